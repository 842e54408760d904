"""Differentiable renderer in pure torch, under the same camera, lighting and floor as the GL renderer.

Choice: a DEFERRED rasteriser of the skinned triangles with a soft outline (nvdiffrast-style, in
torch), not Gaussians on the surface and no longer a SoftRas-style sum over all nearby triangles.
- Visibility (no gradients): a z-buffer of (depth, triangle id) keys per pixel centre, filled by
  one scatter-min over the pixels of each triangle's box; back faces of closed meshes are skipped
  (a ray from outside meets a front face first). Then, for the pixels within `radius * sigma` of a
  silhouette edge (edge between a front- and a back-facing triangle), the nearest edge that lies on
  the OUTLINE there (the pixel just outside it is empty), and the nearest occluding edge.
- Differentiable pass: barycentrics of the chosen triangle at each pixel recomputed from the
  projected vertices, attributes interpolated (perspective-correct) and shaded; soft coverage
  alpha = sigmoid(+-distance to the outline edge / sigma) (+ inside, - outside), so the 0.5 level
  is exactly the hard silhouette (IoU with pyrender ~0.999) and alpha is continuous as the mesh
  moves: gradients agree with finite differences (tests/render/test_soft_raster.py). An occluding
  edge's soft tail blends its colour over the surface behind, so interior outlines get gradients.
- Shading: pyrender's PBR formula (mesh.frag, metallic 0). It is linear in the albedo, so the
  diffuse and specular terms are computed per vertex and interpolated (Gouraud; per-pixel shading
  is an option); base colour, vertex colours and UV textures as pyrender uses them (trilinear
  mipmaps with repeat wrap; the mip level from each triangle's texels per pixel).
- Cost grows with covered pixels plus the outline band, not with pixels x triangles (timings:
  benchmarks/bench_render.py, docs/EXPERIMENTS.md#soft-renderer-cost). Several torch threads on a
  loaded machine need OMP_WAIT_POLICY=PASSIVE (the package sets it before torch loads).
  torch.set_flush_denormal(True) is set (sigmoid tails).
Gradients reach vertices (hence root position and joint rotations through linear blend skinning)
through coverage, barycentric interpolation and shading.

The scene it draws (surfaces, skinning, vertex normals, headlight, floor) is render/scene.py's, the
same as the GL renderer's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import AnymoleError
from ..rig.skeleton import Character
from .cameras import Camera, Device, camera_stack, project_points
from .scene import Floor, Lighting, skin_surfaces, surfaces_for, vertex_normals

Tensor = torch.Tensor
BG_WHITE = (1.0, 1.0, 1.0)


# --- shading: pyrender's mesh.frag in torch ---------------------------------------------------

def srgb_to_linear(c: Tensor) -> Tensor:
    """pyrender's exact sRGB decode of base colour textures."""
    return torch.where(c >= 0.04045, ((c.clamp_min(0.0) + 0.055) / 1.055) ** 2.4, c / 12.92)


def pbr_terms(normal: Tensor, position: Tensor, eye: Tensor, light_pos: Tensor, light_intensity: Tensor,
              ambient: float) -> tuple[Tensor, Tensor]:
    """pyrender mesh.frag for a dielectric (metallic 0, roughness 1) under one point light + ambient,
    split as linear colour = albedo * diffuse + specular (both [...,1]); the shading is linear in the
    albedo, so the two geometric terms can be computed per vertex and interpolated (Gouraud).

    Inputs broadcast [...,3] (light_intensity [...,1])."""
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
    lit = nl * (light_intensity / dist2)
    diffuse = lit * (1.0 - F) * (1.0 - f0) / math.pi + ambient
    specular = lit * F * G * D / (4.0 * nl * nv + 0.001)
    return diffuse, specular


def pbr_shade(albedo: Tensor, normal: Tensor, position: Tensor, eye: Tensor, light_pos: Tensor,
              light_intensity: Tensor, ambient: float) -> Tensor:
    """pyrender mesh.frag for a dielectric (metallic 0, roughness 1) under one point light + ambient.

    All inputs broadcast [...,3] (light_intensity [...,1]); returns LINEAR colour (before the 1/2.2 gamma).
    """
    diffuse, specular = pbr_terms(normal, position, eye, light_pos, light_intensity, ambient)
    return albedo * diffuse + specular


def to_display(linear: Tensor) -> Tensor:
    """pyrender's output transfer: clamp(c ** (1/2.2), 0, 1); the gradient stays finite at 0."""
    return linear.clamp(1e-6, None).pow(1.0 / 2.2).clamp(0.0, 1.0)


# --- deferred soft rasteriser ---------------------------------------------------------------------

@dataclass(frozen=True)
class SoftSettings:
    """sigma_px: edge softness in pixels (0.5 level = the exact edge; 0.35 matches the GL renders'
    4x multisampling best, larger widens the gradients' reach); radius: coverage is evaluated within
    radius * sigma pixels of the outline (exactly 0 / 1 beyond); gamma: an occluding edge's tail
    blends over a surface only when nearer than it by gamma x the depth range of the drawn
    vertices; max_pairs: limit on enumerated (pixel, triangle or edge) candidates per call (memory
    guard); per_pixel_shading: evaluate the lighting per pixel from interpolated normals (as
    pyrender does) instead of per vertex (Gouraud: faster, and close to per-pixel except on very
    coarse meshes; docs/EXPERIMENTS.md#soft-renderer-cost)."""

    sigma_px: float = 0.5
    radius: float = 5.0
    gamma: float = 1e-2
    max_pairs: int = 60_000_000
    per_pixel_shading: bool = False


def _cross2(ax, ay, bx, by):
    return ax * by - ay * bx


@dataclass(frozen=True, eq=False)
class Topology:
    """Edge adjacency of a mesh, welded by bind-pose position (UV seams are not silhouette edges).
    face_edges [Fc,3] edge ids of (ab, bc, ca); edge_faces [E,2] adjacent faces (-1: boundary or
    non-manifold, always a silhouette). facing [Fc] (float or None): for a closed, consistently
    wound mesh, s with "s * screen area > 0" meaning front-facing (0: cannot tell, draw both sides).
    A ray from outside a closed surface first meets a front-facing triangle, so back-facing ones
    can be skipped: they change neither the visible surface nor the outer silhouette."""

    face_edges: Tensor
    edge_faces: Tensor
    facing: Optional[Tensor] = None

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray, device=None) -> "Topology":
        v = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        scale = max(float(np.ptp(v, axis=0).max()) if len(v) else 1.0, 1e-12)
        _, first, weld = np.unique(np.round(v / (scale * 1e-6)).astype(np.int64), axis=0, return_index=True,
                                   return_inverse=True)
        weld = weld.reshape(-1)
        f = weld[faces]
        directed = np.stack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], 1).reshape(-1, 2)
        pairs = np.sort(directed, 1)
        uniq, eid = np.unique(pairs, axis=0, return_inverse=True)
        eid = eid.reshape(-1)
        E = len(uniq)
        face_of = np.repeat(np.arange(len(f)), 3)
        cnt = np.bincount(eid, minlength=E)
        ef = np.full((E, 2), -1, np.int64)
        order = np.argsort(eid, kind="stable")
        starts = np.cumsum(cnt) - cnt
        first_f = face_of[order[starts]]
        second = face_of[order[np.minimum(starts + 1, len(order) - 1)]]
        ok = cnt == 2
        ef[ok, 0], ef[ok, 1] = first_f[ok], second[ok]
        # closed and consistently wound: every edge has two faces that traverse it in opposite directions
        facing = None
        if len(f) and ok.all():
            fwd = directed[:, 0] < directed[:, 1]
            n_fwd = np.bincount(eid, weights=fwd.astype(np.float64), minlength=E)
            if np.all(n_fwd == 1):
                p = v[first][f]                                  # welded positions [Fc,3,3]
                vol = float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum()) / 6.0
                if abs(vol) > 1e-9 * scale ** 3:
                    # outward winding is counter-clockwise in NDC (y up) = negative area in pixels (y down)
                    facing = torch.full((len(f),), -1.0 if vol > 0 else 1.0, device=device)
        return cls(torch.as_tensor(eid.reshape(-1, 3), device=device), torch.as_tensor(ef, device=device), facing)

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
        fe, ef, fc, e_off, f_off = [], [], [], 0, 0
        for t, nf in zip(parts, face_counts):
            fe.append(t.face_edges + e_off)
            ef.append(torch.where(t.edge_faces >= 0, t.edge_faces + f_off, t.edge_faces))
            fc.append(t.facing if t.facing is not None else torch.zeros(int(nf), device=t.face_edges.device))
            e_off += t.edge_faces.shape[0]
            f_off += int(nf)
        facing = torch.cat(fc) if any(t.facing is not None for t in parts) else None
        return Topology(torch.cat(fe), torch.cat(ef), facing)


def _box_pixels(x0: Tensor, y0: Tensor, x1: Tensor, y1: Tensor, chunk: int = 1_000_000):
    """Yield (item index [P], px [P], py [P]) over the inclusive pixel boxes of items, in chunks."""
    bw = x1 - x0 + 1
    cnt = bw * (y1 - y0 + 1)
    n = len(cnt)
    if n == 0:
        return
    cum = torch.cumsum(cnt, 0)
    # within-box offsets are split into (x, y) in floating point (exact below 2^24; integer
    # division is several times slower on the CPU)
    fdt = torch.float32 if int(cnt.max()) < 2 ** 22 else torch.float64
    bwf = bw.to(fdt)
    lo = 0
    while lo < n:
        start = int(cum[lo - 1]) if lo else 0
        hi = int(torch.searchsorted(cum, torch.tensor(start + chunk, device=cum.device), right=True))
        hi = min(max(hi, lo + 1), n)
        c = cnt[lo:hi]
        item = torch.repeat_interleave(torch.arange(lo, hi, device=cnt.device), c)
        k = (torch.arange(start, int(cum[hi - 1]), device=cnt.device) - (cum - cnt).index_select(0, item)).to(fdt)
        w = bwf.index_select(0, item)
        qy = torch.floor((k + 0.5) / w)
        yield item, x0.index_select(0, item) + (k - qy * w).long(), y0.index_select(0, item) + qy.long()
        lo = hi


@dataclass
class Visibility:
    """Non-differentiable visibility of B images of one mesh (flat pixel index p = b*H*W + y*W + x).

    front [B*H*W] long: the nearest triangle covering the pixel centre (-1: none); front_depth its
    view depth. The soft band: (pixel, silhouette edge) pairs within the soft radius, the edge given
    as image pair_b, triangle pair_f and edge pair_k (0: ab, 1: bc, 2: ca); alpha_pair [B*H*W] the
    pair giving the pixel's distance to the OUTLINE (the nearest silhouette edge with nothing drawn
    just outside it; any nearest edge for an uncovered pixel), edge_pair the nearest edge of a
    triangle nearer than the visible surface that the pixel lies outside of (an occluding edge's
    tail); -1 where none.
    """

    front: Tensor
    front_depth: Tensor
    alpha_pair: Tensor
    edge_pair: Tensor
    pair_b: Tensor
    pair_f: Tensor
    pair_k: Tensor
    pair_px: Tensor
    pair_py: Tensor


def _triangle_table(txy: Tensor, tz: Tensor) -> Tensor:
    """Per triangle [...,12]: barycentrics as planes in the pixel centre (x, y) (3 x-coefficients,
    3 y-coefficients, 3 constants) and the plane of 1/z (perspective-correct depth is linear in
    screen space)."""
    a, b, c = txy[..., 0, :], txy[..., 1, :], txy[..., 2, :]
    area = _cross2(b[..., 0] - a[..., 0], b[..., 1] - a[..., 1], c[..., 0] - a[..., 0], c[..., 1] - a[..., 1])
    inv_a = 1.0 / torch.where(area.abs() < 1e-12, torch.full_like(area, 1e-12), area)
    cx, cy, cc = [], [], []
    for p0, p1 in ((b, c), (c, a), (a, b)):                  # barycentric of a, b, c
        ex, ey = p1[..., 0] - p0[..., 0], p1[..., 1] - p0[..., 1]
        # cross(p1 - p0, p - p0) = ex (py - p0y) - ey (px - p0x)
        cx.append(-ey * inv_a)
        cy.append(ex * inv_a)
        cc.append((ey * p0[..., 0] - ex * p0[..., 1]) * inv_a)
    cx, cy, cc = (torch.stack(v, -1) for v in (cx, cy, cc))
    iz = 1.0 / tz.clamp_min(1e-12)
    izc = [(v * iz).sum(-1, keepdim=True) for v in (cx, cy, cc)]
    return torch.cat([cx, cy, cc] + izc, -1)


def _planes(tab: Tensor, fx: Tensor, fy: Tensor, rows: tuple[int, int, int]) -> Tensor:
    """Evaluate the plane rows (x-coefficient, y-coefficient, constant) of a gathered table [C,P]."""
    return torch.addcmul(torch.addcmul(tab[rows[2]], tab[rows[0]], fx), tab[rows[1]], fy)


def segment_distance(px: Tensor, py: Tensor, ax: Tensor, ay: Tensor, bx: Tensor, by: Tensor) -> Tensor:
    """Distance (pixels) from points to segments ab (differentiable; +1e-12 inside the sqrt)."""
    dx, dy = bx - ax, by - ay
    t = (((px - ax) * dx + (py - ay) * dy) / (dx * dx + dy * dy).clamp_min(1e-12)).clamp(0.0, 1.0)
    ex, ey = px - ax - t * dx, py - ay - t * dy
    return (ex * ex + ey * ey + 1e-12).sqrt()


_NO_KEY = torch.iinfo(torch.int64).max     # an empty slot of the scatter-min key buffers


def _zbuffer(txy: Tensor, drawn: Tensor, table: Tensor, height: int, width: int,
             settings: SoftSettings) -> tuple[Tensor, Tensor]:
    """(front [B*H*W] nearest drawn triangle at each pixel centre i + 0.5 or -1, its view depth or inf):
    one scatter-min of (depth bits, triangle) keys over the pixels of each triangle's box."""
    B, Fc = txy.shape[0], txy.shape[1]
    dev, dt = txy.device, txy.dtype
    HW = height * width
    npx = B * HW
    lo, hi = txy.min(2).values, txy.max(2).values
    x0 = torch.ceil(lo[..., 0] - 0.5).clamp_min(0).long()
    y0 = torch.ceil(lo[..., 1] - 0.5).clamp_min(0).long()
    x1 = torch.floor(hi[..., 0] - 0.5).clamp_max(width - 1).long()
    y1 = torch.floor(hi[..., 1] - 0.5).clamp_max(height - 1).long()
    ids = torch.nonzero((drawn & (x1 >= x0) & (y1 >= y0)).reshape(-1))[:, 0]
    x0, y0, x1, y1 = (v.reshape(-1).index_select(0, ids) for v in (x0, y0, x1, y1))
    _check_pairs((x1 - x0 + 1) * (y1 - y0 + 1), settings)
    zbuf = torch.full((npx + 1,), _NO_KEY, dtype=torch.int64, device=dev)    # slot npx: discarded
    for item, px, py in _box_pixels(x0, y0, x1, y1):
        bf = ids.index_select(0, item)
        t = table.index_select(1, bf)
        fx, fy = px.to(dt) + 0.5, py.to(dt) + 0.5
        inside = torch.minimum(torch.minimum(_planes(t, fx, fy, (0, 3, 6)), _planes(t, fx, fy, (1, 4, 7))),
                               _planes(t, fx, fy, (2, 5, 8))) >= 0
        izp = _planes(t, fx, fy, (9, 10, 11))
        b_ = torch.div(bf, Fc, rounding_mode="floor")
        pix = torch.where(inside, b_ * HW + py * width + px, npx)
        zbits = (1.0 / izp.clamp_min(1e-30)).to(torch.float32).view(torch.int32).to(torch.int64)
        zbuf.scatter_reduce_(0, pix, (zbits << 32) | (bf - b_ * Fc), reduce="amin")
    zbuf = zbuf[:npx]
    covered = zbuf != _NO_KEY
    front = torch.where(covered, zbuf & 0xFFFFFFFF, -1)
    front_depth = torch.where(covered, (zbuf >> 32).to(torch.int32).view(torch.float32).to(dt), torch.inf)
    return front, front_depth


def _band_pairs(txy: Tensor, area: Tensor, use: Tensor, r: float, height: int, width: int,
                settings: SoftSettings) -> tuple[Tensor, Tensor, Tensor]:
    """The (silhouette edge, pixel) pairs within r pixels: (eid [E] = (b*Fc + f)*3 + k of the used
    edges, etab [7,E] per edge (end a, direction d, 1/|d|^2, outward unit normal), kept [5,P] rows
    (edge item, px, py, distance * 2^20, segment parameter * 2^20))."""
    dev, dt = txy.device, txy.dtype
    p0 = txy
    p1 = txy[:, :, [1, 2, 0]]                            # edges ab, bc, ca
    x0 = torch.floor(torch.minimum(p0[..., 0], p1[..., 0]) - r - 0.5).add(1).clamp_min(0).long()
    y0 = torch.floor(torch.minimum(p0[..., 1], p1[..., 1]) - r - 0.5).add(1).clamp_min(0).long()
    x1 = torch.floor(torch.maximum(p0[..., 0], p1[..., 0]) + r - 0.5).clamp_max(width - 1).long()
    y1 = torch.floor(torch.maximum(p0[..., 1], p1[..., 1]) + r - 0.5).clamp_max(height - 1).long()
    use = use & (x1 >= x0) & (y1 >= y0)
    eid = torch.nonzero(use.reshape(-1))[:, 0]           # (b*Fc + f)*3 + k
    x0, y0, x1, y1 = (v.reshape(-1).index_select(0, eid) for v in (x0, y0, x1, y1))
    _check_pairs((x1 - x0 + 1) * (y1 - y0 + 1), settings)
    # per edge: end a, direction d, 1/|d|^2, outward unit normal (away from its triangle)
    sgn = torch.where(area >= 0, 1.0, -1.0).to(dt)[..., None]        # [B,Fc,1]
    d = p1 - p0
    nrm = torch.stack([d[..., 1], -d[..., 0]], -1) * sgn[..., None]  # outward for either winding
    nrm = nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    etab = torch.cat([p0, d, (1.0 / (d * d).sum(-1, keepdim=True).clamp_min(1e-12)), nrm], -1)
    etab = etab.reshape(-1, 7).index_select(0, eid).T.contiguous()   # [7, E]
    keep_l = []
    for item, px, py in _box_pixels(x0, y0, x1, y1):
        e = etab.index_select(1, item)
        fx, fy = px.to(dt) + 0.5, py.to(dt) + 0.5
        rx, ry = fx - e[0], fy - e[1]
        tt = ((rx * e[2] + ry * e[3]) * e[4]).clamp(0.0, 1.0)
        ex, ey = rx - tt * e[2], ry - tt * e[3]
        dist = (ex * ex + ey * ey).sqrt()
        k = torch.nonzero(dist <= r)[:, 0]
        keep_l.append(torch.stack([item.index_select(0, k), px.index_select(0, k), py.index_select(0, k),
                                   (dist.index_select(0, k) * 2 ** 20).long(),
                                   (tt.index_select(0, k) * 2 ** 20).long()], 0))
    kp = torch.cat(keep_l, 1) if keep_l else torch.zeros(5, 0, dtype=torch.long, device=dev)
    return eid, etab, kp


def _nearest_pair(pix: Tensor, key: Tensor, where: Tensor, npx: int) -> Tensor:
    """[npx] per pixel the pair (index into `pix`) of smallest key among those `where` holds; -1: none."""
    buf = torch.full((npx + 1,), _NO_KEY, dtype=torch.int64, device=pix.device)
    buf.scatter_reduce_(0, torch.where(where, pix, npx), key, reduce="amin")
    return torch.where(buf[:npx] != _NO_KEY, buf[:npx] & 0xFFFFFFFF, -1)


def visibility(xy: Tensor, depth: Tensor, faces: Tensor, height: int, width: int, near: Tensor,
               settings: SoftSettings, topology: Optional[Topology] = None, cull: bool = True) -> Visibility:
    """The z-buffer and the soft band of B images (no gradients; see Visibility).

    xy [B,N,2] pixels, depth [B,N] view depth (> 0 in front), faces [Fc,3], near [B]. Without a
    topology every triangle edge counts as a silhouette edge (interior ones then never qualify as
    outline: pixels just across them are covered). With a closed mesh's topology, back faces are
    skipped (cull).
    """
    B, Fc = xy.shape[0], faces.shape[0]
    dev, dt = xy.device, xy.dtype
    HW = height * width
    npx = B * HW
    r = settings.radius * settings.sigma_px
    with torch.no_grad():
        xy, depth = xy.detach(), depth.detach()
        txy = xy[:, faces]                       # [B,Fc,3,2]
        tz = depth[:, faces]                     # [B,Fc,3]
        e1, e2 = txy[:, :, 1] - txy[:, :, 0], txy[:, :, 2] - txy[:, :, 0]
        area = _cross2(e1[..., 0], e1[..., 1], e2[..., 0], e2[..., 1])
        orient = torch.sign(area) * (area.abs() > 1e-10)
        sil = torch.ones(B, Fc, 3, dtype=torch.bool, device=dev) if topology is None else topology.silhouette_edges(orient)
        drawn = (tz.min(-1).values > near[:, None]) & (orient != 0)
        if cull and topology is not None and topology.facing is not None:
            drawn &= orient * topology.facing.to(orient.dtype) >= 0     # skip back faces of closed meshes
        table = _triangle_table(txy, tz).reshape(B * Fc, 12).T.contiguous()   # [12, B*Fc]
        front, front_depth = _zbuffer(txy, drawn, table, height, width, settings)
        covered = front >= 0
        eid, etab, kp = _band_pairs(txy, area, drawn[..., None] & sil, r, height, width, settings)
        item, px, py, dq = kp[0], kp[1], kp[2], kp[3]
        tt = kp[4].to(dt) / 2 ** 20
        e = etab.index_select(1, item)
        fx, fy = px.to(dt) + 0.5, py.to(dt) + 0.5
        code = eid.index_select(0, item)
        bf = torch.div(code, 3, rounding_mode="floor")
        bi = torch.div(bf, Fc, rounding_mode="floor")
        f = bf - bi * Fc
        kk = code - bf * 3
        pix = bi * HW + py * width + px
        # is the edge on the outline here? the pixel one step outside its nearest point is empty
        ax = torch.floor(e[0] + tt * e[2] + e[5]).long()
        ay = torch.floor(e[1] + tt * e[3] + e[6]).long()
        inimg = (ax >= 0) & (ax < width) & (ay >= 0) & (ay < height)
        across = torch.where(inimg, bi * HW + ay.clamp(0, height - 1) * width + ax.clamp(0, width - 1), 0)
        outline = ~(inimg & covered[across])
        cov_p = covered[pix]
        key = (dq << 32) | torch.arange(len(pix), device=dev)
        alpha_pair = _nearest_pair(pix, key, outline | ~cov_p, npx)
        # an occluding edge: the pixel outside the edge, covered by another triangle that is farther
        # than this edge's triangle (its plane extended to the pixel) by a margin
        outside = (fx - e[0]) * e[5] + (fy - e[1]) * e[6] > 0
        zp = 1.0 / _planes(table.index_select(1, bf), fx, fy, (9, 10, 11)).clamp_min(1e-30)
        zspan = float(depth.max() - depth.min()) if depth.numel() else 1.0
        occl = cov_p & outside & (front[pix] != f) & (zp < front_depth[pix] - settings.gamma * max(zspan, 1e-9))
        edge_pair = _nearest_pair(pix, key, occl, npx)
        edge_pair = torch.where(covered, edge_pair, alpha_pair)   # uncovered: the colour of the nearest edge
    return Visibility(front=front, front_depth=front_depth, alpha_pair=alpha_pair, edge_pair=edge_pair,
                      pair_b=bi, pair_f=f, pair_k=kk, pair_px=px, pair_py=py)


def _check_pairs(counts: Tensor, settings: SoftSettings) -> None:
    total = int(counts.sum()) if len(counts) else 0
    if total > settings.max_pairs:
        raise AnymoleError(f"soft render needs {total} pixel-triangle pairs (limit {settings.max_pairs}): "
                           "render fewer frames at once or a smaller size")


def _perspective_bary(fxy: Tensor, inv_z: Tensor, px: Tensor, py: Tensor) -> Tensor:
    """Perspective-correct barycentrics [P,3] of pixel centres in triangles fxy [P,3,2] with vertex
    inverse depths inv_z [P,3] (clamped to the triangle: a pixel outside takes the attributes of
    the triangle's edge)."""
    ax, ay = fxy[:, 0, 0], fxy[:, 0, 1]
    bx, by = fxy[:, 1, 0], fxy[:, 1, 1]
    cx, cy = fxy[:, 2, 0], fxy[:, 2, 1]
    area = _cross2(bx - ax, by - ay, cx - ax, cy - ay)
    safe = torch.where(area.abs() < 1e-12, torch.full_like(area, 1e-12), area)
    la = _cross2(bx - px, by - py, cx - px, cy - py) / safe
    lb = _cross2(cx - px, cy - py, ax - px, ay - py) / safe
    bc = torch.stack([la, lb, 1.0 - la - lb], -1).clamp(0.0, 1.0)
    inv = bc * inv_z
    return inv / inv.sum(-1, keepdim=True).clamp_min(1e-30)


def _mip_pyramid(texture: Tensor) -> list[Tensor]:
    """[1,3,h,w] -> levels down to 1x1 (2x2 box filter; odd sizes floor, as GL), each padded by one
    texel on every side with the opposite edge (GL_REPEAT for bilinear lookups)."""
    levels = [texture]
    while max(levels[-1].shape[-2:]) > 1:
        t = levels[-1]
        h, w = max(t.shape[-2] // 2, 1), max(t.shape[-1] // 2, 1)
        levels.append(torch.nn.functional.adaptive_avg_pool2d(t, (h, w)))
    return [torch.nn.functional.pad(t, (1, 1, 1, 1), mode="circular") for t in levels]


def _sample_trilinear(levels: Sequence[Tensor], uv: Tensor, lod: Optional[Tensor]) -> Tensor:
    """Colours [P,3] at uv [P,2] (in [0, 1), v down) of padded mip levels, blending the two levels
    around lod [P] (bilinear within a level, repeat wrap; level 0 where lod is None), as
    GL_LINEAR_MIPMAP_LINEAR."""

    def at(level: int, sel: Optional[Tensor]) -> Tensor:
        t = levels[level]
        h, w = t.shape[-2] - 2, t.shape[-1] - 2
        u = uv if sel is None else uv[sel]
        scale = torch.tensor([w / (w + 2.0), h / (h + 2.0)], dtype=u.dtype, device=u.device)
        shift = torch.tensor([1.0 / (w + 2.0), 1.0 / (h + 2.0)], dtype=u.dtype, device=u.device)
        grid = ((u * scale + shift) * 2.0 - 1.0)[None, None]   # v down = grid y down (glTF convention)
        return torch.nn.functional.grid_sample(t, grid, mode="bilinear", align_corners=False)[0, :, 0].T

    if lod is None:
        return at(0, None)
    top = len(levels) - 1
    lod = lod.clamp(0.0, float(top))
    lo = torch.floor(lod).long().clamp_max(max(top - 1, 0))
    frac = (lod - lo.to(lod.dtype)).clamp(0.0, 1.0)[:, None] if top > 0 else torch.zeros_like(lod)[:, None]
    out = torch.zeros(uv.shape[0], 3, dtype=uv.dtype, device=uv.device)
    for level in torch.unique(lo).tolist():
        sel = torch.nonzero(lo == level)[:, 0]
        c = at(level, sel)
        if top > 0:
            c = c + frac[sel] * (at(level + 1, sel) - c)
        out = out.index_put((sel,), c)
    return out


#: sub-pixel sample positions of 4x multisampling (the standard rotated grid), as GL resolves them
MSAA4 = ((0.375, 0.125), (0.875, 0.375), (0.125, 0.625), (0.625, 0.875))


def floor_background(floor: Optional[Floor], cameras: Sequence[Camera], centre: np.ndarray, lighting: Lighting,
                     dtype: torch.dtype = torch.float32, device: Device = None,
                     samples: Sequence[tuple[float, float]] = MSAA4) -> Tensor:
    """[V,H,W,3] display-space background: the lit checkerboard floor by ray casting, white elsewhere,
    averaged over `samples` sub-pixel positions (as the GL render's multisample resolve does)."""
    H, W = cameras[0].height, cameras[0].width
    out = []
    for cam in cameras:
        if floor is None:
            out.append(torch.ones(H, W, 3, dtype=torch.float64))
            continue
        acc = torch.zeros(H, W, 3, dtype=torch.float64)
        fx, fy, cx, cy = cam.intrinsics()
        c2w = torch.as_tensor(np.array(cam.camera_to_world))
        eye = c2w[:3, 3]
        lp, li = lighting.light_for(cam, centre)
        he = floor.half_extent
        for ox, oy in samples:
            xs = (torch.arange(W, dtype=torch.float64) + ox - cx) / fx
            ys = -(torch.arange(H, dtype=torch.float64) + oy - cy) / fy
            dirs_c = torch.stack(torch.broadcast_tensors(xs[None, :], ys[:, None], -torch.ones(H, W, dtype=torch.float64)), -1)
            dirs = dirs_c @ c2w[:3, :3].T
            t = (floor.y - eye[1]) / torch.where(dirs[..., 1].abs() < 1e-12, torch.full_like(dirs[..., 1], 1e-12), dirs[..., 1])
            hit = eye + t[..., None] * dirs   # t is the view depth (unit-z camera rays)
            inside = ((t > cam.near) & (t < cam.far) & ((hit[..., 0] - floor.cx).abs() <= he)
                      & ((hit[..., 2] - floor.cz).abs() <= he))
            i = torch.floor((hit[..., 0] - floor.cx + he) / floor.square)
            k = torch.floor((hit[..., 2] - floor.cz + he) / floor.square)
            light_sq = ((i + k) % 2 == 0)[..., None]
            alb = torch.where(light_sq, torch.tensor(floor.light, dtype=torch.float64),
                              torch.tensor(floor.dark, dtype=torch.float64))
            n = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64).expand_as(hit)
            lin = pbr_shade(alb, n, hit, eye, torch.as_tensor(lp), torch.tensor([li], dtype=torch.float64),
                            lighting.ambient)
            acc += torch.where(inside[..., None], to_display(lin), torch.ones_like(lin))
        out.append(acc / len(samples))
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

    def __init__(self, character: Character, cameras: Sequence[Camera], *, centre: Optional[np.ndarray] = None,
                 lighting: Lighting = Lighting(), floor: Optional[Floor] = None,
                 settings: SoftSettings = SoftSettings(), dtype: torch.dtype = torch.float32, device: Device = None,
                 shade: bool = True):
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
        self.uvs = None
        if any(s.texture is not None for s in self.surfaces):
            self.uvs = torch.cat([s.uvs if s.texture is not None else torch.zeros(n, 2, dtype=dtype, device=device)
                                  for s, n in zip(self.surfaces, nv)])
        # mip pyramids (2x2 box filter of the stored sRGB values, as glGenerateMipmap) and per-face
        # UV areas in texels, for trilinear sampling like the GL renderer's
        self.mips = {k: _mip_pyramid(s.texture) for k, s in enumerate(self.surfaces) if s.texture is not None}
        self.face_texels = None
        if self.uvs is not None:
            fuv = self.uvs[self.faces]                                          # [Fc,3,2]
            e1, e2 = fuv[:, 1] - fuv[:, 0], fuv[:, 2] - fuv[:, 0]
            tex_px = torch.cat([torch.full((n,), float(s.texture.shape[-1] * s.texture.shape[-2]) if s.texture is not None
                                           else 0.0, dtype=dtype, device=device) for s, n in zip(self.surfaces, nf)])
            self.face_texels = 0.5 * _cross2(e1[:, 0], e1[:, 1], e2[:, 0], e2[:, 1]).abs() * tex_px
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
        sig = self.settings.sigma_px
        # soft coverage from the distance to the outline (covered: 0.5..1, uncovered: 0..0.5), and
        # the tail of an occluding edge over the surface behind it (edge pairs at covered pixels)
        covered = vis.front >= 0
        a_pix = torch.nonzero(vis.alpha_pair >= 0)[:, 0]
        e_pix = torch.nonzero(vis.edge_pair >= 0)[:, 0]
        sel = torch.cat([vis.alpha_pair[a_pix], vis.edge_pair[e_pix]])
        sb, sf, sk = vis.pair_b[sel], vis.pair_f[sel], vis.pair_k[sel]
        spx, spy = vis.pair_px[sel].to(dt) + 0.5, vis.pair_py[sel].to(dt) + 0.5
        fv = self.faces[sf]
        pa = xy[sb, fv.gather(1, sk[:, None])[:, 0]]
        pb = xy[sb, fv.gather(1, ((sk + 1) % 3)[:, None])[:, 0]]
        dist = segment_distance(spx, spy, pa[:, 0], pa[:, 1], pb[:, 0], pb[:, 1])
        nA = len(a_pix)
        sgn = torch.where(covered[a_pix], 1.0, -1.0).to(dt)
        alpha = covered.to(dt).index_put((a_pix,), torch.sigmoid(sgn * dist[:nA] / sig))
        cov_e = torch.sigmoid(-dist[nA:] / sig)
        # shading: the front triangle at covered pixels, the edge's triangle at edge pixels
        f_pix = torch.nonzero(covered)[:, 0]
        fb = torch.div(f_pix, HW, rounding_mode="floor")
        rem = f_pix - fb * HW
        fpy = torch.div(rem, W, rounding_mode="floor")
        fpx = rem - fpy * W
        attr = self._vertex_attributes(xy, z, vw, F)
        cols = self._shade(attr, torch.cat([fb, sb[nA:]]), torch.cat([vis.front[f_pix], sf[nA:]]),
                           torch.cat([fpx.to(dt) + 0.5, spx[nA:]]), torch.cat([fpy.to(dt) + 0.5, spy[nA:]]))
        c_front, c_edge = cols[:len(f_pix)], cols[len(f_pix):]
        surf = torch.zeros(npx, 3, dtype=dt, device=dev).index_put((f_pix,), c_front)
        if len(e_pix):
            under = surf[e_pix]
            cov_px = covered[e_pix][:, None]
            mix = torch.where(cov_px, cov_e[:, None] * c_edge + (1.0 - cov_e[:, None]) * under, c_edge)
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

    def _vertex_attributes(self, xy: Tensor, z: Tensor, vw: Tensor, F: int) -> Tensor:
        """Per image and vertex [B,N,C]: pixel x, y, 1/z, then the shading terms (diffuse, specular;
        Gouraud: per vertex), UVs and vertex colours where present; gathered once per pixel."""
        V = len(self.cameras)
        cols = [xy, (1.0 / z.clamp_min(1e-12))[..., None]]
        if self.shade:
            normals = vertex_normals(vw, self.faces)                       # [F,N,3]
            if self.settings.per_pixel_shading:
                cols += [normals.repeat(V, 1, 1), vw.repeat(V, 1, 1)]
            else:
                diffuse, specular = pbr_terms(normals[None], vw[None], self.eyes[:, None, None],
                                              self.light_pos[:, None, None], self.light_int[:, None, None],
                                              self.lighting.ambient)          # [V,F,N,1]
                cols += [diffuse.reshape(V * F, -1, 1), specular.reshape(V * F, -1, 1)]
        if self.uvs is not None:
            cols.append(self.uvs.expand(V * F, -1, 2))
        if self.has_vcol:
            cols.append(self.vcol.expand(V * F, -1, 3))
        return torch.cat(cols, -1)

    def _shade(self, attr: Tensor, batch: Tensor, face: Tensor, px: Tensor, py: Tensor) -> Tensor:
        """Display-space colour [P,3] of triangle `face` of image `batch` at pixel centres (px, py)."""
        fv = self.faces[face]                                  # [P,3]
        g = attr[batch[:, None], fv]                           # [P,3,C]
        lod = None
        if self.face_texels is not None:
            with torch.no_grad():                              # mip level: texels per pixel of the triangle
                gx = g[..., 0:2].detach()
                e1, e2 = gx[:, 1] - gx[:, 0], gx[:, 2] - gx[:, 0]
                pix_area = 0.5 * _cross2(e1[:, 0], e1[:, 1], e2[:, 0], e2[:, 1]).abs().clamp_min(1e-12)
                lod = 0.5 * torch.log2((self.face_texels[face] / pix_area).clamp_min(1e-12))
        bary = _perspective_bary(g[..., 0:2], g[..., 2], px, py)[..., None]   # [P,3,1] (g[...,2] = 1/z)
        val = (bary * g[..., 3:]).sum(1)                       # [P,C-3] interpolated attributes
        albedo = self.face_color[face]
        c = 0
        if self.shade and self.settings.per_pixel_shading:
            view = torch.div(batch, attr.shape[0] // len(self.cameras), rounding_mode="floor")   # b = view * F + frame
            diffuse, specular = pbr_terms(val[:, 0:3], val[:, 3:6], self.eyes[view], self.light_pos[view],
                                          self.light_int[view], self.lighting.ambient)
            c = 6
        elif self.shade:
            diffuse, specular = val[:, 0:1], val[:, 1:2]
            c = 2
        if self.uvs is not None:
            uv = val[:, c:c + 2]
            c += 2
            for k, s in enumerate(self.surfaces):
                if s.texture is None:
                    continue
                lo, hi = int(self._f_off[k]), int(self._f_off[k + 1])
                m = torch.nonzero((face >= lo) & (face < hi))[:, 0] if len(self.surfaces) > 1 else None
                u = uv if m is None else uv[m]
                u = u - torch.floor(u.detach())                 # GL_REPEAT
                lod_k = None if lod is None else (lod if m is None else lod[m])
                tex = srgb_to_linear(_sample_trilinear(self.mips[k], u, lod_k))
                albedo = albedo * tex if m is None else albedo.index_put((m,), albedo[m] * tex)
        lin = albedo * diffuse + specular if self.shade else albedo
        if self.has_vcol:
            lin = lin * val[:, c:c + 3]
        return to_display(lin)
