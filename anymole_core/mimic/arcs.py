"""Which way a root turns between two keyframes: the short arc or the long one, as the video shows.

The keyframe slerp takes the shortest arc, which is only a convention: two keyframes whose headings
differ by 180 degrees (half a spin) are as well joined by turning left as right, and a character that
spins 240 degrees between them turns the long way. Every other part of the lifting starts from the
interpolation (each frame's start carried along it, the keypoint prior around its keypoints, the
unseen rotation parts' reference), so an interpolation that turns the wrong way holds the fit on
the wrong side: half a turn off in the middle of the gap, where the readings are then many of their
standard deviations away and the robust joint term no longer pulls.

Both arcs interpolate the same keyframes, so the choice is the video's: per gap and root, the arc
whose keypoints (the rest of the pose on its slerp) agree better with the gap's readings, on the
joint term's own robust cost (Cauchy at `joint_robust` standard deviations of the readings). The long
arc of one root at a time, the others on the short arc: a character's roots are separate bodies (two
bouncing balls) whose keypoints do not overlap. Only a root whose whole rotation the joints show
(children in more than one direction, `rig.markers.free_axes` kind 0) is chosen for: the two arcs of
a root with one child (a tentacle's base) differ in the twist about that bone as much as in what is
seen, and the readings would pick an arc for its visible part and take along a twist nothing
supports.

The short arc is the default, and the long one is taken only when the readings leave no doubt, on
two counts. (1) Its cost must be lower by more than the comparison's own spread: the standard
error of the summed per-frame differences (sqrt(n) times their standard deviation over the gap's
n frames), so an arc that wins by what reading noise alone moves the sum is not taken. (2) The
readings' depth, the one part of them that tells a body from its mirror image, must not favour the
short arc beyond its own spread (the same test on the depth channel's cost alone). A body seen
from behind and read as if seen from the front (left and right swapped) projects like the body
turned half a turn, which is where the long arc of a small turn is in the middle of the gap; only
the joints' depths, i.e. their 3D positions, show which of the two it is.
Nothing here is a tuned constant: the readings' standard deviations are the ones the joint term
uses, the margin is the score's own spread, and a tie keeps the short arc.
"""

from __future__ import annotations

import torch

from ..rig.rotations import quat_dot, slerp
from .confidence import reading_z
from .terms import robust_loss

Tensor = torch.Tensor

SAME_ROTATION = 1e-9  # |dot| above 1 - this: the keyframes agree, and the long arc (a full spin) has no axis


def far_end(q0: Tensor, q1: Tensor) -> Tensor:
    """q1 or -q1 (the same rotation), whichever lies in the other hemisphere from q0: the long arc's end."""
    return -q1 if float(quat_dot(q0, q1)) >= 0 else q1


def long_arc(q0: Tensor, q1: Tensor, s: Tensor) -> Tensor:
    """[n,4] the slerp from q0 [4] to q1 [4] the long way round, at gap times s [n], sign-continuous
    from q0 to far_end(q0, q1)."""
    end = far_end(q0, q1)
    return slerp(q0.expand(len(s), 4), end.expand(len(s), 4), s[:, None], shortest=False)


def reading_costs(prob, q: Tensor, t: Tensor, targets: Tensor, sigma: Tensor) -> tuple[Tensor, Tensor]:
    """([n], [n]) per frame: the joint term's robust cost (terms.robust_loss at joint_robust, summed
    over keypoints) of the poses q [n,J,4], t [n,J,3] against readings targets [n,K,3] (depth in NDC)
    with sigma [n,K,3], and the same cost of the depth channel alone."""
    z = reading_z(prob, q, t, targets, sigma)
    c = prob.settings.joint_robust
    return robust_loss(z.pow(2).sum(-1), c).sum(-1), robust_loss(z[..., 2].pow(2), c).sum(-1)


def beats(per_frame: Tensor, base_frames: Tensor) -> bool:
    """Whether costs per_frame [n] are lower than base_frames [n] by more than the standard error of
    the sum of their differences (sqrt(n) x their standard deviation): never with one frame."""
    d = per_frame - base_frames
    if len(d) < 2:
        return False
    return bool(d.sum() < -(len(d) ** 0.5) * d.std())


def choose_arcs(prob, curve, targets: Tensor, sigma: Tensor) -> list[int]:
    """Put each root of the gap `curve` on the arc its readings favour beyond doubt (module doc; in
    place: the interpolation iq, the start q and the free reference qref). targets / sigma [N,K,3]:
    every video frame's readings and their standard deviations. Returns the roots turned the long way."""
    idx = torch.as_tensor(curve.idx)
    tg, sg = targets[idx], sigma[idx]
    inner = slice(1, curve.n + 1)
    base, base_depth = reading_costs(prob, curve.iq[inner], curve.t[inner], tg, sg)
    turned = []
    for r in prob.roots:
        if int(prob.free_kind[r]) != 0:
            continue
        q0, q1 = curve.iq[0, r], curve.iq[-1, r]
        if float(quat_dot(q0, q1).abs()) > 1.0 - SAME_ROTATION:
            continue
        alt = curve.iq.clone()
        alt[inner, r] = long_arc(q0, q1, curve.s[inner]).to(alt)
        alt[-1, r] = far_end(q0, q1)
        cost, depth = reading_costs(prob, alt[inner], curve.t[inner], tg, sg)
        if beats(cost, base) and not beats(base_depth, depth):
            curve.iq, base, base_depth = alt, cost, depth
            turned.append(r)
    if turned:
        curve.q, curve.qref = curve.iq.clone(), curve.iq.clone()
    return turned
