"""Training the scene-specific joint estimator on a render set (docs/method.md#estimator), with a stage cache.

Data: every view's context renders and keyframe renders (keyframes weighted w = 3, the back view left
out by default), targets = the render set's joint pixels and NDC depth. Optional extra training
poses: blends of known poses (nearby pairs, or any two poses, optionally extrapolated a little past
the pair) with random perturbations, rendered under the SAME cameras with exact labels; they cover
the in-between poses the context never shows, which a from-scratch estimator otherwise cannot
recognise. A share of them (`gap_poses`) is carried onto the gaps: the body of a known pose on the
root of the keyframe interpolation at a random time of a gap, so the estimator has seen the
character where the video will show it and facing the way it will face (a turn between keyframes).
Settings and presets: estimator/settings.py; figures: docs/EXPERIMENTS.md.

A reading (`EstimatorHandle.read`) also says how sure the estimator is: the spread of its answers
over small jitters of the crop box (or pixel shifts) drawn from its own training augmentation. A
joint the head has really learnt does not move when the frame moves by a few pixels; one it guesses
does. MotionMimic weighs each joint by it (mimic/confidence.py).
"""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field, replace
from typing import Callable, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..autograd import trains
from ..cache import StageCache, StageResult, cached_stage, stage_key
from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn, raise_if_cancelled, report
from ..render.cameras import project_joints
from ..rig.fk import motion_fk
from ..rig.markers import Markers, character_markers, keypoints
from ..rig.rotations import quat_mul, quat_normalise, axis_angle_to_quat, slerp
from ..rig.skeleton import Motion
from ..stages import ESTIMATOR
from . import pose_renders
from .crop import boxes_from_masks, crop_images, foreground_mask, from_crop, jitter_boxes
from .head import EstimatorConfig, JointEstimator, build_estimator
from .heldout import EarlyStop, HeldOut
from .incremental import (Parent, changed_fraction, heldout_count, indexed_key, keyed_settings, latest, lineage_key,
                          pose_digests, record, steps_needed)
from .settings import ESTIMATOR_PRESETS, EstimatorSettings
from .train import shift_batch, train_estimator

log = logging.getLogger("anymole.estimator")

__all__ = ["ESTIMATOR_PRESETS", "EstimatorSettings", "EstimatorHandle", "EstimatorReading", "train_scene_estimator"]


@dataclass(frozen=True)
class EstimatorReading:
    """The estimator's answer on a batch of frames: joints [N,K,3] (x_px, y_px, ndc_depth) of the frames
    as they are, and spread [N,K,3], the standard deviation of that answer over jittered copies of
    each frame (same units; zeros when no jitter was asked for)."""

    joints: torch.Tensor
    spread: torch.Tensor


@dataclass(frozen=True, eq=False)
class EstimatorHandle:
    """A trained estimator with the cameras it was trained for: IMAGE frames -> per-joint (x, y, depth).

    With bone markers (``rig.markers``) the output has the J joints first, then the M markers."""

    model: JointEstimator
    cameras: tuple
    view_names: tuple
    render_hw: tuple[int, int]
    key: str = ""
    info: dict = field(default_factory=dict)
    markers: Markers = field(default_factory=Markers.none)
    crop_margin: float = 0.0  # > 0: images are read in character-centred crops
    backgrounds: Optional[torch.Tensor] = None  # [V,H,W,3] each view's scene without the character
    shift_px: int = 0  # training pixel shift range (whole frames): the reading's jitter
    box_jitter: tuple[float, float] = (0.15, 0.08)  # training crop jitter (log-scale, shift): the reading's

    @property
    def num_keypoints(self) -> int:
        return self.model.cfg.num_joints

    @property
    def num_joints(self) -> int:
        return self.model.cfg.num_joints - self.markers.count

    def estimate_joints(self, images: torch.Tensor, batch: int = 16, view: int = 0) -> torch.Tensor:
        """Like `estimate`, the J joints only (no markers)."""
        return self.estimate(images, batch, view)[:, :self.num_joints]

    def _prepared(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[-1] != 3:
            raise AnymoleError(f"the estimator takes IMAGE batches [N,H,W,3], got {tuple(images.shape)}")
        if images.shape[0] == 0:
            raise AnymoleError("the estimator got no frames")
        x = images.float()
        h, w = self.render_hw
        if tuple(x.shape[1:3]) != (h, w):
            x = F.interpolate(x.permute(0, 3, 1, 2), size=(h, w), mode="bilinear", align_corners=False,
                              antialias=True).permute(0, 2, 3, 1)
        return x.clamp(0, 1)

    def _predict(self, x: torch.Tensor, boxes: Optional[torch.Tensor], batch: int) -> torch.Tensor:
        """Frames at the render size (in their boxes when reading crops) -> [N,K,3] in frame pixels."""
        if boxes is None:
            return self.model.predict(x, batch=batch)
        hw = tuple(self.render_hw)
        out = self.model.predict(crop_images(x, boxes, hw), batch=batch)
        out[..., :2] = from_crop(out[..., :2], boxes, hw)
        return out

    def estimate(self, images: torch.Tensor, batch: int = 16, view: int = 0) -> torch.Tensor:
        """IMAGE [N,H,W,3] (any size: resized to the training resolution, outputs in its pixels) ->
        [N,J+M,3] (x_px, y_px, ndc_depth), M = 0 without markers. view: the camera the frames were
        taken from (its background locates the character when the estimator reads crops)."""
        x = self._prepared(images)
        return self._predict(x, self.crop_boxes(x, view) if self.crop_margin else None, batch)

    def read(self, images: torch.Tensor, view: int = 0, samples: int = 8, batch: int = 16,
             seed: int = 0) -> EstimatorReading:
        """`estimate` plus the spread of the answer over `samples` jittered copies of every frame (crop
        boxes scaled and moved, or whole frames shifted, within the training augmentation)."""
        x = self._prepared(images)
        boxes = self.crop_boxes(x, view) if self.crop_margin else None
        joints = self._predict(x, boxes, batch)
        if samples < 2:
            return EstimatorReading(joints, torch.zeros_like(joints))
        gen = torch.Generator().manual_seed(seed)
        draws = []
        for _ in range(samples):
            if boxes is not None:
                draws.append(self._predict(x, jitter_boxes(boxes, *self.box_jitter, gen), batch))
                continue
            zero = torch.zeros(x.shape[0], self.num_keypoints, 3)
            xs, moved = shift_batch(x, zero, max(self.shift_px, 1), gen)
            out = self._predict(xs, None, batch)
            out[..., :2] -= moved[..., :2]  # back into the frame's own pixels
            draws.append(out)
        return EstimatorReading(joints, torch.stack(draws).std(0))

    def crop_boxes(self, images: torch.Tensor, view: int = 0) -> torch.Tensor:
        """[N,4] the character's box in each frame of `view` (what differs from that view's background)."""
        if self.backgrounds is None:
            raise AnymoleError("this estimator reads character crops but has no background images; "
                               "retrain it with TrainSceneEstimator")
        if not 0 <= view < len(self.backgrounds):
            raise AnymoleError(f"view {view} out of range: the estimator knows {len(self.backgrounds)} views")
        return boxes_from_masks(foreground_mask(images, self.backgrounds[view]), self.render_hw, self.crop_margin)


def training_views(view_names: Sequence[str], exclude_back: bool) -> list[int]:
    idx = [i for i, n in enumerate(view_names) if not (exclude_back and n == "back")]
    return idx or [0]


def renderset_training_data(renders, views: Sequence[int], keyframe_weight: float):
    """(images [N,H,W,3], targets [N,J,3], weights [N]) from a RenderSet."""
    imgs = renders.images[list(views)]
    v, f = imgs.shape[:2]
    tgt = torch.cat([renders.joints_px[list(views)], renders.joints_ndc_depth[list(views)][..., None]], -1)
    w = torch.where(torch.as_tensor(renders.is_keyframe), float(keyframe_weight), 1.0).float()
    return imgs.reshape(v * f, *imgs.shape[2:]), tgt.reshape(v * f, *tgt.shape[2:]).float(), w.repeat(v)


def synthetic_pose_motion(motion: Motion, frames: Sequence[int], count: int, perturb_deg: float,
                          seed: int, objects: bool = False, pair_span: int = 3,
                          extrapolate: float = 0.0) -> Motion:
    """`count` poses blended between random pairs of known frames, with small random rotations.

    pair_span > 0: the second pose is 1..pair_span known frames after the first (nearby poses);
    pair_span <= 0: ANY two known poses (wider coverage: an in-between far from every known pose,
    e.g. a snake's turn, is still often near a blend of two of them). The blend weight t is uniform in
    [-extrapolate, 1 + extrapolate] (slerp and the linear translation blend extend past the pair).
    Translations are blended too (roots move between the two poses); for multi-object scenes only
    positions are blended.
    """
    g = torch.Generator().manual_seed(seed)
    fr = np.asarray(sorted(frames))
    rot = torch.tensor(motion.rotations, dtype=torch.float64)
    tr = torch.tensor(motion.translations, dtype=torch.float64)
    j = rot.shape[1]
    a_idx = torch.randint(0, len(fr), (count,), generator=g)
    if pair_span > 0:
        step = torch.randint(1, pair_span + 1, (count,), generator=g)
        b_idx = torch.clamp(a_idx + step, max=len(fr) - 1)
    else:
        b_idx = torch.randint(0, len(fr), (count,), generator=g)
    a, b = torch.as_tensor(fr)[a_idx], torch.as_tensor(fr)[b_idx]
    t = torch.rand(count, 1, generator=g, dtype=torch.float64) * (1 + 2 * extrapolate) - extrapolate
    q = slerp(rot[a], rot[b], t[..., None].expand(count, j, 1))
    p = tr[a] + (tr[b] - tr[a]) * t[..., None]
    if perturb_deg > 0 and not objects:
        aa = torch.randn(count, j, 3, generator=g, dtype=torch.float64) * np.deg2rad(perturb_deg) / np.sqrt(3)
        q = quat_normalise(quat_mul(q, axis_angle_to_quat(aa)))
    return Motion(q.numpy(), p.numpy(), motion.fps, "synthetic poses")


def carry_onto_gaps(poses: Motion, motion: Motion, gaps: Sequence[tuple[int, int]], roots: Sequence[int],
                    count: int, seed: int) -> Motion:
    """The first `count` poses with their roots' rotation and translation replaced by the keyframe
    interpolation (slerp / lerp between the gap's two known frames) at a uniform random time of a
    random gap: the known bodies where the gap will show them, facing the way it will face."""
    count = min(int(count), poses.num_frames)
    if count <= 0 or not gaps or not roots:
        return poses
    g = torch.Generator().manual_seed(seed + 1)
    gi = torch.randint(0, len(gaps), (count,), generator=g)
    s = torch.rand(count, generator=g, dtype=torch.float64)
    a = torch.as_tensor([gaps[int(i)][0] for i in gi])
    b = torch.as_tensor([gaps[int(i)][1] for i in gi])
    r = list(roots)
    rot = torch.tensor(motion.rotations, dtype=torch.float64)[:, r]
    tr = torch.tensor(motion.translations, dtype=torch.float64)[:, r]
    q, p = np.array(poses.rotations), np.array(poses.translations)
    w = s[:, None, None]
    q[:count, r] = slerp(rot[a], rot[b], w.expand(count, len(r), 1)).numpy()
    p[:count, r] = (tr[a] + (tr[b] - tr[a]) * w).numpy()
    return Motion(q, p, poses.fps, poses.name)


def marker_targets(character, motion: Motion, frames: Sequence[int], cameras, markers: Markers) -> torch.Tensor:
    """[V,F,M,3] (x_px, y_px, ndc_depth) of the bone markers of `motion` at `frames` in every camera."""
    from ..render.cameras import project_joints

    with torch.no_grad():
        fk = motion_fk(character.skeleton, motion)
        idx = torch.as_tensor(list(frames), dtype=torch.long)
        pts = keypoints(fk.positions[idx], fk.linear[idx], markers)[:, character.num_joints:]
    xy, d = project_joints(list(cameras), pts.numpy())
    return torch.cat([xy, d[..., None]], -1).float()


def scene_backgrounds(task, renders) -> torch.Tensor:
    """[V,H,W,3] every view of the render set's scene without the character (floor, light, white)."""
    out = renders.render_motion(task.character, task.motion, [int(renders.frames[0])], masks=False)
    return torch.as_tensor(out.background, dtype=torch.float32)


def synthetic_motion(task, renders, settings: EstimatorSettings) -> Motion:
    """The synthetic training poses of these settings: blends of the known frames, a share of them
    carried onto the gaps."""
    s = settings
    syn = synthetic_pose_motion(task.motion, renders.frames, s.synthetic_poses, s.perturb_deg, s.seed,
                                task.character.objects, s.pair_span, s.blend_extrapolate)
    if not task.character.objects:
        syn = carry_onto_gaps(syn, task.motion, task.gaps(), task.character.skeleton.roots,
                              int(round(s.gap_poses * s.synthetic_poses)), s.seed)
    return syn


def _render_scene(renders, views: Sequence[int]) -> pose_renders.Scene:
    """What the training views' renders depend on besides the pose (estimator/pose_renders.py)."""
    return pose_renders.Scene(tuple(renders.cameras[v] for v in views), renders.floor, np.asarray(renders.centre),
                              renders.lighting)


def _usable_views(kept: Optional[pose_renders.KeptRenders], scene: pose_renders.Scene, shape: tuple) -> list[int]:
    """The views (positions among the training views) in which a parent's kept renders are this scene's
    renders (pose_renders.same_renders), at this size; [] when none is."""
    if kept is None:
        return []
    if tuple(kept.images.shape[:1]) + tuple(kept.images.shape[2:]) != shape:
        log.info("kept synthetic renders are of another size: rendering every pose")
        return []
    j = kept.joints.reshape(-1, 3).double().numpy()
    why = pose_renders.same_renders(kept.scene, scene, np.stack([j.min(0), j.max(0)]))
    for v, reason in enumerate(why):
        if reason:
            log.info("kept synthetic renders of training view %d not used (%s): rendering all its poses", v, reason)
    return [v for v, reason in enumerate(why) if reason is None]


def _render_into(task, renders, syn: Motion, poses: list[int], views: Sequence[int], at: list[int],
                 images: torch.Tensor, joints: torch.Tensor, cancel: Optional[CancelFn]) -> None:
    """Render the synthetic poses `poses` in the training views `views` into images[at][:, poses] and their
    joint world positions into joints[poses]."""
    if not poses or not at:
        return
    sub = Motion(np.asarray(syn.rotations)[poses], np.asarray(syn.translations)[poses], syn.fps, syn.name)
    out = renders.render_motion(task.character, sub, list(range(len(poses))), views=[views[v] for v in at],
                                cancel=cancel, masks=False)
    src = torch.from_numpy(out.images)
    for i, v in enumerate(at):
        images[v, poses] = src[i]
    joints[poses] = torch.as_tensor(np.asarray(out.joints), dtype=torch.float64)


def _render_poses(task, renders, syn: Motion, views: Sequence[int], digests: list,
                  kept: Optional[pose_renders.KeptRenders], usable: Sequence[int],
                  cancel: Optional[CancelFn]) -> tuple[torch.Tensor, torch.Tensor]:
    """(images uint8 [V,N,H,W,3], joint world positions [N,J,3] float64) of the synthetic poses in the
    training views: in the `usable` views the kept images of the poses the parent rendered too, everything
    else rendered."""
    n = syn.num_frames
    have = kept.index() if kept is not None and usable else {}
    take = [have.get(d, -1) for d in digests]
    hit = [i for i, j in enumerate(take) if j >= 0]
    miss = [i for i, j in enumerate(take) if j < 0]
    if not hit:  # nothing kept: the poses as drawn
        out = renders.render_motion(task.character, syn, list(range(n)), views=views, cancel=cancel, masks=False)
        return torch.from_numpy(out.images), torch.as_tensor(np.asarray(out.joints), dtype=torch.float64)
    src = torch.as_tensor([take[i] for i in hit])
    images = torch.empty((len(views), n) + tuple(kept.images.shape[2:]), dtype=torch.uint8)
    joints = torch.empty((n,) + tuple(kept.joints.shape[1:]), dtype=torch.float64)
    for v in usable:
        images[v, hit] = kept.images[v, src]
    joints[hit] = kept.joints[src].double()
    every = list(range(len(views)))
    _render_into(task, renders, syn, miss, views, every, images, joints, cancel)
    _render_into(task, renders, syn, hit, views, [v for v in every if v not in usable], images, joints, cancel)
    log.info("synthetic poses: %d of %d renders kept from the parent run in %d of %d views, %d rendered in every view",
             len(hit), n, len(usable), len(views), len(miss))
    return images, joints


def _synthetic_set(task, renders, views: Sequence[int], settings: EstimatorSettings, markers: Markers, cams,
                   cancel: Optional[CancelFn], kept: Optional[pose_renders.KeptRenders] = None):
    """(images, targets, weights, what to keep for the next run) of the synthetic training poses rendered
    in the training views; with `kept` (a parent run's renders) the poses it has are not rendered again."""
    syn = synthetic_motion(task, renders, settings)
    h, w = renders.height, renders.width
    scene = _render_scene(renders, views)
    digests = pose_digests(np.asarray(syn.rotations), np.asarray(syn.translations), np.ones(syn.num_frames))
    usable = _usable_views(kept, scene, (len(views), h, w, 3))
    images, joints = _render_poses(task, renders, syn, views, digests, kept, usable, cancel)
    xy, depth = project_joints(list(cams), joints.numpy())
    si = images.float().div_(255.0).reshape(-1, h, w, 3)
    st = torch.cat([xy, depth[..., None]], -1)
    if markers.count:
        st = torch.cat([st, marker_targets(task.character, syn, range(syn.num_frames), cams, markers)], 2)
    mine = pose_renders.KeptRenders(digests, images, joints, scene)
    return si, st.reshape(si.shape[0], -1, 3).float(), torch.ones(len(si)), mine


def _training_set(task, renders, views: Sequence[int], settings: EstimatorSettings, markers: Markers,
                  cancel: Optional[CancelFn], kept: Optional[pose_renders.KeptRenders] = None):
    """(images [N,H,W,3], targets [N,K,3], weights [N], the synthetic renders to keep or None): the render
    set's views, then synthetic poses (those in `kept`, a parent run's, not rendered again)."""
    images, targets, weights = renderset_training_data(renders, views, settings.keyframe_weight)
    cams = [renders.cameras[v] for v in views]
    if markers.count:
        mt = marker_targets(task.character, task.motion, renders.frames, cams, markers)
        targets = torch.cat([targets, mt.reshape(-1, markers.count, 3)], 1)
    mine = None
    if settings.synthetic_poses > 0:
        si, st, sw, mine = _synthetic_set(task, renders, views, settings, markers, cams, cancel, kept)
        images, targets, weights = torch.cat([images, si]), torch.cat([targets, st]), torch.cat([weights, sw])
    return images, targets, weights, mine


def _training_boxes(images: torch.Tensor, base: dict, views: Sequence[int], known_frames: int,
                    settings: EstimatorSettings) -> Optional[torch.Tensor]:
    """[N,4] character boxes of the (view-major) training images: each view's `known_frames` renders, then
    its synthetic poses, against the views' backgrounds in `base` (`_handle_base`). None when crops are off
    or the character already fills the frame (median box at least `crop_max_fraction` of the width: whole
    frames then)."""
    if settings.crop_margin <= 0:
        return None
    backgrounds = base["backgrounds"][views]
    per_view = [known_frames] + ([settings.synthetic_poses] if settings.synthetic_poses > 0 else [])
    h, w = images.shape[1:3]
    view_of = torch.cat([torch.arange(len(backgrounds)).repeat_interleave(k) for k in per_view])
    boxes = torch.cat([boxes_from_masks(foreground_mask(images[i:i + 256], backgrounds[view_of[i:i + 256]]), (h, w),
                                        settings.crop_margin) for i in range(0, len(images), 256)])
    frac = float(boxes[:, 2].median()) / w
    return None if frac >= settings.crop_max_fraction else boxes


def _handle_base(task, renders, settings: EstimatorSettings, key: str, markers: Markers) -> dict:
    h = renders.height
    base = dict(cameras=tuple(renders.cameras), view_names=tuple(renders.view_names), render_hw=(h, renders.width),
                key=key, markers=markers, shift_px=settings.shift_px(h),
                box_jitter=(settings.box_scale_jitter, settings.box_shift_jitter))
    if settings.crop_margin > 0:
        base.update(crop_margin=float(settings.crop_margin), backgrounds=scene_backgrounds(task, renders))
    return base


def _model_for(task, renders, cfg: Optional[EstimatorConfig], markers: Markers) -> EstimatorConfig:
    h, w = renders.height, renders.width
    nj = len(renders.joint_names) or task.character.num_joints
    nk = nj + markers.count
    cfg = cfg or EstimatorConfig.tiny(nk, (h, w))
    if tuple(cfg.render_hw) != (h, w):
        cfg = cfg.with_(render_hw=(h, w))
    if cfg.num_joints != nk:
        what = f"{nj} joints" + (f" + {markers.count} bone markers" if markers.count else "")
        raise AnymoleError(f"the estimator is configured for {cfg.num_joints} keypoints but the rig has {what}; "
                           f"build its config with EstimatorConfig.tiny/full({nk}, ...)")
    return cfg


HELDOUT_SEED = 7919  # added to the settings' seed: the held-out poses are never the training poses


def heldout_set(task, renders, views: Sequence[int], settings: EstimatorSettings, markers: Markers,
                backgrounds: Optional[torch.Tensor], crops: bool, cancel: Optional[CancelFn]) -> HeldOut:
    """`heldout_poses` poses per training view, drawn and rendered like the synthetic training poses
    (another seed), read as a video frame is: the un-jittered character box, or the whole frame."""
    s = replace(settings, synthetic_poses=settings.heldout_poses, seed=settings.seed + HELDOUT_SEED)
    cams = [renders.cameras[v] for v in views]
    images, targets, _, _ = _synthetic_set(task, renders, views, s, markers, cams, cancel)
    boxes = None
    if crops:
        view_of = torch.arange(len(views)).repeat_interleave(s.synthetic_poses)
        boxes = boxes_from_masks(foreground_mask(images, backgrounds[view_of]), (renders.height, renders.width),
                                 settings.crop_margin)
    return HeldOut(images, targets, boxes)


def training_pose_digests(task, renders, settings: EstimatorSettings) -> tuple[list[str], np.ndarray]:
    """(a digest per training pose, its loss weight): the render set's known frames, then the synthetic
    poses; what an incremental run compares with its parent's (estimator/incremental.py)."""
    frames = np.asarray(renders.frames)
    rot, tr = np.asarray(task.motion.rotations)[frames], np.asarray(task.motion.translations)[frames]
    w = np.where(np.asarray(renders.is_keyframe), float(settings.keyframe_weight), 1.0)
    if settings.synthetic_poses > 0:
        syn = synthetic_motion(task, renders, settings)
        rot, tr = np.concatenate([rot, syn.rotations]), np.concatenate([tr, syn.translations])
        w = np.concatenate([w, np.ones(syn.num_frames)])
    return pose_digests(rot, tr, w), w


def _load_head(model, head: dict, device) -> None:
    """Put a cached head's tensors into `model` (its frozen backbones kept), every name checked."""
    model.load_state_dict({**model.state_dict(), **{k: v.to(device) for k, v in head.items()}}, strict=True)


def _continue_from(task, renders, model, settings: EstimatorSettings, parent: Optional[Parent], device
                   ) -> tuple[int, Optional[float], dict, list]:
    """(the schedule step this run starts at, the held-out error that ends it early or None, what it
    continued from, its poses' digests): with a parent, its head loaded into `model`, the run the
    schedule's last steps_needed(f) steps, and the parent's target (estimator/incremental.py)."""
    if getattr(task, "motion", None) is None:
        return 0, None, {}, []
    digests, weights = training_pose_digests(task, renders, settings)
    if parent is None:
        return 0, None, {}, digests
    f = changed_fraction(digests, weights, parent.digests)
    _load_head(model, parent.tensors, device)
    return (settings.steps - steps_needed(f, settings.steps), parent.target,
            {"continued_from": parent.key, "changed_fraction": round(f, 4)}, digests)


def _train(task, renders, model, views, settings: EstimatorSettings, markers: Markers, base: dict, device,
           progress: Optional[ProgressFn], cancel: Optional[CancelFn],
           keep: Optional[Callable[[Optional[pose_renders.KeptRenders]], None]] = None,
           kept: Optional[pose_renders.KeptRenders] = None, *, start: int = 0, target: Optional[float] = None,
           lineage: bool = False) -> tuple[list, int, bool, dict]:
    """Train `model` in place on the render set (and synthetic poses): (losses, images, trained on
    crops, early-stopping summary or {}). kept: a parent run's synthetic renders to take poses from;
    keep(renders): called with this run's before training (incremental re-runs keep them). start: the
    schedule step to begin at; target (a continued run of a lineage): stop at the first held-out reading at
    or below it; lineage: read the final head on the held-out set (`heldout_px`) and pass the lineage's
    target on (`target_px`)."""
    images, targets, weights, mine = _training_set(task, renders, views, settings, markers, cancel, kept)
    del kept
    if keep is not None:
        keep(mine)
    del mine
    raise_if_cancelled(cancel)
    boxes = _training_boxes(images, base, views, renders.images.shape[1], settings)
    held = stopper = None
    if settings.heldout_poses > 0 or lineage:
        bgs = base["backgrounds"][views] if boxes is not None else None
        hs = replace(settings, heldout_poses=heldout_count(settings, lineage))
        held = heldout_set(task, renders, views, hs, markers, bgs, boxes is not None, cancel)
    if settings.heldout_poses > 0 or target is not None:
        stopper = EarlyStop(held, settings.steps - start, settings.patience if settings.heldout_poses > 0 else None,
                            settings.min_gain, target)
    if target is not None and stopper.at_start(model.eval()):
        # the parent's head already reads this task's held-out set at the lineage's target: kept as it is
        # (its first steps, at the tail's rates, would first raise the error they then bring back down)
        report(progress, settings.steps - start, settings.steps - start)
        losses = []
    else:
        model, losses = train_estimator(model, images.to(device), targets.to(device), weights.to(device), settings,
                                        boxes=boxes, progress=progress, cancel=cancel, watch=stopper,
                                        watch_every=settings.check_every, start=start)
    if losses and not np.isfinite(losses[-1]):
        from ..errors import OptimisationError

        raise OptimisationError(f"estimator training diverged (loss {losses[-1]}); lower the learning rate "
                                f"(now {settings.lr})")
    summary = stopper.summary() if stopper is not None else {}
    if lineage:
        level = held.error(model)
        summary.update(heldout_px=round(level, 4), target_px=target if target is not None else level)
    return losses, len(images), boxes is not None, summary


def _fresh_or_continued(cache: Optional[StageCache], inputs: tuple, lineage: Optional[str], expect: dict
                        ) -> tuple[tuple, Optional[Parent], Optional[Parent]]:
    """(the cache inputs of this run, the parent it continues, an entry of exactly this task to serve):
    a fresh entry of these inputs first, then the lineage's latest entry (estimator/incremental.py)."""
    fresh = stage_key(ESTIMATOR, *inputs)
    if cache is None or lineage is None:
        return inputs, None, None
    hit = cache.load(ESTIMATOR.name, fresh, expect)
    if hit is not None:  # served as it is: loaded (and verified) once
        return inputs, None, Parent(fresh, hit[0], hit[1])
    parent = latest(cache, lineage, expect)
    if parent is None or parent.digests is None:
        return inputs, None, None
    if parent.meta.get("fresh_key") == fresh:  # the lineage's latest is this very task, continued
        return inputs, None, parent
    return inputs + (("continued_from", parent.key),), parent, None


@trains
def train_scene_estimator(task, renders, cfg: Optional[EstimatorConfig] = None,
                          settings: EstimatorSettings = EstimatorSettings(), backbone_dir=None,
                          cache: Optional[StageCache] = None, device: str | torch.device = "cpu",
                          progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None) -> EstimatorHandle:
    """Train (or load from the cache) the estimator for this render set's cameras. With `incremental`
    on, a task edited since an earlier run continues that run's head (estimator/incremental.py)."""
    markers = character_markers(task.character, settings.bone_markers)
    cfg = _model_for(task, renders, cfg, markers)
    model = build_estimator(cfg, backbone_dir).to(device)
    # the known frames and which are keyframes too: the loss weights, the synthetic and gap poses follow them
    inputs = (renders.images, renders.joints_px, renders.joints_ndc_depth, np.asarray(renders.frames),
              np.asarray(renders.is_keyframe, bool), cfg.to_dict(), keyed_settings(settings),
              model.backbone_fingerprint())
    views = training_views(renders.view_names, settings.exclude_back)
    fresh_key = stage_key(ESTIMATOR, *inputs)
    base = _handle_base(task, renders, settings, fresh_key, markers)
    expect = {k: (tuple(v.shape), v.dtype) for k, v in model.head_state_dict().items()}
    lineage = (lineage_key(task, renders, cfg.to_dict(), settings, model.backbone_fingerprint())
               if settings.incremental and cache is not None else None)
    inputs, parent, own = _fresh_or_continued(cache, inputs, lineage, expect)
    run_key = stage_key(ESTIMATOR, *inputs)
    trained: dict = {}

    def keep(renders_made: Optional[pose_renders.KeptRenders]) -> None:
        if lineage is not None and renders_made is not None:  # for the lineage's next run
            pose_renders.save(cache, run_key, renders_made)

    def compute():
        from .footprint import check_estimator

        measured = replace(settings, heldout_poses=heldout_count(settings, lineage is not None))
        check_estimator(cfg, measured, len(views), int(renders.images.shape[1]), device=torch.device(device).type)
        start, target, cont, digests = _continue_from(task, renders, model, settings, parent, device)
        try:
            losses, n, crop, stop = _train(task, renders, model, views, settings, markers, base, device, progress,
                                           cancel, keep, pose_renders.load(cache, parent.key) if parent is not None
                                           else None, start=start, target=target, lineage=lineage is not None)
        except BaseException:  # cancelled or failed: no head will name the renders it kept for its next edit
            if lineage is not None:
                pose_renders.drop(cache, run_key)
            raise
        trained.update(losses=losses, num_images=n, steps_trained=len(losses), **stop, **cont)
        return model.head_state_dict(), {"losses": [float(x) for x in losses[-50:]], "config": cfg.to_dict(),
                                         "crop": crop, "steps_trained": len(losses), **stop, **cont,
                                         "fresh_key": fresh_key, "pose_digests": digests}

    if own is not None:
        res = StageResult(own.tensors, own.meta, own.key, True)
    else:
        res = cached_stage(cache, ESTIMATOR, inputs, compute, expect=expect)
    replaced = indexed_key(cache, lineage)
    record(cache, lineage, res.key)
    if replaced is not None and replaced != res.key:  # only the latest run is ever a parent
        pose_renders.drop(cache, replaced)
    base["key"] = res.key
    if not res.meta.get("crop", True):  # trained on whole frames (the character fills the frame)
        base.update(crop_margin=0.0, backgrounds=None)
    if not res.cached:
        return EstimatorHandle(model.eval(), info={"cached": False, **trained}, **base)
    _load_head(model, res.tensors, device)
    report(progress, settings.steps, settings.steps)
    kept = ("steps_trained", "heldout_best_px", "best_step", "stopped_at", "continued_from", "changed_fraction",
            "heldout_px", "target_px")
    stop = {k: res.meta[k] for k in kept if k in res.meta}
    return EstimatorHandle(model.eval(), info={"cached": True, "losses": res.meta.get("losses", [])[-1:], **stop},
                           **base)
