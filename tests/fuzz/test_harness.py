"""The fuzz harness itself catches what it claims to: outside reads, hangs, cap breaches, tracebacks."""

from __future__ import annotations

import time

from tests.fuzz import harness


def _outside(path):
    (path.parent.parent.parent / "secret.bin").read_bytes()
    return "ok", ""


def _hang(path):
    time.sleep(30)
    return "ok", ""


def _hog(path):
    import numpy as np

    block = np.empty(16 << 30, np.uint8)  # 16 GB of address space, far over the cap
    return "ok", str(block.size)


def _bug(path):
    return {}["missing"]


def _clean(path):
    from anymole_core.errors import FormatError

    raise FormatError(path, "bad")


def test_harness_classifies_every_failure_kind():
    w = harness.Worker({"outside": _outside, "hang": _hang, "hog": _hog, "bug": _bug, "clean": _clean}, budget_s=3)
    try:
        assert w.run("outside", {"f": b""}, "f")[0] == "outside"
        assert w.run("hang", {"f": b""}, "f")[0] == "hang"
        assert w.run("hog", {"f": b""}, "f")[0] == "cap"
        assert w.run("bug", {"f": b""}, "f")[0] == "traceback"
        assert w.run("clean", {"f": b""}, "f")[0] == "clean"
    finally:
        w.close()
        for k in ("outside", "hang", "hog", "bug", "clean"):  # not part of the tally of real inputs
            harness.TALLY.pop((k, k if k != "hog" else "cap"), None)
            harness.TALLY.pop((k, "traceback"), None)
        harness.FAILURES[:] = [f for f in harness.FAILURES if f[0] not in ("outside", "hang", "hog", "bug", "clean")]
