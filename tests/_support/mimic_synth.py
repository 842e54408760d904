"""Synthetic rigs, tasks and cameras for the mimic tests (no files, no renderer)."""

from __future__ import annotations

import numpy as np
import torch

from tests._support.render_synth import looking_at
from anymole_core.render.cameras import Camera
from anymole_core.rig.fk import fk_numpy
from tests._support.rotations import euler_to_quat
from anymole_core.rig.skeleton import Character, Motion, Skeleton
from anymole_core.task import make_task

# a small creature: root, spine, head, two arms (branching so rotations are observable), a tail
PARENTS = [-1, 0, 1, 1, 1, 0, 3, 4]
OFFSETS = [[0, 1.0, 0], [0, 0.4, 0], [0, 0.35, 0.05], [0.3, 0.2, 0], [-0.3, 0.2, 0], [0, -0.1, -0.4],
           [0.3, 0, 0.05], [-0.3, 0, 0.05]]


def skeleton() -> Skeleton:
    return Skeleton(names=tuple(f"j{i}" for i in range(len(PARENTS))), parents=np.array(PARENTS),
                    offsets=np.array(OFFSETS, float))


def true_motion(n_frames: int = 41, fps: float = 30.0, seed: int = 0, amp: float = 0.5) -> Motion:
    """Smooth sinusoidal joint angles and a drifting, bobbing root."""
    rng = np.random.default_rng(seed)
    sk = skeleton()
    J = sk.num_joints
    t = np.arange(n_frames) / fps
    freq = rng.uniform(0.5, 1.2, (J, 3))
    phase = rng.uniform(0, 2 * np.pi, (J, 3))
    ang = amp * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])
    ang[:, 0] *= 0.4
    q = euler_to_quat(torch.as_tensor(ang), "ZXY").numpy()
    tr = np.tile(sk.offsets[None], (n_frames, 1, 1))
    tr[:, 0, 0] = 0.6 * t
    tr[:, 0, 1] = 1.0 + 0.05 * np.sin(2 * np.pi * 2 * t)
    return Motion(q, tr, fps, "synthetic")


def character(objects: bool = False) -> Character:
    return Character(skeleton(), name="synthetic", objects=objects)


def task(n_frames: int = 41, n_context: int = 11, keyframes=(20, 30, 40), motion=None, objects=False):
    m = motion if motion is not None else true_motion(n_frames)
    return make_task(character(objects), m, n_context=n_context, keyframes=list(keyframes))


def camera(width: int = 208, height: int = 128) -> Camera:
    return looking_at((0.3, 1.2, 6.0), (0.3, 1.2, 0.0), width=width, height=height, fov_y=40.0,
                             near=0.1, far=30.0)


def video_times(task, fps: float = 15.0) -> np.ndarray:
    """Video frames at `fps` from the context's last frame to the last keyframe."""
    t0, t1 = (task.n_context - 1) / task.fps, task.end_frame / task.fps
    n = int(round((t1 - t0) * fps)) + 1
    return t0 + np.arange(n) / fps


def projected_targets(task, times: np.ndarray, cam: Camera, motion=None) -> torch.Tensor:
    """Exact estimator output for the true motion at the given times: (x_px, y_px, ndc_depth)."""
    from anymole_core.rig.resample import sample_motion

    m = sample_motion(motion if motion is not None else task.motion, times)
    pos, _ = fk_numpy(task.character.skeleton, m)
    xy, d = cam.project(torch.as_tensor(pos))
    return torch.cat([xy, d[..., None]], -1)


def true_batch(cfg, offset_px: float = 0.0):
    """A Problem on the synthetic creature and a 2-frame Batch at true poses (frames 22 and 25), the
    targets their exact projections moved by offset_px in x: (task, camera, problem, batch)."""
    from anymole_core.mimic.fixed import FixedStep
    from anymole_core.mimic.problem import Batch, Problem

    tk, cam = task(), camera()
    d = torch.float64
    prob = Problem(tk, cam, cfg, None, float(cam.height), tk.character.skeleton.size(), d)
    frames = [22, 25]
    q = torch.tensor(tk.motion.rotations[frames], dtype=d)
    tr = torch.tensor(tk.motion.translations[frames], dtype=d)
    xy, dz = cam.project(torch.tensor(fk_numpy(tk.character.skeleton, tk.motion)[0][frames]))
    targets = torch.cat([xy, dz[..., None]], -1)
    targets[..., 0] += offset_px
    root = tr[:, prob.roots]
    weights = FixedStep(torch.ones(2, dtype=d), prob.size)
    return tk, cam, prob, Batch(q, root, root.clone(), tr, targets, None, weights, q.clone())


def measured_weights(b, reading: float = 1.0, root: float = 1.0, rotation: float = 1.0, free: float = 1.0,
                     pose=None):
    """MeasuredStep for batch b with every standard deviation the given constant (prior targets: b's
    targets, prior sigma 1)."""
    from anymole_core.mimic.measured import MeasuredStep

    n, k = b.targets.shape[:2]
    d = torch.float64
    nj, nr = b.q_init.shape[1], b.root_init.shape[1]

    def full(shape, v):
        return torch.full(shape, float(v), dtype=d)

    return MeasuredStep(full((n, k, 3), reading), b.targets.clone(), full((n, k, 3), 1.0), full((n, nr, 3), root),
                        full((n, nj), rotation), full((n, nj), free), None if pose is None else full((n, nj), pose))
