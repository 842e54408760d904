"""Character and motion files: BVH and glTF 2.0 (.gltf/.glb), read and written without any SDK; FBX read
through ufbx in a child process (the optional extra `fbx`).

`load_character` / `save_motion` dispatch on the extension; every problem with a file is a
`FormatError` naming the file and what is wrong.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Optional

from .. import limits
from ..errors import FormatError
from ..rig.skeleton import Character, Motion
from ..rig.resample import resample_motion
from .bone_mesh import bone_mesh, joint_side, part_colour
from ._util import atomic_write
from .bvh import BvhLayout, bvh_bytes, read_bvh, read_bvh_frames, read_bvh_layout, write_bvh
from .morph import morph_only_clips
from .gltf import glb_bytes, gltf_bytes, read_gltf, write_glb, write_gltf

SUPPORTED = (".bvh", ".gltf", ".glb", ".fbx")
WRITABLE = (".bvh", ".gltf", ".glb")
_HINT = "supported: .bvh .gltf .glb .fbx (FBX is read only)"

__all__ = [
    "load_character", "save_motion", "encode_motion", "read_bvh", "write_bvh", "read_bvh_layout", "read_bvh_frames", "BvhLayout",
    "read_gltf", "write_glb", "write_gltf", "bone_mesh", "joint_side", "part_colour",
    "SUPPORTED", "WRITABLE",
]


def _ext(path: Path, allowed: tuple[str, ...] = SUPPORTED) -> str:
    ext = path.suffix.lower()
    if ext == ".fbx" and ".fbx" not in allowed:
        raise FormatError(path, "FBX is read only; write .glb (or .gltf / .bvh) instead")
    if ext not in allowed:
        raise FormatError(path, f"unsupported file type {ext or '(no extension)'!r}; {_HINT}")
    return ext


def load_character(path: str | os.PathLike, clip: Optional[str] = None,
                   fps: Optional[float] = 30.0) -> tuple[Character, Motion]:
    """Load a character and one motion from .bvh/.gltf/.glb/.fbx.

    BVH characters get a generated bone mesh. The motion (and every glTF clip) is resampled to `fps`;
    None keeps the file's own rate (BVH's Frame Time, a glTF clip's key grid). `clip` picks one by
    name (default: the first). A file without animation gives a one-frame rest pose (30 fps when None).
    """
    path = Path(path)
    ext = _ext(path)
    if fps is not None and not (fps > 0 and math.isfinite(fps)):
        raise FormatError(path, f"fps must be a positive finite number, got {fps}")
    if ext == ".bvh":
        char, motion = read_bvh(path)
        if clip not in (None, "", "bvh"):
            raise FormatError(path, f"no clip named {clip!r}; a BVH file has one clip: 'bvh'")
        if fps is not None:
            limits.check_motion(math.floor(motion.duration * fps) + 1, motion.num_joints,
                                f"{path}: resampling {motion.duration:.6g} s to {fps:g} fps")
            motion = resample_motion(motion, fps)
        char = Character(skeleton=char.skeleton, meshes=(bone_mesh(char.skeleton),), name=char.name,
                         source=char.source, clips={"bvh": motion})
        return char, motion
    if ext == ".fbx":
        from .fbx import read_fbx

        char = read_fbx(path, fps=fps)
    else:
        char = read_gltf(path, fps=fps)
        # no skin, and every clip drives morph weights: if none of them moves a node, nothing we animate moves
        if char.objects and set(char.clips) <= set(char.clip_weights):
            morphs = morph_only_clips(path)
            if morphs:
                raise FormatError(path, f"its only animation is morph targets (blend-shape weights: "
                                        f"{', '.join(map(repr, morphs))}) on meshes without a skeleton; AnyMoLe "
                                        "animates rigs: give the character an armature and skin, and bake the "
                                        "motion to its bones")
    if not char.clips:
        if clip not in (None, ""):
            raise FormatError(path, f"no clip named {clip!r}: the file has no animation")
        return char, char.skeleton.rest_pose().replace(fps=30.0 if fps is None else fps, name="rest")
    if clip in (None, ""):
        return char, next(iter(char.clips.values()))
    if clip not in char.clips:
        raise FormatError(path, f"no clip named {clip!r}; clips: {', '.join(char.clips)}")
    return char, char.clips[clip]


def _source_layout(character: Character):
    """The channel layout of the BVH file the character came from, when it still matches its joints."""
    src = Path(character.source) if character.source else None
    if src is None or src.suffix.lower() != ".bvh" or not src.is_file():
        return None
    try:
        layout = read_bvh_layout(src)
    except FormatError:
        return None
    return layout.channels if layout.names == character.skeleton.names else None


def encode_motion(path: str | os.PathLike, character: Character, motion: Optional[Motion],
                  clip_name: str = "anymole", keep_clips: bool = False) -> bytes:
    """The contents `save_motion` writes (for savers that pick the file name themselves).

    .bvh: the skeleton and `motion`, in the source BVH's channel layout when it came from one.
    .glb/.gltf: the character and `motion` as clip `clip_name`; keep_clips also stores the
    character's own clips under their names (motion=None: only those).
    """
    path = Path(path)
    ext = _ext(path, WRITABLE)
    if ext == ".bvh":
        if motion is None:
            raise FormatError(path, "a BVH file needs a motion")
        return bvh_bytes(path, character.skeleton, motion, channels=_source_layout(character))
    encode = glb_bytes if ext == ".glb" else gltf_bytes
    return encode(path, character, motion, clip_name=clip_name, keep_clips=keep_clips)


def save_motion(path: str | os.PathLike, character: Character, motion: Optional[Motion], overwrite: bool = False,
                clip_name: str = "anymole", keep_clips: bool = False) -> Path:
    """Write `motion` on `character` to .bvh (skeleton + motion) or .glb/.gltf (character + clip).

    A character read from a BVH file is written back with that file's channel layout.
    """
    data = encode_motion(path, character, motion, clip_name=clip_name, keep_clips=keep_clips)
    return atomic_write(path, data, overwrite=overwrite)
