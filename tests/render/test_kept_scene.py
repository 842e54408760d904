"""render/kept_scene.py: an edited task keeps the scene of an earlier run while it still frames it."""

import json

import numpy as np
import pytest
import torch

from anymole_core.render.cameras import auto_frame
from anymole_core.render.kept_scene import KEEP_MOVE, Scene, SceneStore, frames_key, keeps
from anymole_core.render.renderset import render_multiview
from anymole_core.render.scene import Floor, Lighting
from anymole_core.task import make_task

from tests._support.render_synth import box_chain, wave_motion

MARGIN = 0.06


def _points(seed=0, n=400):
    g = np.random.default_rng(seed)
    return g.uniform([-0.5, 0.0, -0.3], [0.5, 2.0, 0.3], (n, 3))


def _scene(pts, views=(0.0, 90.0, -90.0, 180.0)):
    cams = auto_frame(pts, list(views), 20.0, 40.0, 192, 128, margin=MARGIN)
    return Scene(tuple(cams), Floor.under(pts), pts.mean(0), Lighting())


def test_the_same_points_are_kept_and_a_small_move_too():
    pts = _points()
    s = _scene(pts)
    assert keeps(s, s, pts, MARGIN) is None
    moved = pts + np.array([0.004, 0.0, 0.0])  # 0.2 % of the character's height: under a pixel at 128 rows
    assert keeps(s, _scene(moved), moved, MARGIN) is None


@pytest.mark.parametrize("change, why", [
    (lambda p: np.vstack([p, p[:1] + np.array([3.0, 0.0, 0.0])]), "leaves the frame"),  # a hand out of view
    (lambda p: p * np.array([0.8, 0.8, 0.8]) + np.array([0, 0.4, 0]), "framing moved"),  # smaller: fresh zooms in
    (lambda p: np.vstack([p, [[0.0, -0.1, 0.0]]]), "lowest point"),          # a foot below the floor
])
def test_a_scene_that_no_longer_frames_the_task_is_refused(change, why):
    pts = _points()
    s = _scene(pts)
    new = change(pts)
    reason = keeps(s, _scene(new), new, MARGIN)
    assert reason is not None and why in reason


def test_the_move_threshold_is_a_fraction_of_the_frame_height():
    pts = _points()
    s = _scene(pts)
    # shift the points sideways until the front view's fresh framing moves by more than KEEP_MOVE x H
    for dx in np.linspace(0.0, 0.2, 41):
        new = pts + np.array([dx, 0.0, 0.0])
        if keeps(s, _scene(new), new, MARGIN) is not None:
            break
    else:
        pytest.fail("no shift was refused")
    cam = s.cameras[0]
    px_per_unit = cam.height / 2.0 / (np.tan(np.radians(cam.fov_y) / 2.0) * -(cam.world_to_camera[:3, :3] @ pts.mean(0)
                                                                           + cam.world_to_camera[:3, 3])[2])
    assert 0.5 * KEEP_MOVE * cam.height < dx * px_per_unit < 3.0 * KEEP_MOVE * cam.height


def test_the_store_prefers_the_tasks_own_scene_then_the_latest(tmp_path):
    store = SceneStore(tmp_path)
    a, b = _points(0), _points(0) + np.array([0.004, 0.0, 0.0])
    far = _points(0) * 3.0
    sa, how = store.choose("L", "task a", _scene(a), a, MARGIN)
    assert how == "framed"
    sb, how = store.choose("L", "task b", _scene(b), b, MARGIN)
    assert how == "kept" and all(np.array_equal(x.world_to_camera, y.world_to_camera)
                                 for x, y in zip(sa.cameras, sb.cameras))
    sf, how = store.choose("L", "task far", _scene(far), far, MARGIN)
    assert how == "framed"
    # task a again: its own scene, although the latest one is task far's
    again, how = store.choose("L", "task a", _scene(a), a, MARGIN)
    assert how == "kept" and np.array_equal(again.cameras[1].world_to_camera, sa.cameras[1].world_to_camera)
    assert np.array_equal(again.centre, sa.centre) and again.floor == sa.floor
    # another lineage knows nothing of these
    assert store.choose("M", "task a", _scene(b), b, MARGIN)[1] == "framed"


def test_an_unreadable_record_frames_afresh_and_is_replaced(tmp_path):
    store = SceneStore(tmp_path)
    pts = _points()
    store.choose("L", "t", _scene(pts), pts, MARGIN)
    path = tmp_path / "render_scenes" / "L.json"
    path.write_text("{not json")
    s, how = store.choose("L", "t", _scene(pts), pts, MARGIN)
    assert how == "framed"
    assert json.loads(path.read_text())["lineage"] == "L"


def test_a_scene_survives_its_json_exactly():
    s = _scene(_points())
    back = Scene.from_meta(json.loads(json.dumps(s.to_meta())))
    assert all(np.array_equal(x.world_to_camera, y.world_to_camera) and (x.near, x.far) == (y.near, y.far)
               for x, y in zip(s.cameras, back.cameras))
    assert back.floor == s.floor and np.array_equal(back.centre, s.centre)


@pytest.mark.gl
def test_a_moved_keyframe_renders_the_unchanged_frames_as_before(tmp_path):
    ch = box_chain()
    m = wave_motion(ch, 24, walk=0.2)
    first = make_task(ch, m, n_context=8, keyframes=[14, 20])
    moved = make_task(ch, m, n_context=8, keyframes=[15, 20])
    store = SceneStore(tmp_path)
    a = render_multiview(first, size=(32, 48), scenes=store)
    b = render_multiview(moved, size=(32, 48), scenes=store)
    assert (a.scene, b.scene) == ("framed", "kept")
    assert torch.equal(a.images[:, :8], b.images[:, :8]) and torch.equal(a.images[:, -1], b.images[:, -1])
    assert torch.equal(a.masks[:, :8], b.masks[:, :8])
    # without the store the same edit re-frames: the context renders differ (what the store is for)
    fresh = render_multiview(moved, size=(32, 48))
    assert fresh.scene == "framed" and not torch.equal(a.images[:, :8], fresh.images[:, :8])
    assert frames_key(first.known_frames) != frames_key(moved.known_frames)


@pytest.mark.gl
def test_a_rerun_renders_no_frame_and_an_edit_only_the_moved_one(tmp_path, monkeypatch):
    import shutil

    import anymole_core.render.renderset as renderset

    ch = box_chain()
    m = wave_motion(ch, 24, walk=0.2)
    first = make_task(ch, m, n_context=8, keyframes=[14, 20])
    moved = make_task(ch, m, n_context=8, keyframes=[15, 20])
    drawn = []
    real = renderset.render_motion_frames
    monkeypatch.setattr(renderset, "render_motion_frames",
                        lambda c, mo, frames, *a, **k: drawn.append([int(f) for f in frames]) or real(c, mo, frames, *a, **k))
    store = SceneStore(tmp_path / "a")
    a = render_multiview(first, size=(32, 48), scenes=store)
    again = render_multiview(first, size=(32, 48), scenes=store)
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    b = render_multiview(moved, size=(32, 48), scenes=store)
    assert drawn == [list(first.known_frames), [15]]
    fields = ("images", "masks", "joints_px", "joints_ndc_depth")
    assert all(torch.equal(getattr(a, f), getattr(again, f)) for f in fields)
    # the kept frames are what rendering every frame in the same scene gives
    shutil.rmtree(tmp_path / "b" / "render_frames")
    whole = render_multiview(moved, size=(32, 48), scenes=SceneStore(tmp_path / "b"))
    assert whole.scene == "kept" and drawn[-1] == list(moved.known_frames)
    assert all(torch.equal(getattr(b, f), getattr(whole, f)) for f in fields)
    assert b.floor == whole.floor and np.array_equal(b.centre, whole.centre)
    # one set of frames per scene: the first task's entry was replaced by the edited task's
    assert len(list((tmp_path / "a" / "render_frames").glob("*.safetensors"))) == 1


@pytest.mark.gl
def test_a_corrupt_frames_entry_is_rendered_again(tmp_path):
    ch = box_chain()
    m = wave_motion(ch, 24, walk=0.2)
    task = make_task(ch, m, n_context=8, keyframes=[14, 20])
    store = SceneStore(tmp_path)
    a = render_multiview(task, size=(32, 48), scenes=store)
    entry = next((tmp_path / "render_frames").glob("*.safetensors"))
    data = bytearray(entry.read_bytes())
    data[len(data) // 2] ^= 0x55
    entry.write_bytes(bytes(data))
    b = render_multiview(task, size=(32, 48), scenes=store)
    assert torch.equal(a.images, b.images)
    assert list((tmp_path / "render_frames").glob("*.corrupt"))


@pytest.mark.gl
def test_a_cache_folder_that_cannot_take_the_scene_or_frames_still_renders(tmp_path, monkeypatch, caplog):
    """A full disk (fileio raises OutputWriteError, not OSError) costs the next edit its kept scene and
    frames, not this render its result."""
    import logging

    from anymole_core.fileio import OutputWriteError

    ch = box_chain()
    task = make_task(ch, wave_motion(ch, 24, walk=0.2), n_context=8, keyframes=[14, 20])
    plain = render_multiview(task, size=(32, 48))

    def full(path, *a, **k):
        raise OutputWriteError(path, OSError(28, "No space left on device"))

    monkeypatch.setattr("anymole_core.render.kept_scene.atomic_write_bytes", full)
    monkeypatch.setattr("anymole_core.cache.atomic_write_bytes", full)
    with caplog.at_level(logging.WARNING):
        r = render_multiview(task, size=(32, 48), scenes=SceneStore(tmp_path))
    assert torch.equal(r.images, plain.images) and r.scene == "framed"
    assert any("could not record the render scene" in rec.getMessage() for rec in caplog.records)
    assert not list(tmp_path.rglob("*.safetensors")) and not list(tmp_path.rglob("*.json"))
    # the scene's record fits, its frames do not
    monkeypatch.undo()
    monkeypatch.setattr("anymole_core.cache.atomic_write_bytes", full)
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        r2 = render_multiview(task, size=(32, 48), scenes=SceneStore(tmp_path))
    assert torch.equal(r2.images, plain.images)
    assert any("could not keep the render set's frames" in rec.getMessage() for rec in caplog.records)
    assert list(tmp_path.rglob("*.json")) and not list(tmp_path.rglob("*.safetensors"))
