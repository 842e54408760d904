"""BVH (Biovision hierarchy) reading and writing, with no third-party parser.

Conventions (the same as the independent `bvhio` package, checked in tests):
- a joint's rotation channels, in file order, are intrinsic Euler angles in degrees
  ("Zrotation Xrotation Yrotation" is R = Rz @ Rx @ Ry);
- position channels (on roots or any other joint) *replace* the OFFSET component they name;
- local transform = T(translation) R(rotation); End Sites are kept in `skeleton.end_sites` (joint
  index -> offset) for writing back, they are not joints.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import torch

from .. import limits
from ..errors import FormatError
from ..fileio import read_regular_file
from ..rig.rotations import euler_filter, quat_to_euler
from ..rig.skeleton import Character, Motion, Skeleton
from ._util import FLOAT32_MAX, atomic_write, check_storable, q_axis, q_mul, q_normalise

_AX = {"X": 0, "Y": 1, "Z": 2}
_POS = {"xposition": "Xposition", "yposition": "Yposition", "zposition": "Zposition"}
_ROT = {"xrotation": "Xrotation", "yrotation": "Yrotation", "zrotation": "Zrotation"}
_SCALE = {"xscale", "yscale", "zscale"}


@dataclass
class BvhLayout:
    """What a BVH file says beyond the Skeleton: each joint's channel list, in file order."""

    channels: list[tuple[str, ...]] = field(default_factory=list)
    frame_time: float = 1.0 / 30.0
    names: tuple[str, ...] = ()


# ----------------------------------------------------------------------------- reading

# a (token, line) pair costs about 140 bytes in CPython (the tuple, the string, the line number, the list's
# pointer), and a hierarchy line of n characters holds at most (n + 1) / 2 tokens
TOKEN_BYTES_PER_CHAR = 72


class _Tokens:
    """Whitespace tokens with line numbers, so errors can say where the file went wrong."""

    def __init__(self, path: Path, lines: list[str]):
        self.path = path
        limits.check_memory(float(sum(len(line) + 1 for line in lines)) * TOKEN_BYTES_PER_CHAR,
                            f"{path}: the hierarchy's {len(lines):,} lines as tokens")
        self.toks: list[tuple[str, int]] = []
        for ln, line in enumerate(lines, 1):
            for t in line.split():
                self.toks.append((t, ln))
        self.i = 0

    def error(self, problem: str) -> FormatError:
        ln = self.toks[min(self.i, len(self.toks) - 1)][1] if self.toks else 0
        return FormatError(self.path, f"{problem} (line {ln})")

    def peek(self) -> Optional[str]:
        return self.toks[self.i][0] if self.i < len(self.toks) else None

    def next(self, what: str) -> str:
        if self.i >= len(self.toks):
            raise FormatError(self.path, f"file is truncated: expected {what} but the file ended")
        t = self.toks[self.i][0]
        self.i += 1
        return t

    def expect(self, word: str) -> None:
        t = self.next(repr(word))
        if t.upper() != word.upper():
            self.i -= 1
            raise self.error(f"expected {word!r} but found {t!r}")

    def number(self, what: str) -> float:
        t = self.next(what)
        try:
            v = float(t)
        except ValueError:
            self.i -= 1
            raise self.error(f"expected a number for {what} but found {t!r}") from None
        if not math.isfinite(v):
            self.i -= 1
            raise self.error(f"{what} is not a finite number ({t!r})")
        return v

    def rest_of_line(self) -> str:
        """Joint names may contain spaces: take every token left on the current line (minus '{')."""
        if self.i >= len(self.toks):
            raise FormatError(self.path, "file is truncated: expected a joint name")
        ln = self.toks[self.i][1]
        parts = []
        while self.i < len(self.toks) and self.toks[self.i][1] == ln and self.toks[self.i][0] != "{":
            parts.append(self.toks[self.i][0])
            self.i += 1
        return " ".join(parts)


def _channels(tk: _Tokens, name: str) -> tuple[str, ...]:
    """The CHANNELS line of a joint (after the keyword): count, then that many channel names."""
    t = tk.next("channel count")
    if not re.fullmatch(r"[0-9]+", t):  # ASCII digits (str.isdigit takes superscripts, which int() refuses)
        tk.i -= 1
        raise tk.error(f"joint {name!r}: CHANNELS needs a count, found {t!r}")
    n = int(t)
    if n > 64:
        raise tk.error(f"joint {name!r}: CHANNELS {n} is more than any joint can have")
    got = []
    for k in range(n):
        c = tk.next(f"channel {k + 1} of {n} for joint {name!r}")
        cl = c.lower()
        if cl in _POS:
            got.append(_POS[cl])
        elif cl in _ROT:
            got.append(_ROT[cl])
        elif cl in _SCALE:
            got.append(c[0].upper() + "scale")
        else:
            tk.i -= 1
            raise tk.error(f"joint {name!r}: CHANNELS {n} lists {k} channel names, then {c!r} "
                           "(wrong channel count or unknown channel)")
    return tuple(got)


def _parse_hierarchy(tk: _Tokens):
    """The joint tree, read with an explicit stack (no recursion on the file's nesting depth)."""
    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[tuple[str, ...]] = []
    end_sites: dict[int, np.ndarray] = {}
    max_joints, max_depth = limits.JOINTS.value, limits.DEPTH.value

    def offset() -> list[float]:
        tk.expect("OFFSET")
        return [tk.number("OFFSET x"), tk.number("OFFSET y"), tk.number("OFFSET z")]

    def open_joint(parent: int, depth: int) -> int:
        if len(names) >= max_joints:
            raise tk.error(f"more than {max_joints:,} joints: over the {limits.JOINTS.name} limit "
                           f"(set {limits.JOINTS.env} to raise it)")
        if depth > max_depth:
            raise tk.error(f"joints nested more than {max_depth:,} deep: over the {limits.DEPTH.name} limit "
                           f"(set {limits.DEPTH.env} to raise it)")
        name = tk.rest_of_line() or f"joint{len(names)}"
        tk.expect("{")
        idx = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(offset())
        chans: tuple[str, ...] = ()
        if (tk.peek() or "").upper() == "CHANNELS":
            tk.next("CHANNELS")
            chans = _channels(tk, name)
        channels.append(chans)
        return idx

    tk.expect("HIERARCHY")
    if (tk.peek() or "").upper() != "ROOT":
        raise tk.error("expected ROOT after HIERARCHY")
    while (tk.peek() or "").upper() == "ROOT":
        tk.next("ROOT")
        stack = [open_joint(-1, 1)]
        while stack:
            idx = stack[-1]
            t = tk.next(f"'}}' closing joint {names[idx]!r}")
            tu = t.upper()
            if tu == "}":
                stack.pop()
            elif tu == "JOINT":
                stack.append(open_joint(idx, len(stack) + 1))
            elif tu == "END":
                tk.expect("Site")
                tk.expect("{")
                end_sites[idx] = np.asarray(offset(), np.float64)
                tk.expect("}")
            else:
                tk.i -= 1
                raise tk.error(f"unexpected {t!r} inside joint {names[idx]!r}")
    return names, parents, offsets, channels, end_sites


def _decode(path: Path, raw: bytes) -> str:
    """UTF-8 (a byte-order mark is dropped); other bytes are read as Latin-1 and reported, never replaced."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        warnings.warn(f"{path}: not UTF-8 text (byte 0x{raw[e.start]:02x} on line {line}); read as Latin-1, so "
                      "joint names keep every byte", stacklevel=4)
        return raw.decode("latin-1")


def _header_int(path: Path, line: str, k: int) -> int:
    value = line.split(":", 1)[1].strip() if ":" in line else line.strip()[len("frames"):].strip()
    if not re.fullmatch(r"[-+]?\d+", value):
        raise FormatError(path, f"the frame count must be a whole number, got {value!r} (line {k + 1})")
    return int(value)


def _header(path: Path, lines: list[str], mline: int) -> tuple[int, float, int]:
    """(frames, frame time, first frame line) from the lines after MOTION."""
    head = _Tokens(path, lines[mline:mline + 3])
    head.toks = [(t, ln + mline) for t, ln in head.toks]
    head.expect("MOTION")
    frames = frame_time = None
    body_start = mline + 1
    for k in range(mline + 1, min(mline + 4, len(lines))):
        l = lines[k].strip()
        low = l.lower().replace(" ", "").replace("\t", "")
        if low.startswith("frames:") or (low.startswith("frames") and not low.startswith("frametime")):
            frames = _header_int(path, l, k)
            body_start = k + 1
        elif low.startswith("frametime"):
            m = re.fullmatch(r"\s*([-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)\s*", l.split(":", 1)[-1])
            if not m:
                raise FormatError(path, f"cannot read the frame time from {l!r} (line {k + 1})")
            frame_time = float(m.group(1))
            body_start = k + 1
            break
    if frames is None:
        raise FormatError(path, "file is truncated or malformed: no 'Frames:' line after MOTION")
    if frame_time is None:
        raise FormatError(path, "file is truncated or malformed: no 'Frame Time:' line after MOTION")
    if frames < 0:
        raise FormatError(path, f"negative frame count {frames}")
    if not (frame_time > 0 and math.isfinite(frame_time) and math.isfinite(1.0 / frame_time)):
        raise FormatError(path, f"frame time must be a positive number with a finite frame rate, got {frame_time}")
    return frames, frame_time, body_start


def _frame_block(path: Path, lines: list[str], body_start: int, frames: int, nch: int) -> np.ndarray:
    """The [frames, channels] values; every line-count problem named precisely."""
    limits.enforce(limits.FRAMES, frames, f"{path}: 'Frames:'")
    limits.check_memory(float(frames) * max(nch, 1) * 80, f"{path}: {frames:,} frames x {nch} channels")
    rows = [l for l in lines[body_start:] if l.strip()]
    # a row at a time, each split once (the whole block as tokens would be ~50x the text); a non-numeric value
    # is reported after the line counts are checked, as the first problem is the one to fix
    values: list[Optional[np.ndarray]] = []
    counts: list[int] = []
    bad: Optional[tuple[int, str]] = None  # (row, the first non-numeric value)
    for k, r in enumerate(rows):
        vals = r.split()
        counts.append(len(vals))
        try:
            values.append(np.array(vals, dtype=np.float64))
        except ValueError:
            values.append(None)
            if bad is None:
                bad = (k, next(t for t in vals if not _is_float(t)))
    total = sum(counts)
    if total != frames * nch:  # (values wrapped over several lines are fine when the total matches)
        if len(rows) > frames and all(n == nch for n in counts[:frames]):
            warnings.warn(f"{path}: {len(rows) - frames} extra frame lines after the {frames} declared; ignored",
                          stacklevel=4)
            values = values[:frames]
            bad = bad if bad is not None and bad[0] < frames else None
        else:
            for k, n in enumerate(counts[:frames]):
                if n != nch:
                    last = " (the file looks truncated)" if k == len(rows) - 1 and n < nch else ""
                    raise FormatError(path, f"frame {k} (line {body_start + 1 + k}) has {n} values but the hierarchy "
                                            f"declares {nch} channels{last}")
            if len(rows) < frames:
                raise FormatError(path, f"file is truncated: header says {frames} frames but only {len(rows)} "
                                        "frame lines follow")
            raise FormatError(path, f"frame data has {total} values; {frames} frames x {nch} channels "
                                    f"need {frames * nch}")
    if bad is not None:
        raise FormatError(path, f"non-numeric value {bad[1]!r} in the frame data")
    data = (np.concatenate(values) if values else np.zeros(0)).reshape(frames, nch)
    if not np.isfinite(data).all():
        f, c = np.argwhere(~np.isfinite(data))[0]
        raise FormatError(path, f"frame {f} channel {c} is not a finite number (NaN/inf keys)")
    if data.size and np.abs(data).max() > FLOAT32_MAX:
        f, c = np.argwhere(np.abs(data) > FLOAT32_MAX)[0]
        raise FormatError(path, f"frame {f} channel {c} is {data[f, c]:.3g}, beyond the 32-bit range the pack "
                                f"computes in (|x| < {FLOAT32_MAX:.3g})")
    return data


def _parse(path: Path):
    text = _decode(path, read_regular_file(path, "BVH file"))
    lines = text.splitlines()
    # Split at the MOTION line: the hierarchy is tokenised, the frame block is parsed in bulk.
    mline = next((i for i, l in enumerate(lines) if l.strip().upper().startswith("MOTION")), None)
    tk = _Tokens(path, lines if mline is None else lines[:mline])
    if not tk.toks:
        if mline is not None:
            raise FormatError(path, "no HIERARCHY section: the file has a MOTION block but no skeleton (a BVH file "
                                    "starts with HIERARCHY and a ROOT joint, then MOTION)")
        raise FormatError(path, "file is empty")
    names, parents, offsets, channels, end_sites = _parse_hierarchy(tk)
    if tk.peek() is not None:
        raise tk.error(f"unexpected {tk.peek()!r} after the hierarchy (expected MOTION)")
    if mline is None:
        raise FormatError(path, "file is truncated: no MOTION section")
    big = [k for k, o in enumerate(offsets) if max(abs(x) for x in o) > FLOAT32_MAX]
    if big:
        raise FormatError(path, f"joint {names[big[0]]!r} has an OFFSET beyond the 32-bit range the pack computes "
                                f"in (|x| < {FLOAT32_MAX:.3g})")
    frames, frame_time, body_start = _header(path, lines, mline)
    nch = sum(len(c) for c in channels)
    data = _frame_block(path, lines, body_start, frames, nch)
    return names, parents, offsets, channels, end_sites, frame_time, data


def _is_float(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return False


def _nice_fps(frame_time: float) -> float:
    """1/frame_time, snapped to a nearby integer (files store 0.0333333 for 30 fps)."""
    fps = 1.0 / frame_time
    r = round(fps)
    return float(r) if r > 0 and abs(fps - r) < 5e-4 * r else fps


def read_bvh_layout(path: str | os.PathLike) -> BvhLayout:
    """Each joint's channel list and the frame time, e.g. to write a motion back in the same layout."""
    names, parents, offsets, channels, end_sites, ft, _ = _parse(Path(path))
    return BvhLayout(channels=list(channels), frame_time=ft, names=tuple(names))


def read_bvh_frames(path: str | os.PathLike) -> tuple[list[tuple[str, str]], np.ndarray]:
    """The MOTION block as written: (joint name, channel) per column, and the values [T, columns]
    (degrees for rotations), e.g. to check how far a channel jumps between frames."""
    names, _, _, channels, _, _, data = _parse(Path(path))
    return [(names[j], c) for j, chans in enumerate(channels) for c in chans], data


def read_bvh(path: str | os.PathLike) -> tuple[Character, Motion]:
    """Read a BVH file: a Character (skeleton only, clip "bvh") and its Motion at the file's frame rate."""
    path = Path(path)
    names, parents, offsets, channels, end_sites, frame_time, data = _parse(path)
    skel = Skeleton(names=tuple(names), parents=np.asarray(parents), offsets=np.asarray(offsets), end_sites=end_sites)
    J = len(names)
    T = data.shape[0]
    limits.check_motion(T, J, f"{path}: the motion")
    fps = _nice_fps(frame_time)
    if T == 0:
        warnings.warn(f"{path}: the file has 0 frames; using the rest pose as a 1-frame motion", stacklevel=2)
        motion = skel.rest_pose().replace(fps=fps, name=path.stem)
    else:
        trans = np.repeat(skel.offsets[None], T, axis=0).copy()
        rots = np.zeros((T, J, 4))
        rots[..., 0] = 1.0
        col = 0
        scale_warned = False
        for j, chans in enumerate(channels):
            q = None
            for c in chans:
                ax = _AX[c[0]]
                if c.endswith("position"):
                    trans[:, j, ax] = data[:, col]
                elif c.endswith("rotation"):
                    qa = q_axis(ax, np.deg2rad(data[:, col]))
                    q = qa if q is None else q_mul(q, qa)
                elif not scale_warned:
                    warnings.warn(f"{path}: scale channels are not supported and are ignored", stacklevel=2)
                    scale_warned = True
                col += 1
            if q is not None:
                rots[:, j] = q_normalise(q)
        motion = Motion(rots, trans, fps, path.stem)  # made sign-continuous by Motion
    char = Character(skeleton=skel, meshes=(), name=path.stem, source=str(path), clips={"bvh": motion})
    return char, motion


# ----------------------------------------------------------------------------- writing

def _children_lists(skeleton: Skeleton) -> list[list[int]]:
    """Each joint's children in index order, in one pass (children(j) per joint is quadratic)."""
    kids: list[list[int]] = [[] for _ in range(skeleton.num_joints)]
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


def _frame_time_text(path: Path, fps: float) -> str:
    """Frame Time with enough digits that it reads back as the same rate (1e-300 s must not become 0)."""
    ft = 1.0 / float(fps)
    text = f"{ft:.10g}"
    back = float(text)
    if not (math.isfinite(ft) and back > 0 and math.isfinite(1.0 / back)
            and abs(_nice_fps(back) - fps) <= 1e-6 * fps):
        raise FormatError(path, f"frame rate {fps:g} fps cannot be stored as a BVH Frame Time; nothing was written")
    return text


def _dfs_order(skeleton: Skeleton) -> list[int]:
    order: list[int] = []
    stack = list(reversed(skeleton.roots))
    kids = _children_lists(skeleton)
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(kids[j]))
    return order


def _usable_layout(chans: Sequence[str]) -> bool:
    rot = [c[0] for c in chans if c.endswith("rotation")]
    pos = [c[0] for c in chans if c.endswith("position")]
    ok_rot = len(rot) == 3 and len(set(rot)) == 3
    ok_pos = len(pos) in (0, 3) and len(set(pos)) == len(pos)
    return ok_rot and ok_pos and all(c.endswith(("rotation", "position")) for c in chans)


def _fmt(v: float, digits: int) -> str:
    s = f"{v:.{digits}g}"
    return "0" if s in ("-0", "0") else s


def write_bvh(path: str | os.PathLike, skeleton: Skeleton, motion: Motion, order: str = "ZXY",
              channels: Optional[Sequence[Sequence[str]]] = None, overwrite: bool = False) -> Path:
    """Write `motion` on `skeleton` as BVH (see `bvh_bytes`); returns the path. Never overwrites unless asked."""
    return atomic_write(path, bvh_bytes(path, skeleton, motion, order, channels), overwrite=overwrite)


def _check_writable(path: Path, skeleton: Skeleton, motion: Motion, order: str,
                    channels: Optional[Sequence[Sequence[str]]]) -> None:
    if motion.num_joints != skeleton.num_joints:
        raise FormatError(path, f"motion has {motion.num_joints} joints but the skeleton has {skeleton.num_joints}")
    if len(order) != 3 or set(order) != {"X", "Y", "Z"}:
        raise FormatError(path, f"BVH rotation order must be a permutation of XYZ, got {order!r}")
    if motion.num_frames == 0:
        raise FormatError(path, "motion has no frames")
    J = skeleton.num_joints
    if J == 0:
        raise FormatError(path, "skeleton has no joints")
    if channels is not None and len(channels) != J:
        raise FormatError(path, f"channel layout has {len(channels)} joints but the skeleton has {J}")
    check_storable(path, skeleton.offsets, "a joint OFFSET")
    check_storable(path, motion.translations, "a joint translation")
    check_storable(path, skeleton.rest_scales, "a joint scale")


def _baked_scales(path: Path, skeleton: Skeleton, motion: Motion) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(accumulated scale per joint [J], scaled offsets [J,3], scaled translations [T,J,3]): BVH has no
    scale channel, so a joint's translation is scaled by the accumulated scale of its ancestors."""
    rs = skeleton.rest_scales
    if not np.allclose(rs, 1.0, atol=1e-6):
        if not np.allclose(rs, rs.mean(1, keepdims=True), rtol=1e-4):
            warnings.warn(f"{path}: non-uniform joint scales cannot be stored in BVH; using their mean", stacklevel=3)
    su = rs.mean(1)
    cum = np.ones(skeleton.num_joints)
    for j, p in enumerate(skeleton.parents):
        cum[j] = su[j] * (cum[p] if p >= 0 else 1.0)
    pscale = np.array([cum[p] if p >= 0 else 1.0 for p in skeleton.parents])
    return cum, skeleton.offsets * pscale[:, None], motion.translations * pscale[None, :, None]


def _channel_layout(skeleton: Skeleton, motion: Motion, order: str, channels: Optional[Sequence[Sequence[str]]],
                    size: float) -> list[tuple[str, ...]]:
    """Per joint its CHANNELS: the given layout where it can carry the motion, else position channels
    (roots and joints with animated translations) then rotations in `order`."""
    animated = np.abs(motion.translations - skeleton.offsets[None]).max(axis=(0, 2)) > 1e-7 * size
    layout: list[tuple[str, ...]] = []
    for j in range(skeleton.num_joints):
        need_pos = skeleton.parents[j] < 0 or bool(animated[j])
        chans = tuple(channels[j]) if channels is not None else ()
        if chans and _usable_layout(chans) and (not need_pos or any(c.endswith("position") for c in chans)):
            layout.append(chans)
        else:
            rot = tuple(f"{a}rotation" for a in order)
            layout.append((("Xposition", "Yposition", "Zposition") if need_pos else ()) + rot)
    return layout


def _vec(v) -> str:
    return " ".join(_fmt(float(x), 10) for x in v)


def _end_site_lines(skeleton: Skeleton, j: int, ind: str, kids: list[list[int]], offsets: np.ndarray,
                    cum: np.ndarray, size: float) -> list[str]:
    """The End Site block below joint j: its own, or (BVH needs something below a leaf) a short stub
    along the incoming bone."""
    site = skeleton.end_sites.get(j) if isinstance(skeleton.end_sites, dict) else None
    if site is None and not kids[j]:
        o = np.asarray(offsets[j], np.float64)
        n = np.linalg.norm(o)
        site = o / n * max(0.25 * n, 1e-3 * size) if n > 1e-9 * size else np.array([0.0, 0.02 * size, 0.0])
    elif site is not None:
        site = np.asarray(site, np.float64).reshape(-1)[:3] * cum[j]
    if site is None:
        return []
    return [f"{ind}\tEnd Site", f"{ind}\t{{", f"{ind}\t\tOFFSET {_vec(site)}", f"{ind}\t}}"]


def _hierarchy_lines(skeleton: Skeleton, layout: list[tuple[str, ...]], offsets: np.ndarray, cum: np.ndarray,
                     size: float) -> list[str]:
    """The HIERARCHY section, depth-first with an explicit stack (no recursion on the skeleton's
    depth): ("open", j, depth) writes a joint's header and schedules its children, ("close", j,
    depth) its End Site and brace."""
    kids = _children_lists(skeleton)
    out: list[str] = ["HIERARCHY"]
    todo: list[tuple[str, int, int]] = [("open", r, 0) for r in reversed(skeleton.roots)]
    while todo:
        op, j, depth = todo.pop()
        ind = "\t" * depth
        if op == "close":
            out.extend(_end_site_lines(skeleton, j, ind, kids, offsets, cum, size))
            out.append(f"{ind}}}")
            continue
        kw = "ROOT" if skeleton.parents[j] < 0 else "JOINT"
        name = " ".join(t if t not in "{}" else "_" for t in skeleton.names[j].split()) or f"joint{j}"
        out.extend([f"{ind}{kw} {name}", f"{ind}{{", f"{ind}\tOFFSET {_vec(offsets[j])}",
                    f"{ind}\tCHANNELS {len(layout[j])} {' '.join(layout[j])}"])
        todo.append(("close", j, depth))
        todo.extend(("open", c, depth + 1) for c in reversed(kids[j]))
    return out


def _motion_lines(path: Path, skeleton: Skeleton, motion: Motion, layout: list[tuple[str, ...]],
                  trans: np.ndarray) -> list[str]:
    """The MOTION section: columns in DFS order, each joint's channels in its layout order (Euler
    angles per joint in its own order, each frame's triple the one nearest the previous frame's:
    rig.rotations.euler_filter, so a channel jumps only as far as the rotation moves)."""
    q = torch.tensor(np.array(motion.rotations, np.float64))
    euler: dict[str, np.ndarray] = {}
    for o in {"".join(c[0] for c in ch if c.endswith("rotation")) for ch in layout}:
        euler[o] = euler_filter(quat_to_euler(q, o, degrees=True), o, degrees=True).numpy()
    cols = []
    for j in _dfs_order(skeleton):
        o = "".join(c[0] for c in layout[j] if c.endswith("rotation"))
        k = 0
        for c in layout[j]:
            if c.endswith("position"):
                cols.append(("%.9g", trans[:, j, _AX[c[0]]]))
            else:
                cols.append(("%.6f", euler[o][:, j, k]))
                k += 1
    T = motion.num_frames
    out = ["MOTION", f"Frames: {T}", f"Frame Time: {_frame_time_text(path, motion.fps)}"]
    fmt = " ".join(f for f, _ in cols)
    mat = np.stack([c for _, c in cols], axis=1) if cols else np.zeros((T, 0))
    mat = np.where(np.abs(mat) < 1e-12, 0.0, mat)
    check_storable(path, mat, "the frame data")
    out.extend(fmt % tuple(mat[t]) for t in range(T))
    return out


def bvh_bytes(
    path: str | os.PathLike,
    skeleton: Skeleton,
    motion: Motion,
    order: str = "ZXY",
    channels: Optional[Sequence[Sequence[str]]] = None,
) -> bytes:
    """`motion` on `skeleton` as BVH file contents (`path` names the file in messages).

    Every joint gets rotation channels in `order` (intrinsic, as read); roots, and any joint whose
    translation is animated or differs from its offset, also get position channels. `channels`
    (per joint index, e.g. `read_bvh_layout(src).channels`) keeps a file's original layout where it
    can carry the motion. Rest rotations (glTF) need no special care because motion rotations are
    full local rotations; static uniform scales are baked into offsets. Joints are written in
    depth-first order (the order `read_bvh` returns).
    """
    path = Path(path)
    order = order.upper()
    _check_writable(path, skeleton, motion, order, channels)
    size = skeleton.size()
    cum, offsets, trans = _baked_scales(path, skeleton, motion)
    layout = _channel_layout(skeleton, motion, order, channels, size)
    out = _hierarchy_lines(skeleton, layout, offsets, cum, size) + _motion_lines(path, skeleton, motion, layout, trans)
    return ("\n".join(out) + "\n").encode("utf-8")
