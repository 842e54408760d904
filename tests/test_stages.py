"""Each cached stage's code version follows its code: changing a stage's code without bumping its version
in anymole_core/stages.py fails here (stale ICAdapt weights, estimator heads or videos would be reused)."""

from __future__ import annotations


import pytest
import torch

from anymole_core import stages
from anymole_core.cache import StageCache, cached_stage, stage_key


@pytest.mark.parametrize("name", sorted(stages.STAGES))
def test_stage_version_matches_its_code(name):
    s = stages.STAGES[name]
    recorded = stages.read_record().get(name, {})
    assert s.version in recorded, (f"stage {name} v{s.version} is not recorded: run "
                                   "`python -m anymole_core.stages --record`")
    assert recorded[s.version] == stages.source_digest(s), (
        f"the code of stage {name} changed but its version did not: bump {name} in anymole_core/stages.py "
        "(cached results of the old code must not be reused), then `python -m anymole_core.stages --record`")


def test_digest_ignores_docstrings_and_comments_but_not_code(tmp_path, monkeypatch):
    src = tmp_path / "mod.py"
    monkeypatch.setattr(stages, "CORE", tmp_path)
    s = stages.Stage("t", "1", ("mod.py",))
    src.write_text('"""doc"""\ndef f(x):\n    "doc"\n    return x + 1  # note\n')
    d0 = stages.source_digest(s)
    src.write_text('"""other doc"""\ndef f(x):\n    # a comment\n    return x + 1\n')
    assert stages.source_digest(s) == d0
    src.write_text('def f(x):\n    return x + 2\n')
    assert stages.source_digest(s) != d0


def test_record_refuses_new_code_under_an_old_version(tmp_path, monkeypatch):
    rec = tmp_path / "rec.json"
    assert stages.record(rec) == []
    data = stages.read_record(rec)
    data["icadapt"][stages.ICADAPT.version] = "0" * 32  # as if recorded with other code
    rec.write_text(__import__("json").dumps(data))
    problems = stages.record(rec)
    assert problems and "bump" in problems[0]


def test_cached_stage_keys_on_version_and_inputs(tmp_path):
    cache = StageCache(tmp_path)
    calls = []

    def compute():
        calls.append(1)
        return {"w": torch.ones(3)}, {"note": "x"}

    s1 = stages.Stage("demo", "1", ())
    a = cached_stage(cache, s1, (1, "in"), compute)
    b = cached_stage(cache, s1, (1, "in"), compute)
    assert (a.cached, b.cached, len(calls)) == (False, True, 1) and a.key == b.key
    assert torch.equal(b.tensors["w"], torch.ones(3)) and b.meta == {"note": "x"}
    c = cached_stage(cache, stages.Stage("demo", "2", ()), (1, "in"), compute)  # a code change: recomputed
    assert not c.cached and c.key != a.key and len(calls) == 2
    assert stage_key(s1, 2, "in") != a.key
