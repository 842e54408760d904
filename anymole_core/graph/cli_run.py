"""`anymole run WORKFLOW.json [--out DIR] [--set NODE_ID.INPUT=VALUE ...] [--models DIR]`.

anymole_core/cli.py calls `add_run_subcommand(subparsers)`; the parser's `func` is `cmd_run`.
Exit codes: 0 done, 2 the workflow, a node, an option or the output folder failed (a message naming
it, no traceback; --traceback adds a failing node's), 130 cancelled.
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

from anymole_core.errors import failure_message
from anymole_core.graph.execute import ExecutionError
from anymole_core.graph.outputs import DEFAULT_OUTPUT_DIR


def add_run_subcommand(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run", help="run a ComfyUI workflow file headless (UI or API format)",
        description="Run a workflow JSON (ComfyUI UI or API format) without ComfyUI.")
    p.add_argument("workflow", help="workflow .json (e.g. workflows/baseline.json)")
    p.add_argument("--out", default=DEFAULT_OUTPUT_DIR, help=f"output folder (default ./{DEFAULT_OUTPUT_DIR})")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE_ID.INPUT=VALUE",
                   help="override a widget value, e.g. --set 4.steps=10 (repeatable)")
    p.add_argument("--models", default=None, metavar="DIR",
                   help="model folder (default: $ANYMOLE_MODELS_DIR or ./models/anymole)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="at most N independent nodes at a time, the torch threads shared between them (default: "
                        "what the pack allows the workflow: the AnyMoLe pack runs the estimator beside the video "
                        "stages on a CPU; 1: one node at a time, as ComfyUI)")
    p.add_argument("--check", action="store_true", help="only parse and validate, run nothing")
    p.add_argument("--quiet", "-q", action="store_true", help="print only errors and the files written")
    p.add_argument("--traceback", action="store_true", help="show the Python traceback of a failing node")
    p.set_defaults(func=cmd_run)
    return p


def _print_ui(res, out) -> None:
    for nid in res.order:
        ui = res.ui.get(nid) or {}
        for line in ui.get("text", []) if isinstance(ui, dict) else []:
            print(f"node {nid}: {line}", file=out)


def _workflow_note(path) -> str:
    """The workflow's own description (extra.anymole.description), e.g. that it is the smoke configuration."""
    from anymole_core.graph.workflow import read_json, workflow_description

    try:
        return workflow_description(read_json(path))
    except Exception:  # noqa: BLE001 - a note is optional; the run reports a broken file itself
        return ""


EXIT_FAILED = 2
EXIT_CANCELLED = 130


def cmd_run(args: argparse.Namespace) -> int:
    err = sys.stderr
    pack = getattr(args, "pack", None)
    if pack is None:
        print("error: `anymole run` needs a node pack to run workflows with: use the `anymole` command the pack "
              "installs (or `python -m anymole_nodes.cli run ...`)", file=err)
        return EXIT_FAILED
    prepare, run_workflow = pack.prepare, pack.run_workflow
    # on a terminal a progress bar may be on the line: clear it first (the bar redraws below the message)
    clear = "\r\x1b[K" if getattr(err, "isatty", lambda: False)() else ""
    log = None if args.quiet else (lambda msg: print(clear + msg, file=err, flush=True))
    try:
        if getattr(args, "check", False):
            plan = prepare(args.workflow, args.overrides, out_dir=args.out, models_dir=args.models)
            for w in plan.graph.warnings:
                print(f"warning: {w}", file=err)
            print(f"ok: {len(plan.order)} node(s) would run, outputs {', '.join(plan.outputs)}")
            return 0
        note = _workflow_note(args.workflow)
        if note:
            print(f"workflow: {note}", file=sys.stdout, flush=True)
        jobs = getattr(args, "jobs", None)
        if jobs is not None and jobs < 1:
            print(f"error: --jobs {jobs}: give 1 or more nodes at a time", file=err)
            return EXIT_FAILED
        res = run_workflow(args.workflow, args.out, args.overrides, models_dir=args.models, log=log,
                           **({} if jobs is None else {"jobs": jobs}))
    except ExecutionError as e:
        if getattr(args, "traceback", False) and e.traceback_text:
            print(e.traceback_text, file=err)
        if e.cancelled:
            print(f"cancelled: {e}", file=err)
            return getattr(e.cause, "exit_code", EXIT_CANCELLED)
        print(f"error: {e}", file=err)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("aborted", file=err)
        return EXIT_CANCELLED
    except Exception as e:  # noqa: BLE001 - workflow, option, output-folder, OS and memory failures: one message
        print(f"error: {failure_message(e)}", file=err)
        return EXIT_FAILED
    if not args.quiet:
        _print_ui(res, sys.stdout)
        print(f"ran {len(res.order)} node(s) in {res.seconds:.2f}s; output folder {res.out_dir}", file=err)
        note = _workflow_note(args.workflow)
        if "SMOKE" in note:
            print("note: this was the SMOKE CONFIGURATION (tiny random video model and estimator backbone): the "
                  "motion shows the pipeline runs, not the paper's quality; use workflows/anymole_full.json with "
                  "the model files for real results", file=sys.stdout)
    for f in res.files:
        print(f)
    return 0
