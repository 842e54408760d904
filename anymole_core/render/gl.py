"""pyrender offscreen rendering of skinned characters (EGL by default, OSMesa as a fallback).

The GL platform is chosen before anything imports OpenGL: PYOPENGL_PLATFORM if the user set it,
else EGL when an EGL display initialises (probed through ctypes, without importing OpenGL), else
OSMesa. pyrender is imported lazily inside functions. A GL context belongs to the thread that made
it, so each thread gets its own renderer (thread-local), created on first use in that thread.

Scene: white background, a checkerboard floor at the motion's lowest point (y up), one point light
riding with the camera plus ambient (see scene.Lighting), materials from the meshes (base colour,
vertex colours, UV textures).

Speed (llvmpipe on a CPU): the floor is drawn once per view; each frame draws only the character,
over a transparent background, in one shaded pass per view, and is composited over the floor with its
multisample coverage (alpha). The silhouette mask comes from a single-sample flat segmentation
pass of the character (a pixel is in the mask when its centre is covered, the soft renderer's 0.5
level); that pass costs a few ms, the shaded multisample pass tens.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys
import threading
from dataclasses import dataclass
from functools import cached_property
from typing import Optional, Sequence

import numpy as np
import torch

from ..errors import AnymoleError
from ..progress import CancelFn, ProgressFn, raise_if_cancelled, report
from ..rig.skeleton import Character, Motion
from .cameras import Camera, check_size, points_in_view, project_joints
from .scene import Floor, Lighting, character_meshes, skinned_frames, vertex_normals

Tensor = torch.Tensor

_local = threading.local()
_platform_lock = threading.Lock()


def _egl_works() -> bool:
    """Can pyrender make an EGL offscreen context here? Probed once in a child process, because
    PyOpenGL's platform cannot change after it is imported (and a bare eglGetDisplay probe fails
    on headless Mesa even where pyrender's surfaceless EGL works)."""
    import subprocess

    code = ("import os; os.environ['PYOPENGL_PLATFORM'] = 'egl'; import pyrender; "
            "r = pyrender.OffscreenRenderer(8, 8); r.delete()")
    try:
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


def ensure_gl_platform() -> str:
    """Set PYOPENGL_PLATFORM (egl, or osmesa when EGL is unusable) unless already set; return it."""
    with _platform_lock:
        plat = os.environ.get("PYOPENGL_PLATFORM")
        if plat:
            return plat
        if "OpenGL" in sys.modules:
            # OpenGL was imported by someone else without a platform: it picked its own default.
            os.environ["PYOPENGL_PLATFORM"] = "egl"
            return "egl"
        plat = "egl" if _egl_works() else ("osmesa" if ctypes.util.find_library("OSMesa") else "egl")
        os.environ["PYOPENGL_PLATFORM"] = plat
        return plat


def _renderer(width: int, height: int):
    """This thread's pyrender OffscreenRenderer, resized to (width, height)."""
    ensure_gl_platform()
    import pyrender

    r = getattr(_local, "renderer", None)
    if r is None:
        try:
            r = pyrender.OffscreenRenderer(width, height)
        except Exception as e:  # noqa: BLE001 (platform errors come in many types)
            raise AnymoleError(
                f"could not create an offscreen OpenGL context with PYOPENGL_PLATFORM="
                f"{os.environ.get('PYOPENGL_PLATFORM')!r} ({str(e).strip().splitlines()[0] if str(e).strip() else 'no details'}). Install Mesa EGL "
                "(libegl1 libegl-mesa0 libgl1-mesa-dri) or OSMesa (libosmesa6) and set PYOPENGL_PLATFORM "
                "before starting") from e
        _local.renderer = r
    elif (r.viewport_width, r.viewport_height) != (width, height):
        r.viewport_width, r.viewport_height = width, height
    return r


def _material(mesh, pyrender):
    """pyrender material for a SkinnedMesh: base colour factor and base colour texture, double sided."""
    tex = None
    if mesh.texture is not None and mesh.uvs is not None:
        t = np.asarray(mesh.texture)
        if np.issubdtype(t.dtype, np.floating):
            t = (np.clip(t, 0, 1) * 255).astype(np.uint8)
        if t.ndim == 2:
            t = np.repeat(t[..., None], 3, -1)
        tex = pyrender.Texture(source=np.ascontiguousarray(t[..., :3]), source_channels="RGB")
    return pyrender.MetallicRoughnessMaterial(
        baseColorFactor=[float(c) for c in mesh.base_color[:3]] + [1.0], baseColorTexture=tex,
        metallicFactor=0.0, roughnessFactor=1.0, doubleSided=True)


def _floor_meshes(floor: Floor, pyrender) -> list:
    lv, lf, dv, df = floor.quads()
    out = []
    for v, f, col in ((lv, lf, floor.light), (dv, df, floor.dark)):
        if len(f) == 0:
            continue
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=list(col) + [1.0], metallicFactor=0.0,
                                                 roughnessFactor=1.0, doubleSided=True)
        prim = pyrender.Primitive(positions=v.astype(np.float32),
                                  normals=np.tile(np.float32([0, 1, 0]), (len(v), 1)),
                                  indices=f.astype(np.uint32), material=mat)
        out.append(pyrender.Mesh([prim]))
    return out


@dataclass(frozen=True, eq=False)
class RenderedFrames:
    """GL renders of some frames of a motion from V cameras, with the scene they were made in.

    images uint8 [V,F,H,W,3]; masks bool [V,F,H,W] (pixel centre covered by the character; None when
    the render was asked for images only); joints
    [F,J,3] world; joints_px [V,F,J,2] and joints_ndc_depth [V,F,J] (render.cameras conventions);
    background float [V,H,W,3] 0..1: the scene without the character, what a frame's character
    mask is measured against. floor, centre and lighting are those used (to rebuild the scene).
    """

    images: np.ndarray
    masks: Optional[np.ndarray]
    joints: np.ndarray
    joints_px: Tensor
    joints_ndc_depth: Tensor
    cameras: tuple[Camera, ...]
    floor: Optional[Floor]
    centre: np.ndarray
    lighting: Lighting
    background: np.ndarray

    @cached_property
    def images_f(self) -> Tensor:
        """images as float32 [V,F,H,W,3] 0..1 (ComfyUI's IMAGE range), made once on first use."""
        return torch.from_numpy(self.images).float().div_(255.0)


def _frame_cameras(cameras: Sequence[Camera], size: Optional[tuple[int, int]]) -> tuple[list[Camera], int, int]:
    """The cameras at the render size (H, W): resized to `size`, else their own (shared) size."""
    if not cameras:
        raise AnymoleError("no cameras given")
    if size is not None:
        h, w = int(size[0]), int(size[1])
        check_size(w, h)
        return [c if (c.width, c.height) == (w, h) else c.resized(w, h) for c in cameras], h, w
    h, w = cameras[0].height, cameras[0].width
    check_size(w, h)
    if any((c.width, c.height) != (w, h) for c in cameras):
        raise AnymoleError("cameras of one render must share an image size")
    return list(cameras), h, w


def _check_framing(cameras: Sequence[Camera], points: np.ndarray) -> None:
    for i, cam in enumerate(cameras):
        if not points_in_view(cam, points).any():
            raise AnymoleError(f"camera {i} frames nothing: the character is entirely outside its view "
                               "(check the camera distance / look-at / field of view)")


class _HeadlightViews:
    """pyrender scenes under the render's cameras with one point light, moved to each camera's
    headlight position when that view is drawn (unused lights would still cost shading)."""

    def __init__(self, cameras: Sequence[Camera], lighting: Lighting, centre: np.ndarray, pyrender):
        self.cameras, self.lighting, self.pyrender = list(cameras), lighting, pyrender
        self.lights = [lighting.light_for(cam, centre) for cam in self.cameras]
        self.light_poses = []
        for lp, _ in self.lights:
            pose = np.eye(4)
            pose[:3, 3] = lp
            self.light_poses.append(pose)

    def new_scene(self, bg_alpha: float):
        pr = self.pyrender
        sc = pr.Scene(bg_color=[1.0, 1.0, 1.0, bg_alpha], ambient_light=[self.lighting.ambient] * 3)
        cns = [sc.add(pr.PerspectiveCamera(yfov=np.radians(c.fov_y), znear=c.near, zfar=c.far, aspectRatio=c.aspect),
                      pose=c.camera_to_world) for c in self.cameras]
        ln = sc.add(pr.PointLight(color=np.ones(3), intensity=1.0), pose=np.eye(4))
        return sc, cns, ln

    def use_view(self, sc, cns, ln, vi: int) -> None:
        sc.main_camera_node = cns[vi]
        sc.set_pose(ln, self.light_poses[vi])
        ln.light.intensity = self.lights[vi][1]


def _render_floor(r, views: _HeadlightViews, floor: Floor, h: int, w: int, flags) -> np.ndarray:
    """[V,H,W,3] float32 0..255: the floor alone, once per view (it is static)."""
    fsc, fcns, fln = views.new_scene(1.0)
    for m_ in _floor_meshes(floor, views.pyrender):
        fsc.add(m_)
    floor_img = np.zeros((len(views.cameras), h, w, 3), np.float32)
    for vi in range(len(views.cameras)):
        views.use_view(fsc, fcns, fln, vi)
        col, _ = r.render(fsc, flags=flags)
        floor_img[vi] = col[..., :3]
    return floor_img


def _static_primitive_data(meshes) -> list[tuple[np.ndarray, dict]]:
    """Per mesh: (face indices, the per-vertex attributes that do not move: UVs, vertex colours)."""
    static = []
    for m in meshes:
        kw = {}
        if m.texture is not None and m.uvs is not None:
            uv = np.asarray(m.uvs, np.float32).copy()
            uv[:, 1] = 1.0 - uv[:, 1]  # glTF (v down) -> pyrender (v up; it flips images on upload)
            kw["texcoord_0"] = uv
        if m.vertex_colors is not None:
            vc = np.asarray(m.vertex_colors, np.float32)
            if vc.shape[1] == 3:
                vc = np.concatenate([vc, np.ones((len(vc), 1), np.float32)], 1)
            kw["color_0"] = vc
        static.append((np.asarray(m.faces, np.uint32), kw))
    return static


def _over_floor(rgba: np.ndarray, alpha: np.ndarray, floor_img: Optional[np.ndarray]) -> np.ndarray:
    """The character's resolved colour over white, re-composited over the floor with its coverage:
    resolved = cov * char + (1 - cov) * white  ->  cov * char + (1 - cov) * floor."""
    if floor_img is None:
        return rgba[..., :3]
    out = rgba[..., :3].astype(np.float32) + (1.0 - alpha[..., None].astype(np.float32) / 255.0) * (floor_img - 255.0)
    return np.clip(out + 0.5, 0.0, 255.0).astype(np.uint8)


def _render_character(r, views: _HeadlightViews, meshes, verts_np, normals_np, floor_img: Optional[np.ndarray],
                      shape: tuple[int, int, int, int], progress: Optional[ProgressFn],
                      cancel: Optional[CancelFn], want_masks: bool = True) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """(images uint8 [V,F,H,W,3], masks bool [V,F,H,W] or None): each frame drawn alone over a transparent
    background in every view, composited over the floor with its multisample coverage (exact for the
    resolve's average of samples, as the floor neither occludes nor lights the character). Without
    `want_masks` the silhouette pass is skipped where the shaded pass has alpha (EGL; OSMesa's RGB-only
    pass still needs it to composite), so the images are the same and the masks None."""
    pyrender = views.pyrender
    V, F, h, w = shape
    flags = pyrender.RenderFlags.SKIP_CULL_FACES
    flags_seg = pyrender.RenderFlags.SEG | pyrender.RenderFlags.SKIP_CULL_FACES
    scene, cam_nodes, light_node = views.new_scene(0.0)
    materials = [_material(m, pyrender) for m in meshes]
    static = _static_primitive_data(meshes)
    images = np.zeros((V, F, h, w, 3), np.uint8)
    masks = np.zeros((V, F, h, w), bool)
    for fi in range(F):
        raise_if_cancelled(cancel)
        prims = [pyrender.Primitive(positions=verts_np[k][fi].astype(np.float32), normals=normals_np[k][fi],
                                    indices=idx, material=mat, **kw)
                 for k, ((idx, kw), mat) in enumerate(zip(static, materials))]
        mesh_node = scene.add(pyrender.Mesh(prims))
        for vi in range(V):
            views.use_view(scene, cam_nodes, light_node, vi)
            rgba, _ = r.render(scene, flags=flags | pyrender.RenderFlags.RGBA)
            if want_masks or rgba.shape[-1] != 4:
                # silhouette: a single-sample (pixel centre) flat pass (cheap: no shading, no resolve)
                seg, _ = r.render(scene, flags=flags_seg, seg_node_map={mesh_node: (255, 255, 255)})
                masks[vi, fi] = seg[..., 0] > 127
            # coverage from the resolved alpha; OSMesa returns RGB only: use the hard mask there
            a = rgba[..., 3] if rgba.shape[-1] == 4 else (masks[vi, fi].astype(np.uint8) * 255)
            images[vi, fi] = _over_floor(rgba, a, None if floor_img is None else floor_img[vi])
        scene.remove_node(mesh_node)
        report(progress, fi + 1, F)
    return images, (masks if want_masks else None)


def render_frames(character: Character, motion: Motion, frames: Sequence[int], cameras: Sequence[Camera],
                  size: Optional[tuple[int, int]] = None, *, floor: Optional[Floor] | bool = True,
                  lighting: Lighting = Lighting(), centre: Optional[np.ndarray] = None,
                  progress: Optional[ProgressFn] = None, cancel: Optional[CancelFn] = None,
                  check_framing: bool = True, masks: bool = True) -> RenderedFrames:
    """Render `frames` of `motion` from every camera.

    size: (height, width); default the cameras' size (cameras are resized to it otherwise).
    floor: a Floor, True (a floor under the rendered frames) or False/None (white background only).
    centre: the scene centre the headlight is aimed by (default the mean of the drawn points).
    masks: also the silhouettes (RenderedFrames.masks; off: None, and one pass less per view and frame).
    """
    cameras, h, w = _frame_cameras(cameras, size)
    frames = [int(f) for f in frames]
    if not frames:
        raise AnymoleError("no frames to render")
    motion.check_skeleton(character.skeleton)
    meshes = character_meshes(character)  # raises for no mesh and no bones
    surfaces, verts, joints = skinned_frames(character, motion, frames)
    with torch.no_grad():
        normals = [vertex_normals(v, s.faces) for v, s in zip(verts, surfaces)]
    verts_np = [v.numpy() for v in verts]
    normals_np = [n.numpy().astype(np.float32) for n in normals]
    allpts = np.concatenate([v.reshape(-1, 3) for v in verts_np] + [joints.numpy().reshape(-1, 3)])
    if check_framing:
        _check_framing(cameras, allpts)
    if floor is True:
        floor = Floor.under(allpts)
    elif floor is False:
        floor = None
    centre = allpts.mean(0) if centre is None else np.asarray(centre, np.float64)

    ensure_gl_platform()
    import pyrender

    r = _renderer(w, h)
    views = _HeadlightViews(cameras, lighting, centre, pyrender)
    floor_img = None if floor is None else _render_floor(r, views, floor, h, w, pyrender.RenderFlags.SKIP_CULL_FACES)
    images, sil = _render_character(r, views, meshes, verts_np, normals_np, floor_img,
                                    (len(cameras), len(frames), h, w), progress, cancel, masks)
    background = np.full((len(cameras), h, w, 3), 255.0, np.float32) if floor_img is None else floor_img
    joints_np = joints.numpy()
    joints_px, joints_ndc_depth = project_joints(cameras, joints_np)
    return RenderedFrames(images=images, masks=sil, joints=joints_np, joints_px=joints_px,
                          joints_ndc_depth=joints_ndc_depth, cameras=tuple(cameras), floor=floor, centre=centre,
                          lighting=lighting, background=np.clip(background, 0.0, 255.0) / 255.0)
