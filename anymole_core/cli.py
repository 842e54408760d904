"""The `anymole` command: inspect, convert, baseline and evaluate motion files (and `run` workflows).

Every subcommand is a small function over the core. Every failure prints one line to stderr naming
the file or option and exits 2, never a traceback: user mistakes (bad files, tasks that do not fit,
bad option values), operating-system errors (disk full, read-only or forbidden folder), running out
of memory, and, as "internal error", bugs (ANYMOLE_TRACEBACK=1 shows their traceback). Ctrl-C exits
130. Warnings from the readers (what a file lost on the way in) are one line each.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect as _inspect
import json
import math
import os
import sys
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

from .errors import AnymoleError, failure_message

EXIT_USER_ERROR = 2
EXIT_CANCELLED = 130
RESULT_CLIP = "anymole"  # the clip name save_motion gives a written result


# ------------------------------------------------------------------------------------------- loading

def _formats():
    """The file-format module, imported on use so `anymole --help` stays fast."""
    from . import formats

    missing = [n for n in ("load_character", "save_motion") if not hasattr(formats, n)]
    if missing:
        raise AnymoleError(f"this installation lacks anymole_core.formats.{', '.join(missing)}")
    return formats


def _load(path: str, clip: Optional[str] = None, fps: Optional[float] = None):
    """(character, motion) from a file, the motion at `fps` when one is asked for (native otherwise)."""
    from .rig.resample import resample_motion

    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no such file: {path}")
    if p.is_dir():
        raise IsADirectoryError(f"{path} is a folder, not a motion file")
    fmt = _formats()
    character, motion = fmt.load_character(str(p), clip=clip, fps=None if fps is None else float(fps))
    if fps is not None and abs(motion.fps - float(fps)) > 1e-9:
        motion = resample_motion(motion, float(fps))
    return character, motion


def _save(path: str, character, motion, overwrite: bool, **extra) -> None:
    fmt = _formats()
    params = _inspect.signature(fmt.save_motion).parameters
    kw = {"overwrite": overwrite} if "overwrite" in params else {}
    kw.update({k: v for k, v in extra.items() if k in params})
    if Path(path).exists() and not overwrite:
        raise AnymoleError(f"{path} already exists; pass --overwrite to replace it")
    fmt.save_motion(str(path), character, motion, **kw)


def _note(msg: str) -> None:
    print(f"anymole: note: {msg}", file=sys.stderr)


def _parse_keyframes(text: Optional[str]) -> Optional[list[int]]:
    if text in (None, ""):
        return None
    try:
        return [int(x) for x in text.replace(" ", "").split(",") if x != ""]
    except ValueError:
        raise AnymoleError(f"--keyframes must be comma-separated frame numbers such as 90,120,150; got {text!r}") from None


def _task(character, motion, args):
    from .task import make_task

    return make_task(
        character,
        motion,
        n_context=args.context_frames,
        keyframe_interval=args.keyframe_interval,
        keyframes=_parse_keyframes(args.keyframes),
        num_keyframes=args.num_keyframes,
        loop=args.loop,
    )


# ------------------------------------------------------------------------------------------- commands

def cmd_inspect(args) -> int:
    character, motion = _load(args.file, args.clip, args.fps)
    sk = character.skeleton
    info = {
        "file": str(args.file),
        "name": character.name,
        "joints": [
            {"index": i, "name": n, "parent": int(p), "parent_name": (sk.names[p] if p >= 0 else None)}
            for i, (n, p) in enumerate(zip(sk.names, sk.parents))
        ],
        "num_joints": sk.num_joints,
        "roots": [sk.names[r] for r in sk.roots],
        "clip": motion.name,
        "num_frames": motion.num_frames,
        "fps": motion.fps,
        "duration_s": motion.duration,
        "clips": [
            {"name": name, "num_frames": m.num_frames, "fps": m.fps, "duration_s": m.duration}
            for name, m in character.clips.items()
        ],
        "meshes": [
            {"name": m.name, "num_vertices": m.num_vertices, "num_faces": m.num_faces} for m in character.meshes
        ],
        "objects": bool(character.objects),
        "size": sk.size(),
    }
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"{args.file}: {sk.num_joints} joints, {motion.num_frames} frames at {motion.fps:g} fps "
          f"({motion.duration:.3f} s), clip {motion.name!r}")
    print("joints:")
    for j in info["joints"]:
        print(f"  {j['index']:3d} {j['name']}  (parent: {j['parent_name'] or '-'})")
    print("clips:" if info["clips"] else "clips: none")
    for c in info["clips"]:
        print(f"  {c['name']}: {c['num_frames']} frames at {c['fps']:g} fps ({c['duration_s']:.3f} s)")
    print("meshes:" if info["meshes"] else "meshes: none")
    for m in info["meshes"]:
        print(f"  {m['name'] or '(unnamed)'}: {m['num_vertices']} vertices, {m['num_faces']} faces")
    return 0


def _clips_to_convert(character, motion, clip: Optional[str]) -> dict:
    """Every clip of the source (each at its own rate unless --fps), or only the one --clip names."""
    clips = dict(character.clips) if character.clips else {motion.name or "clip": motion}
    if clip:
        clips = {name: m for name, m in clips.items() if name == clip} or {clip: motion}
    return clips


def cmd_convert(args) -> int:
    character, motion = _load(args.input, args.clip, args.fps)
    clips = _clips_to_convert(character, motion, args.clip)
    dropped = [n for n in character.clips if n not in clips]
    if Path(args.output).suffix.lower() == ".bvh":
        first = next(iter(clips))
        if len(clips) > 1:
            _note(f"a BVH file holds one clip: wrote {first!r}; not written: {', '.join(map(repr, list(clips)[1:]))} "
                  "(use --clip NAME to convert another)")
        _save(args.output, character, motion, args.overwrite)
        written = {first: motion}
    else:
        out_char = dataclasses.replace(character, clips=clips)
        _save(args.output, out_char, None, args.overwrite, keep_clips=True)
        written = clips
    if dropped:
        _note(f"only clip {args.clip!r} was asked for; not written: {', '.join(map(repr, dropped))}")
    desc = ", ".join(f"{n!r} {m.num_frames} frames at {m.fps:g} fps" for n, m in written.items())
    print(f"wrote {args.output}: {character.skeleton.num_joints} joints, {len(written)} clip(s): {desc}")
    return 0


def cmd_baseline(args) -> int:
    from .baselines import run_baseline

    character, motion = _load(args.input, args.clip, args.fps)
    task = _task(character, motion, args)
    out = run_baseline(task, args.method)
    _save(args.output, character, out, args.overwrite)
    print(f"wrote {args.output}: {args.method} baseline, frames 0..{task.end_frame} at {task.fps:g} fps, "
          f"context {task.n_context}, keyframes {list(task.keyframes)}, {len(task.generated_frames)} generated")
    return 0


def cmd_evaluate(args) -> int:
    from .metrics import evaluate_motion
    from .rig.resample import resample_motion

    character, gt = _load(args.gt, args.clip, args.fps)
    task = _task(character, gt, args)
    pred_char, pred = _load(args.pred, args.pred_clip, task.fps)
    pred_clip = args.pred_clip
    if pred_clip is None and len(pred_char.clips) > 1:
        # An in-betweened GLB carries its result as an added clip ("anymole", written last).
        pred_clip = RESULT_CLIP if RESULT_CLIP in pred_char.clips else list(pred_char.clips)[-1]
        pred = pred_char.clip(pred_clip)
        if abs(pred.fps - task.fps) > 1e-9:
            pred = resample_motion(pred, task.fps)
    if abs(pred.fps - task.fps) > 1e-9:
        pred = resample_motion(pred, task.fps)
    result = evaluate_motion(
        task, pred,
        hemisphere=args.hemisphere,
        quat_space=args.quat_space,
        hierarchy_ratio=args.hierarchy_ratio,
        sign_continuity=not args.no_sign_continuity,
        npss_sequences=args.npss_sequences,
    )
    result["conventions"]["prediction"] = {"file": str(args.pred), "clip": pred.name or pred_clip}
    result["conventions"]["ground_truth"] = {"file": str(args.gt), "clip": gt.name}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"scored {result['num_scored_frames']} generated frames of {args.pred} against {args.gt} "
          f"(context {task.n_context}, keyframes {list(task.keyframes)}, {task.fps:g} fps)")
    print("LaFAN1 family (global quaternions; L2P z-scored with "
          f"{result['conventions']['lafan1']['l2p_stats']}):")
    for k in ("lafan1_l2q", "lafan1_l2p", "lafan1_npss"):
        print(f"  {k:18s} {result[k]:.6f}")
    pj = result["conventions"]["per_joint"]
    print(f"per-joint family ({pj['quat_space']} quaternions, hemisphere {pj['hemisphere']}, "
          f"H ratio {pj['hierarchy_ratio']:g}, height {pj['height']:.4g}):")
    for k in ("l2q_joint", "hl2q_joint", "l2q_joint_mse", "hl2q_joint_mse", "l2p_joint", "l2p_joint_height"):
        print(f"  {k:18s} {result[k]:.6f}")
    return 0


# ------------------------------------------------------------------------------------------- parser

def _number(kind: Callable, lo: float, hi: float = math.inf, lo_open: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number of `kind` in [lo, hi] (or (lo, hi] when lo_open)."""
    def parse(text: str):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if not math.isfinite(v) or v < lo or (lo_open and v == lo) or v > hi:
            rng = f"{'above' if lo_open else 'at least'} {lo:g}" + (f" and at most {hi:g}" if hi < math.inf else "")
            raise argparse.ArgumentTypeError(f"must be a finite number {rng}, got {text!r}")
        return v

    parse.__name__ = kind.__name__
    return parse


_FPS = _number(float, 0.0, 100_000.0, lo_open=True)


def _add_task_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("task (defaults: the paper's 2 s context and a keyframe every second at 30 fps)")
    g.add_argument("--clip", default=None, help="clip name (glTF files with several animations)")
    g.add_argument("--fps", type=_FPS, default=30.0, help="resample the motion to this frame rate first (default 30)")
    g.add_argument("--context-frames", type=_number(int, 2), default=61, help="number of context frames (default 61)")
    g.add_argument("--keyframe-interval", type=_number(int, 2), default=30, help="frames between keyframes (default 30)")
    g.add_argument("--num-keyframes", type=_number(int, 1), default=None,
                   help="exactly this many keyframes (default: all that fit)")
    g.add_argument("--keyframes", default=None, help="explicit keyframe list, e.g. 90,120,150 (overrides the interval)")
    g.add_argument("--loop", action="store_true", help="repeat a cyclic clip to reach the needed length")


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as an exit code instead of sys.exit inside main()."""

    def error(self, message):  # pragma: no cover - exercised through main
        self.print_usage(sys.stderr)
        raise _UsageError(f"{self.prog}: error: {message}")


class _UsageError(Exception):
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="anymole", description="AnyMoLe motion in-betweening tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    p = sub.add_parser("inspect", help="show joints, frames, clips and meshes of a BVH/glTF/GLB file")
    p.add_argument("file")
    p.add_argument("--clip", default=None)
    p.add_argument("--fps", type=_FPS, default=None,
                   help="sample the motion at this rate (default: the file's own rate)")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("convert", help="convert between BVH and GLB (or rewrite in the same format)")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--clip", default=None)
    p.add_argument("--fps", type=_FPS, default=None, help="resample every clip to this frame rate (default: keep)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.set_defaults(func=cmd_convert)

    p = sub.add_parser("baseline", help="in-between with a classic baseline and write the result")
    p.add_argument("input")
    p.add_argument("output")
    p.add_argument("--method", choices=("interp", "zero"), required=True)
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    _add_task_options(p)
    p.set_defaults(func=cmd_baseline)

    p = sub.add_parser("evaluate", help="score a predicted motion against ground truth on the generated frames")
    p.add_argument("pred")
    p.add_argument("gt")
    p.add_argument("--pred-clip", default=None, help="clip of PRED to score (default: the 'anymole' result clip, else its last clip)")
    p.add_argument("--hemisphere", choices=("none", "time_continuity", "align_to_gt"), default="none")
    p.add_argument("--quat-space", choices=("global", "local"), default="global")
    p.add_argument("--hierarchy-ratio", type=_number(float, 0.0, 1.0), default=0.5)
    p.add_argument("--npss-sequences", choices=("gaps", "all"), default="gaps")
    p.add_argument("--no-sign-continuity", action="store_true",
                   help="do not make local quaternions sign-continuous before FK")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    _add_task_options(p)
    p.set_defaults(func=cmd_evaluate)

    _add_run_hook(sub)
    from .graph.batch_ray import add_batch_subcommand

    add_batch_subcommand(sub)
    return parser


def _add_run_hook(sub) -> None:
    """`anymole run`, provided by anymole_core.graph.cli_run when that module exists."""
    try:
        from .graph import cli_run
    except ModuleNotFoundError as e:
        if e.name != __package__ + ".graph.cli_run":
            raise
        return
    cli_run.add_run_subcommand(sub)


def main(argv: Optional[Sequence[str]] = None, pack: Any = None) -> int:
    """The command line. `pack`: the node pack `anymole run` runs workflows with (a module with
    `prepare` and `run_workflow`, e.g. anymole_nodes.headless; the installed `anymole` passes it)."""
    parser = build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except _UsageError as e:
        print(str(e), file=sys.stderr)
        return 2
    except SystemExit as e:  # --help
        return int(e.code or 0)
    func = getattr(args, "func", None)
    if func is None and getattr(args, "command", None) == "run":
        from .graph import cli_run

        func = cli_run.cmd_run
    args.pack = pack
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        try:
            rc = func(args)
        except BrokenPipeError:  # output piped into `head` and closed early
            try:
                sys.stdout = open(os.devnull, "w")
            except OSError:
                pass
            return 0
        except KeyboardInterrupt:
            print("anymole: interrupted", file=sys.stderr)
            return EXIT_CANCELLED
        except Exception as e:  # noqa: BLE001 - every failure is one line, never a traceback
            print(f"anymole: error: {failure_message(e)}", file=sys.stderr)
            return EXIT_USER_ERROR
    return int(rc or 0)


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    print(f"anymole: warning: {message}", file=sys.stderr)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
