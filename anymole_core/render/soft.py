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


# --- deferred soft rasteriser ---------------------------------------------------------------------

@dataclass(frozen=True)
class SoftSettings:
    """sigma_px: edge softness in pixels (0.5 level = the exact edge); radius: soft tails evaluated
    within radius * sigma pixels of contour triangles; gamma: an edge's soft tail blends over a
    surface only when nearer than it by gamma x the depth range of the drawn vertices; max_pairs:
    limit on (pixel, triangle) pairs per call (memory guard)."""

    sigma_px: float = 0.7
    radius: float = 5.0
    gamma: float = 1e-2
    max_pairs: int = 60_000_000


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

    @staticmethod
    def concatenate(parts: Sequence["Topology"], face_counts: Sequence[int]) -> "Topology":
        """One topology for meshes drawn together (face ids offset, no edges shared between meshes)."""
        fe, ef, e_off, f_off = [], [], 0, 0
        for t, nf in zip(parts, face_counts):
            fe.append(t.face_edges + e_off)
            ef.append(torch.where(t.edge_faces >= 0, t.edge_faces + f_off, t.edge_faces))
            e_off += t.edge_faces.shape[0]
            f_off += int(nf)
        return Topology(torch.cat(fe), torch.cat(ef))


def _box_pixels(x0: Tensor, y0: Tensor, x1: Tensor, y1: Tensor, chunk: int = 2_000_000):
    """Yield (item index [P], px [P], py [P]) over the inclusive pixel boxes of items, in chunks."""
    bw = x1 - x0 + 1
    cnt = bw * (y1 - y0 + 1)
    if len(cnt) == 0:
        return
    cum = torch.cumsum(cnt, 0)
    total = int(cum[-1])
    start = 0
    lo = 0
    n = len(cnt)
    while lo < n and start < total:
        hi = int(torch.searchsorted(cum, torch.tensor(start + chunk, device=cum.device), right=True))
        hi = min(max(hi, lo + 1), n)
        c = cnt[lo:hi]
        item = torch.repeat_interleave(torch.arange(lo, hi, device=cnt.device), c)
        first = cum[lo:hi] - c
        k = torch.arange(start, int(cum[hi - 1]), device=cnt.device) - first[item - lo]
        w = bw[item]
        yield item, x0[item] + k % w, y0[item] + torch.div(k, w, rounding_mode="floor")
        start = int(cum[hi - 1])
        lo = hi


@dataclass
class Visibility:
    """Non-differentiable visibility of B images of one mesh (flat pixel index p = b*H*W + y*W + x).

    front [B*H*W] long: the nearest triangle covering the pixel centre (-1: none); front_depth its view
    depth; solid [B*H*W] bool: covered by a triangle without silhouette edges (coverage exactly 1);
    alpha_pair / edge_pair [B*H*W] long: the contour pair of largest coverage (for alpha) and the pair
    of largest coverage nearer than the visible surface (an occluding edge's tail), -1 when none;
    pair_* the contour (pixel, triangle) pairs those index into.
    """

    front: Tensor
    front_depth: Tensor
    solid: Tensor
    alpha_pair: Tensor
    edge_pair: Tensor
    pair_face: Tensor
    pair_batch: Tensor
    pair_px: Tensor
    pair_py: Tensor
    pair_sil: Tensor


def visibility(xy: Tensor, depth: Tensor, faces: Tensor, height: int, width: int, near: Tensor,
               settings: SoftSettings, topology: Optional[Topology] = None) -> Visibility:
    """The z-buffer and the contour tails of B images (no gradients; see Visibility).

    xy [B,N,2] pixels, depth [B,N] view depth (> 0 in front), faces [Fc,3], near [B]. Without a
    topology every edge counts as a silhouette edge."""
    B, Fc = xy.shape[0], faces.shape[0]
    dev, dt = xy.device, xy.dtype
    HW = height * width
    npx = B * HW
    r = settings.radius * settings.sigma_px
    with torch.no_grad():
        xy, depth = xy.detach(), depth.detach()
        txy = xy[:, faces]                       # [B,Fc,3,2]
        tz = depth[:, faces]                     # [B,Fc,3]
        a, b, c = txy[:, :, 0], txy[:, :, 1], txy[:, :, 2]
        area = _cross2(b[..., 0] - a[..., 0], b[..., 1] - a[..., 1], c[..., 0] - a[..., 0], c[..., 1] - a[..., 1])
        orient = torch.sign(area) * (area.abs() > 1e-10)
        sil = torch.ones(B, Fc, 3, dtype=torch.bool, device=dev) if topology is None else topology.silhouette_edges(orient)
        front_ok = (tz.min(-1).values > near[:, None]) & (orient != 0)
        lo = txy.min(2).values
        hi = txy.max(2).values
        # --- z-buffer: pixel centres i + 0.5 inside the triangle -----------------------------------
        x0 = torch.ceil(lo[..., 0] - 0.5).clamp_min(0).long()
        y0 = torch.ceil(lo[..., 1] - 0.5).clamp_min(0).long()
        x1 = torch.floor(hi[..., 0] - 0.5).clamp_max(width - 1).long()
        y1 = torch.floor(hi[..., 1] - 0.5).clamp_max(height - 1).long()
        ok = front_ok & (x1 >= x0) & (y1 >= y0)
        ids = torch.nonzero(ok.reshape(-1))[:, 0]
        _check_pairs(((x1 - x0 + 1) * (y1 - y0 + 1)).reshape(-1)[ids], settings)
        # per triangle: 3 edge functions (+ inside, scaled to barycentrics) and 1/z as planes in (x, y)
        inv_a = 1.0 / torch.where(area.abs() < 1e-12, torch.full_like(area, 1e-12), area)
        coef = []
        for p0, p1 in ((b, c), (c, a), (a, b)):             # barycentric of a, b, c
            ex, ey = p1[..., 0] - p0[..., 0], p1[..., 1] - p0[..., 1]
            # cross(p1 - p0, p - p0) = ex (py - p0y) - ey (px - p0x)
            coef.append(torch.stack([-ey * inv_a, ex * inv_a, (ey * p0[..., 0] - ex * p0[..., 1]) * inv_a], -1))
        coef = torch.stack(coef, -2)                         # [B,Fc,3,3] bary = coef @ (x, y, 1)
        iz = (coef * (1.0 / tz.clamp_min(1e-12))[..., None]).sum(-2)   # [B,Fc,3] 1/z plane
        table = torch.cat([coef.reshape(B, Fc, 9), iz], -1).reshape(B * Fc, 12)
        noncontour = ~sil.any(-1).reshape(-1)
        zbuf = torch.full((npx,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=dev)
        solid = torch.zeros(npx, dtype=torch.bool, device=dev)
        for item, px, py in _box_pixels(x0.reshape(-1)[ids], y0.reshape(-1)[ids], x1.reshape(-1)[ids],
                                        y1.reshape(-1)[ids]):
            bf = ids[item]
            t = table[bf]
            fx, fy = px.to(dt) + 0.5, py.to(dt) + 0.5
            l0 = t[:, 0] * fx + t[:, 1] * fy + t[:, 2]
            l1 = t[:, 3] * fx + t[:, 4] * fy + t[:, 5]
            l2 = t[:, 6] * fx + t[:, 7] * fy + t[:, 8]
            inside = (l0 >= 0) & (l1 >= 0) & (l2 >= 0)
            izp = t[:, 9] * fx + t[:, 10] * fy + t[:, 11]
            bf, px, py, izp = bf[inside], px[inside], py[inside], izp[inside]
            pix = torch.div(bf, Fc, rounding_mode="floor") * HW + py * width + px
            zbits = (1.0 / izp.clamp_min(1e-30)).to(torch.float32).view(torch.int32).to(torch.int64)
            zbuf.scatter_reduce_(0, pix, (zbits << 32) | (bf % Fc), reduce="amin")
            solid[pix[noncontour[bf]]] = True
        covered = zbuf != torch.iinfo(torch.int64).max
        front = torch.where(covered, zbuf & 0xFFFFFFFF, torch.full_like(zbuf, -1))
        front_depth = torch.where(covered, (zbuf >> 32).to(torch.int32).view(torch.float32).to(dt),
                                  torch.full((npx,), torch.inf, dtype=dt, device=dev))
        # --- contour tails: triangles with a silhouette edge, boxes widened by the soft radius ------
        cont = front_ok & sil.any(-1)
        x0 = torch.floor(lo[..., 0] - r - 0.5).clamp_min(0).long()
        y0 = torch.floor(lo[..., 1] - r - 0.5).clamp_min(0).long()
        x1 = torch.floor(hi[..., 0] + r - 0.5).add(1).clamp_max(width - 1).long()
        y1 = torch.floor(hi[..., 1] + r - 0.5).add(1).clamp_max(height - 1).long()
        cont &= (x1 >= x0) & (y1 >= y0)
        ids = torch.nonzero(cont.reshape(-1))[:, 0]
        _check_pairs(((x1 - x0 + 1) * (y1 - y0 + 1)).reshape(-1)[ids], settings)
        silf = sil.reshape(B * Fc, 3)
        keep_l = []
        for item, px, py in _box_pixels(x0.reshape(-1)[ids], y0.reshape(-1)[ids], x1.reshape(-1)[ids],
                                        y1.reshape(-1)[ids]):
            bf = ids[item]
            t = table[bf]
            fx, fy = px.to(dt) + 0.5, py.to(dt) + 0.5
            # barycentrics x 2*area = edge function; scaled by the edge length it is a line distance
            l = torch.stack([t[:, 0] * fx + t[:, 1] * fy + t[:, 2], t[:, 3] * fx + t[:, 4] * fy + t[:, 5],
                             t[:, 6] * fx + t[:, 7] * fy + t[:, 8]], -1)
            g = t[:, [0, 3, 6]].square() + t[:, [1, 4, 7]].square()
            dist = l * torch.rsqrt(g.clamp_min(1e-30))        # signed distance to each edge line
            s = silf[bf][:, [1, 2, 0]]                         # bary of a <-> edge bc, etc.
            keep = (dist > -r).all(-1) & ~((dist < 0) & ~s).any(-1)
            keep_l.append(torch.stack([bf[keep], px[keep], py[keep]], 0))
        kp = torch.cat(keep_l, 1) if keep_l else torch.zeros(3, 0, dtype=torch.long, device=dev)
        bf, px, py = kp[0], kp[1], kp[2]
        bi = torch.div(bf, Fc, rounding_mode="floor")
        f = bf - bi * Fc
        sil_p = silf[bf]
        sd, bary, _ = _coverage_terms(txy.reshape(B * Fc, 3, 2)[bf], px.to(dt) + 0.5, py.to(dt) + 0.5, sil_p)
        cover = torch.sigmoid(sd.clamp(-60.0 * settings.sigma_px, 60.0 * settings.sigma_px) / settings.sigma_px)
        pix = bi * HW + py * width + px
        P = len(pix)
        pid = torch.arange(P, device=dev)
        q = (cover.clamp(0, 1) * (2 ** 30)).to(torch.int64) << 32
        alpha_key = torch.full((npx,), -1, dtype=torch.int64, device=dev)
        alpha_key.scatter_reduce_(0, pix, q | pid, reduce="amax")
        # plane depth of the pair's triangle at the pixel (unclamped barycentrics), for occlusion
        izp = (table[bf, 9] * (px.to(dt) + 0.5) + table[bf, 10] * (py.to(dt) + 0.5) + table[bf, 11])
        zspan = float(depth.max() - depth.min()) if depth.numel() else 1.0
        zp = 1.0 / izp.clamp_min(1e-30)
        fr = front[pix]
        eligible = (fr < 0) | ((zp < front_depth[pix] - settings.gamma * max(zspan, 1e-9)) & (fr != f))
        edge_key = torch.full((npx,), -1, dtype=torch.int64, device=dev)
        edge_key.scatter_reduce_(0, pix[eligible], (q | pid)[eligible], reduce="amax")
        alpha_pair = torch.where(alpha_key >= 0, alpha_key & 0xFFFFFFFF, alpha_key)
        edge_pair = torch.where(edge_key >= 0, edge_key & 0xFFFFFFFF, edge_key)
    return Visibility(front=front, front_depth=front_depth, solid=solid, alpha_pair=alpha_pair, edge_pair=edge_pair,
                      pair_face=f, pair_batch=bi, pair_px=px, pair_py=py, pair_sil=sil_p)


def _check_pairs(counts: Tensor, settings: SoftSettings) -> None:
    total = int(counts.sum()) if len(counts) else 0
    if total > settings.max_pairs:
        raise AnymoleError(f"soft render needs {total} pixel-triangle pairs (limit {settings.max_pairs}): "
                           "render fewer frames at once or a smaller size")


def _perspective_bary(fxy: Tensor, fz: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """Perspective-correct barycentrics [P,3] of pixel centres in triangles fxy [P,3,2] (clamped to
    the triangle, so a pixel outside takes the attributes of the nearest point of the triangle)."""
    ax, ay = fxy[:, 0, 0], fxy[:, 0, 1]
    bx, by = fxy[:, 1, 0], fxy[:, 1, 1]
    cx, cy = fxy[:, 2, 0], fxy[:, 2, 1]
    area = _cross2(bx - ax, by - ay, cx - ax, cy - ay)
    safe = torch.where(area.abs() < 1e-12, torch.full_like(area, 1e-12), area)
    la = _cross2(bx - px, by - py, cx - px, cy - py) / safe
    lb = _cross2(cx - px, cy - py, ax - px, ay - py) / safe
    bc = torch.stack([la, lb, 1.0 - la - lb], -1).clamp(0.0, 1.0)
    inv = bc / fz
    return inv / inv.sum(-1, keepdim=True).clamp_min(1e-30)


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
        # all surfaces drawn as one mesh: global vertex / face numbering, per-face surface id
        nv = [s.vertices.shape[0] for s in self.surfaces]
        nf = [s.faces.shape[0] for s in self.surfaces]
        self._v_off = np.concatenate([[0], np.cumsum(nv)]).astype(int)
        self._f_off = np.concatenate([[0], np.cumsum(nf)]).astype(int)
        self.faces = torch.cat([s.faces + int(o) for s, o in zip(self.surfaces, self._v_off)])
        self.topology = Topology.concatenate([Topology.of(s.mesh.vertices, s.mesh.faces, device) for s in self.surfaces], nf)
        self.face_color = torch.cat([s.base_color.expand(n, 3) for s, n in zip(self.surfaces, nf)])
        self.has_vcol = any(s.vertex_colors is not None for s in self.surfaces)
        self.vcol = torch.cat([s.vertex_colors if s.vertex_colors is not None
                               else torch.ones(n, 3, dtype=dtype, device=device) for s, n in zip(self.surfaces, nv)])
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
        B, HW = V * F, H * W
        npx = B * HW
        vw = torch.cat(list(verts), 1) if len(verts) > 1 else verts[0]          # [F,N,3]
        w2c, proj = self.w2c[:, None], self.proj[:, None]                        # [V,1,4,4]
        xy, _ = project_points(vw[None], w2c, proj, W, H)                       # [V,F,N,2]
        cam = vw[None] @ self.w2c[:, None, :3, :3].transpose(-1, -2) + self.w2c[:, None, None, :3, 3]
        xy, z = xy.reshape(B, -1, 2), (-cam[..., 2]).reshape(B, -1)             # view depth > 0 in front
        near_b = self.near[:, None].expand(V, F).reshape(B)
        vis = visibility(xy, z, self.faces, H, W, near_b, self.settings, self.topology)
        dt, dev = xy.dtype, xy.device
        # soft coverage of the chosen contour pairs: the alpha pair where the pixel is not solid,
        # and the tail of an occluding edge (edge pair)
        a_pix = torch.nonzero((vis.alpha_pair >= 0) & ~vis.solid)[:, 0]
        e_pix = torch.nonzero(vis.edge_pair >= 0)[:, 0]
        sel = torch.cat([vis.alpha_pair[a_pix], vis.edge_pair[e_pix]])
        sb, sf = vis.pair_batch[sel], vis.pair_face[sel]
        spx, spy = vis.pair_px[sel].to(dt) + 0.5, vis.pair_py[sel].to(dt) + 0.5
        s_xy = xy[sb[:, None], self.faces[sf]]
        sd, _, _ = _coverage_terms(s_xy, spx, spy, vis.pair_sil[sel])
        sig = self.settings.sigma_px
        cover = torch.sigmoid(sd.clamp(-60.0 * sig, 60.0 * sig) / sig)
        cov_a, cov_e = cover[:len(a_pix)], cover[len(a_pix):]
        alpha = vis.solid.to(dt).index_put((a_pix,), cov_a)
        # shading: the front triangle at covered pixels, the edge pair's triangle at edge pixels
        f_pix = torch.nonzero(vis.front >= 0)[:, 0]
        fb = torch.div(f_pix, HW, rounding_mode="floor")
        rem = f_pix - fb * HW
        fpy = torch.div(rem, W, rounding_mode="floor")
        fpx = rem - fpy * W
        nE = len(e_pix)
        cols = self._shade(torch.cat([fb, sb[len(a_pix):]]), torch.cat([vis.front[f_pix], sf[len(a_pix):]]),
                           torch.cat([fpx.to(dt) + 0.5, spx[len(a_pix):]]), torch.cat([fpy.to(dt) + 0.5, spy[len(a_pix):]]),
                           xy, z, vw, F)
        c_front, c_edge = cols[:len(f_pix)], cols[len(f_pix):]
        surf = torch.zeros(npx, 3, dtype=dt, device=dev).index_put((f_pix,), c_front)
        if nE:
            under = surf[e_pix]
            covered = (vis.front[e_pix] >= 0)[:, None]
            mix = torch.where(covered, cov_e[:, None] * c_edge + (1.0 - cov_e[:, None]) * under, c_edge)
            surf = surf.index_put((e_pix,), mix)
        if len(sel) == 0 and len(f_pix) == 0:
            alpha = alpha + 0.0 * xy.sum()                   # keep the graph connected (nothing in view)
        alpha = alpha.reshape(V, F, H, W)
        bg = self.background[:, None]
        rgb = bg + alpha[..., None] * (surf.reshape(V, F, H, W, 3) - bg)
        if joints is None:
            jxy = torch.zeros(V, F, 0, 2, dtype=self.dtype, device=dev)
            jd = torch.zeros(V, F, 0, dtype=self.dtype, device=dev)
        else:
            jxy, jd = project_points(joints[None].to(self.dtype), w2c, proj, W, H)
        return SoftRender(rgb=rgb, silhouette=alpha, joints_px=jxy, joints_ndc_depth=jd)

    def _shade(self, batch: Tensor, face: Tensor, px: Tensor, py: Tensor, xy: Tensor, z: Tensor, vw: Tensor,
               F: int) -> Tensor:
        """Display-space colour [P,3] of triangle `face` of image `batch` at pixel centres (px, py)."""
        fv = self.faces[face]                                  # [P,3]
        bi = batch[:, None]
        bary = _perspective_bary(xy[bi, fv], z[bi, fv], px, py)[..., None]   # [P,3,1]
        albedo = self.face_color[face]
        for k, s in enumerate(self.surfaces):
            if s.texture is None:
                continue
            lo, hi = int(self._f_off[k]), int(self._f_off[k + 1])
            m = torch.nonzero((face >= lo) & (face < hi))[:, 0]
            if len(m) == 0:
                continue
            uv = (bary[m] * s.uvs[fv[m] - int(self._v_off[k])]).sum(1)
            uv = uv - torch.floor(uv.detach())                  # GL_REPEAT
            grid = (uv * 2.0 - 1.0)[None, None]                 # v down = grid y down (glTF convention)
            tex = torch.nn.functional.grid_sample(s.texture, grid, mode="bilinear", align_corners=False)
            albedo = albedo.index_put((m,), albedo[m] * srgb_to_linear(tex[0, :, 0].T))
        if not self.shade:
            lin = albedo
        else:
            frame = batch % F
            view = torch.div(batch, F, rounding_mode="floor")
            normals = vertex_normals(vw, self.faces)            # [F,N,3]
            fr = frame[:, None]
            pos = (bary * vw[fr, fv]).sum(1)
            nrm = (bary * normals[fr, fv]).sum(1)
            lin = pbr_shade(albedo, nrm, pos, self.eyes[view], self.light_pos[view], self.light_int[view],
                            self.lighting.ambient)
        if self.has_vcol:
            lin = lin * (bary * self.vcol[fv]).sum(1)
        return to_display(lin)


def soft_render(character: Character, cameras: Sequence[Camera], rotations: Tensor, translations: Tensor,
                **kw) -> SoftRender:
    """One-shot convenience wrapper around SoftRenderer (build it once when rendering repeatedly)."""
    return SoftRenderer(character, cameras, dtype=rotations.dtype if rotations.is_floating_point() else torch.float32,
                        device=rotations.device, **kw).render(rotations, translations)
