"""A forked worker that runs one hostile input at a time under a memory cap and a time budget.

Each case is classified: "ok" (read and round-tripped), "clean" (an AnymoleError), "reported" (a
lossy conversion the reader or writer warned about), "traceback"
(any other exception), "wrong" (read but did not round-trip), "outside" (opened a file outside its
folder), "cap" (hit the memory cap), "hang" (ran past the time budget), "crash" (the worker died).
The worker is forked from the test process (torch already imported, one thread) so a case costs
milliseconds; an audit hook records every file the case opens.
"""

from __future__ import annotations

import collections
import multiprocessing as mp
import os
import resource
import shutil
import sys
import tempfile
import traceback
import warnings
from pathlib import Path
from typing import Callable

MB = 1 << 20
BAD = ("traceback", "wrong", "outside", "cap", "hang", "crash")
TALLY: collections.Counter = collections.Counter()
FAILURES: list[tuple[str, str, str]] = []
SECRET = b"ANYMOLE-FUZZ-SECRET-" * 64
_LIB_ROOTS = tuple({sys.prefix, sys.base_prefix, sys.exec_prefix, "/usr/lib", "/usr/share", "/usr/local/lib",
                    "/etc/ld.so", "/proc", "/sys", "/dev/null", "/dev/urandom", "/tmp/pymp"})


def _vm_bytes() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _serve(conn, cap_mb: int, handlers: dict[str, Callable], setup: Callable | None) -> None:
    warnings.simplefilter("ignore")
    if setup is not None:
        setup()
    base = _vm_bytes()
    resource.setrlimit(resource.RLIMIT_AS, (base + cap_mb * MB, resource.RLIM_INFINITY))
    os.environ["ANYMOLE_MAX_MEMORY_MB"] = str(max(cap_mb // 4, 16))
    opened: list[tuple[str, object]] = []
    active = [False]

    def hook(event, args):
        if active[0] and event == "open" and args and isinstance(args[0], (str, bytes, os.PathLike)):
            opened.append((os.fsdecode(args[0]), args[1] if len(args) > 1 else None))

    sys.addaudithook(hook)
    conn.send("ready")
    while True:
        try:
            msg = conn.recv()
        except EOFError:
            return
        kind, files, main = msg
        root = Path(tempfile.mkdtemp(prefix="anymole-fuzz-"))
        case = root / "case" / "in"
        case.mkdir(parents=True)
        (root / "secret.bin").write_bytes(SECRET)
        for name, data in files.items():
            (case / name).write_bytes(data)
        opened.clear()
        active[0] = True
        try:
            status, detail = handlers[kind](case / main)
        except MemoryError:
            status, detail = "cap", "MemoryError under the cap: " + "".join(traceback.format_exc()[-600:])
        except Exception as e:  # noqa: BLE001
            from anymole_core.errors import AnymoleError

            if isinstance(e, AnymoleError):
                status, detail = "clean", str(e)[:300]
            else:
                status, detail = "traceback", "".join(traceback.format_exception(e)[-3:])[-1500:]
        finally:
            active[0] = False
        real_case = os.path.realpath(root / "case")
        for path, _mode in opened:
            rp = os.path.realpath(path)
            module = rp.endswith((".py", ".pyc", ".so")) or "__pycache__" in rp  # lazy imports
            if not (rp.startswith(real_case + os.sep) or rp.startswith(_LIB_ROOTS) or module) and status != "outside":
                status, detail = "outside", f"opened {path!r}"
        shutil.rmtree(root, ignore_errors=True)
        conn.send((status, detail))


def preload() -> None:
    """Import what the cases use before the cap and the audit hook (imports are not the inputs' doing)."""
    import PIL.Image
    import PIL.PngImagePlugin  # noqa: F401

    import anymole_core.formats  # noqa: F401
    import anymole_core.graph.runner  # noqa: F401
    import anymole_core.rig.fk  # noqa: F401
    import anymole_core.task  # noqa: F401

    PIL.Image.init()


class Worker:
    """One forked worker; restarted after a hang or a crash."""

    def __init__(self, handlers: dict[str, Callable], cap_mb: int = 1536, budget_s: float = 20.0,
                 setup: Callable | None = preload):
        self.handlers, self.cap_mb, self.budget_s, self.setup = handlers, cap_mb, budget_s, setup
        self.proc = None
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, self.cap_mb, self.handlers, self.setup), daemon=True)
        self.proc.start()
        if not self.conn.poll(300) or self.conn.recv() != "ready":  # the budget starts with each case
            raise RuntimeError("the fuzz worker did not start")

    def _restart(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
        self.proc.join(5)
        self._start()

    def run(self, kind: str, files: dict[str, bytes], main: str) -> tuple[str, str]:
        try:
            self.conn.send((kind, files, main))
            if not self.conn.poll(self.budget_s):
                self._restart()
                result = ("hang", f"no answer in {self.budget_s:g} s")
            else:
                result = self.conn.recv()
        except (EOFError, BrokenPipeError, ConnectionResetError):
            code = self.proc.exitcode
            self._restart()
            result = ("crash", f"worker died (exit {code})")
        TALLY[(kind, result[0])] += 1
        if result[0] in BAD:
            FAILURES.append((kind, result[0], result[1]))
        return result

    def close(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


def summary() -> str:
    kinds = sorted({k for k, _ in TALLY})
    rows = []
    for k in kinds:
        counts = {s: TALLY[(k, s)] for s in ("ok", "clean", "reported") + BAD}
        rows.append(f"{k}: {sum(counts.values())} cases, " + ", ".join(f"{s} {n}" for s, n in counts.items()))
    return "\n".join(rows)
