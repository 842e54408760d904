"""The scene both renderers draw: the surfaces (meshes or the bone mesh), skinning, the headlight and the floor.

gl.py (pyrender) and soft.py (the differentiable rasteriser) import these, so the two renders of one
pose agree by construction: the same skinned vertices, vertex normals, light position and intensity
per camera, and checkerboard. Cameras are render/cameras.py's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import AnymoleError
from ..rig.fk import forward_kinematics, global_transforms, linear_blend_skinning, skinning_weights_dense
from ..rig.skeleton import Character, Motion, SkinnedMesh
from .cameras import Camera, Device

Tensor = torch.Tensor


@dataclass(frozen=True)
class Lighting:
    """One point light riding with each camera (a headlight, raised and to the right) plus ambient.

    offset: light position relative to the eye in camera (right, up, back) axes, in units of the
    eye-to-centre distance. strength: the light's radiance at the scene centre (intensity scaled by
    the squared distance so the image brightness does not depend on the character's size).
    """

    ambient: float = 0.35
    strength: float = 3.0
    offset: tuple[float, float, float] = (0.35, 0.6, 0.0)

    def light_for(self, camera: Camera, centre: np.ndarray) -> tuple[np.ndarray, float]:
        """(light position [3], pyrender intensity) for this camera."""
        eye = camera.eye
        d = float(np.linalg.norm(eye - centre))
        rot = camera.world_to_camera[:3, :3]
        pos = eye + d * (rot.T @ np.asarray(self.offset, np.float64))
        return pos, float(self.strength * np.sum((pos - centre) ** 2))


@dataclass(frozen=True)
class Floor:
    """A checkerboard of n x n squares (side `square`) at height y, centred at (cx, cz), y up.
    Colours are linear base colours (pyrender's baseColorFactor)."""

    y: float
    cx: float
    cz: float
    square: float
    n: int = 24
    light: tuple[float, float, float] = (0.85, 0.85, 0.85)
    dark: tuple[float, float, float] = (0.45, 0.45, 0.45)

    @classmethod
    def under(cls, points: np.ndarray, squares_across_character: float = 8.0, n: int = 32) -> "Floor":
        """A floor at the lowest point of `points` [...,3], squares sized to the character."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        lo, hi = p.min(0), p.max(0)
        size = float(max(np.ptp(p, axis=0).max(), 1e-6))
        ext = float(max(hi[0] - lo[0], hi[2] - lo[2], 0.25 * size))
        square = ext / squares_across_character
        return cls(y=float(lo[1]) - 1e-3 * size, cx=float(0.5 * (lo[0] + hi[0])), cz=float(0.5 * (lo[2] + hi[2])),
                   square=square, n=int(n))

    @property
    def half_extent(self) -> float:
        return 0.5 * self.n * self.square

    def quads(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(vertices, faces) of the light squares and of the dark squares (faces wound towards +y)."""
        out = []
        for parity in (0, 1):
            vs, fs = [], []
            for i in range(self.n):
                for k in range(self.n):
                    if (i + k) % 2 != parity:
                        continue
                    x0 = self.cx - self.half_extent + i * self.square
                    z0 = self.cz - self.half_extent + k * self.square
                    b = len(vs)
                    vs += [[x0, self.y, z0], [x0, self.y, z0 + self.square], [x0 + self.square, self.y, z0 + self.square],
                           [x0 + self.square, self.y, z0]]
                    fs += [[b, b + 1, b + 2], [b, b + 2, b + 3]]
            out += [np.asarray(vs, np.float64).reshape(-1, 3), np.asarray(fs, np.int64).reshape(-1, 3)]
        return out[0], out[1], out[2], out[3]


def character_meshes(character: Character) -> tuple[SkinnedMesh, ...]:
    """The meshes to draw: the character's skinned meshes, or the generated bone mesh for a bare rig."""
    meshes = tuple(m for m in character.meshes if m.num_faces > 0)
    if meshes:
        return meshes
    if character.skeleton.num_joints == 0:
        raise AnymoleError(f"character {character.name or character.source!r} has no mesh and no bones: nothing to render")
    try:
        from ..formats import bone_mesh  # noqa: WPS433 (written by the formats module)
    except ImportError:
        raise AnymoleError("this character has no mesh and the bone-mesh generator "
                           "(anymole_core.formats.bone_mesh) is not available") from None
    m = bone_mesh(character.skeleton)
    if isinstance(m, SkinnedMesh):
        return (m,)
    return tuple(m)


@dataclass(frozen=True, eq=False)
class Surface:
    """Torch-ready static data of one skinned mesh (built once, reused for every frame)."""

    vertices: Tensor            # [N,3] bind pose
    faces: Tensor               # [Fc,3] long
    weights: Tensor             # [N,J] dense skinning weights
    inverse_bind: Tensor        # [J,4,4]
    base_color: Tensor          # [3] linear
    vertex_colors: Optional[Tensor]  # [N,3] multipliers or None
    uvs: Optional[Tensor]       # [N,2] glTF convention (v down from the image's top) or None
    texture: Optional[Tensor]   # [1,3,h,w] sRGB 0..1 or None
    mesh: Optional[SkinnedMesh] = field(repr=False, default=None)


def surfaces_for(character: Character, dtype: torch.dtype = torch.float32, device: Device = None) -> list[Surface]:
    """The character's drawable surfaces as tensors (vertex and texture colours kept where present)."""
    out = []
    J = character.skeleton.num_joints
    for m in character_meshes(character):
        vc = None
        if m.vertex_colors is not None:
            vc = torch.as_tensor(np.asarray(m.vertex_colors, np.float64)[:, :3], dtype=dtype, device=device)
        tex = uvs = None
        if m.texture is not None and m.uvs is not None:
            t = np.asarray(m.texture)
            t = t.astype(np.float64) / 255.0 if np.issubdtype(t.dtype, np.integer) else t.astype(np.float64)
            if t.ndim == 2:
                t = np.repeat(t[..., None], 3, -1)
            tex = torch.as_tensor(t[..., :3], dtype=dtype, device=device).permute(2, 0, 1)[None].contiguous()
            uvs = torch.as_tensor(np.asarray(m.uvs, np.float64), dtype=dtype, device=device)
        out.append(Surface(
            vertices=torch.as_tensor(np.array(m.vertices), dtype=dtype, device=device),
            faces=torch.tensor(m.faces, dtype=torch.long, device=device),
            weights=skinning_weights_dense(m, J, dtype=dtype, device=device),
            inverse_bind=torch.tensor(m.inverse_bind, dtype=dtype, device=device),
            base_color=torch.as_tensor(m.base_color[:3], dtype=dtype, device=device),
            vertex_colors=vc, uvs=uvs, texture=tex, mesh=m))
    return out


def skin_surfaces(character: Character, surfaces: Sequence[Surface], rotations: Tensor, translations: Tensor
                  ) -> tuple[list[Tensor], Tensor]:
    """Skinned vertices per surface [F,N,3] and joint positions [F,J,3] for poses [F,J,4] / [F,J,3]."""
    sk = character.skeleton
    scales = torch.tensor(sk.rest_scales, dtype=rotations.dtype, device=rotations.device)
    fk = forward_kinematics(sk.parents, rotations, translations, scales)
    g = global_transforms(fk)
    return [linear_blend_skinning(s.vertices, s.weights, g, s.inverse_bind) for s in surfaces], fk.positions


def motion_tensors(motion: Motion, frames: Sequence[int], dtype: torch.dtype = torch.float32,
                   device: Device = None) -> tuple[Tensor, Tensor]:
    """(rotations [F,J,4], translations [F,J,3]) of these frames of the motion, as tensors."""
    idx = np.asarray(frames, np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= motion.num_frames):
        raise AnymoleError(f"frame index out of range 0..{motion.num_frames - 1}: {idx.min()}..{idx.max()}")
    return (torch.as_tensor(motion.rotations[idx], dtype=dtype, device=device),
            torch.as_tensor(motion.translations[idx], dtype=dtype, device=device))


def vertex_normals(verts: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted vertex normals [...,N,3] (unit; zero-area neighbourhoods give +y)."""
    a, b, c = verts[..., faces[:, 0], :], verts[..., faces[:, 1], :], verts[..., faces[:, 2], :]
    fn = torch.linalg.cross(b - a, c - a, dim=-1)
    n = torch.zeros_like(verts)
    for k in range(3):
        n = n.index_add(-2, faces[:, k], fn)
    norm = n.norm(dim=-1, keepdim=True)
    up = torch.zeros_like(n)
    up[..., 1] = 1.0
    return torch.where(norm > 1e-20, n / norm.clamp_min(1e-20), up)


def skinned_frames(character: Character, motion: Motion, frames: Sequence[int]
                   ) -> tuple[list[Surface], list[Tensor], Tensor]:
    """(surfaces, skinned vertices per surface [F,N,3], joint positions [F,J,3]) of `frames`, float64,
    without gradients: what the GL render draws and what camera framing must contain."""
    surfaces = surfaces_for(character, torch.float64)
    rot, tr = motion_tensors(motion, frames, torch.float64)
    with torch.no_grad():
        verts, joints = skin_surfaces(character, surfaces, rot, tr)
    return surfaces, verts, joints


def motion_points(character: Character, motion: Motion, frames: Sequence[int]) -> np.ndarray:
    """Joints and skinned vertices [F, N, 3] of the given frames (the volume to frame)."""
    _, verts, joints = skinned_frames(character, motion, frames)
    return torch.cat([joints] + list(verts), 1).numpy()
