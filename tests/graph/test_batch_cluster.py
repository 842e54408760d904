"""`anymole batch` on a real Ray cluster on this machine: a head and a second worker node started here
(and stopped by pid), 8 baseline_compare items and a bad row, 2 short anymole_cpu_tiny items with one
worker killed mid-run (retried elsewhere, finished once), and re-runs that skip everything in seconds."""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray")

from tests._support.fast import fast_overrides  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
pytestmark = pytest.mark.ray


# Ray 2.61 turns token authentication on for every cluster (2.59 for local ones): the nodes and the clients must
# share a token. Set here for every Ray version the pack allows (older ones ignore it), as a user's cluster would be.
RAY_ENV = {"RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "ray"), "start", *args, "--num-cpus=1", "--object-store-memory=80000000",
                             "--disable-usage-stats", "--block"], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True, env={**os.environ, **RAY_ENV})


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(10)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    logs = tmp_path_factory.mktemp("ray_logs")
    port = _free_port()
    head = _start(["--head", f"--port={port}", "--include-dashboard=false", "--node-ip-address=127.0.0.1"],
                  logs / "head.log")
    nodes = [head]
    try:
        address = f"127.0.0.1:{port}"
        deadline = time.time() + 120
        while "Ray runtime started" not in (logs / "head.log").read_text():
            assert head.poll() is None and time.time() < deadline, (logs / "head.log").read_text()[-2000:]
            time.sleep(0.5)
        worker = _start([f"--address={address}", "--node-ip-address=127.0.0.1"], logs / "worker.log")
        nodes.append(worker)
        while "Ray runtime started" not in (logs / "worker.log").read_text():
            assert worker.poll() is None and time.time() < deadline, (logs / "worker.log").read_text()[-2000:]
            time.sleep(0.5)
        yield address
    finally:
        for p in reversed(nodes):
            _stop(p)


def _batch(manifest: Path, workflow: str, out: Path, address: str | None, *extra: str, wait: bool = True):
    cmd = [str(BIN / "anymole"), "batch", str(manifest), "--workflow", str(ROOT / "workflows" / workflow),
           "--out", str(out), *(["--address", address] if address else []), *extra]
    env = {**os.environ, **RAY_ENV, "OMP_WAIT_POLICY": "PASSIVE"}
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    return p.communicate(timeout=900) + (p.returncode,) if wait else p


def _results(out: Path) -> dict:
    return {r["name"]: r for r in json.loads((out / "batch_results.json").read_text())["items"]}


def test_baseline_batch_with_a_bad_row_then_all_skipped(cluster, tmp_path):
    rows = ["name,character,keyframes,context"]
    for k, (sample, kf) in enumerate([("snake (bvh)", ""), ("snake (bvh)", "90,120"), ("snake (bvh)", "100,150"),
                                      ("bird (bvh)", ""), ("bird (bvh)", "91"), ("bird (bvh)", "120"),
                                      ("fox (glb, quadruped)", ""), ("two balls (generated scene)", "")]):
        rows.append(f'i{k},"{sample}","{kf}",{"" if k % 2 else 61}')
    rows.append("broken,no_such_file.bvh,,")
    m = tmp_path / "m.csv"
    m.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    _, err, rc = _batch(m, "baseline_compare.json", out, cluster)
    assert rc == 2, err  # one row failed
    res = _results(out)
    assert res["broken"]["status"] == "failed" and "no_such_file.bvh not found" in res["broken"]["error"]
    done = [r for r in res.values() if r["status"] == "done"]
    assert len(done) == 8, err
    for r in done:
        bvh = [f for f in r["files"] if f.endswith(".bvh")]
        assert len(bvh) == 1 and (out / bvh[0]).is_file() and r["metrics"]["interpolation"]["l2p_joint"] >= 0
    assert "8 done, 0 skipped, 1 failed of 9" in err and "items/hour" in err
    assert (out / "batch_results.csv").read_text().count("\n") == 10
    t0 = time.perf_counter()
    _, err2, rc2 = _batch(m, "baseline_compare.json", out, cluster)
    assert rc2 == 2 and "0 done, 8 skipped, 1 failed of 9" in err2
    assert time.perf_counter() - t0 < 30  # nothing to run: no cluster work at all
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == sorted(f"i{k}" for k in range(8))


def test_a_killed_worker_is_retried_and_its_item_finishes_once(cluster, tmp_path):
    m = tmp_path / "m.jsonl"
    m.write_text("".join(json.dumps({"name": n, "character": c}) + "\n" for n, c in (("bird", "bird (bvh)"),
                                                                                 ("snake", "snake (bvh)"))))
    out = tmp_path / "out"
    sets = [a for k, v in fast_overrides("anymole_cpu_tiny").items() for a in ("--set", f"{k}={v}")]
    p = _batch(m, "anymole_cpu_tiny.json", out, cluster, "--retries", "2", *sets, wait=False)
    killed = None
    deadline = time.time() + 600
    while killed is None and time.time() < deadline and p.poll() is None:
        for pid_file in (out / ".staging").glob("bird-*/worker.pid"):
            time.sleep(3.0)  # mid-run: the item has started its nodes
            pid = int(pid_file.read_text().split()[1])
            os.kill(pid, signal.SIGKILL)
            killed = pid
            break
        time.sleep(0.2)
    _, err = p.communicate(timeout=900)
    assert killed is not None, err
    assert p.returncode == 0, err
    res = _results(out)
    assert res["bird"]["status"] == res["snake"]["status"] == "done"
    bird = sorted(f for f in res["bird"]["files"])
    assert [f for f in bird if f.endswith((".bvh", ".glb"))] == ["bird/anymole/anymole_00001_.bvh",
                                                                 "bird/anymole/anymole_00001_.glb"]  # once each
    on_disk = sorted(p.relative_to(out).as_posix() for p in (out / "bird").rglob("*") if p.is_file())
    assert on_disk == sorted(bird + ["bird/anymole_item.json"])  # nothing from the killed attempt
    assert not (out / ".staging").exists()
    t0 = time.perf_counter()
    _, err2, rc2 = _batch(m, "anymole_cpu_tiny.json", out, None, *sets)
    assert rc2 == 0 and "0 done, 2 skipped" in err2 and time.perf_counter() - t0 < 30


def test_without_an_address_a_fresh_local_instance_runs_it(cluster, tmp_path):
    """With a cluster running on this machine (and recorded by `ray start`), a batch without --address
    still starts its own local instance on the loopback interface, as the default promises."""
    m = tmp_path / "m.csv"
    m.write_text('name,character\nlocal,"snake (bvh)"\n')
    _, err, rc = _batch(m, "baseline_compare.json", tmp_path / "out", None)
    assert rc == 0 and "1 done, 0 skipped, 0 failed of 1" in err, err
