"""The ONE adapter to ComfyUI services, with plain fallbacks when ComfyUI is not importable.

Inside ComfyUI: comfy.utils.ProgressBar, comfy.model_management (interrupts, devices, caches),
folder_paths (model folders, output/temp folders). Headless: a console progress bar on stderr, a
cancellation flag set by SIGINT (or a test), cpu/cuda, ANYMOLE_MODELS_DIR or ./models/anymole,
the runner's --out folder (default ./anymole_output). Nothing else in the repo imports ComfyUI.
Set ANYMOLE_HEADLESS=1 to force the fallbacks even where ComfyUI is importable.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import signal
import sys
import threading
import time
import weakref
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable, Iterator, Sequence

from anymole_core.errors import Cancelled, ModelFileMissing
from anymole_core.graph import display as _display
from anymole_core.graph import outputs as _outputs

MODEL_FOLDER = "anymole"
MODELS_ENV = "ANYMOLE_MODELS_DIR"
DEFAULT_MODELS_DIR = os.path.join("models", MODEL_FOLDER)

# ----------------------------------------------------------------------------- detection

_services: SimpleNamespace | None | bool = False  # False: not probed yet; None: headless


def _probe() -> SimpleNamespace | None:
    if os.environ.get("ANYMOLE_HEADLESS", "") not in ("", "0"):
        return None
    try:
        folder_paths = importlib.import_module("folder_paths")
        utils = importlib.import_module("comfy.utils")
        mm = importlib.import_module("comfy.model_management")
    except Exception:  # noqa: BLE001 - anything short of a working ComfyUI means headless
        return None
    return SimpleNamespace(folder_paths=folder_paths, utils=utils, mm=mm)


def comfy() -> SimpleNamespace | None:
    """The ComfyUI modules (folder_paths, utils, mm) when running inside ComfyUI, else None."""
    global _services
    if _services is False:
        _services = _probe()
        if _services is not None:
            _register_model_folder(_services)
    return _services


def _register_model_folder(svc: SimpleNamespace) -> None:
    fp = svc.folder_paths
    path = os.path.join(fp.models_dir, MODEL_FOLDER)
    try:
        fp.add_model_folder_path(MODEL_FOLDER, path)
    except Exception:  # noqa: BLE001 - older folder_paths: register by hand
        fp.folder_names_and_paths.setdefault(MODEL_FOLDER, ([path], set()))


# ----------------------------------------------------------------------------- progress

def _fmt_time(s: float) -> str:
    s = int(max(0, s))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60:02d}:{s % 60:02d}"


class _StatusLine:
    """The live line of a terminal, shared by the bars running at once (nodes side by side): each redraw
    writes every active bar of the stream on it, cut to the terminal's width, so two bars never
    overwrite each other's text; a bar that finishes is printed on a line of its own above it. Bars are
    held weakly: one abandoned by a failed or cancelled node leaves the line with its node."""

    lock = threading.Lock()

    def __init__(self) -> None:
        self.bars: list[weakref.ref] = []

    def draw(self, bar: "ConsoleProgress", final: bool) -> None:
        with self.lock:
            live = [b for b in (r() for r in self.bars) if b is not None and not b.finished]  # in order of start
            if not final and bar not in live:
                live.append(bar)
            stream = bar.stream
            cols = max(20, _terminal_columns(stream) - 1)
            if final:
                stream.write("\r\x1b[K" + bar.render(bar.done, bar.total)[:cols] + "\n")
            self.bars = [weakref.ref(b) for b in live]
            here = [b for b in live if b.stream is stream]
            if here:
                compact = len(here) > 1
                stream.write("\r" + " | ".join(b.render(b.done, b.total, compact) for b in here)[:cols] + "\x1b[K")
            stream.flush()


def _terminal_columns(stream) -> int:
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, OSError, ValueError):
        return 120


_STATUS = _StatusLine()


class ConsoleProgress:
    """A tqdm-like bar on stderr: 'label:  40%|####      | 4/10 [00:02<00:03]'. On a terminal it redraws
    in place, on the line it shares with the other bars running at once; elsewhere (a pipe, a log file)
    it prints whole lines, throttled."""

    def __init__(self, total: int, label: str = "", stream=None, width: int = 24, min_interval: float = 0.2):
        self.total = max(1, int(total))
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self.min_interval = min_interval
        self.start = time.monotonic()
        self.last_draw = 0.0
        self.done = 0
        self.finished = False
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())

    def render(self, done: int, total: int, compact: bool = False) -> str:
        """The bar's text; compact (several bars on one line): '<label> 40% 4/10 <00:03'."""
        total = max(1, total)
        frac = min(1.0, max(0.0, done / total))
        elapsed = time.monotonic() - self.start
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        if compact:
            return f"{self.label + ' ' if self.label else ''}{int(frac * 100)}% {done}/{total} <{_fmt_time(eta)}"
        fill = int(round(frac * self.width))
        head = f"{self.label}: " if self.label else ""
        return (f"{head}{int(frac * 100):3d}%|{'#' * fill}{' ' * (self.width - fill)}| {done}/{total} "
                f"[{_fmt_time(elapsed)}<{_fmt_time(eta)}]")

    def update(self, done: int, total: int | None = None) -> None:
        if total is not None:
            self.total = max(1, int(total))
        self.done = int(done)
        now = time.monotonic()
        final = self.done >= self.total
        if self.finished:
            return
        if not final and now - self.last_draw < (self.min_interval if self.tty else 5.0):
            return
        self.last_draw = now
        self.finished = final
        if self.tty:
            _STATUS.draw(self, final)
            return
        self.stream.write(self.render(self.done, self.total) + "\n")
        self.stream.flush()


def progress_callback(total: int, label: str = "") -> Callable[[int, int], None]:
    """A `(done, total)` callback for core loops: ComfyUI's ProgressBar, or a console bar."""
    svc = comfy()
    if svc is not None:
        bar = svc.utils.ProgressBar(int(total))

        def report(done: int, tot: int) -> None:
            bar.update_absolute(int(done), int(tot))

        return report
    console = ConsoleProgress(total, label)
    return console.update


# ----------------------------------------------------------------------------- cancellation

_cancel_flag = threading.Event()
_cancel_signal: list[int] = []  # the signal that asked for the cancellation, if one did


def request_cancel(signum: int | None = None) -> None:
    """Ask the headless run to stop at the next check (the SIGINT / SIGTERM handler calls this)."""
    if signum is not None and not _cancel_signal:
        _cancel_signal.append(int(signum))
    _cancel_flag.set()


def clear_cancel() -> None:
    _cancel_flag.clear()
    _cancel_signal.clear()


def check_cancel() -> None:
    """Call inside long loops: raises ComfyUI's interrupt inside ComfyUI, Cancelled headless."""
    svc = comfy()
    if svc is not None:
        svc.mm.throw_exception_if_processing_interrupted()
        return
    if _cancel_flag.is_set():
        if _cancel_signal and _cancel_signal[0] == signal.SIGTERM:
            raise Cancelled("terminated (SIGTERM); finished stages are kept in the cache and a re-run resumes "
                            "after them", exit_code=128 + signal.SIGTERM)
        raise Cancelled("cancelled by the user; finished stages are kept in the cache and a re-run resumes after them")


def cancel_callback() -> Callable[[], None]:
    """The `cancel` callable to pass into core loops."""
    return check_cancel


@contextlib.contextmanager
def sigint_cancels() -> Iterator[None]:
    """While active (headless, main thread), Ctrl-C or SIGTERM requests cancellation (the node stops at
    its next check, finished stages stay in the cache); a second one aborts."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signums = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in signums}

    def handler(signum, frame):
        if _cancel_signal:  # a signal asked already (the runner's own stop after a failure does not count)
            raise KeyboardInterrupt
        what = "terminate (SIGTERM)" if signum == signal.SIGTERM else "interrupt"
        sys.stderr.write(f"\n{what}: stopping at the next check (send it again to abort)\n")
        request_cancel(signum)

    for s in signums:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for s in signums:
            signal.signal(s, previous[s])


# ----------------------------------------------------------------------------- devices

def get_torch_device():
    """ComfyUI's compute device, or cuda when available, else cpu (ANYMOLE_DEVICE overrides)."""
    import torch

    svc = comfy()
    if svc is not None:
        return svc.mm.get_torch_device()
    forced = os.environ.get("ANYMOLE_DEVICE")
    if forced:
        return torch.device(forced)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def offload_device():
    """Where to park weights between uses (ComfyUI's unet_offload_device, else cpu)."""
    import torch

    svc = comfy()
    if svc is not None and hasattr(svc.mm, "unet_offload_device"):
        return svc.mm.unet_offload_device()
    return torch.device("cpu")


def soft_empty_cache() -> None:
    svc = comfy()
    if svc is not None and hasattr(svc.mm, "soft_empty_cache"):
        svc.mm.soft_empty_cache()
        return
    import torch

    if torch.cuda.is_available():
        torch.cuda.empty_cache()


# ----------------------------------------------------------------------------- model folders

_models_dir: Path | None = None


def models_dir() -> Path:
    """The folder model files live in: ComfyUI's models/anymole, else option, env var, default."""
    svc = comfy()
    if svc is not None:
        paths = svc.folder_paths.get_folder_paths(MODEL_FOLDER)
        return Path(paths[0]) if paths else Path(svc.folder_paths.models_dir) / MODEL_FOLDER
    if _models_dir is not None:
        return _models_dir
    env = os.environ.get(MODELS_ENV)
    return Path(env) if env else Path(DEFAULT_MODELS_DIR)


def _model_folders() -> list[Path]:
    svc = comfy()
    if svc is not None:
        paths = list(svc.folder_paths.get_folder_paths(MODEL_FOLDER) or [])
        return [Path(p) for p in paths] or [models_dir()]
    return [models_dir()]


def model_name_problem(name: str) -> str | None:
    """Why `name` cannot name a model file (outside the model folder), or None; looks nothing up."""
    from anymole_core.fileio import PathOutside, confined

    try:
        for folder in _model_folders():
            confined(folder, name, "model file", "the model folder")
    except PathOutside as e:
        return str(e)
    return None


def find_model_file(name: str, hint: str = "") -> Path:
    """Full path of a model file, or ModelFileMissing naming the file and the folder to put it in.

    The name must be relative to the model folder (no absolute path, no '..', no symbolic link out of
    it: fileio.confined); that is checked before anything is looked up, so the answer for a name
    outside the folder is the same whether or not such a file exists.
    """
    from anymole_core.fileio import confined

    folders = _model_folders()
    for folder in folders:
        confined(folder, name, "model file", "the model folder")
    svc = comfy()
    if svc is not None:  # ComfyUI's own lookup (extra_model_paths too), on a name already confined
        full = svc.folder_paths.get_full_path(MODEL_FOLDER, name)
        if full:
            return Path(full)
    else:
        for folder in folders:
            cand = folder / name
            if cand.is_file():
                return cand
    raise ModelFileMissing(name, str(models_dir()), hint)


def missing_model_files(files: Sequence[tuple[str, str]]) -> str | None:
    """One message naming every missing file of `files` ((name, what it is) pairs) and the folder they go
    in, or None when all are there (a node's VALIDATE_INPUTS returns it, so it is read before any run)."""
    for name, _hint in files:  # every name is confined before any is looked up
        outside = model_name_problem(name) if isinstance(name, str) else None
        if outside:
            return outside
    missing = []
    for name, hint in files:
        try:
            find_model_file(name, hint)
        except ModelFileMissing:
            missing.append(f"'{name}'" + (f" ({hint})" if hint else ""))
    if not missing:
        return None
    what = "model file" if len(missing) == 1 else f"{len(missing)} model files"
    return f"{what} not found: {'; '.join(missing)}; put {'it' if len(missing) == 1 else 'them'} in '{models_dir()}'"


# ----------------------------------------------------------------------------- output folders

def set_output_dir(path: os.PathLike | str | None) -> None:
    """Headless output folder (the runner sets it from --out)."""
    _outputs.set_output_dir(path)


def output_dir() -> Path:
    svc = comfy()
    if svc is not None:
        return Path(svc.folder_paths.get_output_directory())
    return _outputs.get_output_dir()


def temp_dir() -> Path:
    """Where previews go: ComfyUI's temp folder, or `temp/` inside the headless output folder (refused
    when that is a symbolic link out of it)."""
    svc = comfy()
    if svc is not None:
        return Path(svc.folder_paths.get_temp_directory())
    return _outputs.get_temp_dir()


CACHE_ENV = "ANYMOLE_CACHE_DIR"
CACHE_FOLDER = ".anymole_cache"


def cache_dir() -> Path:
    """The stage cache: $ANYMOLE_CACHE_DIR when set (the user's own choice), else `.anymole_cache` in the
    output folder, refused when that is a symbolic link out of it."""
    from anymole_core.fileio import confined

    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    return confined(output_dir(), CACHE_FOLDER, "stage cache folder", "the output folder")


def cache_dir_problem() -> str | None:
    """Why the stage cache cannot be used (checked at validation), or None: outside the output folder,
    not a folder, or not writable."""
    from anymole_core.errors import AnymoleError
    from anymole_core.fileio import can_write_in

    try:
        root = cache_dir()
    except AnymoleError as e:
        return str(e)
    how = f"set {CACHE_ENV} to another folder" if os.environ.get(CACHE_ENV) else \
        f"remove it or set {CACHE_ENV} to another folder"
    if os.path.lexists(root):
        if not root.is_dir():
            return f"stage cache folder '{root}' is not a folder: {how}"
        if not can_write_in(root):
            return f"stage cache folder '{root}' is not writable: {how}"
        return None
    probe = root.parent
    while not os.path.lexists(probe) and probe.parent != probe:
        probe = probe.parent
    if not probe.is_dir():
        return f"stage cache folder '{root}' cannot be created ('{probe}' is not a folder): {how}"
    if not can_write_in(probe):
        return f"stage cache folder '{root}' cannot be created ('{probe}' is not writable): {how}"
    return None


def declared_problem(cls: type, **values: Any) -> str | None:
    """The option and min/max check of each input as the node declares it (what ComfyUI skips for the
    inputs a VALIDATE_INPUTS takes), or None; linked inputs (None) are skipped."""
    from anymole_core.graph.spec import bounds_problem, input_info

    for name, value in values.items():
        info = input_info(cls, name)
        if value is None or info is None:
            continue
        if info.options is None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            return f"{name} must be a number, got {value!r}"
        p = bounds_problem(info, value)
        if p:
            return f"{name}: {p}"
    return None


def prefix_problem(prefix: Any) -> str | None:
    """Why a saver's filename prefix cannot be used in the output folder (checked at validation): it
    leaves the folder, has a NUL byte, or a name too long to write. None when fine or linked (None)."""
    from anymole_core.errors import AnymoleError

    if not isinstance(prefix, str):
        return None
    try:
        _outputs.split_prefix(output_dir(), prefix)
    except AnymoleError as e:
        return str(e)
    return None


def output_relpath(path: os.PathLike | str) -> str:
    """A path as ComfyUI's viewers want it: relative to the output folder, '/' separated."""
    p = Path(path)
    try:
        return p.resolve().relative_to(output_dir().resolve()).as_posix()
    except ValueError:
        return str(p)


@contextlib.contextmanager
def headless_settings(out_dir: os.PathLike | str | None = None,
                      models: os.PathLike | str | None = None) -> Iterator[None]:
    """Set the headless output/model folders for a run and restore the previous ones after."""
    global _models_dir
    prev_models = _models_dir
    if models is not None:
        _models_dir = Path(models)
    try:
        with _outputs.using_output_dir(out_dir) if out_dir is not None else contextlib.nullcontext():
            yield
    finally:
        _models_dir = prev_models


# ----------------------------------------------------------------------------- previews

def preview_images(images: Any, prefix: str = "anymole_preview", temp: bool = True) -> dict:
    """Write an IMAGE batch as PNGs and return the ui dict {"images": [...]} a node returns."""
    folder = temp_dir() if temp else output_dir()
    entries = _display.save_image_batch(images, folder, prefix, kind="temp" if temp else "output",
                                        base=folder, compress_level=1 if temp else 4)
    return {"images": entries}


def preview_animation(frames: Any, fps: float = 8.0, prefix: str = "anymole_anim", temp: bool = True) -> dict:
    """Write frames as one animated WebP; ui dict {"images": [...], "animated": (True,)}."""
    folder = temp_dir() if temp else output_dir()
    entry = _display.save_animated_webp(frames, folder, prefix, fps=fps, kind="temp" if temp else "output",
                                        base=folder)
    return {"images": [entry], "animated": (True,)}


def with_ui(ui: dict, *result: Any) -> dict:
    """What a node returns to show something: {"ui": ui, "result": result}."""
    return {"ui": ui, "result": tuple(result)}


def text_ui(*lines: str) -> dict:
    """A ui dict with text (shown by display-text front ends; printed by `anymole run`)."""
    return {"text": list(lines)}


# ----------------------------------------------------------------------------- whole-prompt validation

def _is_link(v: Any) -> bool:
    """An API prompt's link: [source node id, output index]."""
    return isinstance(v, list) and len(v) == 2 and isinstance(v[0], str)


# A node with a VALIDATE_GRAPH check declares this hidden input: the prompt check writes what it found
# there, and the node's VALIDATE_INPUTS returns it, so ComfyUI's own validation refuses the prompt naming
# the node (ComfyUI calls VALIDATE_INPUTS with the node's constants only, never with its neighbours').
GRAPH_PROBLEM = "anymole_graph_problem"
GRAPH_PROBLEM_KIND = "ANYMOLE_GRAPH_PROBLEM"

def node_problem(cls: type, inputs: dict) -> str | None:
    """What is wrong with a pack node's constant inputs (an API prompt's), or None: a widget outside its
    range or options, a non-finite number, the node's own VALIDATE_INPUTS (overrides, model files). The
    same checks ComfyUI and the headless validator run; links are not judged here."""
    from anymole_core.graph.spec import ValueProblem, bounds_problem, coerce_input, input_infos, validate_inputs_args

    consts = {k: v for k, v in inputs.items() if not _is_link(v)}
    v_args, v_kwargs = validate_inputs_args(cls)
    for info in input_infos(cls):
        if info.name not in consts or info.is_socket:
            continue
        try:
            value = coerce_input(info, consts[info.name])
        except ValueProblem as e:
            return f"input '{info.name}' {e}"
        problem = None if info.name in v_args or v_kwargs else bounds_problem(info, value)
        if problem:
            return f"input '{info.name}': {problem}"
    if hasattr(cls, "VALIDATE_INPUTS"):
        args = dict(consts) if v_kwargs else {k: consts[k] for k in v_args if k in consts}
        verdict = cls.VALIDATE_INPUTS(**args)
        if verdict is not True:
            return str(verdict)
    return None


def graph_problems(prompt: dict, registry: dict, faulty: set) -> dict[str, str]:
    """VALIDATE_GRAPH of the pack nodes not in `faulty`, with the constants of the nodes feeding them."""
    from anymole_core.graph.validate import graph_check_problem

    def consts(node: dict) -> dict:
        inputs = node.get("inputs") or {}
        return {k: v for k, v in inputs.items() if not _is_link(v) and k != GRAPH_PROBLEM}

    out = {}
    for nid, node in prompt.items():
        cls = registry.get(node.get("class_type")) if isinstance(node, dict) else None
        if cls is None or getattr(cls, "NODE_SPEC", None) is None or str(nid) in faulty:
            continue

        def upstream(name: str, node=node):
            link = (node.get("inputs") or {}).get(name)
            src = prompt.get(link[0]) if _is_link(link) else None
            if not isinstance(src, dict) or link[0] in faulty:
                return None
            return src.get("class_type"), consts(src)

        problem = graph_check_problem(cls, consts(node), upstream)
        if problem:
            out[str(nid)] = problem
    return out


def blocked_outputs(prompt: dict, registry: dict) -> tuple[list[str], dict[str, str]]:
    """The output nodes of an API prompt that depend on a pack node with a problem, and the problems by
    node id: a workflow with a bad setting runs nothing (ComfyUI alone would run its other branches,
    minutes of training, before the artist reads the error)."""
    problems = {}
    for nid, node in prompt.items():
        cls = registry.get(node.get("class_type")) if isinstance(node, dict) else None
        if cls is not None and getattr(cls, "NODE_SPEC", None) is not None:
            problem = node_problem(cls, {k: v for k, v in (node.get("inputs") or {}).items() if k != GRAPH_PROBLEM})
            if problem:
                problems[str(nid)] = problem
    problems.update(graph_problems(prompt, registry, set(problems)))
    if not problems:
        return [], {}
    blocked = []
    for nid, node in prompt.items():
        cls = registry.get(node.get("class_type")) if isinstance(node, dict) else None
        if cls is None or not getattr(cls, "OUTPUT_NODE", False):
            continue
        seen, stack = set(), [str(nid)]
        while stack:
            cur = stack.pop()
            if cur in seen or cur not in prompt:
                continue
            seen.add(cur)
            for v in (prompt[cur].get("inputs") or {}).values():
                if _is_link(v):
                    stack.append(v[0])
        if seen & set(problems):
            blocked.append(str(nid))
    return blocked, problems


def refuse_whole_prompt(json_data: dict, registry: dict, report=None) -> dict:
    """ComfyUI on_prompt handler: when a pack node has a problem, narrow the prompt's execution targets to
    the outputs that depend on it, so ComfyUI's own validation refuses the whole prompt (HTTP 400, the
    node errors listed) and nothing runs. A prompt without problems passes unchanged. `report` (when
    given) is called with the problems by node id, empty ones included, for every prompt checked."""
    prompt = json_data.get("prompt") if isinstance(json_data, dict) else None
    if not isinstance(prompt, dict):
        return json_data
    blocked, problems = blocked_outputs(prompt, registry)
    if report is not None:
        report(problems)
    chosen = json_data.get("partial_execution_targets")
    if chosen is not None:
        blocked = [o for o in blocked if o in {str(c) for c in chosen}]
    if blocked:
        json_data = dict(json_data, partial_execution_targets=blocked)
        stamped = dict(prompt)
        for nid, problem in problems.items():  # the graph checks' verdicts, for the nodes' VALIDATE_INPUTS
            node = prompt.get(nid)
            cls = registry.get(node.get("class_type")) if isinstance(node, dict) else None
            if cls is not None and GRAPH_PROBLEM in (cls.INPUT_TYPES().get("hidden") or {}):
                stamped[nid] = dict(node, inputs={**(node.get("inputs") or {}), GRAPH_PROBLEM: problem})
        json_data["prompt"] = stamped
    return json_data


PROBLEMS_EVENT = "anymole.problems"  # the websocket message web/anymole.js listens for (api.addEventListener)


def install_prompt_check(registry: dict) -> bool:
    """Register `refuse_whole_prompt` with ComfyUI's server (inside ComfyUI only); True when installed.
    Each queued prompt's problems (none: an empty table) go to the client that queued it as a websocket
    message, so the frontend extension shows them, and clears the old ones, through the frontend's public
    event API instead of wrapping its queue call (frontend 1.27 has no public hook on the /prompt answer)."""
    try:
        server = importlib.import_module("server")
        instance = server.PromptServer.instance
    except Exception:  # noqa: BLE001 - not inside a running ComfyUI server
        return False

    def handler(data: dict) -> dict:
        # every node class ComfyUI knows (its own output nodes too: a SaveImage fed by a faulty node is
        # blocked as well); only the pack's nodes are judged
        everything = getattr(sys.modules.get("nodes"), "NODE_CLASS_MAPPINGS", None) or {}
        client = data.get("client_id") if isinstance(data, dict) else None

        def report(problems: dict) -> None:
            if client:
                instance.send_sync(PROBLEMS_EVENT, {"problems": problems}, client)

        return refuse_whole_prompt(data, {**everything, **registry}, report)

    instance.add_on_prompt_handler(handler)
    return True


# Probe once at import: inside ComfyUI this registers models/anymole before any dropdown is built.
comfy()
