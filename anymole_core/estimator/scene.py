"""Training the scene-specific joint estimator on a render set (METHOD.md section 4), with a stage cache.

Data: every view's context renders and keyframe renders (keyframes weighted w = 3, the back view left
out by default), targets = the render set's joint pixels and NDC depth. Optional extra training
poses: blends of known poses (nearby pairs, or any two poses, optionally extrapolated a little past
the pair) with random perturbations, rendered under the SAME cameras with exact labels; they cover
the in-between poses the context never shows, which a from-scratch estimator otherwise cannot
recognise (the snake: PCK@5% 0.12 -> 0.96 with any-pair blends, a thicker generated body, 128x208).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..autograd import trains
from ..cache import StageCache, hash_inputs
from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn, check, report
from ..rig.fk import motion_fk
from ..rig.markers import Markers, character_markers, keypoints
from ..rig.rotations import quat_mul, quat_normalize, axis_angle_to_quat, slerp
from ..rig.skeleton import Motion
from .crop import boxes_from_masks, crop_images, foreground_mask, from_crop
from .head import EstimatorConfig, JointEstimator, build_estimator
from .train import train_estimator


@dataclass(frozen=True)
class EstimatorSettings:
    steps: int = 3500
    batch: int = 32
    lr: float = 3e-4
    keyframe_weight: float = 3.0
    exclude_back: bool = True
    shift_px: Optional[int] = None       # None: +-30 px at 320 rows, scaled to the render height
    jitter: float = 0.2
    synthetic_poses: int = 0             # extra blended/perturbed poses rendered per view
    perturb_deg: float = 8.0
    pair_span: int = 3                   # synthetic blends: pairs 1..pair_span known frames apart; <= 0: any pair
    blend_extrapolate: float = 0.0       # synthetic blend weight t in [-e, 1 + e]
    seed: int = 0
    depth_weight: float = 1.0            # scale of the depth coordinate in the loss (1 = the paper)
    depth_lr_mult: float = 1.0           # depth MLP learning rate = lr * depth_lr_mult
    bone_markers: float = 0.0            # > 0: also predict bone markers at this ratio of the bone length
    crop_margin: Optional[float] = None  # read character-centred crops (estimator/crop.py): box = margin x extent
    crop_max_fraction: float = 0.6       # ... unless the median box is at least this fraction of the frame

    @staticmethod
    def full() -> "EstimatorSettings":
        """The paper's schedule (3,500 steps, lr 3e-4, no synthetic poses): for the published backbones."""
        return EstimatorSettings()

    @staticmethod
    def tiny() -> "EstimatorSettings":
        """Measured CPU settings for the tiny from-scratch estimator (benchmarks/bench_estimator.py,
        results/bench_estimator.json, runs "v4_s600" and "v4_spider_s600"): 600 steps at lr 2e-3
        (one-cycle), 600 synthetic poses per view blended from known poses at most 3 apart with 4 deg
        perturbations (small perturbations keep the limbs' coordination, which is what tells where an
        occluded limb is: the Fox's hind feet behind its front legs), depth MLP at 5x the rate.
        At 128x208 on 2 cores: PCK@5% / mean px / train s = fox 0.989 / 1.27 / 444, spider 0.992 /
        0.72 / 486, snake 0.978 / 2.46 / 472, bird 1.000 / 0.70 / 459 (800 steps: fox 0.992 / 1.01,
        spider 0.997 / 0.59 but 736 s). Any-pair blends with 12 deg perturbations (run "final") gave
        fox 0.938, spider 0.968 / 1.92 px. Character crops (crop_margin) are off here: they are measured
        only on the oracle benchmark (bench_mimic_oracle.json run "v5_crop_s800": snake 2.41 -> 1.41 px
        on its video at 800 steps, spider 0.61 -> 0.73 px when forced on a character that fills the
        frame, which crop_max_fraction now prevents)."""
        return EstimatorSettings(steps=600, lr=2e-3, synthetic_poses=600, perturb_deg=4.0, pair_span=3,
                                 blend_extrapolate=0.0, depth_lr_mult=5.0)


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
    crop_margin: Optional[float] = None  # set: images are read in character-centred crops
    backgrounds: Optional[torch.Tensor] = None  # [V,H,W,3] each view's scene without the character

    @property
    def num_keypoints(self) -> int:
        return self.model.cfg.num_joints

    @property
    def num_joints(self) -> int:
        return self.model.cfg.num_joints - self.markers.count

    def estimate_joints(self, images: torch.Tensor, batch: int = 16, view: int = 0) -> torch.Tensor:
        """Like `estimate`, the J joints only (no markers)."""
        return self.estimate(images, batch, view)[:, :self.num_joints]

    def estimate(self, images: torch.Tensor, batch: int = 16, view: int = 0) -> torch.Tensor:
        """IMAGE [N,H,W,3] (any size: resized to the training resolution, outputs in its pixels) ->
        [N,J+M,3] (x_px, y_px, ndc_depth), M = 0 without markers. view: the camera the frames were
        taken from (its background locates the character when the estimator reads crops)."""
        if images.ndim != 4 or images.shape[-1] != 3:
            raise AnymoleError(f"the estimator takes IMAGE batches [N,H,W,3], got {tuple(images.shape)}")
        if images.shape[0] == 0:
            raise AnymoleError("the estimator got no frames")
        x = images.float()
        h, w = self.render_hw
        if tuple(x.shape[1:3]) != (h, w):
            x = F.interpolate(x.permute(0, 3, 1, 2), size=(h, w), mode="bilinear", align_corners=False,
                              antialias=True).permute(0, 2, 3, 1)
        x = x.clamp(0, 1)
        if not self.crop_margin:
            return self.model.predict(x, batch=batch)
        boxes = self.crop_boxes(x, view)
        out = self.model.predict(crop_images(x, boxes, (h, w)), batch=batch)
        out[..., :2] = from_crop(out[..., :2], boxes, (h, w))
        return out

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
        q = quat_normalize(quat_mul(q, axis_angle_to_quat(aa)))
    return Motion(q.numpy(), p.numpy(), motion.fps, "synthetic poses")


def marker_targets(character, motion: Motion, frames: Sequence[int], cameras, markers: Markers) -> torch.Tensor:
    """[V,F,M,3] (x_px, y_px, ndc_depth) of the bone markers of `motion` at `frames` in every camera."""
    from ..render.renderset import project_joints

    with torch.no_grad():
        fk = motion_fk(character.skeleton, motion)
        idx = torch.as_tensor(list(frames), dtype=torch.long)
        pts = keypoints(fk.positions[idx], fk.linear[idx], markers)[:, character.num_joints:]
    xy, d = project_joints(list(cameras), pts.numpy())
    return torch.cat([xy, d[..., None]], -1).float()


def scene_backgrounds(task, renders) -> torch.Tensor:
    """[V,H,W,3] every view of the render set's scene without the character (floor, light, white)."""
    out = renders.render_motion(task.character, task.motion, [int(renders.frames[0])])
    return torch.as_tensor(out["background"], dtype=torch.float32)


def estimator_key(renders, cfg: EstimatorConfig, settings: EstimatorSettings, fingerprint: str) -> str:
    return hash_inputs("estimator", renders.images, renders.joints_px, renders.joints_ndc_depth, cfg.to_dict(),
                       asdict(settings), fingerprint)


@trains
def train_scene_estimator(task, renders, cfg: Optional[EstimatorConfig] = None,
                          settings: EstimatorSettings = EstimatorSettings(), backbone_dir=None,
                          cache: Optional[StageCache] = None, device: str | torch.device = "cpu",
                          progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None) -> EstimatorHandle:
    """Train (or load from the cache) the estimator for this render set's cameras."""
    h, w = renders.height, renders.width
    nj = len(renders.joint_names) or task.character.num_joints
    markers = character_markers(task.character, settings.bone_markers)
    nk = nj + markers.count
    cfg = cfg or EstimatorConfig.tiny(nk, (h, w))
    if tuple(cfg.render_hw) != (h, w):
        cfg = cfg.with_(render_hw=(h, w))
    if cfg.num_joints != nk:
        what = f"{nj} joints" + (f" + {markers.count} bone markers" if markers.count else "")
        raise AnymoleError(f"the estimator is configured for {cfg.num_joints} keypoints but the rig has {what}; "
                           f"build its config with EstimatorConfig.tiny/full({nk}, ...)")
    model = build_estimator(cfg, backbone_dir).to(device)
    key = estimator_key(renders, cfg, settings, model.backbone_fingerprint())
    views = training_views(renders.view_names, settings.exclude_back)
    base = dict(cameras=tuple(renders.cameras), view_names=tuple(renders.view_names), render_hw=(h, w), key=key,
                markers=markers)
    if settings.crop_margin:
        base.update(crop_margin=float(settings.crop_margin), backgrounds=scene_backgrounds(task, renders))
    if cache is not None:
        hit = cache.load("estimator", key)
        if hit is not None:
            tensors, meta = hit
            if not meta.get("crop", True):  # trained on whole frames (the character fills the frame)
                base.update(crop_margin=None, backgrounds=None)
            model.load_state_dict({**model.state_dict(), **{k: v.to(device) for k, v in tensors.items()}}, strict=True)
            report(progress, settings.steps, settings.steps)
            return EstimatorHandle(model.eval(), info={"cached": True, "losses": meta.get("losses", [])[-1:]}, **base)
    images, targets, weights = renderset_training_data(renders, views, settings.keyframe_weight)
    cams = [renders.cameras[v] for v in views]
    if markers.count:
        mt = marker_targets(task.character, task.motion, renders.frames, cams, markers)
        targets = torch.cat([targets, mt.reshape(-1, markers.count, 3)], 1)
    if settings.synthetic_poses > 0:
        syn = synthetic_pose_motion(task.motion, renders.frames, settings.synthetic_poses, settings.perturb_deg,
                                    settings.seed, task.character.objects, settings.pair_span,
                                    settings.blend_extrapolate)
        out = renders.render_motion(task.character, syn, list(range(syn.num_frames)), views=views, cancel=cancel)
        si = out["images_f"].reshape(-1, h, w, 3)
        st = torch.cat([out["joints_px"], out["joints_ndc_depth"][..., None]], -1)
        if markers.count:
            st = torch.cat([st, marker_targets(task.character, syn, range(syn.num_frames), cams, markers)], 2)
        st = st.reshape(-1, nk, 3).float()
        images = torch.cat([images, si])
        targets = torch.cat([targets, st])
        weights = torch.cat([weights, torch.ones(len(si))])
    check(cancel)
    boxes = None
    if settings.crop_margin:
        bg = base["backgrounds"][views]  # training images are view-major: renders, then synthetic poses
        per_view = [renders.images.shape[1]] + ([settings.synthetic_poses] if settings.synthetic_poses > 0 else [])
        view_of = torch.cat([torch.arange(len(views)).repeat_interleave(k) for k in per_view])  # each image's view
        boxes = torch.cat([boxes_from_masks(foreground_mask(images[i:i + 256], bg[view_of[i:i + 256]]), (h, w),
                                            settings.crop_margin) for i in range(0, len(images), 256)])
        frac = float(boxes[:, 2].median()) / w
        if frac >= settings.crop_max_fraction:  # the character already fills the frame: whole frames
            boxes = None
            base.update(crop_margin=None, backgrounds=None)
    model, losses = train_estimator(model, images.to(device), targets.to(device), weights.to(device),
                                    steps=settings.steps, batch=settings.batch, lr=settings.lr,
                                    shift_px=settings.shift_px, jitter=settings.jitter, seed=settings.seed,
                                    depth_weight=settings.depth_weight, depth_lr_mult=settings.depth_lr_mult,
                                    boxes=boxes, progress=progress, cancel=cancel)
    if not np.isfinite(losses[-1]):
        from ..errors import OptimisationError

        raise OptimisationError(f"estimator training diverged (loss {losses[-1]}); lower the learning rate "
                                f"(now {settings.lr})")
    if cache is not None:
        cache.save("estimator", key, model.head_state_dict(), {"losses": [float(x) for x in losses[-50:]],
                                                               "config": cfg.to_dict(),
                                                               "crop": bool(base.get("crop_margin"))})
    return EstimatorHandle(model.eval(), info={"cached": False, "losses": losses, "num_images": len(images)}, **base)
