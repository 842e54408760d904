"""Differentiable renderer in pure torch, under the same camera, lighting and floor as the GL renderer.

Choice: a soft rasteriser of the skinned TRIANGLES (SoftRas-style), not Gaussians on the surface.
- Silhouettes: a triangle's coverage is sigmoid(signed pixel distance / sigma), so the 0.5 level set
  is the exact triangle edge: the soft silhouette agrees with pyrender's to IoU ~0.98+, which
  Gaussian splats (blobby edges, need many splats per triangle) do not reach without tuning per mesh.
- Colours: barycentric, perspective-correct interpolation of the same vertex attributes pyrender
  uses (base colour, vertex colours, UV textures, vertex normals) and the same PBR shading formula
  (pyrender's mesh.frag, metallic 0), so the colour images are directly comparable to RenderMultiView.
- Cost: (triangle, pixel) pairs are enumerated only inside each triangle's pixel box widened by the
  soft radius, and pairs further than the radius are dropped before the differentiable pass, so work
  grows with covered area, not with pixels x triangles. Measured in benchmarks/bench_render.py.
Visibility: pixel colour = sum_j w_j c_j / sum_j w_j with w_j = D_j exp(-z_j / gamma) (z view depth,
gamma a fraction of the scene depth), composited over the floor/white background with the soft
silhouette alpha = 1 - prod_j (1 - D_j). Gradients reach vertices (hence root position and joint
rotations through linear blend skinning) through coverage, depth weights and shading.

This module also holds what both renderers share: the surfaces to draw (meshes or the bone mesh),
batched skinning, vertex normals, the headlight and the checkerboard floor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import AnymoleError
from ..rig.fk import forward_kinematics, global_transforms, linear_blend_skinning, skinning_weights_dense
from ..rig.skeleton import Character, Motion, SkinnedMesh
from .cameras import Camera, camera_stack, project_points

Tensor = torch.Tensor
BG_WHITE = (1.0, 1.0, 1.0)


# --- scene shared by both renderers ---------------------------------------------------------------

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
    def under(cls, points, squares_across_character: float = 8.0, n: int = 32) -> "Floor":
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
    mesh: SkinnedMesh = field(repr=False, default=None)


def surfaces_for(character: Character, dtype=torch.float32, device=None) -> list[Surface]:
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
            faces=torch.as_tensor(m.faces, dtype=torch.long, device=device),
            weights=skinning_weights_dense(m, J, dtype=dtype, device=device),
            inverse_bind=torch.as_tensor(m.inverse_bind, dtype=dtype, device=device),
            base_color=torch.as_tensor(m.base_color[:3], dtype=dtype, device=device),
            vertex_colors=vc, uvs=uvs, texture=tex, mesh=m))
    return out


def skin_surfaces(character: Character, surfaces: Sequence[Surface], rotations: Tensor, translations: Tensor
                  ) -> tuple[list[Tensor], Tensor]:
    """Skinned vertices per surface [F,N,3] and joint positions [F,J,3] for poses [F,J,4] / [F,J,3]."""
    sk = character.skeleton
    scales = torch.as_tensor(sk.rest_scales, dtype=rotations.dtype, device=rotations.device)
    fk = forward_kinematics(sk.parents, rotations, translations, scales)
    g = global_transforms(fk)
    return [linear_blend_skinning(s.vertices, s.weights, g, s.inverse_bind) for s in surfaces], fk.positions


def motion_tensors(motion: Motion, frames: Sequence[int], dtype=torch.float32, device=None) -> tuple[Tensor, Tensor]:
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


def srgb_to_linear(c: Tensor) -> Tensor:
    """pyrender's exact sRGB decode of base colour textures."""
    return torch.where(c >= 0.04045, ((c.clamp_min(0.0) + 0.055) / 1.055) ** 2.4, c / 12.92)


def pbr_shade(albedo: Tensor, normal: Tensor, position: Tensor, eye: Tensor, light_pos: Tensor,
              light_intensity: Tensor, ambient: float) -> Tensor:
    """pyrender mesh.frag for a dielectric (metallic 0, roughness 1) under one point light + ambient.

    All inputs broadcast [...,3] (light_intensity [...,1]); returns LINEAR colour (before the 1/2.2 gamma).
    """
    n = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    v = eye - position
    v = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    l_vec = light_pos - position
    dist2 = (l_vec * l_vec).sum(-1, keepdim=True).clamp_min(1e-20)
    l = l_vec / dist2.sqrt()
    h = v + l
    h = h / h.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    nl = (n * l).sum(-1, keepdim=True).clamp(0.001, 1.0)
    nv = (n * v).sum(-1, keepdim=True).abs().clamp(0.001, 1.0)
    nh = (n * h).sum(-1, keepdim=True).clamp(0.0, 1.0)
    vh = (v * h).sum(-1, keepdim=True).clamp(0.0, 1.0)
    roughness, f0 = 1.0, 0.04
    F = f0 + (1.0 - f0) * (1.0 - vh) ** 5
    k = (roughness + 1.0) ** 2 / 8.0
    G = (nv / (nv * (1 - k) + k)) * (nl / (nl * (1 - k) + k))
    a2 = roughness ** 4
    denom = nh * nh * (a2 - 1.0) + 1.0
    D = a2 / (math.pi * denom * denom)
    c_diff = albedo * (1.0 - 0.04)
    radiance = light_intensity / dist2
    brdf = (1.0 - F) * c_diff / math.pi + F * G * D / (4.0 * nl * nv + 0.001)
    return nl * radiance * brdf + albedo * ambient


def to_display(linear: Tensor) -> Tensor:
    """pyrender's output transfer: clamp(c ** (1/2.2), 0, 1); the gradient stays finite at 0."""
    return linear.clamp(1e-6, None).pow(1.0 / 2.2).clamp(0.0, 1.0)


# --- soft rasteriser ------------------------------------------------------------------------------

@dataclass(frozen=True)
class SoftSettings:
    """sigma_px: edge softness in pixels (0.5 level = the exact edge); radius: pairs kept within
    radius * sigma of a triangle; gamma: depth softness as a fraction of the scene depth range."""

    sigma_px: float = 0.7
    radius: float = 5.0
    gamma: float = 2e-3
    max_pairs: int = 60_000_000


@dataclass
class Pairs:
    """(pixel, triangle) pairs of one surface for a batch of B images."""

    pix: Tensor       # [P] flat pixel index b*H*W + y*W + x
    batch: Tensor     # [P] image index b
    face: Tensor      # [P] face index within the surface
    cover: Tensor     # [P] soft coverage D in (0,1)
    depth: Tensor     # [P] interpolated view depth
    bary: Tensor      # [P,3] perspective-correct barycentrics (clamped to the triangle)
    group: Tensor     # [P] bool: screen orientation of the triangle (front- vs back-facing group)


def _cross2(ax, ay, bx, by):
    return ax * by - ay * bx


def _segment_dist2(px, py, ax, ay, bx, by):
    dx, dy = bx - ax, by - ay
    t = ((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy).clamp_min(1e-12)
    t = t.clamp(0.0, 1.0)
    ex, ey = px - ax - t * dx, py - ay - t * dy
    return ex * ex + ey * ey


def _coverage_terms(tri_xy: Tensor, px: Tensor, py: Tensor, sil: Tensor):
    """Signed distance (pixels, + inside) of pixel centres to triangles, counting only SILHOUETTE edges.

    tri_xy [P,3,2]; px, py [P] pixel centres; sil [P,3] bool per edge (ab, bc, ca). Inside: distance
    to the nearest silhouette edge (+inf if none: interior pixels are covered hard). Outside across
    an interior edge: -inf (the neighbour covers the pixel). Outside across silhouette edges only:
    minus the distance to the triangle. Returns (signed distance, unclamped barycentrics, 2*area).
    """
    ax, ay = tri_xy[:, 0, 0], tri_xy[:, 0, 1]
    bx, by = tri_xy[:, 1, 0], tri_xy[:, 1, 1]
    cx, cy = tri_xy[:, 2, 0], tri_xy[:, 2, 1]
    area = _cross2(bx - ax, by - ay, cx - ax, cy - ay)
    safe = torch.where(area.abs() < 1e-12, torch.full_like(area, 1e-12), area)
    la = _cross2(bx - px, by - py, cx - px, cy - py) / safe
    lb = _cross2(cx - px, cy - py, ax - px, ay - py) / safe
    lc = 1.0 - la - lb
    d2 = torch.stack([_segment_dist2(px, py, ax, ay, bx, by), _segment_dist2(px, py, bx, by, cx, cy),
                      _segment_dist2(px, py, cx, cy, ax, ay)], -1)         # edges ab, bc, ca
    outside_edge = torch.stack([lc < 0, la < 0, lb < 0], -1)            # pixel beyond edge ab / bc / ca
    inside = ~outside_edge.any(-1)
    big = torch.full_like(d2, 1e30)
    d_in = torch.where(sil, d2, big).min(-1).values
    d_out = d2.min(-1).values
    blocked = (outside_edge & ~sil).any(-1)
    d_in = (d_in + 1e-12).sqrt()
    d_out = (d_out + 1e-12).sqrt()
    sd = torch.where(inside, d_in, torch.where(blocked, torch.full_like(d_out, -1e15), -d_out))
    return sd, torch.stack([la, lb, lc], -1), area


@dataclass(frozen=True, eq=False)
class Topology:
    """Edge adjacency of a mesh, welded by bind-pose position (UV seams are not silhouette edges).
    face_edges [Fc,3] edge ids of (ab, bc, ca); edge_faces [E,2] adjacent faces (-1: boundary or
    non-manifold, always a silhouette)."""

    face_edges: Tensor
    edge_faces: Tensor

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray, device=None) -> "Topology":
        v = np.asarray(vertices, np.float64)
        scale = max(float(np.ptp(v, axis=0).max()) if len(v) else 1.0, 1e-12)
        _, weld = np.unique(np.round(v / (scale * 1e-6)).astype(np.int64), axis=0, return_inverse=True)
        weld = weld.reshape(-1)
        f = weld[np.asarray(faces, np.int64)]
        pairs = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1).reshape(-1, 2)
        pairs.sort(1)
        uniq, eid = np.unique(pairs, axis=0, return_inverse=True)
        eid = eid.reshape(-1)
        E = len(uniq)
        face_of = np.repeat(np.arange(len(f)), 3)
        cnt = np.bincount(eid, minlength=E)
        ef = np.full((E, 2), -1, np.int64)
        order = np.argsort(eid, kind="stable")
        starts = np.cumsum(cnt) - cnt
        first = face_of[order[starts]]
        second = face_of[order[np.minimum(starts + 1, len(order) - 1)]]
        ok = cnt == 2
        ef[ok, 0], ef[ok, 1] = first[ok], second[ok]
        return cls(torch.as_tensor(eid.reshape(-1, 3), device=device), torch.as_tensor(ef, device=device))

    def silhouette_edges(self, orient: Tensor) -> Tensor:
        """[B,Fc,3] bool: is each face edge on the silhouette (adjacent faces face opposite ways)?
        orient [B,Fc]: sign of the screen-space area."""
        f0, f1 = self.edge_faces[:, 0], self.edge_faces[:, 1]
        bnd = f0 < 0
        o0 = orient[:, f0.clamp_min(0)]
        o1 = orient[:, f1.clamp_min(0)]
        sil_e = bnd[None] | (o0 != o1) | (o0 == 0)
        return sil_e[:, self.face_edges]


def rasterize_pairs(xy: Tensor, depth: Tensor, faces: Tensor, height: int, width: int, near: Tensor,
                    settings: SoftSettings, topology: Optional[Topology] = None) -> Pairs:
    """Enumerate and evaluate (pixel, triangle) pairs. xy [B,N,2] pixels, depth [B,N] view depth (>0
    in front), faces [Fc,3], near [B] near-plane depth per image. Without a topology every edge
    counts as a silhouette edge (SoftRas behaviour: faint lines at interior edges)."""
    B, Fc = xy.shape[0], faces.shape[0]
    dev = xy.device
    r = settings.radius * settings.sigma_px
    with torch.no_grad():
        txy = xy[:, faces]                       # [B,Fc,3,2]
        tz = depth[:, faces]                     # [B,Fc,3]
        e1, e2 = txy[:, :, 1] - txy[:, :, 0], txy[:, :, 2] - txy[:, :, 0]
        area_f = e1[..., 0] * e2[..., 1] - e1[..., 1] * e2[..., 0]
        orient = torch.sign(area_f) * (area_f.abs() > 1e-10)
        if topology is None:
            sil = torch.ones(B, Fc, 3, dtype=torch.bool, device=dev)
        else:
            sil = topology.silhouette_edges(orient)
        lo = torch.floor(txy.min(2).values - r - 0.5)
        hi = torch.floor(txy.max(2).values + r - 0.5) + 1
        x0 = lo[..., 0].clamp(0, width - 1).long()
        y0 = lo[..., 1].clamp(0, height - 1).long()
        x1 = hi[..., 0].clamp(-1, width - 1).long()
        y1 = hi[..., 1].clamp(-1, height - 1).long()
        ok = (tz.min(-1).values > near[:, None]) & (x1 >= x0) & (y1 >= y0) & (orient != 0)
        ok &= (lo[..., 0] <= width - 1) & (lo[..., 1] <= height - 1) & (hi[..., 0] >= 0) & (hi[..., 1] >= 0)
        bw = (x1 - x0 + 1).clamp_min(0)
        counts = torch.where(ok, bw * (y1 - y0 + 1).clamp_min(0), torch.zeros_like(bw)).reshape(-1)
        total = int(counts.sum())
        if total > settings.max_pairs:
            raise AnymoleError(f"soft render needs {total} pixel-triangle pairs (limit {settings.max_pairs}): "
                               "render fewer frames at once or a smaller size")
        # edge lines as unit normals pointing inwards: e_k(p) = n_k . p + c_k (pixels, + inside)
        a_, b_, c_ = txy[:, :, 0], txy[:, :, 1], txy[:, :, 2]
        sgn = torch.where(area_f >= 0, 1.0, -1.0).to(xy.dtype)[..., None]
        lines = []
        for p0, p1 in ((a_, b_), (b_, c_), (c_, a_)):
            d = p1 - p0
            nrm = torch.stack([-d[..., 1], d[..., 0]], -1) * sgn
            nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            lines.append(torch.cat([nrm, -(nrm * p0).sum(-1, keepdim=True)], -1))
        lines = torch.stack(lines, 2).reshape(B * Fc, 3, 3)           # [BF,3,(nx,ny,c)]
        # enumerate per row band to bound memory; a cheap line test prunes pairs before the exact pass
        bf_l, px_l, py_l = [], [], []
        chunk = 4_000_000
        face_ids = torch.nonzero(counts > 0)[:, 0]
        cum = torch.cumsum(counts[face_ids], 0)
        lo_i = 0
        while lo_i < len(face_ids):
            base = int(cum[lo_i - 1]) if lo_i > 0 else 0
            hi_i = int(torch.searchsorted(cum, torch.tensor(base + chunk, device=dev), right=True))
            hi_i = max(hi_i, lo_i + 1)
            ids = face_ids[lo_i:hi_i]
            cnt = counts[ids]
            bf = torch.repeat_interleave(ids, cnt)
            st = torch.cumsum(cnt, 0) - cnt
            k = torch.arange(int(cnt.sum()), device=dev) - torch.repeat_interleave(st, cnt)
            bwf = bw.reshape(-1)[bf]
            px = x0.reshape(-1)[bf] + k % bwf
            py = y0.reshape(-1)[bf] + torch.div(k, bwf, rounding_mode="floor")
            ln = lines[bf]
            e = ln[..., 0] * (px.to(xy.dtype) + 0.5)[:, None] + ln[..., 1] * (py.to(xy.dtype) + 0.5)[:, None] + ln[..., 2]
            silp = sil.reshape(B * Fc, 3)[bf]
            keep = (e > -r).all(-1) & ~((e < 0) & ~silp).any(-1)
            bf_l.append(bf[keep]); px_l.append(px[keep]); py_l.append(py[keep])
            lo_i = hi_i
        bf = torch.cat(bf_l) if bf_l else torch.zeros(0, dtype=torch.long, device=dev)
        px = torch.cat(px_l) if px_l else bf.clone()
        py = torch.cat(py_l) if py_l else bf.clone()
        sil_p = sil.reshape(B * Fc, 3)[bf]
        grp = (orient.reshape(-1)[bf] > 0)
    b = torch.div(bf, Fc, rounding_mode="floor")
    f = bf - b * Fc
    fxy = xy[b[:, None], faces[f]]               # [P,3,2] with grad
    fz = depth[b[:, None], faces[f]]             # [P,3]
    sd, bary, _ = _coverage_terms(fxy, px.to(xy.dtype) + 0.5, py.to(xy.dtype) + 0.5, sil_p)
    cover = torch.sigmoid(sd.clamp(-60.0 * settings.sigma_px, 60.0 * settings.sigma_px) / settings.sigma_px)
    bc = bary.clamp(0.0, 1.0)
    bc = bc / bc.sum(-1, keepdim=True).clamp_min(1e-12)
    inv = bc / fz
    inv_sum = inv.sum(-1, keepdim=True)
    # depth for visibility from the triangle's plane extended to the pixel (unclamped barycentrics),
    # so a neighbour's soft tail is not nearer than the surface actually covering the pixel
    inv_plane = (bary / fz).sum(-1).clamp_min(1e-12)
    inv_plane = torch.maximum(inv_plane, 0.5 * inv_sum[:, 0].detach())
    return Pairs(pix=b * (height * width) + py * width + px, batch=b, face=f, cover=cover,
                 depth=1.0 / inv_plane, bary=inv / inv_sum, group=grp)


def floor_background(floor: Optional[Floor], cameras: Sequence[Camera], centre: np.ndarray, lighting: Lighting,
                     dtype=torch.float32, device=None) -> Tensor:
    """[V,H,W,3] display-space background: the lit checkerboard floor by ray casting, white elsewhere."""
    H, W = cameras[0].height, cameras[0].width
    out = []
    for cam in cameras:
        img = torch.ones(H, W, 3, dtype=torch.float64)
        if floor is not None:
            fx, fy, cx, cy = cam.intrinsics()
            xs = (torch.arange(W, dtype=torch.float64) + 0.5 - cx) / fx
            ys = -(torch.arange(H, dtype=torch.float64) + 0.5 - cy) / fy
            dirs_c = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None], -torch.ones(H, W, dtype=torch.float64)), -1)
            c2w = torch.as_tensor(cam.camera_to_world)
            dirs = dirs_c @ c2w[:3, :3].T
            eye = c2w[:3, 3]
            t = (floor.y - eye[1]) / torch.where(dirs[..., 1].abs() < 1e-12, torch.full_like(dirs[..., 1], 1e-12), dirs[..., 1])
            hit = eye + t[..., None] * dirs
            depth = t  # along the unit-z camera ray, so t is the view depth
            he = floor.half_extent
            inside = ((t > cam.near) & (depth < cam.far) & ((hit[..., 0] - floor.cx).abs() <= he)
                      & ((hit[..., 2] - floor.cz).abs() <= he))
            i = torch.floor((hit[..., 0] - floor.cx + he) / floor.square)
            k = torch.floor((hit[..., 2] - floor.cz + he) / floor.square)
            light_sq = ((i + k) % 2 == 0)[..., None]
            alb = torch.where(light_sq, torch.tensor(floor.light, dtype=torch.float64),
                              torch.tensor(floor.dark, dtype=torch.float64))
            lp, li = lighting.light_for(cam, centre)
            n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(hit)
            lin = pbr_shade(alb, n, hit, eye, torch.as_tensor(lp), torch.tensor([li], dtype=torch.float64),
                            lighting.ambient)
            img = torch.where(inside[..., None], to_display(lin), img)
        out.append(img)
    return torch.stack(out).to(dtype=dtype, device=device)


@dataclass
class SoftRender:
    rgb: Tensor          # [V,F,H,W,3] display space 0..1 (white or floor background)
    silhouette: Tensor   # [V,F,H,W] soft coverage 0..1
    joints_px: Tensor    # [V,F,J,2]
    joints_ndc_depth: Tensor  # [V,F,J]


class SoftRenderer:
    """Differentiable renderer for one character under fixed cameras (all the same size).

    Build once (static mesh data, camera matrices, lighting, floor background), then call
    `render(rotations [F,J,4], translations [F,J,3])` as often as needed; both may require grad.
    `floor=None` gives a white background (silhouette losses); pass the RenderSet's floor to compare
    colour images with RenderMultiView's.
    """

    def __init__(self, character: Character, cameras: Sequence[Camera], *, centre=None, lighting: Lighting = Lighting(),
                 floor: Optional[Floor] = None, settings: SoftSettings = SoftSettings(), dtype=torch.float32,
                 device=None, shade: bool = True):
        torch.set_flush_denormal(True)
        self.character = character
        self.cameras = list(cameras)
        self.settings = settings
        self.lighting = lighting
        self.shade = shade
        self.dtype, self.device = dtype, device
        self.surfaces = surfaces_for(character, dtype, device)
        self.topologies = {id(s): Topology.of(s.mesh.vertices, s.mesh.faces, device) for s in self.surfaces}
        self.w2c, self.proj = camera_stack(self.cameras, dtype, device)
        self.H, self.W = self.cameras[0].height, self.cameras[0].width
        if centre is None:
            centre = np.concatenate([np.asarray(s.mesh.vertices) for s in self.surfaces]).mean(0)
        self.centre = np.asarray(centre, np.float64)
        lights = [lighting.light_for(c, self.centre) for c in self.cameras]
        self.light_pos = torch.as_tensor(np.stack([p for p, _ in lights]), dtype=dtype, device=device)
        self.light_int = torch.as_tensor([[i] for _, i in lights], dtype=dtype, device=device)
        self.eyes = torch.as_tensor(np.stack([c.eye for c in self.cameras]), dtype=dtype, device=device)
        self.near = torch.as_tensor([c.near for c in self.cameras], dtype=dtype, device=device)
        self.background = floor_background(floor, self.cameras, self.centre, lighting, dtype, device)

    def render(self, rotations: Tensor, translations: Tensor) -> SoftRender:
        verts, joints = skin_surfaces(self.character, self.surfaces, rotations.to(self.dtype), translations.to(self.dtype))
        return self.render_vertices(verts, joints)

    def render_vertices(self, verts: Sequence[Tensor], joints: Optional[Tensor] = None) -> SoftRender:
        """verts: per surface [F,N,3] world positions; joints [F,J,3] (optional, for projections)."""
        V, H, W = len(self.cameras), self.H, self.W
        F = verts[0].shape[0]
        B = V * F
        w2c, proj = self.w2c[:, None], self.proj[:, None]    # [V,1,4,4]
        all_pairs, colours = [], []
        zmin, zmax = None, None
        for surf, vw in zip(self.surfaces, verts):
            xy, _ = project_points(vw[None], w2c, proj, W, H)   # [V,F,N,2]
            cam = vw[None] @ self.w2c[:, None, :3, :3].transpose(-1, -2) + self.w2c[:, None, None, :3, 3]
            z = -cam[..., 2]                                     # view depth [V,F,N]
            near_b = self.near[:, None].expand(V, F).reshape(B)
            pr = rasterize_pairs(xy.reshape(B, -1, 2), z.reshape(B, -1), surf.faces, H, W, near_b, self.settings,
                                 self.topologies[id(surf)])
            colours.append(self._pair_colours(surf, vw, pr, F))
            all_pairs.append(pr)
            with torch.no_grad():
                zlo, zhi = z.min(), z.max()
                zmin = zlo if zmin is None else torch.minimum(zmin, zlo)
                zmax = zhi if zmax is None else torch.maximum(zmax, zhi)
        pix = torch.cat([p.pix for p in all_pairs])
        cover = torch.cat([p.cover for p in all_pairs])
        depth = torch.cat([p.depth for p in all_pairs])
        col = torch.cat(colours)
        npx = B * H * W
        # coverage: the max over a pixel's pairs. Interior edges are hard (see _coverage_terms), so
        # the max is the soft distance to the nearest silhouette edge; a union (1 - prod(1 - D)) would
        # double count where two silhouette triangles meet (convex vertices, front/back folds) and
        # fatten thin parts by up to a pixel.
        alpha = torch.zeros(npx, dtype=self.dtype, device=cover.device).scatter_reduce(
            0, pix, cover, reduce="amax", include_self=True)
        gamma = self.settings.gamma * float((zmax - zmin).clamp_min(1e-6)) if zmin is not None else 1.0
        # visibility: each pixel's reference depth is its nearest COVERING surface (coverage > 0.5;
        # the nearest tail where nothing covers it); nearer tails count by their coverage only,
        # farther surfaces fade as exp(-dz / gamma). A soft tail of a nearer triangle can then not
        # take over a pixel it does not cover (SoftRas's exp(-z/gamma) lets it).
        with torch.no_grad():
            d = depth.detach()
            inf = torch.full((npx,), torch.inf, dtype=self.dtype, device=cover.device)
            zc = inf.scatter_reduce(0, pix, torch.where(cover > 0.5, d, torch.full_like(d, torch.inf)), reduce="amin")
            za = inf.scatter_reduce(0, pix, d, reduce="amin")
            zref = torch.where(torch.isfinite(zc), zc, za)[pix]
        wgt = cover * torch.exp(-torch.relu(depth - zref) / gamma)
        wsum = torch.zeros(npx, dtype=self.dtype, device=cover.device).index_add(0, pix, wgt)
        csum = torch.zeros(npx, 3, dtype=self.dtype, device=cover.device).index_add(0, pix, wgt[:, None] * col)
        surf_col = csum / wsum.clamp_min(1e-12)[:, None]
        alpha = alpha.reshape(V, F, H, W)
        bg = self.background[:, None]
        rgb = alpha[..., None] * surf_col.reshape(V, F, H, W, 3) + (1.0 - alpha[..., None]) * bg
        if joints is None:
            jxy = torch.zeros(V, F, 0, 2, dtype=self.dtype, device=cover.device)
            jd = torch.zeros(V, F, 0, dtype=self.dtype, device=cover.device)
        else:
            jxy, jd = project_points(joints[None].to(self.dtype), w2c, proj, W, H)
        return SoftRender(rgb=rgb, silhouette=alpha, joints_px=jxy, joints_ndc_depth=jd)

    def _pair_colours(self, surf: Surface, vw: Tensor, pr: Pairs, F: int) -> Tensor:
        """Shaded display-space colour of every pair [P,3]."""
        fv = surf.faces[pr.face]                           # [P,3]
        albedo = surf.base_color.expand(pr.face.shape[0], 3)
        if surf.texture is not None:
            uv = (pr.bary[..., None] * surf.uvs[fv]).sum(1)
            uv = uv - torch.floor(uv.detach())             # GL_REPEAT
            grid = (uv * 2.0 - 1.0)[None, None]            # v down = grid y down (glTF convention)
            tex = torch.nn.functional.grid_sample(surf.texture, grid, mode="bilinear", align_corners=False)
            albedo = albedo * srgb_to_linear(tex[0, :, 0].T)
        if not self.shade:
            lin = albedo
            if surf.vertex_colors is not None:
                lin = lin * (pr.bary[..., None] * surf.vertex_colors[fv]).sum(1)
            return to_display(lin)
        frame = pr.batch % F
        view = torch.div(pr.batch, F, rounding_mode="floor")
        normals = vertex_normals(vw, surf.faces)           # [F,N,3]
        pos = (pr.bary[..., None] * vw[frame[:, None], fv]).sum(1)
        nrm = (pr.bary[..., None] * normals[frame[:, None], fv]).sum(1)
        lin = pbr_shade(albedo, nrm, pos, self.eyes[view], self.light_pos[view], self.light_int[view],
                        self.lighting.ambient)
        if surf.vertex_colors is not None:
            lin = lin * (pr.bary[..., None] * surf.vertex_colors[fv]).sum(1)
        return to_display(lin)


def soft_render(character: Character, cameras: Sequence[Camera], rotations: Tensor, translations: Tensor,
                **kw) -> SoftRender:
    """One-shot convenience wrapper around SoftRenderer (build it once when rendering repeatedly)."""
    return SoftRenderer(character, cameras, dtype=rotations.dtype if rotations.is_floating_point() else torch.float32,
                        device=rotations.device, **kw).render(rotations, translations)
