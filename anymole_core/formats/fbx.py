"""FBX (.fbx, binary 7.x and ASCII) reading through ufbx, isolated in a child process.

Why ufbx: it is a fuzzed, widely used C loader that reads every FBX version and both encodings,
bakes pre/post rotations, pivots and rotation orders into plain local transforms, and converts
units and axes for us; writing our own parser of Autodesk's undocumented format would repeat that
work badly. Why a child process: the Python binding (`ufbx` 0.0.5, the wheel on the index) crashes the
interpreter on some accesses and when a scene is freed, and a native crash inside ComfyUI's server
would end every open workflow. `fbx_child.py` loads the file in a fresh interpreter and returns plain
arrays in an .npz file; a crash there becomes a FormatError here.

The joints' world matrices (Y up, metres) are taken apart into a scale-free skeleton: each joint's
world rotation (orthonormalised) and position are kept exactly, local rotation = R_parent^T R_joint,
local translation = R_parent^T (p_joint - p_parent). Joint world positions per frame are therefore
those ufbx evaluates; a bone that scales (unit conversion included) moves its children as it should,
and skinned vertices are stored in world bind space with inverse binds of the rigid bind transforms.
"""

from __future__ import annotations

import io
import json
import math
import os
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Optional

import numpy as np

from .. import limits
from ..errors import AnymoleError, FormatError
from ..rig.resample import resample_motion
from ..rig.skeleton import Character, Motion, Skeleton, SkinnedMesh
from ._util import decompose, q_continuity, q_mul, q_to_mat

EXTRA_HINT = "FBX support is an optional extra: pip install 'comfyui-anymole[fbx]' (installs ufbx)"
CHILD = Path(__file__).with_name("fbx_child.py")
TIMEOUT_S = 600.0  # one load; a file that takes longer is refused rather than hanging the caller


def ufbx_available() -> bool:
    """True when ufbx can be imported (checked without importing it here: it may crash)."""
    import importlib.util

    return importlib.util.find_spec("ufbx") is not None


def _run_child(path: Path, out: Path, timeout: float) -> None:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    bounds = [str(limits.FRAMES.value), str(limits.MEMORY_MB.value * limits.MB)]  # checked before sampling
    try:
        proc = subprocess.run([sys.executable, "-X", "faulthandler", str(CHILD), str(path), str(out), *bounds],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              timeout=timeout, env=env, close_fds=True)
    except subprocess.TimeoutExpired:
        raise FormatError(path, f"reading the FBX file took longer than {timeout:g} s; it was stopped") from None
    err = proc.stderr.decode("utf-8", "replace").strip()
    if proc.returncode == 5:
        info = json.loads(err.splitlines()[-1])
        try:
            limits.check_motion(info["frames"], info["joints"], f"stack {info['stack']!r}")
        except AnymoleError as e:
            raise FormatError(path, str(e)) from None
        raise FormatError(path, f"stack {info['stack']!r} is too long to sample")
    if proc.returncode == 4:
        raise FormatError(path, f"{EXTRA_HINT}; {err}")
    if proc.returncode == 3:
        line = err.splitlines()[-1] if err else "unknown error"
        raise FormatError(path, f"not a readable FBX file ({line})")
    if proc.returncode != 0 or not out.is_file():
        how = f"signal {-proc.returncode}" if proc.returncode < 0 else f"exit code {proc.returncode}"
        raise FormatError(path, f"the FBX loader (ufbx, in a separate process) crashed on this file ({how}); "
                                "the file is likely damaged or uses something ufbx cannot read; re-export it "
                                "(e.g. from Blender) as binary FBX or glTF")


def read_fbx_arrays(path: str | os.PathLike, timeout: float = TIMEOUT_S) -> tuple[dict, dict]:
    """(meta, arrays) as the child process wrote them (see fbx_child.extract)."""
    path = Path(path)
    if not path.is_file():
        raise FormatError(path, "file not found")
    limits.check_file_size(path.stat().st_size, str(path))
    if not ufbx_available():
        raise FormatError(path, EXTRA_HINT)
    with tempfile.TemporaryDirectory(prefix="anymole_fbx_") as tmp:
        out = Path(tmp) / "scene.npz"
        _run_child(path, out, timeout)
        try:
            with np.load(out, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as e:
            raise FormatError(path, f"the FBX loader returned unreadable data ({e})") from None
    meta = json.loads(str(arrays.pop("meta")))
    return meta, arrays


def _rigid(world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """[...,4,4] -> (positions [...,3], rotation quaternions [...,4]) with any scale dropped."""
    t, q, _ = decompose(world)
    return t, q


def _locals(parents: np.ndarray, pos: np.ndarray, quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World positions/rotations [...,J,*] -> local translations and rotations under the parents."""
    t = pos.copy()
    q = quat.copy()
    for j, p in enumerate(parents):
        if p < 0:
            continue
        rp = q_to_mat(quat[..., p, :])
        t[..., j, :] = np.einsum("...ji,...j->...i", rp, pos[..., j, :] - pos[..., p, :])
        qp_inv = quat[..., p, :] * np.array([1.0, -1.0, -1.0, -1.0])
        q[..., j, :] = q_mul(qp_inv, quat[..., j, :])
    return t, q


def _texture(path: Path, data: Optional[np.ndarray], what: str) -> Optional[np.ndarray]:
    if data is None or not len(data):
        return None
    try:
        from PIL import Image

        with Image.open(io.BytesIO(data.tobytes())) as im:
            im = im.convert("RGBA" if "A" in im.getbands() else "RGB")
            return np.asarray(im, np.uint8).copy()
    except Exception as e:  # an undecodable image is not worth failing the character for
        warnings.warn(f"{path}: {what}: texture could not be decoded ({type(e).__name__}); base colour used",
                      stacklevel=3)
        return None


def read_fbx(path: str | os.PathLike, fps: Optional[float] = 30.0, timeout: float = TIMEOUT_S) -> Character:
    """Read an .fbx file: skeleton (its bone nodes), skinned meshes (a bone mesh for a bare armature),
    every animation stack that animates something as a clip.

    Clips are sampled at the file's frame rate from the stack's start to its end, then resampled to
    `fps` (None keeps the file's rate). The rest pose is the bind pose where the file has one (Blender
    writes its current pose as the nodes' transforms), else the nodes' own transforms.
    """
    path = Path(path)
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise FormatError(path, f"fps must be a positive finite number, got {fps}")
    meta, a = read_fbx_arrays(path, timeout=timeout)
    return character_from_arrays(path, meta, a, fps)


def character_from_arrays(path: str | os.PathLike, meta: dict, a: dict, fps: Optional[float] = 30.0) -> Character:
    """The Character for what `read_fbx_arrays` returned (clips resampled to `fps`, None: the file's)."""
    path = Path(path)
    try:
        return _character(path, meta, a, fps)
    except FormatError:
        raise
    except AnymoleError as e:
        raise FormatError(path, str(e)) from None
    except (KeyError, IndexError, ValueError) as e:
        raise FormatError(path, f"unexpected FBX content ({type(e).__name__}: {e})") from None


def _matrices(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """[N,4,4] rigid transforms from positions and rotations."""
    m = np.tile(np.eye(4), (len(pos), 1, 1))
    m[:, :3, :3] = q_to_mat(quat)
    m[:, :3, 3] = pos
    return m


def _mesh(path: Path, a: dict, k: str, name: str, rigid_rest: np.ndarray) -> SkinnedMesh:
    """One mesh part: inverse binds of the rigid bind transforms (the rest pose for unbound joints)."""
    ibm = np.linalg.inv(rigid_rest)
    bj = a[k + "bind_joints"]
    if len(bj):
        ibm[bj] = np.linalg.inv(_matrices(*_rigid(a[k + "bind"])))
    tex = _texture(path, a.get(k + "texture"), f"mesh {name!r}")
    colour = tuple(float(x) for x in a[k + "color"])
    return SkinnedMesh(vertices=a[k + "vertices"], faces=a[k + "faces"], joints=a[k + "joints"],
                       weights=a[k + "weights"], inverse_bind=ibm,
                       base_color=(1.0, 1.0, 1.0, colour[3]) if tex is not None else colour,
                       uvs=a.get(k + "uvs") if tex is not None else None, texture=tex, name=name)


def _character(path: Path, meta: dict, a: dict, fps: Optional[float]) -> Character:
    names = tuple(str(n) for n in a["names"])
    if not names:
        raise FormatError(path, "the FBX file has no skeleton (no bone / LimbNode nodes); only rigged "
                                "characters can be loaded")
    limits.enforce(limits.JOINTS, len(names), f"{path}: the skeleton")
    parents = np.asarray(a["parents"], np.int64)
    rest_p, rest_q = _rigid(a["rest_world"])
    off, rr = _locals(parents, rest_p, rest_q)
    sk = Skeleton(names=names, parents=parents, offsets=off, rest_rotations=rr)
    file_fps = float(meta.get("fps") or 30.0)
    clips: dict[str, Motion] = {}
    for si, st in enumerate(meta["stacks"]):
        w = a[f"clip{si}"]
        limits.check_motion(w.shape[0], len(names), f"{path}: stack {st['name']!r}")
        p, q = _rigid(w)
        t, lq = _locals(parents, p, q)
        name = str(st["name"]) or f"stack{si}"
        while name in clips:
            name += "_"
        mo = Motion(rotations=q_continuity(lq), translations=t, fps=file_fps, name=name)
        if fps is not None:
            limits.check_motion(math.floor(mo.duration * fps) + 1, len(names),
                                f"{path}: resampling {mo.duration:.6g} s to {fps:g} fps")
            mo = resample_motion(mo, float(fps))
        clips[name] = mo
    meshes = [_mesh(path, a, f"mesh{mi}_", mname, _matrices(rest_p, rest_q))
              for mi, mname in enumerate(meta["meshes"])]
    for note in meta.get("notes", []):
        warnings.warn(f"{path}: {note}", stacklevel=3)
    if not meshes:  # a bare armature renders as a body of bones, as a BVH skeleton does
        from .bone_mesh import bone_mesh

        meshes.append(bone_mesh(sk))
    return Character(skeleton=sk, meshes=tuple(meshes), name=path.stem, source=str(path), clips=clips)

