"""The evaluation set of the oracle benchmark: characters and motions the lifting was never tuned on.

Every case has the paper's layout (61 context frames, a keyframe every 30 frames, 30 fps):
- the four bundled samples (Fox Walk looped, spider, snake, bird), the Fox's near-static Survey and
  its Run (looped);
- the CMU walk (../shared/assets/bvh, 120 fps, 2.2 s): one gait cycle cut out at 30 fps and looped;
- SimpleSkin (../shared/assets/gltf): a two-joint skinned strip;
- four procedurally generated creatures, each with a near-static idle (breathing-like moves of a
  few degrees) and a locomotion or dance with turns: a centipede (14 legs, 56 joints), a long-necked
  quadruped (32 joints), a long-armed two-armed humanoid (21 joints) and a tentacle (9 joints);
- roots that turn (kind 'turn'): the shared Mixamo character's skeleton (65 joints, fingers included,
  read through the pack's FBX loader) walking a full circle over ten gaps, generated at 60 fps and read
  at 30, and the generated humanoid spinning on the spot through 450 degrees over six gaps.

The creatures are written as BVH files (bone meshes come from formats/bone_mesh.py when loaded), so
any of them runs through the shipped workflow:

    python -m benchmarks.characters --write benchmarks/.cache/characters
    anymole run workflows/anymole_oracle.json --set 1.path=benchmarks/.cache/characters/centipede_walk.bvh

`Case.overrides(path)` gives the workflow overrides of a case, addressed by node role (LoadCharacter,
DefineTask: tests/_support/roles.py gives them a workflow's node ids).
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from anymole_core.formats.bvh import write_bvh  # noqa: E402
from anymole_core.rig.rotations import axis_angle_to_quat, quat_mul  # noqa: E402
from anymole_core.rig.skeleton import Motion, Skeleton  # noqa: E402

FPS = 30.0
FRAMES = 181  # 6 s: context 0..60, keyframes 90, 120, 150, 180
SHARED = Path(os.environ.get("ANYMOLE_SHARED", ROOT.parent / "shared")) / "assets"
DEFAULT_DIR = ROOT / "benchmarks" / ".cache" / "characters"


# --- building skeletons and motions --------------------------------------------------------------

class Rig:
    """A skeleton under construction: joints by name, parents before children."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[tuple[float, float, float]] = []

    def add(self, name: str, parent: Optional[str], offset) -> str:
        self.names.append(name)
        self.parents.append(-1 if parent is None else self.names.index(parent))
        self.offsets.append(tuple(float(x) for x in offset))
        return name

    def chain(self, parent: str, links) -> str:
        """Joints (name, offset) each the child of the previous, from `parent`; returns the last name."""
        for name, offset in links:
            parent = self.add(name, parent, offset)
        return parent

    def skeleton(self) -> Skeleton:
        return Skeleton(names=tuple(self.names), parents=np.array(self.parents), offsets=np.array(self.offsets))

    def index(self, name: str) -> int:
        return self.names.index(name)


def _axis_quat(axis: int, angle: np.ndarray) -> torch.Tensor:
    aa = torch.zeros(len(angle), 3, dtype=torch.float64)
    aa[:, axis] = torch.as_tensor(angle, dtype=torch.float64)
    return axis_angle_to_quat(aa)


class Poser:
    """Per-joint yaw (Y), pitch (X) and roll (Z) curves in radians, root position; -> Motion."""

    def __init__(self, rig: Rig, n: int = FRAMES, fps: float = FPS):
        self.rig, self.n, self.fps = rig, n, fps
        self.t = np.arange(n) / fps
        j = len(rig.names)
        self.ang = np.zeros((n, j, 3))  # yaw, pitch, roll
        self.root = np.tile(np.asarray(rig.offsets[0]), (n, 1))

    def turn(self, name: str, yaw=0.0, pitch=0.0, roll=0.0) -> None:
        j = self.rig.index(name)
        self.ang[:, j, 0] += yaw
        self.ang[:, j, 1] += pitch
        self.ang[:, j, 2] += roll

    def motion(self, name: str) -> Motion:
        n, j = self.ang.shape[:2]
        a = torch.as_tensor(self.ang.reshape(-1, 3))
        q = quat_mul(quat_mul(_axis_quat(1, a[:, 0]), _axis_quat(0, a[:, 1])), _axis_quat(2, a[:, 2]))
        tr = np.tile(np.asarray(self.rig.offsets, np.float64)[None], (n, 1, 1))
        tr[:, 0] = self.root
        return Motion(q.reshape(n, j, 4).numpy(), tr, self.fps, name)


def creature(rig: Rig, pose, kind: str, name: str) -> tuple[Skeleton, Motion]:
    """A generated creature's skeleton and motion: pose(poser, times, kind) writes the angle curves."""
    p = Poser(rig)
    pose(p, p.t, kind)
    return rig.skeleton(), p.motion(f"{name} {kind}")


def smoothstep(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    x = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def travel(p: Poser, speed: np.ndarray, heading: np.ndarray) -> None:
    """Root moves `speed` (units/s, per frame) along `heading` (yaw, per frame); the root yaws with it."""
    step = speed / p.fps
    p.root[:, 0] += np.cumsum(step * np.sin(heading)) - step[0] * np.sin(heading[0])
    p.root[:, 2] += np.cumsum(step * np.cos(heading)) - step[0] * np.cos(heading[0])
    p.ang[:, 0, 0] += heading


def breathe(t: np.ndarray, period: float, amp: float, phase: float = 0.0) -> np.ndarray:
    return amp * np.sin(2 * np.pi * t / period + phase)


# --- the creatures ---------------------------------------------------------------------------------

SEGMENTS, LEG_SEGMENTS = 9, 7  # centipede: body segments, of which 1..7 carry a pair of legs


def centipede_rig() -> Rig:
    r = Rig()
    r.add("Seg0", None, (0, 0.22, 0))
    for i in range(1, SEGMENTS):
        r.add(f"Seg{i}", f"Seg{i - 1}", (0, 0, -0.16))
    r.add("Head", "Seg0", (0, 0.02, 0.14))
    for s, x in (("L", 1), ("R", -1)):
        r.add(f"Antenna1.{s}", "Head", (0.04 * x, 0.03, 0.06))
        r.add(f"Antenna2.{s}", f"Antenna1.{s}", (0.08 * x, 0.05, 0.12))
        for i in range(1, LEG_SEGMENTS + 1):
            r.add(f"Coxa{i}.{s}", f"Seg{i}", (0.06 * x, 0, 0))
            r.add(f"Knee{i}.{s}", f"Coxa{i}.{s}", (0.12 * x, 0.06, 0))
            r.add(f"Foot{i}.{s}", f"Knee{i}.{s}", (0.06 * x, -0.28, 0))
    return r


def _centipede_motion(p: "Poser", t: np.ndarray, kind: str) -> None:
    if kind == "walk":
        w = 2 * np.pi * 1.6  # gait frequency
        heading = 0.4 * np.sin(2 * np.pi * t / 6.0) + 1.6 * smoothstep(t, 2.4, 4.6)  # turns ~90 deg after the context
        travel(p, 0.45 + 0.15 * smoothstep(t, 3.0, 5.0), heading)
        for i in range(1, SEGMENTS):
            p.turn(f"Seg{i}", yaw=0.12 * np.sin(w * t - 0.7 * i))
        for s, sign in (("L", 1), ("R", -1)):
            for i in range(1, LEG_SEGMENTS + 1):
                ph = w * t - 0.9 * i + (0 if s == "L" else np.pi)
                p.turn(f"Coxa{i}.{s}", yaw=0.45 * np.sin(ph), roll=sign * 0.25 * np.maximum(0, np.cos(ph)))
                p.turn(f"Knee{i}.{s}", roll=-sign * 0.3 * np.maximum(0, np.cos(ph)))
            p.turn(f"Antenna1.{s}", yaw=sign * 0.3 * np.sin(2 * np.pi * 0.7 * t), pitch=0.2 * np.sin(2 * np.pi * 0.5 * t))
    else:  # idle: breathing segments, antennae feeling slowly, a leg that shifts
        p.root[:, 1] += breathe(t, 3.1, 0.004)
        for i in range(1, SEGMENTS):
            p.turn(f"Seg{i}", pitch=breathe(t, 3.1, 0.02, 0.3 * i), yaw=breathe(t, 5.3, 0.015, 0.5 * i))
        for s, sign in (("L", 1), ("R", -1)):
            p.turn(f"Antenna1.{s}", yaw=sign * breathe(t, 2.3, 0.08), pitch=breathe(t, 3.7, 0.05, sign))
            p.turn(f"Coxa3.{s}", yaw=0.06 * smoothstep(t, 3.5, 4.2) * sign)


def quadruped_rig() -> Rig:
    r = Rig()
    r.add("Pelvis", None, (0, 1.5, 0))
    r.chain("Pelvis", [("Spine1", (0, 0.05, 0.35)), ("Spine2", (0, 0.05, 0.35)), ("Spine3", (0, 0.05, 0.3))]
            + [(f"Neck{i}", (0, 0.3, 0.12)) for i in range(1, 7)] + [("Head", (0, 0.12, 0.15)), ("Jaw", (0, -0.05, 0.3))])
    r.chain("Pelvis", [(f"Tail{i}", (0, -0.06, -0.22)) for i in range(1, 5)])
    for s, x in (("L", 1), ("R", -1)):
        for pre, parent in (("Front", "Spine3"), ("Hind", "Pelvis")):
            r.chain(parent, [(f"{pre}Upper.{s}", (0.22 * x, -0.1, 0)), (f"{pre}Lower.{s}", (0, -0.6, 0.03)),
                             (f"{pre}Foot.{s}", (0, -0.65, -0.03)), (f"{pre}Toe.{s}", (0, -0.05, 0.12))])
    return r


def _quadruped_motion(p: "Poser", t: np.ndarray, kind: str) -> None:
    if kind == "walk":
        w = 2 * np.pi * 0.9
        heading = -2.0 * smoothstep(t, 2.3, 5.5)  # a wide turn of ~115 deg after the context
        travel(p, 1.1 * np.ones_like(t), heading)
        p.root[:, 1] += 0.03 * np.sin(2 * w * t)
        for leg, ph0 in (("FrontUpper.L", 0.0), ("HindUpper.R", 0.25), ("FrontUpper.R", 0.5), ("HindUpper.L", 0.75)):
            ph = w * t - 2 * np.pi * ph0
            p.turn(leg, pitch=0.45 * np.sin(ph))
            p.turn(leg.replace("Upper", "Lower"), pitch=-0.5 * np.maximum(0, np.sin(ph + 1.2)))
            p.turn(leg.replace("Upper", "Foot"), pitch=0.3 * np.maximum(0, np.sin(ph + 2.0)))
        for i in range(1, 7):
            p.turn(f"Neck{i}", pitch=0.04 * np.sin(2 * w * t + 0.3 * i), yaw=-0.05 * smoothstep(t, 2.3, 5.5))
        for i in range(1, 5):
            p.turn(f"Tail{i}", yaw=0.15 * np.sin(w * t - 0.5 * i))
    else:  # idle: breathing, the long neck looking slowly round, a tail sway, weight shift
        p.root[:, 1] += breathe(t, 3.6, 0.004)
        p.root[:, 0] += 0.01 * smoothstep(t, 2.5, 4.5)
        for i in range(1, 4):
            p.turn(f"Spine{i}", pitch=breathe(t, 3.6, 0.012))
        for i in range(1, 7):
            p.turn(f"Neck{i}", yaw=breathe(t, 7.0, 0.025), pitch=breathe(t, 4.5, 0.01, 0.4 * i))
        for i in range(1, 5):
            p.turn(f"Tail{i}", yaw=breathe(t, 2.8, 0.05, 0.6 * i))
        p.turn("Jaw", pitch=0.05 * np.maximum(0, np.sin(2 * np.pi * t / 2.2)))


def humanoid_rig() -> Rig:
    r = Rig()
    r.add("Hips", None, (0, 0.8, 0))
    r.chain("Hips", [("Spine", (0, 0.2, 0)), ("Chest", (0, 0.25, 0)), ("Neck", (0, 0.2, 0)), ("Head", (0, 0.2, 0.03))])
    for s, x in (("Left", 1), ("Right", -1)):
        r.chain("Chest", [(f"{s}Clavicle", (0.08 * x, 0.15, 0)), (f"{s}UpperArm", (0.2 * x, 0, 0)),
                          (f"{s}ForeArm", (0.42 * x, 0, 0)), (f"{s}Hand", (0.4 * x, 0, 0))])  # long arms
        r.chain("Hips", [(f"{s}UpLeg", (0.12 * x, -0.05, 0)), (f"{s}Leg", (0, -0.35, 0)),
                         (f"{s}Foot", (0, -0.35, 0)), (f"{s}Toe", (0, -0.05, 0.12))])  # short legs
    return r


def _humanoid_motion(p: "Poser", t: np.ndarray, kind: str) -> None:
    if kind == "dance":
        w = 2 * np.pi * 1.0
        spin = 2 * np.pi * smoothstep(t, 2.2, 3.8) - 1.5 * smoothstep(t, 4.4, 5.6)  # a spin, then a half turn back
        travel(p, 0.3 * np.ones_like(t), spin)
        p.root[:, 1] += 0.04 * np.abs(np.sin(w * t))
        p.turn("Hips", roll=0.1 * np.sin(w * t))
        p.turn("Chest", yaw=0.2 * np.sin(w * t), roll=-0.08 * np.sin(w * t))
        for s, sign in (("Left", 1), ("Right", -1)):
            ph = w * t + (0 if s == "Left" else np.pi)
            p.turn(f"{s}UpperArm", roll=sign * (0.9 + 0.6 * np.sin(ph)), yaw=0.5 * np.sin(0.5 * ph))
            p.turn(f"{s}ForeArm", yaw=sign * 0.6 * (1 + np.sin(ph + 1.0)))
            p.turn(f"{s}UpLeg", pitch=-0.5 * np.maximum(0, np.sin(ph)))
            p.turn(f"{s}Leg", pitch=0.8 * np.maximum(0, np.sin(ph)))
        p.turn("Head", yaw=0.3 * np.sin(0.5 * w * t))
    else:  # idle: breathing chest, weight shift between the legs, hanging arms swaying a little
        p.root[:, 1] += breathe(t, 3.2, 0.003)
        p.root[:, 0] += 0.015 * np.sin(2 * np.pi * t / 5.5)
        p.turn("Chest", pitch=breathe(t, 3.2, 0.02))
        p.turn("Head", yaw=breathe(t, 6.0, 0.06), pitch=breathe(t, 4.4, 0.02))
        for s, sign in (("Left", 1), ("Right", -1)):
            p.turn(f"{s}UpperArm", roll=-sign * (1.3 + breathe(t, 3.2, 0.02)), pitch=breathe(t, 4.0, 0.03, sign))
            p.turn(f"{s}ForeArm", yaw=-sign * 0.15)
            p.turn(f"{s}UpLeg", roll=sign * 0.02 * np.sin(2 * np.pi * t / 5.5))


TENTACLE_JOINTS = 9


def tentacle_rig() -> Rig:
    r = Rig()
    r.add("Base", None, (0, 0.05, 0))
    for i in range(1, TENTACLE_JOINTS):
        r.add(f"Seg{i}", "Base" if i == 1 else f"Seg{i - 1}", (0, 0.32 * 0.9 ** i, 0))
    return r


def _tentacle_motion(p: "Poser", t: np.ndarray, kind: str) -> None:
    if kind == "dance":
        p.turn("Base", yaw=0.8 * np.sin(2 * np.pi * t / 4.0) + 2.5 * smoothstep(t, 2.2, 5.0))  # the base turns round
        for i in range(1, TENTACLE_JOINTS):
            p.turn(f"Seg{i}", roll=0.35 * np.sin(2 * np.pi * 0.8 * t - 0.6 * i),
                   pitch=0.25 * np.sin(2 * np.pi * 0.55 * t - 0.8 * i + 1.0) * smoothstep(t, 1.0, 3.0))
    else:  # idle: a slow small sway
        for i in range(1, TENTACLE_JOINTS):
            p.turn(f"Seg{i}", roll=breathe(t, 4.0, 0.03, -0.4 * i), pitch=breathe(t, 5.7, 0.02, -0.3 * i))


CREATURES = {"centipede": (centipede_rig, _centipede_motion), "quadruped": (quadruped_rig, _quadruped_motion),
             "humanoid": (humanoid_rig, _humanoid_motion), "tentacle": (tentacle_rig, _tentacle_motion)}


def generated(name: str, kind: str) -> tuple[Skeleton, Motion]:
    """A generated creature (CREATURES) in one of its motions (idle, walk or dance)."""
    rig, pose = CREATURES[name]
    return creature(rig(), pose, kind, name)


# --- turning humanoids: a full circle over many gaps, a spin on the spot (issue 30) ------------------

CIRCLE_S, CIRCLE_FPS = 12.0, 60.0  # ten gaps after the context at 30 fps; written at 60 fps, read at 30
SPIN_FRAMES, SPIN_TURNS = 241, 1.25  # six gaps; 450 degrees, most of it inside them


def total_turn_deg(motion: Motion) -> float:
    """The root's heading change over the motion (degrees, unwrapped): the yaw of its forward axis."""
    from anymole_core.rig.rotations import quat_rotate

    q = torch.tensor(motion.rotations[:, 0], dtype=torch.float64)
    fwd = quat_rotate(q, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand(len(q), 3)).numpy()
    yaw = np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))
    return float(np.degrees(yaw[-1] - yaw[0]))


def rig_of(skeleton: Skeleton) -> Rig:
    r = Rig()
    r.names, r.parents, r.offsets = list(skeleton.names), [int(x) for x in skeleton.parents], \
        [tuple(float(x) for x in o) for o in skeleton.offsets]
    return r


def rest_aligned(skeleton: Skeleton, motion: Motion) -> Motion:
    """A Poser's motion (rotations about the body's axes: yaw Y, pitch X, roll Z, as on the generated
    rigs, whose rest rotations are the identity) on a rig with rest rotations: each joint's rotation is
    its rest rotation times the same rotation seen in the joint's rest frame, so the pose changes by it
    exactly as a generated rig's would."""
    from anymole_core.rig.fk import fk_numpy
    from anymole_core.rig.rotations import quat_conjugate, quat_normalise

    g = torch.tensor(fk_numpy(skeleton, skeleton.rest_pose())[1][0], dtype=torch.float64)  # [J,4]
    d = torch.tensor(motion.rotations, dtype=torch.float64)
    rest = torch.tensor(skeleton.rest_rotations, dtype=torch.float64)
    q = quat_mul(rest.expand_as(d), quat_mul(quat_conjugate(quat_normalise(g)).expand_as(d), quat_mul(d, g.expand_as(d))))
    return Motion(q.numpy(), motion.translations, motion.fps, motion.name)


def mixamo_skeleton() -> Skeleton:
    """The shared Mixamo character's skeleton (65 joints, fingers included) through the pack's loader."""
    from anymole_core.formats import load_character

    return load_character(SHARED / "fbx" / "mixamo_beta.fbx", clip="mixamo.com")[0].skeleton


def _mixamo_walk(p: Poser, hip: float, side_names: dict) -> None:
    """A walk whose heading turns steadily through one full circle over the clip (a circle of 1.5 hip
    heights' radius), arms hanging and swinging, fingers curling and uncurling."""
    t = p.t
    w = 2 * np.pi * 0.9  # one stride per leg every 1.1 s
    heading = 2 * np.pi * t / t[-1]
    travel(p, np.full_like(t, 2 * np.pi * 1.5 * hip / t[-1]), heading)
    p.root[:, 1] += 0.02 * hip * np.sin(2 * w * t)
    p.turn("mixamorig:Spine", yaw=0.08 * np.sin(w * t))
    p.turn("mixamorig:Head", yaw=0.15 * np.sin(2 * np.pi * t / 5.0))
    for s, sign in side_names.items():
        ph = w * t + (0 if s == "Left" else np.pi)
        p.turn(f"mixamorig:{s}UpLeg", pitch=0.45 * np.sin(ph))
        p.turn(f"mixamorig:{s}Leg", pitch=0.6 * np.maximum(0, np.sin(ph + 1.2)))
        p.turn(f"mixamorig:{s}Foot", pitch=-0.25 * np.maximum(0, np.sin(ph + 2.0)))
        p.turn(f"mixamorig:{s}Arm", roll=-sign * 1.25, pitch=-0.35 * np.sin(ph))
        p.turn(f"mixamorig:{s}ForeArm", yaw=-sign * (0.35 + 0.15 * np.sin(ph)))
        for k, finger in enumerate(("Thumb", "Index", "Middle", "Ring", "Pinky")):
            for seg in (1, 2, 3):
                curl = 0.3 + 0.25 * np.sin(2 * np.pi * 0.4 * t - 0.5 * k + sign)
                p.turn(f"mixamorig:{s}Hand{finger}{seg}", roll=-sign * curl)


def mixamo_circle_walk() -> tuple[Skeleton, Motion]:
    """The Mixamo skeleton walking a full circle over ten gaps, 60 fps (issue 30's case, generated)."""
    sk = mixamo_skeleton()
    p = Poser(rig_of(sk), int(round(CIRCLE_S * CIRCLE_FPS)) + 1, CIRCLE_FPS)
    from anymole_core.rig.fk import fk_numpy

    hip = float(fk_numpy(sk, sk.rest_pose())[0][0, 0, 1])
    _mixamo_walk(p, hip, {"Left": 1, "Right": -1})
    return sk, rest_aligned(sk, p.motion("mixamo circle walk"))


def humanoid_spin() -> tuple[Skeleton, Motion]:
    """The generated humanoid turning on the spot through 450 degrees over six gaps, stepping in place,
    arms out."""
    rig = humanoid_rig()
    p = Poser(rig, SPIN_FRAMES)
    t = p.t
    w = 2 * np.pi * 1.2
    p.ang[:, 0, 0] += 2 * np.pi * SPIN_TURNS * smoothstep(t, 1.8, t[-1] - 0.3)
    p.root[:, 1] += 0.015 * np.abs(np.sin(w * t))
    p.turn("Chest", yaw=0.1 * np.sin(w * t))
    for s, sign in (("Left", 1), ("Right", -1)):
        ph = w * t + (0 if s == "Left" else np.pi)
        p.turn(f"{s}UpperArm", roll=-sign * (0.35 + 0.4 * np.sin(ph)))  # arms out, pumping as it spins
        p.turn(f"{s}ForeArm", yaw=-sign * 0.5 * (1 + np.sin(ph + 1.0)))
        p.turn(f"{s}UpLeg", pitch=-0.35 * np.maximum(0, np.sin(ph)))
        p.turn(f"{s}Leg", pitch=0.7 * np.maximum(0, np.sin(ph)))
    return rig.skeleton(), p.motion("humanoid spin")


# --- the CMU walk as a loopable gait cycle ----------------------------------------------------------

def gait_cycle(motion: Motion, min_s: float = 0.8, max_s: float = 1.6) -> tuple[int, int]:
    """(i, j): the frame pair min_s..max_s apart whose poses (local rotations of every non-root joint and
    the root's height) differ least, a gait cycle to loop."""
    q = motion.rotations[:, 1:]
    best, pair = np.inf, (0, motion.num_frames - 1)
    lo, hi = int(round(min_s * motion.fps)), int(round(max_s * motion.fps))
    for i in range(0, motion.num_frames - lo):
        for j in range(i + lo, min(i + hi, motion.num_frames - 1) + 1):
            d = 1.0 - np.abs((q[i] * q[j]).sum(-1))
            cost = float(d.mean()) + abs(motion.translations[i, 0, 1] - motion.translations[j, 0, 1])
            if cost < best:
                best, pair = cost, (i, j)
    return pair


def cmu_walk_cycle() -> tuple[Skeleton, Motion]:
    from anymole_core.formats import load_character

    ch, m = load_character(SHARED / "bvh" / "cmu_08_01_walk.bvh", fps=FPS)
    i, j = gait_cycle(m)
    return ch.skeleton, Motion(m.rotations[i:j + 1], m.translations[i:j + 1], FPS, "cmu walk cycle")


# --- the cases ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One benchmark case: a character file (a bundled sample, a shared asset or a generated BVH) and
    how the workflow's task takes it."""

    name: str
    kind: str  # "locomotion", "idle", "dance", ...
    sample: str = ""  # a bundled sample's dropdown name
    file: str = ""  # a shared asset, relative to ../shared/assets
    make: Optional[Callable[[], tuple[Skeleton, Motion]]] = field(default=None, compare=False)
    clip: str = ""
    loop: bool = False

    def path(self, folder: Path = DEFAULT_DIR) -> Optional[Path]:
        """The character file (generated into `folder` on first use); None for a bundled sample."""
        if self.sample:
            return None
        if self.file:
            return SHARED / self.file
        p = Path(folder) / f"{self.name}.bvh"
        if not p.exists():
            write_case(self, p)
        return p

    def overrides(self, folder: Path = DEFAULT_DIR) -> dict:
        """Workflow overrides (of the LoadCharacter and DefineTask nodes, by role) that run this case."""
        p = self.path(folder)
        load, task = "LoadCharacter", "DefineTask"
        out = {f"{load}.sample": self.sample, f"{load}.path": ""} if self.sample else {f"{load}.path": str(p)}
        out.update({f"{load}.clip": self.clip, f"{load}.fps": FPS, f"{task}.context_frames": 61,
                    f"{task}.keyframe_interval": 30, f"{task}.loop": self.loop,
                    f"{task}.num_keyframes": 4 if self.loop else 0, f"{task}.keyframes": ""})
        return out

    def fingerprint(self, folder: Path = DEFAULT_DIR) -> str:
        """sha256 of the character file (or the sample's name): a changed case is a stale result."""
        p = self.path(folder)
        if p is None:
            from anymole_core.samples import sample_path

            p = sample_path(self.sample)
        return hashlib.sha256(Path(p).read_bytes()).hexdigest()[:16]


def write_case(case: Case, path: Path) -> Path:
    sk, motion = case.make()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.bvh")
    write_bvh(tmp, sk, motion, overwrite=True)
    tmp.replace(path)
    return path


CASES: dict[str, Case] = {c.name: c for c in [
    Case("fox_walk", "locomotion", sample="fox (glb, quadruped)", clip="Walk", loop=True),
    Case("fox_survey", "idle", sample="fox (glb, quadruped)", clip="Survey"),
    Case("fox_run", "locomotion", sample="fox (glb, quadruped)", clip="Run", loop=True),
    Case("spider", "locomotion", sample="spider (gltf, 8 legs)"),
    Case("snake", "locomotion", sample="snake (bvh)"),
    Case("bird", "locomotion", sample="bird (bvh)"),
    Case("cmu_walk", "locomotion", make=cmu_walk_cycle, loop=True),
    Case("simple_skin", "dance", file="gltf/SimpleSkin.gltf"),
    Case("centipede_walk", "locomotion", make=lambda: generated("centipede", "walk")),
    Case("centipede_idle", "idle", make=lambda: generated("centipede", "idle")),
    Case("quadruped_walk", "locomotion", make=lambda: generated("quadruped", "walk")),
    Case("quadruped_idle", "idle", make=lambda: generated("quadruped", "idle")),
    Case("humanoid_dance", "dance", make=lambda: generated("humanoid", "dance")),
    Case("humanoid_idle", "idle", make=lambda: generated("humanoid", "idle")),
    Case("tentacle_dance", "dance", make=lambda: generated("tentacle", "dance")),
    Case("tentacle_idle", "idle", make=lambda: generated("tentacle", "idle")),
    # A Mixamo character as Mixamo gives it (FBX SDK 2020.2, centimetres, 65 joints with fingers).
    Case("mixamo_fbx", "fbx", file="fbx/mixamo_beta.fbx", clip="mixamo.com"),
    # Roots that turn (issue 30): a full circle over ten gaps on the Mixamo skeleton (fingers, 60 fps
    # read at 30), and a spin on the spot through 450 degrees over six gaps.
    Case("mixamo_circle_walk", "turn", make=mixamo_circle_walk),
    Case("humanoid_spin", "turn", make=humanoid_spin),
]}


def select(spec: str) -> list[Case]:
    """Cases by comma-separated names, kinds ('idle'), or 'all'."""
    out: list[Case] = []
    for part in [p.strip() for p in (spec or "all").split(",") if p.strip()]:
        hit = list(CASES.values()) if part == "all" else [c for c in CASES.values() if part in (c.name, c.kind)]
        if not hit:
            raise SystemExit(f"no case {part!r}; cases: {', '.join(CASES)}, or a kind: idle, locomotion, dance, fbx, "
                             "turn")
        out += [c for c in hit if c not in out]
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", default=str(DEFAULT_DIR), help="folder for the generated BVH files")
    ap.add_argument("--cases", default="all")
    a = ap.parse_args()
    for c in select(a.cases):
        p = c.path(Path(a.write))
        print(f"{c.name:16s} {c.kind:10s} {p if p else c.sample}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
