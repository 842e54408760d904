"""The stage cache under concurrent writers (several processes, or machines sharing $ANYMOLE_CACHE_DIR)
racing for one key: every reader gets the right result or a miss, never half an entry, and no good
entry is declared corrupt."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import torch

from anymole_core.cache import StageCache, cached_stage


class _Stage:
    name, version = "race", "1"


def _race(root: str, rounds: int, seed: int) -> list[str]:
    torch.manual_seed(seed)
    cache = StageCache(root)
    problems: list[str] = []
    want = torch.arange(200_000, dtype=torch.float32)
    for k in range(rounds):
        def compute():  # the same result for the key, written with this writer's own metadata
            return {"w": want.clone(), "b": torch.ones(3)}, {"writer": seed, "round": k}

        res = cached_stage(cache, _Stage, ("key", k % 3), compute)
        if not torch.equal(res.tensors["w"], want):
            problems.append(f"writer {seed} round {k}: wrong tensors")
    return problems


def test_processes_racing_for_one_key_never_see_a_bad_entry(tmp_path):
    ctx = mp.get_context("spawn")
    with ctx.Pool(4) as pool:
        results = pool.starmap(_race, [(str(tmp_path), 25, s) for s in range(4)])
    assert [p for r in results for p in r] == []
    corrupt = sorted(p.name for p in Path(tmp_path).rglob("*.corrupt"))
    assert corrupt == [], f"good entries were declared corrupt under the race: {corrupt}"
    entries = sorted(p.name for p in (tmp_path / "race").iterdir())
    assert len([e for e in entries if e.endswith(".safetensors")]) == 3 and not any(".tmp" in e for e in entries)
