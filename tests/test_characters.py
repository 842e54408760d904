"""The oracle benchmark's evaluation set (benchmarks/characters.py): every case loads through the
pipeline's own loader, fits the paper's layout, and the generated creatures are what they claim."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]

from benchmarks import characters as C  # noqa: E402
from tests._support.roles import by_role  # noqa: E402

from anymole_core.baselines import interpolate  # noqa: E402
from anymole_core.formats import load_character  # noqa: E402
from anymole_core.metrics import evaluate_motion  # noqa: E402
from anymole_core.task import make_task  # noqa: E402

GENERATED = [c for c in C.CASES.values() if c.make is not None and c.name != "cmu_walk" and c.kind != "turn"]
TURNS = [c for c in C.CASES.values() if c.kind == "turn"]


def _task(case, folder):
    from anymole_core.samples import sample_path

    p = case.path(folder)
    ch, m = load_character(p if p else sample_path(case.sample), clip=case.clip or None, fps=C.FPS)
    ov = case.overrides(folder)
    return make_task(ch, m, ov["DefineTask.context_frames"], ov["DefineTask.keyframe_interval"],
                     num_keyframes=ov["DefineTask.num_keyframes"] or None, loop=ov["DefineTask.loop"])


def test_the_set_covers_what_the_issue_lists():
    names = set(C.CASES)
    assert {"fox_walk", "fox_survey", "fox_run", "spider", "snake", "bird", "cmu_walk", "simple_skin"} <= names
    creatures = {n.rsplit("_", 1)[0] for n in names if C.CASES[n] in GENERATED}
    assert creatures == {"centipede", "quadruped", "humanoid", "tentacle"}
    for c in creatures:  # each with a near-static idle and a locomotion or dance
        kinds = {C.CASES[n].kind for n in names if n.startswith(c + "_")}
        assert "idle" in kinds and kinds & {"locomotion", "dance"}
    assert [c.name for c in C.select("idle")] == [n for n in C.CASES if C.CASES[n].kind == "idle"]
    with pytest.raises(SystemExit):
        C.select("dragon")


@pytest.mark.parametrize("case", GENERATED, ids=lambda c: c.name)
def test_generated_creatures_load_with_a_body_and_fit_the_paper_layout(case, tmp_path):
    task = _task(case, tmp_path)
    ch = task.character
    assert 8 <= ch.num_joints <= 80 and ch.meshes and ch.meshes[0].num_vertices > 0
    assert task.n_context == 61 and task.keyframes == (90, 120, 150, 180) and task.fps == C.FPS
    # deterministic: written twice, the same bytes
    again = C.write_case(case, tmp_path / "again.bvh")
    assert again.read_bytes() == case.path(tmp_path).read_bytes()
    # idles stray little from the keyframe interpolation, the rest a lot (in the character's own size)
    err = evaluate_motion(task, interpolate(task))["l2p_joint"] / ch.skeleton.size()
    if case.kind == "idle":
        assert err < 0.01, err
    else:
        assert err > 0.02, err


def test_overrides_name_the_workflow_inputs(tmp_path):
    ov = C.CASES["centipede_idle"].overrides(tmp_path)
    assert ov["LoadCharacter.path"].endswith("centipede_idle.bvh") and Path(ov["LoadCharacter.path"]).exists()
    fox = C.CASES["fox_walk"].overrides(tmp_path)
    assert fox["LoadCharacter.sample"] == "fox (glb, quadruped)" and fox["LoadCharacter.clip"] == "Walk"
    assert fox["DefineTask.loop"] is True
    # given the oracle workflow's ids, as the benchmark runs it (nodes 1 and 2)
    ids = by_role(C.ROOT / "workflows" / "anymole_oracle.json", fox)
    assert ids["1.sample"] == "fox (glb, quadruped)" and ids["2.loop"] is True and len(ids) == len(fox)
    assert C.CASES["bird"].fingerprint(tmp_path) == C.CASES["bird"].fingerprint(tmp_path)


def test_the_cmu_walk_becomes_a_loopable_gait_cycle(shared_dir, tmp_path):
    task = _task(C.CASES["cmu_walk"], tmp_path)
    assert task.character.num_joints == 43 and len(task.keyframes) == 4
    m = load_character(C.CASES["cmu_walk"].path(tmp_path))[1]
    assert 0.8 * C.FPS <= m.num_frames - 1 <= 1.6 * C.FPS
    q = m.rotations[:, 1:]
    d = np.abs((q[0] * q[-1]).sum(-1))
    assert float(d.mean()) > 0.99 and float(d.min()) > 0.9  # the cycle closes: first pose ~ last pose


def _needs_fbx(case):
    from anymole_core.formats.fbx import ufbx_available

    if case.name.startswith("mixamo") and not ufbx_available():
        pytest.skip("the Mixamo skeleton is read from FBX: install the fbx extra")


@pytest.mark.parametrize("case", TURNS, ids=lambda c: c.name)
def test_turning_cases_turn_as_they_claim_and_survive_the_loader(case, tmp_path, shared_dir):
    """Issue 30's cases: a full circle over ten gaps on the Mixamo skeleton (fingers, 60 fps read at 30),
    a spin on the spot through more than 360 degrees over six gaps; the written BVH reads back as made."""
    from anymole_core.rig.fk import fk_numpy

    _needs_fbx(case)
    sk, made = case.make()
    task = _task(case, tmp_path)
    m = task.motion
    size = task.character.skeleton.size()
    gaps = task.gaps()
    turn = C.total_turn_deg(m)
    root = fk_numpy(task.character.skeleton, m)[0][:, 0]
    if case.name == "mixamo_circle_walk":
        assert made.fps == 60.0 and task.fps == C.FPS and len(gaps) == 10
        assert task.character.num_joints == 65 and sum("Index" in n for n in sk.names) == 8  # fingers
        assert abs(turn - 360.0) < 5.0, turn
        path = np.linalg.norm(root[-1, [0, 2]] - root[0, [0, 2]])
        assert path < 0.05 * size < 0.5 * np.ptp(root[:, 0])  # round a circle, back where it started
        per_gap = [C.total_turn_deg(m.frames(slice(a, b + 1))) for a, b in gaps]
        assert min(per_gap) > 20.0 and max(per_gap) < 60.0, per_gap  # a little per gap, steadily
    else:
        assert len(gaps) == 6 and 400.0 < turn < 500.0, turn
        assert np.ptp(root[:, [0, 2]], axis=0).max() < 0.02 * size  # on the spot
        inside = C.total_turn_deg(m.frames(slice(gaps[0][0], gaps[-1][1] + 1)))
        assert inside > 360.0, inside  # more than a full turn inside the gaps
    # the loader round trip: the BVH the case writes reads back with the made motion's joint positions
    ch, back = load_character(case.path(tmp_path), fps=None)
    assert back.num_frames == made.num_frames and back.fps == made.fps
    order = [ch.skeleton.names.index(n) for n in sk.names]  # BVH keeps the joints depth-first
    pa, pb = fk_numpy(sk, made)[0], fk_numpy(ch.skeleton, back)[0][:, order]
    assert np.abs(pa - pb).max() < 1e-4 * size
    err = evaluate_motion(task, interpolate(task))["l2p_joint"] / size
    assert err > 0.02, err  # the keyframe interpolation is far from it: something to in-between
