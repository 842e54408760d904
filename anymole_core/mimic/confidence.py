"""How much to trust the video, frame by frame and joint by joint: the lifting as a MAP estimate.

The keyframe interpolation is where the lifting starts and what it must never make worse. Each
frame's fit therefore weighs two measured uncertainties against each other (MotionMimic's
"measured" weighting, `MimicSettings.weighting`):

- The prior: how far the motion strays from keyframe interpolation. Measured on the task's own
  context: every stretch of the context as long as the gap is interpolated from its two ends the way
  the gap is, and compared with what the context really does. Per keypoint and image coordinate
  (pixels of the video's camera, depth as NDC x H/2) this gives a variance that grows like
  4 s (1 - s) from the keyframes (s the time in the gap: the shape of a random walk pinned at both
  ends), and per root coordinate the same in world units. An idle's context strays a fraction of a
  pixel from interpolation, so its fit stays there; a walk's strays tens of pixels, so the video
  decides. A gap may move more than its context (a bird that banks after flying straight): each
  keypoint's variance is at least what the gap's own readings show beyond their noise, taken as
  medians over frames and over keypoints, so the whole body moving widens it and one misread
  keypoint does not (`video_excess`). The rotation terms get their scales from the context too: how
  much each joint's rotation departs from its neighbour's one video frame earlier, carried along
  the interpolation (what the rotation term penalises), and how far the unseen rotation parts (a
  bone's twist, a leaf's rotation) and whole rotations stray from the slerp. The rotation term
  chains every sample to its neighbour, so its variance is at least what that chain (a random walk
  pinned at both keyframes) needs to stray as far as the context does in the middle of a gap
  (`bridge_step_variance`: a smooth motion's steps are correlated and add up to more than their
  sizes say), plus the error of the optimised neighbour each step starts from, its Laplace
  posterior (mimic/lm.py: rotation_variance).
- The likelihood: how far the estimator's reading strays from the truth. Per frame and keypoint,
  the spread of its readings over jittered copies of the frame (estimator/scene.py: a joint the head
  has learnt does not move when the crop moves by a few pixels; a guess does), floored by the
  estimator's error on the video frames whose answer is known (the context frame and the keyframes
  the gaps start and end on) and by a reading resolution of 0.002 of the frame height.

What no joint shows (a leaf's rotation, a bone's twist) has two estimates (free_reference
"context"): the keyframe slerp, whose error grows like 4 s (1 - s) with the scale the context shows,
and the known frame nearest in observable pose (mimic/context_prior.py), whose error is measured on the
context the same way the gap meets it (`retrieval_scales`: a context stretch as long as the gap is
withheld from the pool, its frames retrieve from the rest, querying with their rotations turned by
as much as a first fit's are off, `query_noise`: the readings' spread over the bone's on-screen
length). The two are fused as Gaussians per joint
and frame (`fuse_references`): a gait, whose context repeats its poses, takes the retrieved pose in the
middle of a gap and the slerp near the keyframes; an idle, whose context barely strays from the slerp,
keeps the slerp. The context term (w_context) pulls only the parts joints show towards the retrieved
pose, with the larger of its measured error and its disagreement with the gap's first fit (the
keypoint prior already holds the slerp's information there: no part is counted twice).

Every term is its residual divided by its standard deviation, so the objective is a sum of squared
z-scores with weights 1 (the Gaussian model), and the joint term is robust (Cauchy) beyond
`joint_robust` standard deviations: a reading that disagrees with the rig and the prior by many
of its own standard deviations barely pulls. Nothing here is tuned per character: the scales are
measured on the task itself, the floors are fractions of the frame or of the body size.

Fallback (`fallback_weights`): a frame whose fit still disagrees with its readings by more than
`joint_robust` standard deviations at the median keypoint (the readings cannot be a pose of this
rig: bone lengths, or a root that jumps) is blended back towards the interpolation, smoothly in
time, by the ratio of the two.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..rig.rotations import axis_angle_to_quat, quat_align, quat_conjugate, quat_mul, quat_normalise, slerp
from ..task import Task
from .context_prior import retrieve_reference
from .objective import free_part, relative_vector
from .terms import joint_difference

Tensor = torch.Tensor

READ_FLOOR = 0.002  # of the frame height: the finest a reading is trusted to (0.26 px at 128 rows)
PRIOR_FLOOR = 1e-3  # of the character's on-screen extent (keypoints) or body size (roots)
ROTATION_FLOOR = 1e-3  # quaternion units (about 0.1 degree)


@dataclass(frozen=True)
class PriorScales:
    """Variances of the truth around the keyframe interpolation, measured on the task's context.

    keypoints [K,3]: px^2 (x, y, ndc depth x H/2) at the middle of a gap (s = 1/2; 4 s (1 - s) elsewhere);
    roots [R,3]: world units^2, likewise; rotation [J]: per quaternion component, the change between
    two video frames; free [J]: of the unseen rotation parts (sin^2(angle/2)) around the slerp, at s = 1/2;
    pose [J]: of the whole rotation's vector part around the slerp, at s = 1/2."""

    keypoints: Tensor
    roots: Tensor
    rotation: Tensor
    free: Tensor
    pose: Tensor

    @staticmethod
    def profile(s: Tensor) -> Tensor:
        """4 s (1 - s): 0 at the keyframes, 1 in the middle."""
        return (4.0 * s * (1.0 - s)).clamp_min(0.0)


def _windows(n_context: int, length: int) -> tuple[int, list[int]]:
    """(window length, start frames): context stretches as long as the gap (or as the context allows)."""
    length = int(max(2, min(length, n_context - 1)))
    return length, list(range(0, max(n_context - length, 1)))


def _interpolated(rot: Tensor, tr: Tensor, starts: Sequence[int], length: int):
    """Keyframe interpolation of every window at its interior offsets: (q [W,L-1,J,4], t [W,L-1,J,3], s [L-1])."""
    s = torch.arange(1, length, dtype=rot.dtype) / length
    a = torch.as_tensor(list(starts))
    q0, q1 = rot[a][:, None], rot[a + length][:, None]
    w = s[None, :, None, None]
    q = slerp(q0.expand(-1, len(s), -1, -1), q1.expand(-1, len(s), -1, -1), w.expand(len(a), len(s), rot.shape[1], 1))
    t = tr[a][:, None] * (1 - w) + tr[a + length][:, None] * w
    return q, t, s


def _per_unit_profile(dev2: Tensor, s: Tensor) -> Tensor:
    """Least-squares scale A of dev2 ~ A * 4 s (1 - s); dev2 [W,L-1,...] -> [...]."""
    p = PriorScales.profile(s).view(1, -1, *([1] * (dev2.dim() - 2)))
    return (dev2 * p).sum((0, 1)) / (p ** 2).sum((0, 1)).clamp_min(1e-12) / dev2.shape[0]


def prior_scales(task: Task, prob, window: int, video_step: float) -> PriorScales:
    """Measure the prior's variances on the context (see the module docstring).

    prob: the mimic Problem (rig, camera, keypoints); window: the gap length in task frames;
    video_step: task frames between two video frames (the rotation term's time step)."""
    dtype = prob.dtype
    nc = task.n_context
    rot = torch.tensor(task.motion.rotations[:nc], dtype=dtype)
    tr = torch.tensor(task.motion.translations[:nc], dtype=dtype)
    length, starts = _windows(nc, window)
    qi, ti, s = _interpolated(rot, tr, starts, length)
    frames = torch.as_tensor(starts)[:, None] + torch.arange(1, length)[None]
    qt, tt = rot[frames], tr[frames]
    nw, no, nj = qi.shape[:3]
    with torch.no_grad():
        xy_i, d_i = prob.camera.project(prob.keypoints(qi.reshape(-1, nj, 4), ti.reshape(-1, nj, 3)))
        xy_t, d_t = prob.camera.project(prob.keypoints(qt.reshape(-1, nj, 4), tt.reshape(-1, nj, 3)))
    dev = torch.cat([xy_t - xy_i, ((d_t - d_i) * (0.5 * prob.h))[..., None]], -1).to(dtype)
    keyp = _per_unit_profile(dev.reshape(nw, no, -1, 3) ** 2, s)
    roots = _per_unit_profile((tt[:, :, prob.roots] - ti[:, :, prob.roots]) ** 2, s)
    rel = relative_vector(qt, qi)  # [W,L-1,J,3]
    free = _per_unit_profile(_free_part(prob, rel, tt).pow(2).sum(-1), s)
    pose = _per_unit_profile(rel.pow(2).sum(-1), s)
    rotation = _carried_change(rot[torch.as_tensor(starts)], qt, qi, int(round(video_step)))
    return PriorScales(keyp, roots, rotation, free, pose)


def _carried_change(q0: Tensor, qt: Tensor, qi: Tensor, step: int) -> Tensor:
    """[J] per quaternion component, the variance of what the rotation term penalises: a frame's
    rotation against its neighbour `step` frames earlier carried along the interpolation
    (q_prev I_prev^-1 I), over every window (q0 [W,J,4] the windows' first frames, qt / qi [W,L-1,J,4]
    the truth and the interpolation at the interior offsets)."""
    step = max(step, 1)
    true = torch.cat([q0[:, None], qt], 1)
    interp = torch.cat([q0[:, None], qi], 1)
    if true.shape[1] <= step:
        return torch.zeros(qt.shape[-2], dtype=qt.dtype)
    prev, cur = true[:, :-step], true[:, step:]
    carried = quat_mul(quat_mul(prev, quat_conjugate(interp[:, :-step])), interp[:, step:])
    carried = quat_align(carried, cur)
    return ((cur - carried) ** 2).mean((0, 1, 3))


def _free_part(prob, rel: Tensor, translations: Tensor) -> Tensor:
    """The unseen components (objective.free_part) of relative rotations rel [...,J,3] of poses with
    local translations [...,J,3]."""
    axes = prob.bone_axes(translations.reshape(-1, rel.shape[-2], 3)).reshape(rel.shape)
    return free_part(rel, axes, prob.free_kind)


def video_excess(readings: Tensor, interp: Tensor, sigma: Tensor, s: Tensor) -> Tensor:
    """[K,3] how far a gap's readings stray from the interpolation beyond their own noise, on the
    prior's scale: the median over the gap's middle samples (4 s (1 - s) >= 1/2, where the profile
    does not amplify noise) of ((reading - interp)^2 - sigma^2) / (4 s (1 - s)), at least 0, and at
    most the median of that over the keypoints: medians, so neither a few misread frames nor one
    keypoint the estimator gets wrong throughout widen the prior, while the whole body moving more
    than its context (a bank, a turn) does. readings, interp, sigma [n,K,3] in the same units (px;
    depth as NDC x H/2); s [n] gap times."""
    p = PriorScales.profile(s).to(readings)
    mid = p >= 0.5
    if not bool(mid.any()):
        return torch.zeros_like(readings[0])
    excess = ((readings - interp) ** 2 - sigma ** 2)[mid] / p[mid].view(-1, 1, 1)
    per = excess.median(0).values.clamp_min(0.0)
    return torch.minimum(per, per.median(0, keepdim=True).values)


def prior_sigma(scales: PriorScales, s: Tensor, extent_px: float, size: float,
                keypoints: Optional[Tensor] = None) -> tuple[Tensor, Tensor]:
    """Standard deviations at gap times s [N]: keypoints [N,K,3] (px) and roots [N,R,3] (world units).
    keypoints [K,3]: the variance scale to use instead of the context's (e.g. its max with the video's)."""
    p = PriorScales.profile(s).view(-1, 1, 1)
    a = scales.keypoints if keypoints is None else keypoints
    kp = (a[None] * p + (PRIOR_FLOOR * extent_px) ** 2).sqrt()
    rt = (scales.roots[None] * p + (PRIOR_FLOOR * size) ** 2).sqrt()
    return kp, rt


def query_noise(task: Task, prob, sigma: Tensor) -> Tensor:
    """[J] how far (radians) a first fit's rotation of each joint is off: the readings' spread at its
    farthest child (median over the video frames, sigma [N,K,3] px) over that child's on-screen distance
    from it (median over the context): 1 px of reading error on a 10 px bone turns it by 0.1 rad. 0 for
    leaves (no child: nothing to read)."""
    sk = task.character.skeleton
    lengths = np.linalg.norm(np.asarray(sk.offsets, np.float64), axis=-1)
    child = np.array([max(kids, key=lambda c: lengths[c]) if (kids := sk.children(j)) else -1
                      for j in range(sk.num_joints)])
    nc = task.n_context
    rot = torch.tensor(task.motion.rotations[:nc], dtype=prob.dtype)
    tr = torch.tensor(task.motion.translations[:nc], dtype=prob.dtype)
    with torch.no_grad():
        xy, _ = prob.camera.project(prob.keypoints(rot, tr))
    has = torch.as_tensor(child >= 0)
    c = torch.as_tensor(np.where(child >= 0, child, 0))
    length = (xy[:, c] - xy[:, :sk.num_joints]).norm(dim=-1).median(0).values.to(prob.dtype)
    read = sigma[:, c, :2].to(prob.dtype).mean(-1).median(0).values
    return torch.where(has, (read / length.clamp_min(1e-6)).clamp(max=1.0), torch.zeros_like(read))


def _perturbed(q: Tensor, noise: Tensor, draws: int, gen: torch.Generator) -> Tensor:
    """[draws*N,J,4] copies of q [N,J,4], each joint turned about a random axis by N(0, noise[j]) radians."""
    qq = q.repeat(draws, 1, 1)
    axis = torch.randn(qq.shape[:-1] + (3,), generator=gen, dtype=q.dtype)
    axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    angle = torch.randn(qq.shape[:-1] + (1,), generator=gen, dtype=q.dtype) * noise.to(q)[None, :, None]
    return quat_normalise(quat_mul(qq, axis_angle_to_quat(axis * angle)))


def retrieval_scales(task: Task, prob, window: int, k: int, noise: Optional[Tensor] = None,
                     draws: int = 4) -> tuple[Tensor, Tensor]:
    """([J] free-part, [J] observed-part) variances of the context-pose reference around the truth,
    measured on the context the way the gap uses it: every context stretch as long as the gap has its
    interior withheld from the pool (the gap's frames are unknown too), each interior frame retrieves
    its reference from the rest of the known frames by its own observable pose, and the unseen parts
    and the rest of each rotation (objective.observed_residual) of that reference are compared with the
    frame's. Units as PriorScales' free / pose; no profile (a retrieved pose is not pinned at the
    keyframes). noise [J] (query_noise): the gap retrieves from a first fit, not from the truth, so
    each frame queries `draws` times with its rotations turned by that much (a fixed seed)."""
    dtype = prob.dtype
    known = np.asarray(task.known_frames)
    rot = torch.tensor(task.motion.rotations, dtype=dtype)
    tr = torch.tensor(task.motion.translations, dtype=dtype)
    length, starts = _windows(task.n_context, window)
    free, pose, n = torch.zeros(rot.shape[1], dtype=dtype), torch.zeros(rot.shape[1], dtype=dtype), 0
    gen = torch.Generator().manual_seed(0)
    reps = draws if noise is not None else 1
    for a in starts:
        inside = np.arange(a + 1, a + length)
        pool = known[~np.isin(known, inside)]  # never empty: it holds frame a
        axes = prob.bone_axes(tr[a:a + 1])[0]
        truth = rot[inside].repeat(reps, 1, 1)
        query = truth if noise is None else _perturbed(rot[inside], noise, draws, gen)
        ref = retrieve_reference(query, rot[pool], axes, prob.free_kind, prob.parents, k)
        rel = relative_vector(truth, ref)
        f2 = _free_part(prob, rel, tr[inside].repeat(reps, 1, 1)).pow(2).sum(-1)
        free = free + f2.sum(0)
        pose = pose + (rel.pow(2).sum(-1) - f2).clamp_min(0.0).sum(0)
        n += len(truth)
    return free / n, pose / n


def fuse_references(q_slerp: Tensor, var_slerp: Tensor, q_ret: Tensor, var_ret: Tensor) -> tuple[Tensor, Tensor]:
    """(reference [...,J,4], variance [...,J]): two independent estimates of the same rotations, each
    with its variance per joint, combined as Gaussians are: the reference moves from the slerp towards
    the retrieved pose by var_slerp / (var_slerp + var_ret) (all the way where the slerp knows nothing,
    not at all where the retrieval does not), the variance is the harmonic combination. An idle, whose
    context barely strays from the slerp, keeps the slerp; a gait, whose context repeats its poses,
    takes the retrieved one in the middle of the gap and the slerp near the keyframes."""
    total = (var_slerp + var_ret).clamp_min(1e-30)
    w = (var_slerp / total).clamp(0.0, 1.0)
    fused = slerp(q_slerp, q_ret.to(q_slerp), w[..., None].to(q_slerp))
    return fused, var_slerp * var_ret / total


def profiled_variance(scale: Tensor, s: Tensor, floor: float = ROTATION_FLOOR) -> Tensor:
    """[N,J] a rotation variance scale [J] (at the middle of a gap) at gap times s [N], floored."""
    return scale[None] * PriorScales.profile(s)[:, None].to(scale) + floor ** 2


def bridge_step_variance(scales: PriorScales, steps: int) -> Tensor:
    """[J] the rotation term's variance per quaternion component for a gap of `steps` video steps,
    floored.

    The term chains each sample to its neighbour, a random walk pinned at both keyframes (a bridge):
    with step variance v the middle of the gap strays by v steps / 4 per component. A smooth motion's
    steps are correlated, so its middle strays further than its step-to-step changes add up to, and the
    measured step variance alone would hold every frame near the interpolation. The variance is
    therefore at least the one whose bridge strays as far as the context does in the middle of a gap
    (`pose`, the squared vector part, over 4 components): pose / steps."""
    return torch.maximum(scales.rotation, scales.pose / max(int(steps), 1)) + ROTATION_FLOOR ** 2


def reading_sigma(spread: Tensor, known_error: Optional[Tensor], image_height: float) -> Tensor:
    """[N,K,3] standard deviations of the estimator's readings: the jitter spread [N,K,3], floored by
    the RMS error on the video frames whose answer is known (known_error [K,3] or None) and by the
    reading resolution (READ_FLOOR x the frame height)."""
    floor2 = torch.full_like(spread[0], (READ_FLOOR * image_height) ** 2)
    if known_error is not None:
        floor2 = torch.maximum(floor2, known_error.to(spread) ** 2)
    return (spread ** 2 + floor2[None]).sqrt()


def known_frame_error(readings: Tensor, truth: Tensor) -> Tensor:
    """[K,3] RMS (over frames) of readings [F,K,3] minus the known answer [F,K,3], depth as given."""
    return ((readings - truth) ** 2).mean(0).sqrt()


def reading_z(prob, q: Tensor, t: Tensor, targets: Tensor, sigma: Tensor) -> Tensor:
    """[n,K,3] z-scores (x, y, depth) of the poses q [n,J,4], t [n,J,3] projected against readings
    targets [n,K,3] (depth in NDC) with standard deviations sigma [n,K,3] (depth as NDC x H/2): the
    measured joint term's residual (terms.joint_difference, w_depth included, over sigma). No gradient."""
    with torch.no_grad():
        xy, d = prob.camera.project(prob.keypoints(q, t))
        return joint_difference(prob, xy.to(prob.dtype), d.to(prob.dtype), targets) / sigma


def reading_z2(prob, q: Tensor, t: Tensor, targets: Tensor, sigma: Tensor) -> Tensor:
    """[n,K] squared z-scores of `reading_z`, summed over x, y and depth."""
    return reading_z(prob, q, t, targets, sigma).pow(2).sum(-1)


def fallback_weights(z2: Tensor, limit: float, sigma_frames: float = 1.0) -> Tensor:
    """[S] how much of each sample's fit to keep (1) or give back to the interpolation (0).

    z2 [S,K]: squared z-scores of the fitted keypoints against their readings (0 for the keyframes);
    a sample whose median exceeds limit^2 keeps limit^2 / median; then a Gaussian smoothing over
    `sigma_frames` samples, so a fallback fades in and out instead of jumping."""
    med = z2.median(-1).values
    keep = torch.where(med > limit ** 2, limit ** 2 / med.clamp_min(1e-12), torch.ones_like(med))
    if sigma_frames > 0 and len(keep) > 2:
        x = torch.arange(len(keep), dtype=keep.dtype)
        w = torch.exp(-0.5 * ((x[:, None] - x[None]) / sigma_frames) ** 2)
        keep = torch.minimum(keep, (w * keep[None]).sum(-1) / w.sum(-1))
    return keep.clamp(0.0, 1.0)


def blend_towards(q: Tensor, t: Tensor, qi: Tensor, ti: Tensor, keep: Tensor) -> tuple[Tensor, Tensor]:
    """Samples q [S,J,4], t [S,J,3] moved towards the interpolation (qi, ti) by 1 - keep [S]."""
    w = keep.to(q).view(-1, 1, 1)
    return slerp(qi, q, w.expand(-1, q.shape[1], 1)), ti + (t - ti) * w


def video_step_frames(times: np.ndarray, fps: float) -> float:
    """Median spacing of the video frames in task frames (15 fps video at 30 fps: 2)."""
    d = np.diff(np.sort(np.asarray(times, np.float64)))
    d = d[d > 1e-9]
    return float(np.median(d) * fps) if len(d) else 1.0
