"""The in-betweening task: which frames are known (context + keyframes) and which are generated."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from . import limits
from .errors import TaskError
from .formats.part_colours import colour_parts
from .rig.skeleton import Character, Motion


@dataclass(frozen=True, eq=False)
class Task:
    """motion: the input motion (ground truth where it has one) at `fps`; frames 0..n_context-1 are the
    context; `keyframes` are sorted frame indices after the context; everything between the last context
    frame and the last keyframe that is not a keyframe is generated (and scored)."""

    character: Character
    motion: Motion
    n_context: int
    keyframes: tuple[int, ...]
    has_ground_truth: bool = True

    @property
    def fps(self) -> float:
        return self.motion.fps

    @property
    def end_frame(self) -> int:
        return self.keyframes[-1]

    @property
    def num_frames(self) -> int:
        """Frames of the in-betweened result: 0..last keyframe."""
        return self.end_frame + 1

    @property
    def known_frames(self) -> np.ndarray:
        return np.array(sorted(set(range(self.n_context)) | set(self.keyframes)), dtype=np.int64)

    @property
    def generated_frames(self) -> np.ndarray:
        known = set(self.known_frames.tolist())
        return np.array([f for f in range(self.n_context, self.end_frame + 1) if f not in known], dtype=np.int64)

    def gaps(self) -> list[tuple[int, int]]:
        """(a, b) pairs of consecutive known frames with generated frames strictly between them."""
        anchors = [self.n_context - 1] + list(self.keyframes)
        return [(a, b) for a, b in zip(anchors[:-1], anchors[1:]) if b - a > 1]

    def frame_times(self, frames: Sequence[int] | np.ndarray) -> np.ndarray:
        return np.asarray(frames, dtype=np.float64) / self.fps


def make_task(
    character: Character,
    motion: Motion,
    n_context: int = 61,
    keyframe_interval: Optional[int] = 30,
    keyframes: Optional[Sequence[int]] = None,
    num_keyframes: Optional[int] = None,
    loop: bool = False,
    has_ground_truth: bool = True,
    part_colours: str = "auto",
) -> Task:
    """Build and check a task. Default: the paper's 2 s context at 30 fps and a keyframe every second.

    `part_colours` ("auto" | "on" | "off", see formats/part_colours.py): the task's character (what is
    rendered, generated and read back) gets per-part colours where its mesh is plain (untextured, one
    colour); the character passed in, and so what is saved, keeps its own look.

    Either an explicit keyframe list or an interval (keyframes n_context-1+k*interval while they fit,
    or exactly `num_keyframes` of them). `loop=True` repeats a cyclic clip to reach the needed length.
    """
    motion.check_skeleton(character.skeleton)
    if n_context < 2:
        raise TaskError(f"the context needs at least 2 frames, got {n_context}")
    t = motion.num_frames
    if keyframes is not None and len(keyframes) > 0:
        kf = [int(k) for k in keyframes]
    else:
        kf = _interval_keyframes(n_context, keyframe_interval, num_keyframes, t, loop, motion.num_joints)
    if sorted(kf) != kf or len(set(kf)) != len(kf):
        raise TaskError(f"keyframes must be strictly increasing, got {kf}")
    if kf[0] <= n_context - 1:
        raise TaskError(f"the first keyframe ({kf[0]}) must come after the context (frames 0..{n_context - 1})")
    need = kf[-1] + 1
    if need > t:
        if loop:
            limits.check_motion(need, motion.num_joints, f"the looped motion (frames 0..{kf[-1]})")
            motion = loop_motion(motion, need)
        else:
            have = f"the task needs {need} frames (context {n_context}, last keyframe {kf[-1]}) but the motion has " \
                   f"{t} ({t / motion.fps:.2f} s at {motion.fps:g} fps)"
            if keyframes is not None and len(keyframes) > 0:
                ok = [k for k in kf if k <= t - 1]
                hint = (f"keyframes must be at most frame {t - 1}" + (f" (these fit: {ok})" if ok else ""))
            else:
                fit = max((t - n_context) // max(keyframe_interval, 1), 0)
                max_ctx = t - keyframe_interval
                hint = (f"with this context at most {fit} keyframe(s) of interval {keyframe_interval} fit"
                        + (f"; a context of at most {max_ctx} frames leaves room for one" if max_ctx >= 2 else "")
                        + "; or use a shorter interval")
            raise TaskError(f"{have}: {hint}, or shorten the context, or enable looping for a cyclic clip")
    character = colour_parts(character, part_colours)
    return Task(character=character, motion=motion, n_context=int(n_context), keyframes=tuple(kf),
                has_ground_truth=has_ground_truth)


def _interval_keyframes(n_context: int, interval: Optional[int], num_keyframes: Optional[int], t: int, loop: bool,
                        joints: int) -> list[int]:
    """Keyframes n_context-1+k*interval: `num_keyframes` of them, or as many as fit in t frames.

    The last one is known before the list is built, so a huge count fails on the limits (or as a
    task that does not fit) instead of allocating first.
    """
    if not interval or interval < 2:
        raise TaskError(f"keyframe interval must be at least 2 frames, got {interval}")
    if num_keyframes is not None and num_keyframes < 0:
        raise TaskError(f"the number of keyframes must be at least 1 (0 or empty: as many as fit), got {num_keyframes}")
    start = n_context - 1
    count = num_keyframes or max(max((t - 1 - start) // interval, 0), 1)
    last = start + interval * count
    if loop:
        limits.check_motion(last + 1, joints, f"the looped motion (frames 0..{last})")
    else:
        limits.enforce(limits.FRAMES, last + 1, f"the task (frames 0..{last})")
    return list(range(start + interval, last + 1, interval))


def loop_motion(motion: Motion, num_frames: int) -> Motion:
    """Repeat a cyclic clip to `num_frames`, carrying the root's displacement so it keeps walking.

    The last frame of a cyclic clip equals its first (glTF loops), so each cycle appends frames 1..T-1
    with the root translation offset by the per-cycle displacement.
    """
    r, tr = motion.rotations, motion.translations
    T = r.shape[0]
    if T < 2:
        raise TaskError("cannot loop a motion of fewer than 2 frames")
    step = tr[-1] - tr[0]
    # Only the horizontal drift of moving joints (roots) accumulates; static offsets have zero drift.
    rots, trs = [r], [tr]
    n = T
    k = 1
    while n < num_frames:
        rots.append(r[1:])
        trs.append(tr[1:] + k * step)
        n += T - 1
        k += 1
    return Motion(np.concatenate(rots)[:num_frames], np.concatenate(trs)[:num_frames], motion.fps,
                  motion.name + "(looped)")
