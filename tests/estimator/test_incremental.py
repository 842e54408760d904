"""Incremental re-runs of the scene estimator (anymole_core/estimator/incremental.py): an edited task
continues the latest head of its lineage, under a key naming that parent."""

import dataclasses

import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache
from anymole_core.estimator.head import EstimatorConfig
from anymole_core.estimator.incremental import changed_fraction, keyed_settings, pose_digests, steps_needed
from anymole_core.estimator.settings import EstimatorSettings

HW = (32, 48)
STEPS = 40
SETTINGS = EstimatorSettings(steps=STEPS, batch=4, lr=2e-3, synthetic_poses=24, pair_span=3, gap_poses=0.5,
                             perturb_deg=4.0, incremental=True)


def test_changed_fraction_weighs_the_poses_not_in_the_parent():
    rot = np.random.default_rng(0).normal(size=(5, 2, 4))
    tr = np.zeros((5, 2, 3))
    w = np.array([1.0, 1.0, 1.0, 3.0, 1.0])
    d = pose_digests(rot, tr, w)
    assert changed_fraction(d, w, d) == 0.0
    rot2 = rot.copy()
    rot2[3] += 0.1  # the keyframe (weight 3) moved
    d2 = pose_digests(rot2, tr, w)
    assert changed_fraction(d2, w, d) == pytest.approx(3.0 / 7.0)
    assert changed_fraction(d2, w, []) == 1.0
    assert steps_needed(0.0, 800) == 1 and steps_needed(3.0 / 7.0, 800) == 343 and steps_needed(1.0, 800) == 800


def test_incremental_is_not_part_of_the_key():
    assert keyed_settings(SETTINGS) == keyed_settings(dataclasses.replace(SETTINGS, incremental=False))
    assert "incremental" not in keyed_settings(SETTINGS)


# --- end to end on a small rendered chain -------------------------------------------------------------

def _chain():
    from tests._support.render_synth import box_chain, wave_motion

    ch = box_chain()
    return ch, wave_motion(ch, 24, walk=0.4)


def _cfg(j):
    return EstimatorConfig.tiny(j, HW).with_(dinov2=None, fit3d=None, cnn_channels=(8, 8, 16), branch_channels=8,
                                            fused_channels=16, head_channels=(8, 8), depth_hidden=(8,))


def _run(ch, motion, keyframes, cache, settings=SETTINGS, n_context=6):
    from anymole_core.estimator.scene import train_scene_estimator
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    task = make_task(ch, motion, n_context=n_context, keyframes=list(keyframes))
    r = render_multiview(task, views="paper", size=HW)
    return train_scene_estimator(task, r, _cfg(ch.num_joints), settings, cache=cache)


@pytest.mark.gl
def test_moved_keyframe_continues_the_parent_and_chains(tmp_path):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [11, 16, 23], cache)
    assert a.info["cached"] is False and "continued_from" not in a.info and a.info["steps_trained"] == STEPS
    # one keyframe moved: the child names its parent and trains the changed fraction of the schedule
    b = _run(ch, motion, [11, 18, 23], cache)
    assert b.info["continued_from"] == a.key and b.key != a.key
    assert 0 < b.info["changed_fraction"] < 1
    assert b.info["steps_trained"] == steps_needed(b.info["changed_fraction"], STEPS) < STEPS
    # the same edited task again: served from the cache, the same head
    b2 = _run(ch, motion, [11, 18, 23], cache)
    assert b2.info["cached"] is True and b2.key == b.key and b2.info["continued_from"] == a.key
    x = torch.rand(2, *HW, 3)
    assert torch.equal(b.estimate(x), b2.estimate(x))
    # a second edit continues the first edit's head (the chain), not the first run's
    c = _run(ch, motion, [11, 18, 21], cache)
    assert c.info["continued_from"] == b.key and c.key not in (a.key, b.key)
    # back to the first task: its fresh entry is served
    a2 = _run(ch, motion, [11, 16, 23], cache)
    assert a2.info["cached"] is True and a2.key == a.key


@pytest.mark.gl
def test_a_continued_run_stops_at_the_lineage_roots_held_out_target(tmp_path):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    s = dataclasses.replace(SETTINGS, check_every=4)
    a = _run(ch, motion, [11, 16, 23], cache, s)
    # a fresh run of a lineage reads its final head on its held-out set: its level is the lineage's target
    assert a.info["steps_trained"] == STEPS and "heldout_readings" not in a.info
    assert a.info["target_px"] == pytest.approx(a.info["heldout_px"], abs=1e-4) and a.info["heldout_px"] > 0
    b = _run(ch, motion, [11, 18, 23], cache, s)
    cap = steps_needed(b.info["changed_fraction"], STEPS)
    readings = b.info["heldout_readings"]
    assert b.info["target_px"] == a.info["target_px"]  # handed down, not its own level
    # read before the first step (the parent's head), then every check_every steps
    assert [r[0] for r in readings] == sorted({0, *range(4, cap + 1, 4), cap})[:len(readings)]
    reached = [i for i, (_, e) in enumerate(readings) if e <= a.info["target_px"]]
    if reached:  # it stopped at the first reading that reached the target
        assert len(readings) == reached[0] + 1 and b.info["steps_trained"] == readings[-1][0] <= cap
    else:  # or trained all the steps the changed fraction allows, and kept its best head
        assert b.info["steps_trained"] == cap and b.info["heldout_px"] == pytest.approx(b.info["heldout_best_px"], abs=1e-3)
    # a second edit inherits the root's target, whatever level the first edit stopped at
    c = _run(ch, motion, [11, 18, 21], cache, s)
    assert c.info["continued_from"] == b.key and c.info["target_px"] == a.info["target_px"]
    assert _run(ch, motion, [11, 18, 21], cache, s).info["target_px"] == a.info["target_px"]  # and from the cache


def _reading(monkeypatch, px):
    """Every held-out reading says `px`."""
    from anymole_core.estimator import heldout

    monkeypatch.setattr(heldout.HeldOut, "error", lambda self, model, batch=32: px)


@pytest.mark.gl
def test_a_parent_already_at_the_target_trains_no_step(tmp_path, monkeypatch):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [11, 16, 23], cache)
    _reading(monkeypatch, a.info["target_px"])  # the parent's head reads the edited task at the target
    b = _run(ch, motion, [11, 18, 23], cache)
    assert b.info["continued_from"] == a.key and b.info["steps_trained"] == 0 and b.info["losses"] == []
    assert b.info["heldout_readings"] == [(0, pytest.approx(a.info["target_px"], abs=1e-4))]
    x = torch.rand(2, *HW, 3)
    assert torch.equal(b.estimate(x), a.estimate(x))  # the parent's head, as it was
    # cached like any continued head, under the key naming its parent
    b2 = _run(ch, motion, [11, 18, 23], cache)
    assert b2.info["cached"] is True and b2.key == b.key and torch.equal(b2.estimate(x), a.estimate(x))


@pytest.mark.gl
def test_a_parent_above_the_target_trains_and_is_kept_only_when_no_reading_beats_it(tmp_path, monkeypatch):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [11, 16, 23], cache)
    _reading(monkeypatch, 1.5 * a.info["target_px"])  # above the target at every reading: step 0 stays the best
    b = _run(ch, motion, [11, 18, 23], cache)
    cap = steps_needed(b.info["changed_fraction"], STEPS)
    assert b.info["steps_trained"] == cap > 0 and b.info["best_step"] == 0
    x = torch.rand(2, *HW, 3)
    assert torch.equal(b.estimate(x), a.estimate(x))


@pytest.mark.gl
def test_added_and_removed_keyframes_continue_too(tmp_path):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [11, 16, 23], cache)
    b = _run(ch, motion, [11, 14, 18, 23], cache)  # added
    assert b.info["continued_from"] == a.key and 0 < b.info["changed_fraction"] <= 1
    c = _run(ch, motion, [11, 23], cache)  # removed two
    assert c.info["continued_from"] == b.key
    assert 0 <= c.info["steps_trained"] <= steps_needed(c.info["changed_fraction"], STEPS)
    if c.info["steps_trained"] == 0:  # only a parent already at the target trains no step
        assert c.info["heldout_readings"][0][1] <= c.info["target_px"] + 1e-4
    d = _run(ch, motion, [11, 23], cache, n_context=4)  # another context
    assert d.info["continued_from"] == c.key
    assert torch.isfinite(d.estimate(torch.rand(2, *HW, 3))).all()


@pytest.mark.gl
def test_corrupt_parent_falls_back_to_a_fresh_training(tmp_path):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [11, 16, 23], cache)
    entry = cache.path("estimator", a.key)
    data = bytearray(entry.read_bytes())
    data[-10] ^= 0xFF
    entry.write_bytes(bytes(data))
    b = _run(ch, motion, [11, 18, 23], cache)
    assert b.info["cached"] is False and "continued_from" not in b.info and b.info["steps_trained"] == STEPS
    # an index record that is not JSON is no parent either
    (index,) = (tmp_path / "cache" / "index" / "estimator").glob("*.json")
    index.write_text("{not json")
    c = _run(ch, motion, [11, 18, 21], cache)
    assert "continued_from" not in c.info and c.info["steps_trained"] == STEPS


@pytest.mark.gl
def test_incremental_off_trains_from_scratch(tmp_path):
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    off = dataclasses.replace(SETTINGS, incremental=False)
    a = _run(ch, motion, [11, 16, 23], cache)
    b = _run(ch, motion, [11, 18, 23], cache, off)
    assert "continued_from" not in b.info and b.info["steps_trained"] == STEPS
    # its key is the fresh one: the same task with incremental on is served that entry
    b2 = _run(ch, motion, [11, 18, 23], cache)
    assert b2.info["cached"] is True and b2.key == b.key and a.key != b.key


def test_an_index_the_cache_cannot_take_costs_the_next_edit_its_parent_only(tmp_path, monkeypatch, caplog):
    import logging

    from anymole_core.estimator.incremental import indexed_key, record
    from anymole_core.fileio import OutputWriteError

    def full(path, *a, **k):
        raise OutputWriteError(path, OSError(28, "No space left on device"))

    cache = StageCache(tmp_path)
    monkeypatch.setattr("anymole_core.estimator.incremental.atomic_write_bytes", full)
    with caplog.at_level(logging.WARNING):
        record(cache, "lineage0", "abc123")  # a finished training is not failed by its index
    assert any("next edit trains afresh" in r.getMessage() for r in caplog.records)
    assert indexed_key(cache, "lineage0") is None
    monkeypatch.undo()
    record(cache, "lineage0", "abc123")
    assert indexed_key(cache, "lineage0") == "abc123"


@pytest.mark.gl
def test_the_same_renders_with_another_keyframe_are_another_training(tmp_path):
    """Context 0..2 with keyframes 10, 20 and context 0..1 with keyframes 2, 10, 20 render the same frames the
    same way, but frame 2 weighs keyframe_weight in the second: its head is its own, not the first's."""
    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    s = dataclasses.replace(SETTINGS, incremental=False, steps=4)
    a = _run(ch, motion, [10, 20], cache, s, n_context=3)
    b = _run(ch, motion, [2, 10, 20], cache, s, n_context=2)
    assert a.info["cached"] is False and b.info["cached"] is False and a.key != b.key
    assert _run(ch, motion, [2, 10, 20], cache, s, n_context=2).info["cached"] is True


@pytest.mark.gl
def test_a_cancelled_training_leaves_no_kept_renders_behind(tmp_path):
    from anymole_core.estimator.pose_renders import STAGE
    from anymole_core.estimator.scene import train_scene_estimator
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    class Stop(Exception):
        pass

    ch, motion = _chain()
    cache = StageCache(tmp_path / "cache")
    task = make_task(ch, motion, n_context=6, keyframes=[11, 16, 23])
    r = render_multiview(task, views="paper", size=HW)
    calls = []

    def cancel():  # the artist stops the run once the training has begun
        calls.append(1)
        if len(calls) > 40:
            raise Stop()

    with pytest.raises(Stop):
        train_scene_estimator(task, r, _cfg(ch.num_joints), SETTINGS, cache=cache, cancel=cancel)
    assert not list((tmp_path / "cache" / STAGE).glob("*.safetensors"))  # nothing a later run would name
    done = train_scene_estimator(task, r, _cfg(ch.num_joints), SETTINGS, cache=cache)
    assert len(list((tmp_path / "cache" / STAGE).glob("*.safetensors"))) == 1 and done.info["cached"] is False
