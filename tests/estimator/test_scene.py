"""The render-set adapter of the estimator (anymole_core/estimator/scene.py): data, cache, shapes."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from anymole_core.cache import StageCache
from anymole_core.errors import AnymoleError
from anymole_core.estimator.head import EstimatorConfig
from anymole_core.estimator.scene import (EstimatorSettings, renderset_training_data, synthetic_pose_motion,
                                          train_scene_estimator, training_views)
from anymole_core.estimator.settings import ESTIMATOR_PRESETS
from anymole_core.rig.skeleton import Motion
from anymole_core.settings import resolve

HW = (32, 48)
VIEWS = ("front", "left", "right", "back")


def fake_renders(j: int, frames=(0, 1, 2, 5), keyframes=(5,), seed: int = 0):
    """A RenderSet stand-in: random images, joint pixels inside the image, NDC depth in (0, 1)."""
    g = torch.Generator().manual_seed(seed)
    v, f = len(VIEWS), len(frames)
    images = torch.rand(v, f, *HW, 3, generator=g)
    px = torch.rand(v, f, j, 2, generator=g) * torch.tensor([HW[1] - 8.0, HW[0] - 8.0]) + 4
    # a view-identifying value in the targets, to check which views are used
    depth = torch.arange(v, dtype=torch.float32)[:, None, None].expand(v, f, j) * 0.1 + 0.5
    return SimpleNamespace(images=images, joints_px=px, joints_ndc_depth=depth.contiguous(),
                           is_keyframe=np.array([fr in keyframes for fr in frames]), frames=np.array(frames),
                           view_names=VIEWS, cameras=tuple(f"cam{i}" for i in range(v)), height=HW[0],
                           width=HW[1], joint_names=tuple(f"j{i}" for i in range(j)))


def small_cfg(j: int) -> EstimatorConfig:
    return EstimatorConfig.tiny(j, HW).with_(dinov2=None, fit3d=None, cnn_channels=(8, 8, 16),
                                            branch_channels=8, fused_channels=16, head_channels=(8, 8),
                                            depth_hidden=(8,))


def test_training_views_exclude_back_only_when_asked():
    assert training_views(VIEWS, True) == [0, 1, 2]
    assert training_views(VIEWS, False) == [0, 1, 2, 3]
    assert training_views(("back",), True) == [0]  # never empty


def test_training_data_weights_keyframes_and_drops_back_view():
    r = fake_renders(3)
    imgs, tgt, w = renderset_training_data(r, training_views(r.view_names, True), 3.0)
    assert imgs.shape == (3 * 4, *HW, 3) and tgt.shape == (12, 3, 3) and w.shape == (12,)
    # per view: frames (0, 1, 2) context weight 1, frame 5 keyframe weight 3
    assert w.tolist() == [1, 1, 1, 3] * 3
    # depth column carries the view: 0.5 (front), 0.6, 0.7; the back view (0.8) is absent
    assert sorted(set(np.round(tgt[:, 0, 2].double().numpy(), 3).tolist())) == [0.5, 0.6, 0.7]
    assert torch.equal(imgs[4], r.images[1, 0])


def test_synthetic_poses_are_unit_blends_of_known_frames():
    g = np.random.default_rng(0)
    q = g.normal(size=(10, 4, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    tr = g.normal(size=(10, 4, 3))
    m = Motion(q, tr, 30.0, "m")
    s = synthetic_pose_motion(m, [0, 2, 4, 6], 7, perturb_deg=0.0, seed=1)
    assert s.rotations.shape == (7, 4, 4) and s.translations.shape == (7, 4, 3)
    assert np.allclose(np.linalg.norm(s.rotations, axis=-1), 1.0, atol=1e-6)
    lo, hi = tr[[0, 2, 4, 6]].min(0), tr[[0, 2, 4, 6]].max(0)
    assert np.all(s.translations >= lo - 1e-9) and np.all(s.translations <= hi + 1e-9)
    s2 = synthetic_pose_motion(m, [0, 2, 4, 6], 7, perturb_deg=0.0, seed=1)
    assert np.array_equal(s.rotations, s2.rotations)  # seeded


@pytest.mark.parametrize("j", [1, 5, 57])
def test_handle_shapes_for_several_skeletons(j):
    r = fake_renders(j)
    h = train_scene_estimator(SimpleNamespace(character=None), r, small_cfg(j),
                              EstimatorSettings(steps=2, batch=4, lr=1e-3, shift=320 / HW[0]))
    out = h.estimate(torch.rand(3, *HW, 3))
    assert out.shape == (3, j, 3) and torch.isfinite(out).all()
    assert h.num_joints == j and h.render_hw == HW
    # another input size is resized to the training resolution; outputs stay in its pixels
    assert h.estimate(torch.rand(2, 64, 96, 3)).shape == (2, j, 3)
    with pytest.raises(AnymoleError):
        h.estimate(torch.rand(0, *HW, 3))


def test_wrong_joint_count_is_a_clear_error():
    with pytest.raises(AnymoleError, match="joints"):
        train_scene_estimator(SimpleNamespace(character=None), fake_renders(4), small_cfg(5),
                              EstimatorSettings(steps=1, batch=2))


def test_cache_hit_reloads_identical_outputs(tmp_path):
    r = fake_renders(4)
    cache = StageCache(tmp_path)
    s = EstimatorSettings(steps=3, batch=4, lr=1e-3, jitter=0.1)
    task = SimpleNamespace(character=None)
    a = train_scene_estimator(task, r, small_cfg(4), s, cache=cache)
    b = train_scene_estimator(task, r, small_cfg(4), s, cache=cache)
    assert a.info["cached"] is False and b.info["cached"] is True and a.key == b.key
    x = torch.rand(2, *HW, 3)
    assert torch.equal(a.estimate(x), b.estimate(x))
    # other settings -> another key, trained afresh
    c = train_scene_estimator(task, r, small_cfg(4), EstimatorSettings(steps=3, batch=4, lr=2e-3, jitter=0.1),
                              cache=cache)
    assert c.key != a.key and c.info["cached"] is False


def test_depth_weight_scales_only_the_depth_term():
    from anymole_core.estimator.train import estimator_loss

    t = torch.zeros(2, 3, 3)
    p = t.clone()
    p[..., 2] = 0.01  # depth error only
    w = torch.ones(2)
    base = estimator_loss(p, t, w, 100)
    assert torch.isclose(estimator_loss(p, t, w, 100, depth_weight=10.0), base * 100)
    q = t.clone()
    q[..., 0] = 2.0  # pixel error only: unaffected
    assert torch.isclose(estimator_loss(q, t, w, 100, depth_weight=10.0), estimator_loss(q, t, w, 100))
    s = resolve(EstimatorSettings, ESTIMATOR_PRESETS, "cpu")
    assert s.synthetic_poses > 0 and s.steps < resolve(EstimatorSettings, ESTIMATOR_PRESETS, "paper").steps


def test_synthetic_poses_from_any_pair_and_extrapolated():
    g = np.random.default_rng(1)
    q = g.normal(size=(10, 3, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    tr = np.zeros((10, 3, 3))
    tr[:, 0, 0] = np.arange(10.0)  # root x = frame index
    m = Motion(q, tr, 30.0, "m")
    known = [0, 3, 6, 9]
    near = synthetic_pose_motion(m, known, 200, perturb_deg=0.0, seed=2, pair_span=1)
    wide = synthetic_pose_motion(m, known, 200, perturb_deg=0.0, seed=2, pair_span=0)
    # nearby pairs stay within one known gap of each other; any pair spans the whole motion
    assert near.translations[:, 0, 0].min() >= 0 and near.translations[:, 0, 0].max() <= 9
    assert np.ptp(wide.translations[:, 0, 0]) > 7
    ext = synthetic_pose_motion(m, known, 400, perturb_deg=0.0, seed=2, pair_span=0, extrapolate=0.25)
    x = ext.translations[:, 0, 0]
    assert x.min() < -0.1 or x.max() > 9.1  # beyond the known range (t outside [0, 1])
    assert x.min() >= -0.25 * 9 - 1e-9 and x.max() <= 9 + 0.25 * 9 + 1e-9
    assert np.allclose(np.linalg.norm(ext.rotations, axis=-1), 1.0, atol=1e-6)


def test_node_settings_are_the_preset_then_the_widgets_then_the_overrides(monkeypatch):
    """The TrainSceneEstimator node: the preset's values, its widgets (steps, batch, synthetic_poses, seed)
    over them, then the overrides text; every other field keeps the preset's value."""
    import anymole_core.estimator.scene as scene_mod
    from nodes.estimator import TINY, TrainSceneEstimator

    seen = {}

    class Stop(Exception):
        pass

    def fake(task, renders, cfg, st, **kw):
        seen["st"], seen["cfg"] = st, cfg
        raise Stop

    monkeypatch.setattr(scene_mod, "train_scene_estimator", fake)

    class R:
        height, width = 32, 48

    class T:
        class character:
            num_joints = 3

    widgets = dict(preset="cpu", steps=7, batch=4, synthetic_poses=5, seed=2, overrides="")
    with pytest.raises(Stop):
        TrainSceneEstimator().run(T, R, TINY, **widgets)
    st, cpu = seen["st"], resolve(EstimatorSettings, ESTIMATOR_PRESETS, "cpu")
    assert (st.steps, st.batch, st.synthetic_poses, st.seed) == (7, 4, 5, 2)
    assert (st.lr, st.pair_span, st.perturb_deg, st.depth_lr_mult, st.crop_margin, st.gap_poses) == (
        cpu.lr, cpu.pair_span, cpu.perturb_deg, cpu.depth_lr_mult, cpu.crop_margin, cpu.gap_poses)
    assert st.bone_markers == 0.0 and seen["cfg"].num_joints == 3
    # with bone markers (an override) the head gets one output per joint and per marker
    from anymole_core.rig.markers import bone_markers
    from anymole_core.rig.skeleton import Skeleton

    sk = Skeleton(names=("a", "b", "c"), parents=np.array([-1, 0, 1]), offsets=np.array([[0, 0, 0], [0, 1.0, 0],
                                                                                          [0, 1.0, 0]]))

    class T2:
        class character:
            num_joints, objects, skeleton = 3, False, sk

    with pytest.raises(Stop):
        TrainSceneEstimator().run(T2, R, TINY, **{**widgets, "overrides": "bone_markers=0.5; crop_margin=0"})
    assert seen["st"].bone_markers == 0.5 and seen["cfg"].num_joints == 3 + bone_markers(sk, 0.5).count == 7
    assert seen["st"].crop_margin == 0.0  # whole frames
    from anymole_core.settings import SettingsError

    with pytest.raises(SettingsError, match="crop_margin"):
        TrainSceneEstimator().run(T2, R, TINY, **{**widgets, "overrides": "crop_margin=-1"})
    with pytest.raises(SettingsError, match="no setting"):
        TrainSceneEstimator().run(T2, R, TINY, **{**widgets, "overrides": "crop=1"})


@pytest.mark.gl
def test_bone_markers_are_trained_and_returned_after_the_joints():
    """With settings.bone_markers the estimator predicts J joints then M markers; the marker labels
    are the markers' true projections (checked against the render set's own joint labels' camera)."""
    from tests._support.render_synth import box_chain, wave_motion

    from anymole_core.estimator.scene import marker_targets
    from anymole_core.render.renderset import render_multiview
    from anymole_core.rig.markers import bone_markers
    from anymole_core.task import make_task

    ch = box_chain()
    task = make_task(ch, wave_motion(ch, 12, walk=0.4), n_context=4, keyframes=[7, 11])
    r = render_multiview(task, views="paper", size=HW)
    mk = bone_markers(ch.skeleton, 0.5)
    assert mk.count > 0
    j = ch.num_joints
    # marker labels: zero offsets would put every marker on its joint, so the joint labels must come back
    zero = type(mk)(mk.joint, np.zeros_like(mk.offset))
    mt0 = marker_targets(ch, task.motion, r.frames, r.cameras, zero)
    assert torch.allclose(mt0[..., :2], r.joints_px[:, :, torch.tensor(mk.joint)], atol=1e-3)
    mt = marker_targets(ch, task.motion, r.frames, r.cameras, mk)
    assert mt.shape == (4, len(r.frames), mk.count, 3)
    assert float((mt[..., :2] - mt0[..., :2]).norm(dim=-1).min()) > 0.1  # markers sit off their joints
    st = EstimatorSettings(steps=2, batch=4, synthetic_poses=2, bone_markers=0.5)
    h = train_scene_estimator(task, r, small_cfg(j + mk.count), st)
    assert h.markers.count == mk.count and h.num_joints == j and h.num_keypoints == j + mk.count
    x = r.view_images(0)[:2]
    assert h.estimate(x).shape == (2, j + mk.count, 3) and h.estimate_joints(x).shape == (2, j, 3)
    with pytest.raises(AnymoleError, match="bone markers"):
        train_scene_estimator(task, r, small_cfg(j), st)


def test_the_training_set_memory_is_estimated_before_training(tmp_path, monkeypatch):
    """ANYMOLE_MAX_MEMORY_MB bounds the training images (views x (frames + synthetic poses) x pixels):
    refused naming the variable before any training step."""
    import anymole_core.estimator.scene as scene
    from anymole_core.limits import LimitExceeded

    trained = []
    monkeypatch.setattr(scene, "train_estimator", lambda *a, **k: trained.append(1))
    monkeypatch.setenv("ANYMOLE_MAX_MEMORY_MB", "1")
    s = EstimatorSettings(steps=3, batch=4, lr=1e-3, synthetic_poses=200)
    with pytest.raises(LimitExceeded, match=r"3 view\(s\) x \(4 known frames \+ 200 synthetic poses\) at 32x48.*ANYMOLE_MAX_MEMORY_MB"):
        train_scene_estimator(SimpleNamespace(character=None), fake_renders(4), small_cfg(4), s,
                              cache=StageCache(tmp_path))
    assert trained == []
