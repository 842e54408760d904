"""In-betweening metrics, exactly as docs/metrics.md defines them (two families, never mixed).

LaFAN1 family (parity with Harvey et al. 2020's benchmark code):
  L2Q  = mean over scored frames of || g_hat - g ||_2, one norm over all J*4 global quaternion numbers;
  L2P  = the same over z-scored global positions (J*3 numbers, std with ddof=0);
  NPSS = power-weighted earth mover distance between normalised real-FFT power spectra.
Per-joint family (AnyMoLe's tables):
  e(t,j) = || q_hat(t,j) - q(t,j) ||_2 after a hemisphere policy; L2Q_joint = mean of e over frames and
  joints; HL2Q_joint = the same over the shallow half of the hierarchy; MSE variants; L2P_joint in the
  character's units (and divided by its height).
Only generated frames are scored: never the context, never the keyframes. Array functions take
quaternions (w, x, y, z) with time on axis -3 ([..., T, J, 4]) and positions [..., T, J, 3].
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
import torch

from .errors import AnymoleError, TaskError
from .rig.fk import fk_numpy
from .rig.rotations import quat_continuity
from .rig.skeleton import Character, Motion, Skeleton, joint_depths  # noqa: F401  (joint_depths is part of the metrics API)

HEMISPHERE_POLICIES = ("none", "time_continuity", "align_to_gt")
QUAT_SPACES = ("global", "local")
FRAME0_HEMISPHERE = "ground truth w >= 0; prediction in the ground truth's frame-0 hemisphere"
UNAVAILABLE_LPIPS = "unavailable (no local LPIPS weights; not computed)"
UNAVAILABLE_CLIP = "unavailable (no local CLIP weights for image similarity; not computed)"


# ----------------------------------------------------------------------------------------------
# LaFAN1 family
# ----------------------------------------------------------------------------------------------

def l2q_lafan(pred_q: np.ndarray, gt_q: np.ndarray) -> float:
    """Mean over frames of the norm over all J*4 global quaternion numbers of a frame (no alignment)."""
    d = np.asarray(pred_q, np.float64) - np.asarray(gt_q, np.float64)
    per_frame = np.sqrt((d * d).sum(axis=(-1, -2)))
    return float(per_frame.mean())


def position_stats(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-coordinate mean and std (ddof=0) of global positions [..., J, 3] -> two vectors of length J*3."""
    p = np.asarray(positions, np.float64)
    flat = p.reshape(-1, p.shape[-2] * 3)
    return flat.mean(0), flat.std(0)


def l2p_lafan(pred_p: np.ndarray, gt_p: np.ndarray, mean: np.ndarray, std: np.ndarray) -> float:
    """Mean over frames of the norm over J*3 z-scored global position numbers, (p - mean) / std."""
    pred_p = np.asarray(pred_p, np.float64)
    gt_p = np.asarray(gt_p, np.float64)
    shape = pred_p.shape[:-2] + (pred_p.shape[-2] * 3,)
    mean = np.asarray(mean, np.float64).reshape(-1)
    std = np.asarray(std, np.float64).reshape(-1)
    if mean.size not in (1, 3, shape[-1]) or std.size not in (1, 3, shape[-1]):
        raise AnymoleError(f"L2P stats must have J*3 = {shape[-1]} values, got mean {mean.size}, std {std.size}")
    if mean.size == 3:
        mean = np.tile(mean, shape[-1] // 3)
    if std.size == 3:
        std = np.tile(std, shape[-1] // 3)
    if not (std > 0).all():
        raise AnymoleError("L2P std must be positive in every coordinate")
    zp = (pred_p.reshape(shape) - mean) / std
    zg = (gt_p.reshape(shape) - mean) / std
    return float(np.sqrt(((zp - zg) ** 2).sum(-1)).mean())


def _npss_terms(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """EMD[d] and GT total power[d] for one sequence [T, D].

    Zero-power dimensions (the reference divides by zero there): a signal with no power has its
    normalised spectrum taken as all in bin 0 (the limit of a constant signal), i.e. C = 1 for all t.
    A GT dimension with zero power has weight 0 in the average, so it never contributes.
    """
    def cdf(x):
        f = np.real(np.fft.fft(x, axis=0))
        p = f * f
        tot = p.sum(0)
        safe = np.where(tot > 0, tot, 1.0)
        c = np.cumsum(p / safe, axis=0)
        c = np.where(tot > 0, c, 1.0)
        return c, tot

    cp, _ = cdf(np.asarray(pred, np.float64))
    cg, tg = cdf(np.asarray(gt, np.float64))
    return np.abs(cp - cg).sum(0), tg


def npss(pred, gt) -> float:
    """NPSS over sequences: arrays [B, T, D] (or [T, D]) or lists of [T_b, D] of possibly different T_b.

    One power-weighted average of EMD over all (sequence, dimension) pairs; nothing divided by T.
    Returns 0.0 when the ground truth has no power at all (nothing to weigh; see `_npss_terms`).
    """
    if isinstance(pred, np.ndarray) or torch.is_tensor(pred):
        pred = np.asarray(pred, np.float64)
        gt = np.asarray(gt, np.float64)
        if pred.shape != gt.shape:
            raise AnymoleError(f"NPSS inputs differ in shape: {pred.shape} vs {gt.shape}")
        if pred.ndim == 2:
            pred, gt = pred[None], gt[None]
        pairs = list(zip(pred, gt))
    else:
        pairs = list(zip(pred, gt))
    emds, ws = [], []
    for p, g in pairs:
        p = np.asarray(p, np.float64)
        g = np.asarray(g, np.float64)
        p = p.reshape(p.shape[0], -1)
        g = g.reshape(g.shape[0], -1)
        e, w = _npss_terms(p, g)
        emds.append(e)
        ws.append(w)
    emd = np.concatenate(emds)
    w = np.concatenate(ws)
    if w.sum() <= 0:
        return 0.0
    return float((emd * w).sum() / w.sum())


# ----------------------------------------------------------------------------------------------
# Per-joint family
# ----------------------------------------------------------------------------------------------

def hierarchy_joints(parents: Sequence[int] | np.ndarray, ratio: float = 0.5) -> np.ndarray:
    """H = { j : depth(j) <= ratio * max depth }: the joints HL2Q scores (sorted indices)."""
    d = joint_depths(parents)
    if d.size == 0:
        return np.zeros(0, np.int64)
    return np.nonzero(d <= ratio * d.max() + 1e-12)[0]


def apply_hemisphere(pred_q: np.ndarray, gt_q: np.ndarray, policy: str = "none") -> tuple[np.ndarray, np.ndarray]:
    """Sign policy before per-joint quaternion errors; arrays [..., T, J, 4].

    none: as given. align_to_gt: flip pred where dot(pred, gt) < 0. time_continuity: make each
    sequence (pred and GT separately) sign-continuous along time starting from its frame 0, which
    the caller makes the last context frame (so it anchors both sequences).
    """
    pred_q = np.asarray(pred_q, np.float64)
    gt_q = np.asarray(gt_q, np.float64)
    if policy == "none":
        return pred_q, gt_q
    if policy == "align_to_gt":
        dot = (pred_q * gt_q).sum(-1, keepdims=True)
        return np.where(dot < 0, -pred_q, pred_q), gt_q
    if policy == "time_continuity":
        cont = lambda q: quat_continuity(torch.tensor(q), dim=q.ndim - 3).numpy()
        return cont(pred_q), cont(gt_q)
    raise AnymoleError(f"unknown hemisphere policy {policy!r}; choose one of {', '.join(HEMISPHERE_POLICIES)}")


def joint_quat_errors(pred_q: np.ndarray, gt_q: np.ndarray) -> np.ndarray:
    """e(..., t, j) = || q_hat - q ||_2 per joint (no sign handling: apply a policy first)."""
    d = np.asarray(pred_q, np.float64) - np.asarray(gt_q, np.float64)
    return np.sqrt((d * d).sum(-1))


def l2q_joint(pred_q: np.ndarray, gt_q: np.ndarray, joints: Optional[Sequence[int]] = None) -> float:
    """Mean over frames and joints (optionally a joint subset, e.g. H) of the per-joint quaternion norm."""
    e = joint_quat_errors(pred_q, gt_q)
    if joints is not None:
        e = e[..., list(joints)]
    return float(e.mean())


def l2q_joint_mse(pred_q: np.ndarray, gt_q: np.ndarray, joints: Optional[Sequence[int]] = None) -> float:
    """Mean of squared component differences over frames, joints (optionally a subset) and w,x,y,z."""
    d = np.asarray(pred_q, np.float64) - np.asarray(gt_q, np.float64)
    if joints is not None:
        d = d[..., list(joints), :]
    return float((d * d).mean())


def hl2q_joint(pred_q: np.ndarray, gt_q: np.ndarray, parents, ratio: float = 0.5) -> float:
    return l2q_joint(pred_q, gt_q, hierarchy_joints(parents, ratio))


def l2p_joint(pred_p: np.ndarray, gt_p: np.ndarray, scale: float = 1.0) -> float:
    """Mean over frames and joints of the Euclidean position error, divided by `scale` (e.g. height)."""
    d = np.asarray(pred_p, np.float64) - np.asarray(gt_p, np.float64)
    return float(np.sqrt((d * d).sum(-1)).mean() / scale)


def character_height(character: Character, up_axis: int = 1) -> tuple[float, str]:
    """(height, how it was measured): extent along the up axis (Y for glTF and BVH) of the bind-pose
    mesh vertices, else of the rest-pose joints; a flat rig (a snake) falls back to the skeleton's size."""
    sk = character.skeleton
    size = sk.size()
    if character.meshes:
        v = np.concatenate([np.asarray(m.vertices)[:, up_axis] for m in character.meshes])
        h = float(v.max() - v.min()) if v.size else 0.0
        if h > 1e-6 * size:
            return h, f"mesh extent along axis {'XYZ'[up_axis]}"
    pos = fk_numpy(sk, sk.rest_pose())[0][0]
    h = float(pos[:, up_axis].max() - pos[:, up_axis].min()) if len(pos) else 0.0
    if h > 1e-3 * size:
        return h, f"rest-pose joint extent along axis {'XYZ'[up_axis]}"
    return size, "rest-pose joint bounding-box diagonal (rig is flat along the up axis)"


# ----------------------------------------------------------------------------------------------
# Image metrics
# ----------------------------------------------------------------------------------------------


# ----------------------------------------------------------------------------------------------
# Whole-task evaluation
# ----------------------------------------------------------------------------------------------

def _check_pred(task, pred: Motion) -> None:
    if not task.has_ground_truth:
        raise TaskError("this task has no ground truth to score against")
    pred.check_skeleton(task.character.skeleton, "prediction")
    if abs(pred.fps - task.fps) > 1e-6:
        raise TaskError(f"prediction is at {pred.fps:g} fps but the task at {task.fps:g} fps: resample it first "
                        "(anymole_core.rig.resample.resample_motion)")
    if pred.num_frames < task.num_frames:
        raise TaskError(f"prediction has {pred.num_frames} frames but the task needs {task.num_frames} "
                        f"(frames 0..{task.end_frame})")
    if len(task.generated_frames) == 0:
        raise TaskError("the task has no generated frames to score (keyframes follow each other directly)")


def _anchored(rotations: np.ndarray, anchor: Optional[np.ndarray]) -> np.ndarray:
    """Local quaternions [T,J,4] sign-continuous in time, each joint's frame 0 in the hemisphere of
    `anchor` [J,4] (None: w >= 0). The prediction is anchored at the ground truth's frame 0 (a
    context frame, the same pose in both), so neither a per-frame sign flip nor an Euler re-wrap of
    either motion changes a number, and a rotation near 180 degrees at frame 0 cannot split them."""
    r = quat_continuity(np.asarray(rotations, np.float64))
    ref = np.tile([1.0, 0.0, 0.0, 0.0], (r.shape[1], 1)) if anchor is None else anchor
    return r * np.where((r[0] * ref).sum(-1) < 0, -1.0, 1.0)[None, :, None]


def _prepared(skeleton: Skeleton, motion: Motion, n: int, continuity: bool,
              anchor: Optional[np.ndarray] = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(local quats, global quats, global positions) of frames 0..n-1; with `continuity` the local
    quaternions are sign-continuous from frame 0, anchored as `_anchored` says."""
    m = motion.frames(slice(0, n))
    r = _anchored(m.rotations, anchor) if continuity else np.asarray(m.rotations)
    pos, glq = fk_numpy(skeleton, Motion(r, m.translations, m.fps, m.name))
    return r, glq, pos


def _check_conventions(hemisphere: str, quat_space: str, npss_sequences: str) -> None:
    if hemisphere not in HEMISPHERE_POLICIES:
        raise AnymoleError(f"unknown hemisphere policy {hemisphere!r}; choose one of {', '.join(HEMISPHERE_POLICIES)}")
    if quat_space not in QUAT_SPACES:
        raise AnymoleError(f"quat_space must be 'global' or 'local', got {quat_space!r}")
    if npss_sequences not in ("gaps", "all"):
        raise AnymoleError(f"npss_sequences must be 'gaps' or 'all', got {npss_sequences!r}")


def _l2p_stats(gt_known_pos: np.ndarray, l2p_mean: Optional[np.ndarray], l2p_std: Optional[np.ndarray],
               floor: float) -> tuple[np.ndarray, np.ndarray, str, int]:
    """(mean, std, where they came from, how many std coordinates were raised to `floor`): the given
    stats, else those of the ground truth's known frames with tiny stds floored (a constant
    coordinate would otherwise divide by zero); a given mean or std replaces its computed one."""
    if l2p_mean is not None and l2p_std is not None:
        return np.asarray(l2p_mean, np.float64), np.asarray(l2p_std, np.float64), "given", 0
    mean, std = position_stats(gt_known_pos)
    floored = int((std < floor).sum())
    std = np.maximum(std, floor)
    if l2p_mean is not None:
        mean = np.asarray(l2p_mean, np.float64)
    if l2p_std is not None:
        std = np.asarray(l2p_std, np.float64)
        floored = 0
    return mean, std, "task known frames (context + keyframes) of the ground truth", floored


def _per_joint_scores(task, pq: np.ndarray, gq: np.ndarray, pr_pos: np.ndarray, gt_pos: np.ndarray,
                      hemisphere: str, H: list[int], h: float) -> dict:
    """The per-joint family on the generated frames (the hemisphere policy anchored at the last
    context frame)."""
    gen = task.generated_frames
    start = task.n_context - 1
    pq_s, gq_s = apply_hemisphere(pq[start:], gq[start:], hemisphere)
    sel = gen - start
    pq_s, gq_s = pq_s[sel], gq_s[sel]
    return {"l2q_joint": l2q_joint(pq_s, gq_s), "hl2q_joint": l2q_joint(pq_s, gq_s, H),
            "l2q_joint_mse": l2q_joint_mse(pq_s, gq_s), "hl2q_joint_mse": l2q_joint_mse(pq_s, gq_s, H),
            "l2p_joint": l2p_joint(pr_pos[gen], gt_pos[gen]),
            "l2p_joint_height": l2p_joint(pr_pos[gen], gt_pos[gen], scale=h)}


def _conventions(task, sign_continuity: bool, stats_src: str, floor: float, floored: int, npss_sequences: str,
                 hemisphere: str, quat_space: str, hierarchy_ratio: float, hierarchy_names: list[str],
                 h: float, h_src: str) -> dict:
    """The result's "conventions" entry: every choice the numbers depend on, in words."""
    return {
        "scored_frames": [int(f) for f in task.generated_frames],
        "context_frames": int(task.n_context),
        "keyframes": [int(k) for k in task.keyframes],
        "fps": float(task.fps),
        "lafan1": {
            "quaternions": "global, (w,x,y,z), one norm over J*4 numbers per frame, no alignment at scoring",
            "sign_continuity_before_fk": bool(sign_continuity),
            "frame0_hemisphere": FRAME0_HEMISPHERE if sign_continuity else "as given",
            "l2p_stats": stats_src,
            "l2p_std_ddof": 0,
            "l2p_std_floor": (float(floor) if stats_src != "given" else None),
            "l2p_std_floored_coordinates": floored,
            "npss_sequences": npss_sequences,
            "npss_zero_power": "a zero-power dimension's CDF is taken as 1 (all power in bin 0); "
                               "zero-power GT dimensions have weight 0",
        },
        "per_joint": {
            "hemisphere": hemisphere,
            "quat_space": quat_space,
            "hierarchy_ratio": float(hierarchy_ratio),
            "hierarchy_joints": hierarchy_names,
            "mse": "mean of squared component differences over frames, joints and w,x,y,z",
            "height": float(h),
            "height_source": h_src,
        },
    }


def evaluate_motion(
    task,
    pred_motion: Motion,
    *,
    hemisphere: str = "none",
    quat_space: str = "global",
    hierarchy_ratio: float = 0.5,
    sign_continuity: bool = True,
    l2p_mean: Optional[np.ndarray] = None,
    l2p_std: Optional[np.ndarray] = None,
    std_floor_ratio: float = 1e-3,
    npss_sequences: str = "gaps",
    height: Optional[float] = None,
    up_axis: int = 1,
) -> dict:
    """All metrics of `pred_motion` against the task's ground truth, on the generated frames only.

    Conventions (echoed in the result's "conventions" entry):
    - sign_continuity: make both motions' local quaternions sign-continuous along time before FK
      (LaFAN1's data preparation; frame 0 anchored as `_anchored` says, so no sign flip or Euler
      re-wrap of either motion changes a number); no alignment happens at LaFAN1 scoring time.
    - l2p_mean/l2p_std: LaFAN1 z-score stats (J*3 vectors). Default: computed from the ground truth's
      known frames (context + keyframes) of this task, with any std below std_floor_ratio * height
      raised to that floor (a constant coordinate would otherwise divide by zero).
    - npss_sequences: "gaps" (each keyframe gap is one sequence, like a LaFAN1 transition) or "all"
      (the generated frames concatenated into one sequence).
    - hemisphere / quat_space / hierarchy_ratio: the per-joint family's sign policy, global or local
      quaternions, and the HL2Q depth cut. time_continuity anchors each sequence at the last context frame.
    - height: the L2P_joint normaliser (default: `character_height`).
    """
    _check_conventions(hemisphere, quat_space, npss_sequences)
    _check_pred(task, pred_motion)
    sk = task.character.skeleton
    n = task.num_frames
    gen = task.generated_frames
    gl_loc, gt_glq, gt_pos = _prepared(sk, task.motion, n, sign_continuity)
    pr_loc, pr_glq, pr_pos = _prepared(sk, pred_motion, n, sign_continuity, gl_loc[0])
    h, h_src = character_height(task.character, up_axis) if height is None else (float(height), "given")

    # LaFAN1 family.
    out: dict = {"lafan1_l2q": l2q_lafan(pr_glq[gen], gt_glq[gen])}
    mean, std, stats_src, floored = _l2p_stats(gt_pos[task.known_frames], l2p_mean, l2p_std, std_floor_ratio * h)
    out["lafan1_l2p"] = l2p_lafan(pr_pos[gen], gt_pos[gen], mean, std)
    seqs = [np.arange(a + 1, b) for a, b in task.gaps()] if npss_sequences == "gaps" else [gen]
    J = sk.num_joints
    out["lafan1_npss"] = npss([pr_glq[s].reshape(len(s), J * 4) for s in seqs],
                              [gt_glq[s].reshape(len(s), J * 4) for s in seqs])

    # Per-joint family.
    pq, gq = (pr_glq, gt_glq) if quat_space == "global" else (pr_loc, gl_loc)
    H = hierarchy_joints(sk.parents, hierarchy_ratio)
    out.update(_per_joint_scores(task, pq, gq, pr_pos, gt_pos, hemisphere, H, h))
    out["num_scored_frames"] = int(len(gen))
    out["conventions"] = _conventions(task, sign_continuity, stats_src, std_floor_ratio * h, floored,
                                      npss_sequences, hemisphere, quat_space, hierarchy_ratio,
                                      [sk.names[j] for j in H], h, h_src)
    return out
