"""How far a BVH file's Euler channels jump between frames, against how far the rotations move."""

from __future__ import annotations

import numpy as np
import torch

from anymole_core.formats import read_bvh, read_bvh_frames
from tests._support.rotations import quat_angle


def unexplained_jumps(path, limit_deg: float = 180.0) -> list[tuple[str, str, int, float, float]]:
    """(joint, channel, frame, jump, rotation moved) in degrees for every rotation channel that jumps
    by more than `limit_deg` between frames t-1 and t while the joint's rotation itself moved by less
    than half of it: a wrap or a switch of Euler triple, not a motion."""
    cols, data = read_bvh_frames(path)
    char, motion = read_bvh(path)
    q = torch.tensor(np.array(motion.rotations))
    moved = np.degrees(quat_angle(q[1:], q[:-1]).numpy())  # [T-1, J]
    index = {n: j for j, n in enumerate(char.skeleton.names)}
    out = []
    for k, (name, chan) in enumerate(cols):
        if not chan.lower().endswith("rotation"):
            continue
        jump = np.abs(np.diff(data[:, k]))
        for t in np.nonzero((jump > limit_deg) & (moved[:, index[name]] < 0.5 * jump))[0]:
            out.append((name, chan, int(t) + 1, float(jump[t]), float(moved[t, index[name]])))
    return out


def glb_sign_breaks(path) -> list[tuple[str, int, int]]:
    """(animation, node, frame) wherever a GLB's rotation keys flip hemisphere between frames t-1 and
    t (a LINEAR sampler would then swing the long way round between them)."""
    import json
    import struct
    from pathlib import Path

    data = Path(path).read_bytes()
    jlen = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20:20 + jlen])
    binary = data[20 + jlen + 8:]
    out = []
    for an in doc.get("animations", []):
        for ch in an["channels"]:
            if ch["target"]["path"] != "rotation":
                continue
            acc = doc["accessors"][an["samplers"][ch["sampler"]]["output"]]
            view = doc["bufferViews"][acc["bufferView"]]
            off = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
            q = np.frombuffer(binary, "<f4", acc["count"] * 4, off).reshape(-1, 4).astype(np.float64)
            for t in np.nonzero((q[1:] * q[:-1]).sum(-1) < 0)[0]:
                out.append((an.get("name", ""), int(ch["target"]["node"]), int(t) + 1))
    return out
