"""Baseline in-betweening and evaluation against the ground truth."""

from __future__ import annotations

import json

from . import _comfy
from ._base import ANYMOLE_METRICS, ANYMOLE_MOTION, ANYMOLE_TASK, STRING, Combo, Out, Socket, String, node


@node(category="AnyMoLe/evaluate", display="Baseline In-betweening (AnyMoLe)",
      inputs=[Socket("task", ANYMOLE_TASK), Combo("method", ["interp", "zero"], default="interp",
                                                   tooltip="interp: lerp roots + slerp rotations; zero: hold the last known frame")],
      outputs=[Out(ANYMOLE_MOTION, "motion")])
class BaselineInbetween:
    """Fill the task's gaps with interpolation or zero-velocity (any skeleton)."""

    def run(self, task, method):
        from anymole_core.baselines import run_baseline

        return (run_baseline(task, method),)


def format_metrics(label: str, m: dict) -> str:
    keys = [k for k, v in m.items() if isinstance(v, (int, float))]
    body = ", ".join(f"{k} {m[k]:.5g}" for k in keys)
    return f"{label}: {body}" if label else body


@node(category="AnyMoLe/evaluate", display="Evaluate Motion (AnyMoLe)", output_node=True,
      inputs=[Socket("task", ANYMOLE_TASK), Socket("motion", ANYMOLE_MOTION, "the motion to score against the task's "
                                                                             "ground truth"),
              String("label", "", tooltip="a name for this motion in the text and the saved file"),
              Combo("hemisphere", ["none", "time_continuity", "align_to_gt"], default="none",
                    tooltip="quaternion sign handling before the rotation errors: none, continuous in time, or "
                            "aligned to the ground truth"),
              Combo("quat_space", ["global", "local"], default="global",
                    tooltip="rotation errors on global (LaFAN1) or local joint rotations"),
              String("filename_prefix", "anymole/metrics", tooltip="file name start of the saved .json in the output "
                     "folder; a number is added, nothing is overwritten")],
      outputs=[Out(STRING, "text", "the metrics in one line of text"), Out(STRING, "json", "the metrics as JSON text"),
               Out(ANYMOLE_METRICS, "metrics")])
class EvaluateMotion:
    """All metrics (LaFAN1 and per-joint families) on the generated frames; text, JSON and a saved .json file."""

    @classmethod
    def VALIDATE_INPUTS(cls, filename_prefix):
        """The prefix is checked before anything runs (inside the output folder, no NUL, not too long)."""
        return _comfy.prefix_problem(filename_prefix) or True

    def run(self, task, motion, label, hemisphere, quat_space, filename_prefix):
        from anymole_core.errors import AnymoleError
        from anymole_core.graph.outputs import write_numbered
        from anymole_core.metrics import evaluate_motion

        if not task.has_ground_truth:
            raise AnymoleError("this task has no ground truth to evaluate against")
        metrics = evaluate_motion(task, motion, hemisphere=hemisphere, quat_space=quat_space)
        if label:
            metrics = {"label": label, **metrics}
        text = format_metrics(label, metrics)
        js = json.dumps(metrics, indent=2, default=float)
        path = write_numbered(_comfy.output_dir(), filename_prefix, ".json", js.encode("utf-8"))
        return _comfy.with_ui(_comfy.text_ui(text, f"saved {_comfy.output_relpath(path)}"), text, js, metrics)
