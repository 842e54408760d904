"""Batch in-betweening: one workflow over a manifest of characters, clips and tasks.

Each manifest row is an item: a character (a file, or a bundled sample's name), a clip, a task
(context, keyframes or interval) and any further `NODE.INPUT=VALUE` overrides. The row becomes
overrides of the workflow's Load Character and Define Task nodes, and the item runs through the same
runner as `anymole run`, into its own folder `OUT/<item name>/`.

Resumable and idempotent: an item is keyed by everything that decides its result (the workflow file,
its overrides, the character file's bytes, the pack's code); a finished item leaves
`OUT/<name>/anymole_item.json` with that key, its files and metrics, and a later batch skips it while
the record and its files are there. Each attempt runs in a private staging folder and moves its files
into the item's folder only when it finished, without replacing a file (numbered names as the savers'
own), so a worker killed half-way leaves nothing in the item's folder and two batches writing one folder
never clobber each other. The scheduling (local or cluster, retries of dead workers) is Ray's:
graph/batch_ray.py.
"""

from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import socket
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Optional, Sequence

from ..errors import AnymoleError, failure_message
from ..fileio import WRITE_ERRORS, atomic_write_bytes

RECORD = "anymole_item.json"
STAGING = ".staging"
RESULTS = "batch_results"  # .csv and .json beside the items
WORKER_FILE = "worker.pid"  # in each attempt's staging folder: "host pid" of the worker running it

# manifest column -> (node class, input): what a row sets in the workflow
COLUMNS: dict[str, tuple[str, str]] = {
    "clip": ("LoadCharacter", "clip"),
    "fps": ("LoadCharacter", "fps"),
    "context": ("DefineTask", "context_frames"),
    "interval": ("DefineTask", "keyframe_interval"),
    "num_keyframes": ("DefineTask", "num_keyframes"),
    "keyframes": ("DefineTask", "keyframes"),
}
KNOWN_COLUMNS = ("name", "character", "set") + tuple(COLUMNS)


class BatchError(AnymoleError):
    """The batch as a whole cannot run (no manifest, no workflow, no Ray, an unusable output folder)."""


@dataclass(frozen=True)
class BatchItem:
    """One manifest row: its folder name, line, character, the row's own overrides, or why it is bad."""

    name: str
    line: int
    character: str = ""
    values: tuple[tuple[str, str], ...] = ()  # (manifest column, value) for the COLUMNS the row fills
    sets: tuple[str, ...] = ()  # further NODE.INPUT=VALUE overrides
    error: str = ""  # a row that cannot run: reported, the rest of the batch goes on


@dataclass
class ItemResult:
    """What became of one item: the row of the results table."""

    name: str
    line: int
    status: str  # done | skipped | failed
    error: str = ""
    seconds: float = 0.0
    attempts: int = 0
    stage_seconds: dict[str, float] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    metrics: dict[str, Any] = field(default_factory=dict)
    key: str = ""


# --- the manifest ----------------------------------------------------------------------------------

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def _folder_name(text: str) -> str:
    name = _SAFE.sub("_", text).strip("._")[:80]
    return name or "item"


def _rows(path: Path) -> list[tuple[int, Any]]:
    """(line number, row) for each row: a dict, or the text of a line that is not one."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise BatchError(f"cannot read the manifest {path}: {e}") from None
    if path.suffix.lower() in (".jsonl", ".ndjson", ".json"):
        out: list[tuple[int, Any]] = []
        for no, line in enumerate(text.splitlines(), 1):
            if not line.strip() or line.lstrip().startswith("#"):
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                out.append((no, f"line {no} is not JSON ({e.msg})"))
                continue
            out.append((no, row if isinstance(row, dict) else f"line {no} is not a JSON object"))
        return out
    lines = [ln for ln in text.splitlines(True) if not ln.lstrip().startswith("#")]
    reader = csv.DictReader(io.StringIO("".join(lines)))
    if not reader.fieldnames or "character" not in [f.strip() for f in reader.fieldnames]:
        raise BatchError(f"{path}: a CSV manifest needs a header row with at least a 'character' column "
                         f"(columns: {', '.join(KNOWN_COLUMNS)})")
    out = []
    for row in reader:
        extra = row.pop(None, None)
        no = reader.line_num
        out.append((no, f"line {no} has more fields than the header" if extra else
                    {k.strip(): (v or "").strip() for k, v in row.items() if k}))
    return out


def _item(no: int, row: Any, base: Path, names: set[str]) -> BatchItem:
    if isinstance(row, str):
        return BatchItem(f"line{no}", no, error=row)
    unknown = sorted(set(row) - set(KNOWN_COLUMNS))
    character = str(row.get("character") or "").strip()
    label = str(row.get("name") or "").strip()
    if not label:  # named after what it runs
        label = Path(character).stem if character else f"line{no}"
        label += "".join(f"_{row[c]}" for c in ("clip", "keyframes") if row.get(c) not in (None, ""))
    name = _folder_name(label)
    k = 2
    while name in names:
        name, k = f"{_folder_name(label)}_{k}", k + 1
    names.add(name)
    if unknown:
        return BatchItem(name, no, character, error=f"unknown column(s) {', '.join(unknown)} "
                                                  f"(known: {', '.join(KNOWN_COLUMNS)})")
    if not character:
        return BatchItem(name, no, error="no character: give a file (.glb, .gltf, .bvh) or a bundled sample's name")
    if not _is_sample(character):
        p = Path(character).expanduser()
        p = p if p.is_absolute() else base / p
        if not p.is_file():
            return BatchItem(name, no, character, error=f"character file {character} not found (relative paths "
                                                        "are read from the manifest's folder)")
        character = str(p.resolve())
    values = tuple((c, str(row[c]).strip()) for c in COLUMNS if row.get(c) not in (None, ""))
    sets = row.get("set") or ()
    if isinstance(sets, str):
        sets = tuple(s for s in re.split(r"[;\s]+", sets) if s)
    elif not isinstance(sets, (list, tuple)) or not all(isinstance(s, str) for s in sets):
        return BatchItem(name, no, character, error="'set' must be NODE.INPUT=VALUE overrides (a list, or "
                                                    "separated by spaces or ';')")
    return BatchItem(name, no, character, values, tuple(sets))


def _is_sample(text: str) -> bool:
    from ..samples import sample_names

    return text in sample_names()


def read_manifest(path: os.PathLike | str) -> list[BatchItem]:
    """The items of a CSV (header row; '#' lines are comments) or JSON-lines manifest. A row that cannot
    run becomes an item carrying its error, so one bad row is reported and the rest still run."""
    p = Path(path)
    if not p.is_file():
        raise BatchError(f"no manifest at {p}")
    names: set[str] = set()
    items = [_item(no, row, p.parent, names) for no, row in _rows(p)]
    if not items:
        raise BatchError(f"{p} lists no items")
    return items


# --- an item's overrides and key -------------------------------------------------------------------

def _node_ids(workflow: Mapping, class_type: str) -> list[str]:
    """Ids of the nodes of one class in a workflow dict (UI or API format)."""
    if isinstance(workflow.get("nodes"), list):
        return [str(n.get("id")) for n in workflow["nodes"] if isinstance(n, Mapping) and n.get("type") == class_type]
    return [str(k) for k, v in workflow.items() if isinstance(v, Mapping) and v.get("class_type") == class_type]


def item_overrides(item: BatchItem, workflow: Mapping, common: Sequence[str] = ()) -> list[str]:
    """The `NODE.INPUT=VALUE` overrides that run `item` with `workflow`: the batch's common ones, then
    the row's columns on the workflow's Load Character / Define Task node, then the row's own `set`.
    A `set` may address a node by id, title or (when the workflow has one of it) class name."""
    out = list(common)
    for node_cls in ("LoadCharacter", "DefineTask"):
        ids = _node_ids(workflow, node_cls)
        wanted = [(COLUMNS[c][1], v) for c, v in item.values if COLUMNS[c][0] == node_cls]
        if node_cls == "LoadCharacter":
            source = [("sample", item.character), ("path", "")] if _is_sample(item.character) else [("path", item.character)]
            wanted = source + wanted
        if wanted and len(ids) != 1:
            raise AnymoleError(f"the workflow has {len(ids)} {node_cls} node(s); a batch needs exactly one to set "
                               f"{', '.join(i for i, _ in wanted)}")
        out += [f"{ids[0]}.{inp}={v}" for inp, v in wanted]
    for s in item.sets:
        ref, dot, rest = s.partition(".")
        ids = _node_ids(workflow, ref) if dot else []
        out.append(f"{ids[0]}.{rest}" if len(ids) == 1 else s)
    return out


def code_digest_of_pack(pack_dir: Optional[Path]) -> str:
    """A digest of the code a run executes: anymole_core and the node pack (syntax trees, so comments and
    docstrings do not make finished items stale)."""
    from .. import stages

    parts = [stages.code_digest(sorted(stages.CORE.rglob("*.py")), stages.CORE)]
    if pack_dir is not None:
        parts.append(stages.code_digest(sorted(pack_dir.rglob("*.py")), pack_dir))
    return "-".join(parts)


def item_key(item: BatchItem, workflow_bytes: bytes, overrides: Sequence[str], code: str) -> str:
    """Everything that decides an item's result: workflow, overrides, character bytes, code."""
    from ..cache import file_digest, hash_inputs

    char = file_digest(Path(item.character)) if item.character and Path(item.character).is_file() else item.character
    return hash_inputs("batch-item", workflow_bytes, list(overrides), char, code, length=24)


def finished(out: Path, item: BatchItem, key: str) -> Optional[dict]:
    """The record of an earlier run of the same item with the same key whose files are all there."""
    rec_path = out / item.name / RECORD
    try:
        rec = json.loads(rec_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("key") != key or rec.get("status") != "done":
        return None
    files = rec.get("files") or []
    if not all((out / f).is_file() for f in files):
        return None
    return rec


# --- running one item (in a Ray worker, or in-process) -----------------------------------------------

def _place(src: Path, dest_dir: Path) -> Path:
    """Move a finished file into `dest_dir` under its name, or the next free numbered name beside it:
    never replacing a file (a hard link creates only if absent)."""
    dest_dir.mkdir(parents=True, exist_ok=True)
    stem, suffix = src.name, ""
    m = re.match(r"^(.*?)((?:\.[A-Za-z0-9]+)*)$", src.name)
    if m:
        stem, suffix = m.group(1), m.group(2)
    k = 0
    while True:
        dest = dest_dir / (src.name if k == 0 else f"{stem}_b{k}{suffix}")
        try:
            os.link(src, dest)
        except FileExistsError:
            k += 1
            continue
        except OSError:  # no hard links on this file system: check, then rename
            if dest.exists():
                k += 1
                continue
            os.replace(src, dest)
            return dest
        src.unlink()
        return dest


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _remove_dead_attempts(staging_root: Path, name: str) -> None:
    """Remove the staging folders earlier attempts at `name` left when their worker died (on this host,
    where a dead pid can be told; another host's attempts are left to that host's own retry)."""
    host = socket.gethostname()
    for d in staging_root.glob(f"{name}-*"):
        if len(d.name) != len(name) + 11:  # <name>-<10 hex digits>, not another item's
            continue
        try:
            who, pid = (d / WORKER_FILE).read_text().split()
        except (OSError, ValueError):
            continue
        if who == host and not _alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def _metrics(res) -> dict[str, Any]:
    """The metrics of every Evaluate Motion node that ran, by its label (or id)."""
    out: dict[str, Any] = {}
    for nid in res.nodes_of_type("EvaluateMotion"):
        m = res.outputs[nid][2] if len(res.outputs[nid]) > 2 else None
        if isinstance(m, Mapping):
            label = str(m.get("label") or f"node{nid}")
            out[label] = {k: v for k, v in m.items() if k != "label" and isinstance(v, (int, float, str))}
    return out


def run_item(item: BatchItem, workflow: str, overrides: Sequence[str], out_dir: str, key: str,
             pack_module: str, *, threads: int = 0, models_dir: Optional[str] = None,
             cache_dir: Optional[str] = None) -> dict:
    """Run one item and return its record (a dict of ItemResult's fields). A failure of the item's own
    (bad file, bad keyframes, a node's error) is returned as status 'failed' with its message, not
    raised, so only a worker that dies is retried."""
    import importlib

    out = Path(out_dir)
    t0 = time.perf_counter()
    staging = out / STAGING / f"{item.name}-{uuid.uuid4().hex[:10]}"
    record = ItemResult(item.name, item.line, "failed", key=key, attempts=1)
    try:
        staging.mkdir(parents=True)
        (staging / WORKER_FILE).write_text(f"{socket.gethostname()} {os.getpid()}")
        if threads > 0:
            import torch

            torch.set_num_threads(threads)
        if cache_dir:
            os.environ["ANYMOLE_CACHE_DIR"] = cache_dir
        pack = importlib.import_module(pack_module)
        res = pack.run_workflow(workflow, staging, list(overrides), models_dir=models_dir)
        dest = out / item.name
        placed = [_place(Path(f), dest / Path(f).resolve().relative_to(staging.resolve()).parent)
                  for f in res.files if Path(f).is_file() and Path(f).name != WORKER_FILE]
        record.files = sorted(p.relative_to(out).as_posix() for p in placed)
        record.metrics = _metrics(res)
        record.stage_seconds = {f"{nid} {res.graph.nodes[nid].class_type}": round(s, 3)
                                for nid, s in res.timings.items()}
        record.status = "done"
        _remove_dead_attempts(out / STAGING, item.name)
    except BaseException as e:  # noqa: BLE001 - the item's own failure: one message, the batch goes on
        if isinstance(e, (KeyboardInterrupt, SystemExit)):
            raise
        record.error = failure_message(e)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    record.seconds = round(time.perf_counter() - t0, 3)
    if record.status == "done":
        try:
            atomic_write_bytes(out / item.name / RECORD, json.dumps(asdict(record), indent=2).encode(),
                               overwrite=True)
        except WRITE_ERRORS as e:  # the item's own failure too (a full disk), not a dead worker to retry
            record.status = "failed"
            record.error = (f"its files are in {out / item.name}, but its record could not be written "
                            f"({failure_message(e)}); a re-run runs it again")
    return asdict(record)


# --- the table -------------------------------------------------------------------------------------

TABLE_FIELDS = ("name", "line", "status", "error", "seconds", "attempts", "stage_seconds", "files", "metrics")


def write_results(out: Path, results: Iterable[ItemResult], summary: Mapping[str, Any]) -> list[Path]:
    """OUT/batch_results.csv (one row per item; nested fields as JSON) and .json (items and summary)."""
    rows = sorted(results, key=lambda r: r.line)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(TABLE_FIELDS)
    for r in rows:
        d = asdict(r)
        w.writerow([json.dumps(d[f]) if isinstance(d[f], (dict, list)) else d[f] for f in TABLE_FIELDS])
    paths = [out / f"{RESULTS}.csv", out / f"{RESULTS}.json"]
    atomic_write_bytes(paths[0], buf.getvalue().encode(), overwrite=True)
    atomic_write_bytes(paths[1], json.dumps({"summary": dict(summary), "items": [asdict(r) for r in rows]},
                                            indent=2).encode(), overwrite=True)
    return paths


def summarise(results: Sequence[ItemResult], seconds: float) -> dict[str, Any]:
    count = {s: sum(r.status == s for r in results) for s in ("done", "skipped", "failed")}
    return {**count, "total": len(results), "seconds": round(seconds, 2),
            "items_per_hour": round(3600.0 * count["done"] / seconds, 1) if seconds > 0 and count["done"] else 0.0}


def summary_line(s: Mapping[str, Any]) -> str:
    return (f"batch: {s['done']} done, {s['skipped']} skipped, {s['failed']} failed of {s['total']} in "
            f"{s['seconds']:.1f}s ({s['items_per_hour']:g} items/hour)")
