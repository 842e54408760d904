"""Running a batch on Ray: a local Ray instance by default, or an existing cluster (`--address`).

Ray schedules each item as a task with the CPUs and GPUs it asks for, and retries a task whose worker
died (killed, out of memory) up to `retries` times on any node; an item's own failure is a result, not
an exception, so it is never retried (graph/batch.py run_item). Every node of a cluster needs this
pack installed, and the output folder (and the stage cache, `$ANYMOLE_CACHE_DIR`, when shared) on
storage all of them see.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from ..errors import failure_message
from .batch import (BatchError, BatchItem, ItemResult, STAGING, code_digest_of_pack, finished, item_key,
                    item_overrides, read_manifest, run_item, summarise, summary_line, write_results)

EXTRA_HINT = "install the batch extra: pip install 'comfyui-anymole[batch]' (it brings Ray)"


def import_ray():
    """Ray, or a clear error naming the extra that brings it."""
    try:
        import ray
    except ImportError:
        raise BatchError(f"`anymole batch` needs Ray, which is not installed: {EXTRA_HINT}") from None
    return ray


@dataclass(frozen=True)
class BatchSettings:
    """How a batch runs: where (a Ray address, or None for a local instance) and each item's share."""

    address: Optional[str] = None
    cpus_per_item: float = 1.0
    gpus_per_item: float = 0.0
    retries: int = 2
    models_dir: Optional[str] = None
    cache_dir: Optional[str] = None  # default: OUT/.anymole_cache, shared by every item
    common_overrides: tuple[str, ...] = ()

    def problems(self) -> list[str]:
        out = []
        if not (self.cpus_per_item > 0):
            out.append(f"--cpus-per-item must be above 0 (got {self.cpus_per_item})")
        if not (self.gpus_per_item >= 0):
            out.append(f"--gpus-per-item must be 0 or more (got {self.gpus_per_item})")
        if self.retries < 0:
            out.append(f"--retries must be 0 or more (got {self.retries})")
        return out


def _progress(k: int, n: int, r: ItemResult, say: Callable[[str], None]) -> None:
    width = 20
    bar = "#" * round(width * k / max(n, 1))
    tail = f" ({r.error})" if r.error else (f" in {r.seconds:.1f}s" if r.status == "done" else "")
    say(f"[{bar:<{width}}] {k}/{n} {r.name}: {r.status}{tail}")


def run_batch(manifest: os.PathLike | str, workflow: os.PathLike | str, out_dir: os.PathLike | str,
              pack_module: str, settings: BatchSettings = BatchSettings(), *, pack_dir: Optional[Path] = None,
              log: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True)) -> tuple[list[ItemResult], dict]:
    """Run every item of `manifest` with `workflow` into `out_dir`; (results in manifest order, summary).
    Items finished earlier with the same key are skipped; the table is written to OUT/batch_results.*"""
    bad = settings.problems()
    if bad:
        raise BatchError("; ".join(bad))
    wf = Path(workflow)
    if not wf.is_file():
        raise BatchError(f"no workflow at {wf}")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BatchError(f"cannot make the output folder {out}: {e.strerror or e}") from None
    from .workflow import read_json

    wf_bytes, wf_json = wf.read_bytes(), read_json(wf)
    items = read_manifest(manifest)
    code = code_digest_of_pack(pack_dir)
    t0 = time.perf_counter()
    results: dict[str, ItemResult] = {}
    todo: list[tuple[BatchItem, list[str], str]] = []
    for item in items:
        if item.error:
            results[item.name] = ItemResult(item.name, item.line, "failed", item.error)
            continue
        try:
            ov = item_overrides(item, wf_json, settings.common_overrides)
        except Exception as e:  # noqa: BLE001 - the row's own problem
            results[item.name] = ItemResult(item.name, item.line, "failed", str(e))
            continue
        key = item_key(item, wf_bytes, ov, code)
        rec = finished(out, item, key)
        if rec is not None:
            results[item.name] = ItemResult(item.name, item.line, "skipped", key=key, files=rec.get("files", []),
                                            metrics=rec.get("metrics", {}), stage_seconds=rec.get("stage_seconds", {}))
            continue
        todo.append((item, ov, key))
    n, k = len(items), 0
    for r in list(results.values()):
        k += 1
        _progress(k, n, r, log)
    if todo:
        for r in _run_on_ray(todo, wf, out, pack_module, settings, log):
            results[r.name] = r
            k += 1
            _progress(k, n, r, log)
    _tidy_staging(out)
    ordered = [results[i.name] for i in items]
    summary = summarise(ordered, time.perf_counter() - t0)
    write_results(out, ordered, summary)
    log(summary_line(summary))
    return ordered, summary


def _run_on_ray(todo, wf: Path, out: Path, pack_module: str, s: BatchSettings, log):
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        try:
            # no address: always a fresh local instance on the loopback interface, never a cluster some
            # earlier `ray start` left recorded on this machine
            where = {"address": s.address} if s.address else {"address": "local", "_node_ip_address": "127.0.0.1"}
            ray.init(**where, include_dashboard=False, log_to_driver=False, logging_level="ERROR",
                     configure_logging=True)
        except Exception as e:  # noqa: BLE001 - no cluster at that address, or Ray cannot start here
            where = f"the Ray cluster at {s.address}" if s.address else "a local Ray instance"
            raise BatchError(f"cannot start or join {where}: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
                             + ("" if s.address else " (or pass --address of a running cluster)")) from None
    cache_dir = s.cache_dir or os.environ.get("ANYMOLE_CACHE_DIR") or str((out / ".anymole_cache").resolve())
    task = ray.remote(run_item).options(num_cpus=s.cpus_per_item, num_gpus=s.gpus_per_item,
                                        max_retries=s.retries, retry_exceptions=False)
    threads = max(1, int(s.cpus_per_item))
    refs = {task.remote(item, str(wf.resolve()), ov, str(out.resolve()), key, pack_module, threads=threads,
                        models_dir=s.models_dir, cache_dir=cache_dir): item for item, ov, key in todo}
    try:
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            item = refs[done[0]]
            try:
                rec = ray.get(done[0])
                yield ItemResult(**rec)
            except Exception as e:  # noqa: BLE001 - the worker died on every try
                reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                yield ItemResult(item.name, item.line, "failed", f"the worker running it died on all "
                                 f"{s.retries + 1} tries ({type(e).__name__}: {reason[:200]})", attempts=s.retries + 1)
    except KeyboardInterrupt:
        for ref in refs:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started_here:
            ray.shutdown()


def _tidy_staging(out: Path) -> None:
    """Remove the staging folder when no attempt (of this batch or another) is using it any more."""
    try:
        (out / STAGING).rmdir()
    except OSError:
        pass


def pack_folder(pack_module: str) -> Optional[Path]:
    """The folder of the node pack's package (its code is part of every item's key)."""
    import importlib

    mod = importlib.import_module(pack_module.rpartition(".")[0] or pack_module)
    f = getattr(mod, "__file__", None)
    return Path(f).resolve().parent if f else None


def cmd_batch(args) -> int:
    """`anymole batch MANIFEST --workflow W.json --out DIR [...]`: 0 all done or skipped, 2 any failed."""
    pack = getattr(args, "pack", None)
    if pack is None:
        print("error: `anymole batch` needs the node pack: use the `anymole` command the pack installs", file=sys.stderr)
        return 2
    settings = BatchSettings(args.address, args.cpus_per_item, args.gpus_per_item, args.retries, args.models,
                             None, tuple(args.overrides))
    try:
        results, summary = run_batch(args.manifest, args.workflow, args.out, pack.__name__, settings,
                                     pack_dir=pack_folder(pack.__name__))
    except KeyboardInterrupt:
        print("batch: interrupted; finished items are kept and a re-run skips them", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - one line, never a traceback
        print(f"error: {failure_message(e)}", file=sys.stderr)
        return 2
    for r in results:
        if r.status == "failed":
            print(f"failed: {r.name} (manifest line {r.line}): {r.error}", file=sys.stderr)
    print(f"results: {Path(args.out) / 'batch_results.csv'}")
    return 2 if summary["failed"] else 0


def add_batch_subcommand(subparsers) -> None:
    from .outputs import DEFAULT_OUTPUT_DIR

    p = subparsers.add_parser(
        "batch", help="run a workflow over a manifest of characters/clips/tasks on Ray (local or a cluster)",
        description="Batch in-betweening: one item per manifest row (CSV with a header, or JSON lines) with "
                    "columns name, character (file or sample name), clip, fps, context, interval, num_keyframes, "
                    "keyframes, set (NODE.INPUT=VALUE overrides separated by spaces or ';'). Finished items are "
                    "skipped on a re-run; dead workers are retried.")
    p.add_argument("manifest", help="manifest .csv or .jsonl")
    p.add_argument("--workflow", required=True, help="the workflow .json every item runs")
    p.add_argument("--out", default=DEFAULT_OUTPUT_DIR, help="output folder (one sub-folder per item)")
    p.add_argument("--address", default=None, help="join a running Ray cluster (default: a local Ray instance)")
    p.add_argument("--cpus-per-item", type=float, default=1.0, help="CPUs each item reserves (default 1)")
    p.add_argument("--gpus-per-item", type=float, default=0.0, help="GPUs each item reserves (default 0)")
    p.add_argument("--retries", type=int, default=2, help="retries of an item whose worker died (default 2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.INPUT=VALUE",
                   help="an override for every item (repeatable)")
    p.add_argument("--models", default=None, metavar="DIR", help="model folder")
    p.set_defaults(func=cmd_batch)
