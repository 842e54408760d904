"""The synthetic poses' renders kept for the next edit (anymole_core/estimator/pose_renders.py): a continued
run takes the parent's images of the poses it shares, renders the rest, and gets the training set a
fresh render would give."""

import dataclasses
import logging

import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache
from anymole_core.estimator import pose_renders
from anymole_core.render.cameras import auto_frame
from anymole_core.render.scene import Floor, Lighting
from tests.estimator.test_incremental import HW, SETTINGS, _run

CONTEXT = 25  # one period of the wave: the known frames hold every extreme, so small edits keep the framing

BOX = np.array([[-1.0, 0.0, -1.0], [1.0, 2.0, 1.0]])


def _scene(shift=(0.0, 0.0, 0.0), floor_dx=0.0, centre_dx=0.0) -> pose_renders.Scene:
    pts = BOX + np.asarray(shift)
    cams = tuple(auto_frame(pts, [0.0, 90.0], 20.0, 40.0, 192, 128))
    return pose_renders.Scene(cams, Floor(y=0.0, cx=floor_dx, cz=0.0, square=0.25), np.array([centre_dx, 1.0, 0.0]),
                              Lighting())


def same_render(old, new, box):
    """None when every view's render is the same, else the first view's reason why not."""
    return next((why for why in pose_renders.same_renders(old, new, box) if why), None)


def test_the_same_scene_within_a_quarter_pixel_and_a_thousandth_of_the_light():
    base = _scene()
    assert same_render(base, _scene(), BOX) is None
    # a floor moved by 1e-4 of the character's size: far below a pixel
    assert same_render(base, _scene(floor_dx=2e-4), BOX) is None
    # the light's aim moved by 1e-5 of its distance
    assert same_render(base, _scene(centre_dx=1e-4), BOX) is None
    # cameras framed around a character that moved by a tenth of its size: pixels move
    assert "px" in same_render(base, _scene(shift=(0.2, 0.0, 0.0)), BOX)
    # the checkerboard moved by a tenth of a square
    assert "px" in same_render(base, _scene(floor_dx=0.025), BOX)
    # the headlight aimed a tenth of the character's size away
    assert same_render(base, _scene(centre_dx=0.2), BOX) == "the light moved"
    other = dataclasses.replace(base, lighting=Lighting(ambient=0.5))
    assert same_render(base, other, BOX) == "other views or lighting"
    assert same_render(base, dataclasses.replace(base, floor=None), BOX) == "a floor in one scene only"


def test_the_check_is_per_view_so_one_reframed_camera_keeps_the_others():
    base = _scene()
    moved = _scene(shift=(0.2, 0.0, 0.0))
    one = dataclasses.replace(base, cameras=(base.cameras[0], moved.cameras[1]))
    why = pose_renders.same_renders(base, one, BOX)
    assert why[0] is None and "px" in why[1]
    assert same_render(base, one, BOX) == why[1]
    # what every view shares (the lighting) rules out every view
    assert pose_renders.same_renders(base, dataclasses.replace(one, lighting=Lighting(ambient=0.5)), BOX) == [
        "other views or lighting"] * 2


def test_a_scene_survives_its_metadata_round_trip():
    s = _scene(floor_dx=0.1, centre_dx=0.3)
    back = pose_renders.Scene.from_meta(s.to_meta())
    assert same_render(s, back, BOX) is None
    assert back.floor == s.floor and back.lighting == s.lighting and np.array_equal(back.centre, s.centre)


def _periodic():
    """The box chain waving in place, its 24-frame cycle twice."""
    from anymole_core.rig.skeleton import Motion
    from tests._support.render_synth import box_chain, wave_motion

    ch = box_chain()
    m = wave_motion(ch, 24)
    return ch, Motion(np.concatenate([m.rotations] * 2), np.concatenate([m.translations] * 2), 30.0)


def _task(ch, motion, keyframes, n_context=CONTEXT):
    from anymole_core.render.renderset import render_multiview
    from anymole_core.task import make_task

    task = make_task(ch, motion, n_context=n_context, keyframes=list(keyframes))
    return task, render_multiview(task, views="paper", size=HW)


@pytest.mark.gl
def test_kept_renders_give_the_fresh_training_set(caplog):
    from anymole_core.estimator.scene import _synthetic_set
    from anymole_core.rig.markers import Markers

    ch, motion = _periodic()
    views = [0, 1, 2]
    ta, ra = _task(ch, motion, [30, 36, 42])
    cams_a = [ra.cameras[v] for v in views]
    _, _, _, kept = _synthetic_set(ta, ra, views, SETTINGS, Markers.none(), cams_a, None)
    assert kept.images.dtype == torch.uint8 and kept.images.shape[:2] == (3, SETTINGS.synthetic_poses)
    # one keyframe moved: some synthetic poses change, the others are the parent's
    tb, rb = _task(ch, motion, [30, 38, 42])
    cams_b = [rb.cameras[v] for v in views]
    fresh = _synthetic_set(tb, rb, views, SETTINGS, Markers.none(), cams_b, None)
    with caplog.at_level(logging.INFO, logger="anymole.estimator"):
        reused = _synthetic_set(tb, rb, views, SETTINGS, Markers.none(), cams_b, None, kept)
    said = [r.getMessage() for r in caplog.records if "kept from the parent" in r.getMessage()]
    assert said, [r.getMessage() for r in caplog.records]
    n_kept = int(said[0].split()[2])
    assert 0 < n_kept < SETTINGS.synthetic_poses
    # the labels are this run's (its own cameras), and the images the fresh render's to the rounding
    assert torch.allclose(reused[1], fresh[1], atol=1e-4)
    diff = (reused[0] - fresh[0]).abs()
    assert float(diff.max()) <= 1.5 / 255 and float((diff > 0).float().mean()) < 0.01
    assert reused[3].digests == fresh[3].digests
    # a parent of another size is not used: every pose rendered
    small = dataclasses.replace(kept, images=kept.images[..., :8, :, :])
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="anymole.estimator"):
        again = _synthetic_set(tb, rb, views, SETTINGS, Markers.none(), cams_b, None, small)
    assert torch.equal(again[0], fresh[0])
    assert any("another size" in r.getMessage() for r in caplog.records)


def _moved(cam, dx: float):
    """The camera moved sideways by dx (world units): its images shift, its light moves with it."""
    w2c = np.array(cam.world_to_camera, np.float64)
    w2c[0, 3] += dx
    return dataclasses.replace(cam, world_to_camera=w2c)


@pytest.mark.gl
def test_a_reframed_view_is_rendered_again_and_the_others_kept(caplog):
    from anymole_core.estimator.scene import _synthetic_set
    from anymole_core.rig.markers import Markers

    ch, motion = _periodic()
    views = [0, 1, 2]
    ta, ra = _task(ch, motion, [30, 36, 42])
    _, _, _, kept = _synthetic_set(ta, ra, views, SETTINGS, Markers.none(), [ra.cameras[v] for v in views], None)
    tb, rb = _task(ch, motion, [30, 38, 42])
    cams_b = [rb.cameras[v] for v in views]
    fresh = _synthetic_set(tb, rb, views, SETTINGS, Markers.none(), cams_b, None)
    # the parent's second view was framed elsewhere: its kept images are not this scene's (blanked here, so a
    # use of them would show)
    scene = dataclasses.replace(kept.scene, cameras=(kept.scene.cameras[0], _moved(kept.scene.cameras[1], 0.3),
                                                     kept.scene.cameras[2]))
    images = kept.images.clone()
    images[1] = 0
    with caplog.at_level(logging.INFO, logger="anymole.estimator"):
        reused = _synthetic_set(tb, rb, views, SETTINGS, Markers.none(), cams_b, None,
                                dataclasses.replace(kept, images=images, scene=scene))
    said = [r.getMessage() for r in caplog.records]
    assert any("training view 1 not used" in m for m in said), said
    assert any("kept from the parent run in 2 of 3 views" in m for m in said), said
    diff = (reused[0] - fresh[0]).abs()
    assert float(diff.max()) <= 1.5 / 255 and float((diff > 0).float().mean()) < 0.01
    assert torch.allclose(reused[1], fresh[1], atol=1e-4)


@pytest.mark.gl
def test_an_edit_renders_only_the_new_poses_and_the_cache_keeps_one_set(tmp_path, caplog):
    ch, motion = _periodic()
    cache = StageCache(tmp_path / "cache")
    a = _run(ch, motion, [30, 36, 42], cache, n_context=CONTEXT)
    folder = tmp_path / "cache" / pose_renders.STAGE
    assert pose_renders.load(cache, a.key) is not None and len(list(folder.glob("*.safetensors"))) == 1
    with caplog.at_level(logging.INFO, logger="anymole.estimator"):
        b = _run(ch, motion, [30, 38, 42], cache, n_context=CONTEXT)
    assert b.info["continued_from"] == a.key
    assert any("kept from the parent" in r.getMessage() for r in caplog.records)
    # the edit's renders replace the parent's: one set per lineage
    assert pose_renders.load(cache, b.key) is not None and pose_renders.load(cache, a.key) is None
    assert len(list(folder.glob("*.safetensors"))) == 1
    # a corrupt set is a miss (moved aside), and the next edit renders every pose
    p = cache.path(pose_renders.STAGE, pose_renders.renders_key(b.key))
    p.write_bytes(p.read_bytes()[:-10])
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="anymole.estimator"):
        c = _run(ch, motion, [30, 38, 41], cache, n_context=CONTEXT)
    assert c.info["continued_from"] == b.key
    assert not any("kept from the parent" in r.getMessage() for r in caplog.records)
    assert pose_renders.load(cache, c.key) is not None


@pytest.mark.gl
def test_without_incremental_nothing_is_kept(tmp_path):
    ch, motion = _periodic()
    cache = StageCache(tmp_path / "cache")
    _run(ch, motion, [30, 36, 42], cache, settings=dataclasses.replace(SETTINGS, incremental=False),
         n_context=CONTEXT)
    assert not (tmp_path / "cache" / pose_renders.STAGE).exists()


def test_the_footprint_counts_the_parent_renders_of_an_incremental_run():
    from anymole_core.estimator.footprint import KEPT_BYTES_PER_PIXEL, estimator_footprint
    from anymole_core.estimator.head import EstimatorConfig

    cfg = EstimatorConfig.tiny(5, HW)
    on = estimator_footprint(cfg, SETTINGS, 3, 20)
    off = estimator_footprint(cfg, dataclasses.replace(SETTINGS, incremental=False), 3, 20)
    kept = KEPT_BYTES_PER_PIXEL * HW[0] * HW[1] * 3 * SETTINGS.synthetic_poses
    assert on.phases["assembly"] - off.phases["assembly"] == pytest.approx(kept)
    assert off.parts["the parent run's kept renders"][0] == 0.0


def test_a_cache_that_cannot_take_the_renders_does_not_fail_the_run(tmp_path, monkeypatch, caplog):
    from anymole_core.fileio import OutputWriteError

    cache = StageCache(tmp_path / "cache")

    def full(path, *a, **k):  # what a full disk raises through fileio's atomic writes
        raise OutputWriteError(path, OSError(28, "No space left on device"))

    monkeypatch.setattr("anymole_core.cache.atomic_write_bytes", full)
    kept = pose_renders.KeptRenders(["a"], torch.zeros(1, 1, 4, 4, 3, dtype=torch.uint8),
                                    torch.zeros(1, 2, 3, dtype=torch.float64), _scene())
    with caplog.at_level(logging.WARNING):
        pose_renders.save(cache, "k1", kept)
    assert any("could not keep" in r.getMessage() for r in caplog.records)
    assert pose_renders.load(cache, "k1") is None
    pose_renders.drop(cache, "k1")  # nothing there: no error


def test_kept_renders_round_trip_through_the_cache(tmp_path):
    cache = StageCache(tmp_path / "cache")
    kept = pose_renders.KeptRenders(["a", "b"], torch.randint(0, 255, (2, 2, 4, 4, 3), dtype=torch.uint8),
                                    torch.rand(2, 3, 3, dtype=torch.float64), _scene(floor_dx=0.1))
    pose_renders.save(cache, "k1", kept)
    back = pose_renders.load(cache, "k1")
    assert back.digests == ["a", "b"] and torch.equal(back.images, kept.images)
    assert torch.equal(back.joints, kept.joints)
    assert same_render(kept.scene, back.scene, BOX) is None
    pose_renders.drop(cache, "k1")
    assert pose_renders.load(cache, "k1") is None
