"""Defining the in-betweening task: context frames and keyframes."""

from __future__ import annotations

from . import _comfy
from ._base import ANYMOLE_CHARACTER, ANYMOLE_MOTION, ANYMOLE_TASK, STRING, Bool, Combo, Int, Out, Socket, String, node


def parse_int_list(text: str) -> list[int]:
    from anymole_core.errors import TaskError

    text = (text or "").replace(";", ",").strip()
    if not text:
        return []
    try:
        return [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise TaskError(f"keyframes must be a comma-separated list of frame numbers, got {text!r}") from None


@node(category="AnyMoLe/task", display="Define Task (AnyMoLe)",
      inputs=[Socket("character", ANYMOLE_CHARACTER), Socket("motion", ANYMOLE_MOTION),
              Int("context_frames", 61, min=2, max=100000, tooltip="frames 0..N-1 are known (paper: 2 s at 30 fps)"),
              Int("keyframe_interval", 30, min=2, max=100000, tooltip="a keyframe every K frames after the context"),
              Int("num_keyframes", 0, min=0, max=10000, tooltip="0 = as many as fit in the motion"),
              String("keyframes", "", tooltip="explicit keyframe list, e.g. 90,120,150 (overrides the interval)"),
              Bool("loop", False, tooltip="repeat a cyclic clip (Fox Walk/Run) to reach the needed length"),
              Combo("part_colours", ["auto", "on", "off"], default="auto",
                    tooltip="paint body parts in colours for rendering (left reds, right blues) so legs can be told "
                            "apart; auto = untextured single-colour meshes only")],
      outputs=[Out(ANYMOLE_TASK, "task"),
               Out(STRING, "summary", "the known and generated frames in one line of text")])
class DefineTask:
    """Which frames are known (context + keyframes) and which are generated."""

    def run(self, character, motion, context_frames, keyframe_interval, num_keyframes, keyframes, loop,
            part_colours="auto"):
        from anymole_core.task import make_task

        task = make_task(character, motion, n_context=context_frames, keyframe_interval=keyframe_interval,
                         keyframes=parse_int_list(keyframes) or None, num_keyframes=num_keyframes or None, loop=loop,
                         part_colours=part_colours)
        summary = (f"context 0..{task.n_context - 1}, keyframes {list(task.keyframes)}, "
                   f"{len(task.generated_frames)} generated frames in {len(task.gaps())} gap(s) at {task.fps:g} fps")
        return _comfy.with_ui(_comfy.text_ui(summary), task, summary)
