"""The typed state of the mimicking optimisation: the fixed problem, one step's batch of frames, a
gap's sample curve, and a pose being evaluated.

- `Problem`: what never changes during a run (rig, camera, settings, renderer, units, the rules of
  which rotation parts no joint shows); frozen.
- `Batch`: everything one optimisation step needs for its B frames, its standard deviations as the
  run's weighting hands them out (mimic/weighting.py: the one owner of every standard deviation).
- `GapCurve`: one gap's samples at the video's times (index 0 = the left keyframe, n + 1 = the right
  one), the keyframe interpolation at those times, and the two sweep frontiers.
- `Pose`: rotations, translations and roots of B frames, with the keypoints' projections computed
  once however many terms read them.
"""

from __future__ import annotations

import copy
import enum
from dataclasses import dataclass, field, fields, is_dataclass, replace
from functools import cached_property
from typing import Any, Callable, Optional, Protocol

import numpy as np
import torch

from ..rig.fk import forward_kinematics
from ..rig.fk_tangents import forward_kinematics_tangents
from ..rig.markers import Markers, free_axes, keypoints
from ..rig.rotations import quat_conjugate, quat_mul, quat_normalise, slerp
from ..task import Task
from .settings import MimicSettings

Tensor = torch.Tensor

#: renderer(rotations [B,J,4], translations [B,J,3]) -> RGB [B,H,W,3] in 0..1, differentiable.
Renderer = Callable[[Tensor, Tensor], Tensor]


class Side(enum.IntEnum):
    """Where a frame of a step starts from: its left neighbour, its right one, or both (the middle)."""

    LEFT = 0
    RIGHT = 1
    MIDDLE = 2


class StepWeights(Protocol):
    """The standard deviations of one step's B frames as the terms read them (mimic/weighting.py). A
    dataclass whose tensors are all per frame ([B,...]; anything else is not), so `Batch.frames_at` can cut
    it."""

    prior_targets: Optional[Tensor]  # [B,K,3] the keypoint prior's targets (x_px, y_px, ndc); None: no prior

    def provides(self, sigma: Optional[str]) -> bool:
        """Whether a term dividing by `sigma` (None: by nothing) can be weighed here."""

    def whiten(self, sigma: Optional[str], r: Tensor) -> Tensor:
        """A term's residual r [B,G,C] over its standard deviation `sigma`."""

    def count(self, r: Tensor, per_group: bool) -> int:
        """The number a term's summed (robust) squares are divided by."""


@dataclass(frozen=True, eq=False)
class Batch:
    """Everything one optimisation step needs, for B frames."""

    q_init: Tensor        # [B,J,4] start (and rotation-term target)
    root_init: Tensor     # [B,R,3]
    root_interp: Tensor   # [B,R,3] lerp of the gap's keyframe roots
    translations: Tensor  # [B,J,3] non-root local translations (roots overwritten)
    targets: Tensor       # [B,K,3] estimator (x_px, y_px, ndc_depth)
    frames: Optional[Tensor]  # [B,H,W,3] video frames (image term)
    weights: StepWeights  # the frames' standard deviations (mimic/weighting.py)
    q_ref: Optional[Tensor] = None  # [B,J,4] reference of the free-DOF prior (keyframe slerp or context pose)
    pose_ref: Optional[Tensor] = None  # [B,J,4] the context term's own reference where it is not q_ref
    context: bool = False  # the references are retrieved context poses: the w_context term applies

    def frames_at(self, idx: Tensor) -> "Batch":
        """The batch of frames idx only (every tensor of a batch and of its weights is per frame): each
        frame's objective is its own, so its terms read the same on these frames as in the whole batch (to
        float rounding: a batched product may round another way at another batch size)."""
        return _frames_at(self, idx)


def _frames_at(obj, idx: Tensor):
    cut = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        cut[f.name] = v[idx] if isinstance(v, Tensor) else _frames_at(v, idx) if is_dataclass(v) else v
    return replace(obj, **cut)


@dataclass(frozen=True, init=False, eq=False)
class Problem:
    """The fixed parts of the objective: rig, camera, settings, units. Never changes during a run."""

    markers: Markers
    parents: np.ndarray
    roots: list[int]
    scales: Tensor         # [J,3] rest scales
    camera: Any
    settings: MimicSettings
    renderer: Optional[Renderer]
    h: float               # image height (px)
    size: float            # the character's length scale
    dtype: torch.dtype
    rotate: bool           # joints rotate (not a scene of rigid objects)
    free_kind: Tensor      # [J] rig.markers.free_axes kinds
    nonroot: Tensor        # [J] bool
    free_child: Tensor     # [J] the child whose bone is each joint's twist axis
    root_onehot: Tensor    # [J,R]
    tangent_fk: bool       # FK with closed-form forward-mode tangents (for_jacobians)

    def __init__(self, task: Task, camera, settings: MimicSettings, renderer: Optional[Renderer],
                 image_height: float, size: float, dtype, markers: Optional[Markers] = None):
        sk = task.character.skeleton
        kind, child = free_axes(sk.parents, sk.offsets, sk.rest_scales)
        roots = list(sk.roots)
        onehot = torch.zeros(sk.num_joints, len(roots), dtype=dtype)
        for i, r in enumerate(roots):
            onehot[r, i] = 1.0
        values = dict(markers=markers if markers is not None else Markers.none(), parents=sk.parents, roots=roots,
                      scales=torch.tensor(sk.rest_scales, dtype=dtype), camera=camera, settings=settings,
                      renderer=renderer, h=float(image_height), size=float(size), dtype=dtype,
                      rotate=not task.character.objects, free_kind=torch.as_tensor(kind),
                      nonroot=torch.as_tensor(np.asarray(sk.parents) >= 0),
                      free_child=torch.as_tensor(np.where(child >= 0, child, 0)), root_onehot=onehot,
                      tangent_fk=False)
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def bone_axes(self, translations: Tensor) -> Tensor:
        """[B,J,3] unit twist axes (child local translation x the joint's rest scale)."""
        v = translations[:, self.free_child] * self.scales.to(translations)[None]
        return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def for_jacobians(self) -> "Problem":
        """This problem with FK's closed-form forward-mode tangents (rig/fk_tangents.py): the same values,
        and Jacobian columns by torch.func.jvp at a cost that does not grow with the rig's depth; no
        reverse mode."""
        p = copy.copy(self)
        object.__setattr__(p, "tangent_fk", True)
        return p

    def keypoints(self, q: Tensor, tr: Tensor) -> Tensor:
        """[B,J+M,3] world joints then markers."""
        fk = (forward_kinematics_tangents if self.tangent_fk else forward_kinematics)(self.parents, q, tr,
                                                                                       self.scales)
        return keypoints(fk.positions, fk.linear, self.markers)

    def pose(self, q: Tensor, root: Tensor, b: Batch) -> "Pose":
        """The pose with rotations q and roots `root` (no in-place writes: forward-mode AD runs through it)."""
        onehot = self.root_onehot.to(root)  # [J,R]
        keep = 1.0 - onehot.sum(-1)  # [J]
        tr = b.translations.to(root) * keep[None, :, None] + torch.einsum("jr,brc->bjc", onehot, root)
        return Pose(self, q, tr, root)


@dataclass
class Pose:
    """B frames' rotations [B,J,4], local translations [B,J,3] (roots included) and roots [B,R,3]."""

    prob: Problem
    q: Tensor
    tr: Tensor
    root: Tensor

    @cached_property
    def projected(self) -> tuple[Tensor, Tensor]:
        """(xy [B,K,2] pixels, ndc depth [B,K]) of the keypoints in the problem's camera."""
        xy, depth = self.prob.camera.project(self.prob.keypoints(self.q, self.tr))
        return xy.to(self.q.dtype), depth.to(self.q.dtype)


def gap_schedule(n: int, f: int = 1) -> list[list[tuple[int, Side]]]:
    """Steps for n interior samples: each step a list of (sample index, side). Left frames of a step
    start from the last optimised left sample (or the left keyframe), right ones likewise; a single
    leftover sample in the middle starts from a blend of both sides."""
    steps: list[list[tuple[int, Side]]] = []
    lo, hi = 0, n - 1
    while lo <= hi:
        m = hi - lo + 1
        if m == 1:
            steps.append([(lo, Side.MIDDLE)])
            break
        k = min(f, m // 2)
        steps.append([(lo + i, Side.LEFT) for i in range(k)] + [(hi - i, Side.RIGHT) for i in range(k)])
        lo, hi = lo + k, hi - k
    return steps


@dataclass
class GapCurve:
    """One gap (a, b): samples at its video frames' times (position 0 = keyframe a, n + 1 = keyframe b)."""

    a: int
    b: int
    idx: np.ndarray       # [n] video frame indices, sorted by time
    q: Tensor             # [n+2,J,4] sample rotations (interior ones written by the sweep)
    t: Tensor             # [n+2,J,3] sample local translations
    iq: Tensor            # [n+2,J,4] keyframe slerp at the samples' times
    ir: Tensor            # [n+2,R,3] keyframe lerp of the roots at the samples' times
    qref: Tensor          # [n+2,J,4] the free-DOF prior's reference
    s: Tensor             # [n+2] times in the gap, 0 .. 1
    pose_ref: Optional[Tensor] = None  # [n+2,J,4] second sweep: the context term's own reference (measured)
    steps: list = field(default_factory=list)
    left: int = 0
    right: int = 0

    @property
    def n(self) -> int:
        return len(self.idx)

    def reset(self) -> None:
        """Back to the state before the first step: frontiers at the keyframes."""
        self.left, self.right = 0, self.n + 1

    def advance(self, k: int) -> None:
        """Move each side's frontier past the samples step k optimised."""
        if k < len(self.steps):
            for i, side in self.steps[k]:
                if side == Side.LEFT:
                    self.left = max(self.left, i + 1)
                elif side == Side.RIGHT:
                    self.right = min(self.right, i + 1)

    def carried(self, src: int, pos: int, roots: list[int], mode: str) -> tuple[Tensor, Tensor]:
        """Start of sample `pos` from the optimised sample `src`: a copy ("neighbour", the paper), or the
        neighbour carried along the keyframe interpolation ("carry": q_src * I_src^-1 * I_pos and
        root_src + (I_pos - I_src)), so what the video cannot see follows the interpolation."""
        q, r = self.q[src], self.t[src, roots]
        if mode == "neighbour" or src == pos:
            return q, r
        qi = quat_mul(quat_mul(q, quat_conjugate(self.iq[src])), self.iq[pos])
        return quat_normalise(qi), r + (self.ir[pos] - self.ir[src])

    def start(self, pos: int, side: Side, roots: list[int], settings: MimicSettings) -> tuple[Tensor, Tensor]:
        """(q [J,4], roots [R,3]) a step starts sample `pos` from."""
        if side == Side.LEFT:
            return self.carried(self.left, pos, roots, settings.init)
        if side == Side.RIGHT:
            return self.carried(self.right, pos, roots, settings.init)
        w = settings.middle_slerp
        ql, rl = self.carried(self.left, pos, roots, settings.init)
        qr, rr = self.carried(self.right, pos, roots, settings.init)
        return slerp(ql, qr, w), (1 - w) * rl + w * rr
