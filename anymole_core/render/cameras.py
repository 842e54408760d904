"""The ONE camera model: GL render, soft render, joint projection and estimator targets all use it.

Conventions (documented once, relied on everywhere):
- World: y up (glTF). A character faces +Z (glTF front). "front" is the camera on the +Z side of
  the motion's centre looking towards -Z, azimuth 0. Azimuth turns the camera about +Y: azimuth +90
  puts it on the +X side (the character's left when it faces +Z), so the "left" view is +90,
  "right" is -90, "back" is 180. Elevation lifts the camera above the horizon (positive = looking down).
- Camera frame: OpenGL (x right, y up, looking down -z). `world_to_camera` maps world to that frame;
  pyrender's camera pose is its inverse.
- Projection: pyrender's PerspectiveCamera(yfov, aspectRatio=W/H, znear, zfar) matrix.
- Pixels: pixel i covers [i, i+1); its centre is i + 0.5; x grows right, y grows DOWN from the
  top-left corner of the image (row 0 is the top row, as in the arrays pyrender returns).
- Depth: OpenGL NDC depth in [-1, 1] (near -> -1, far -> +1), the value before the depth range map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence, Union

import numpy as np
import torch

from ..errors import AnymoleError

Tensor = torch.Tensor
#: where tensors go (None: torch's default device)
Device = Optional[Union[torch.device, str]]

MAX_SIZE = 4096

#: view presets: name -> ((view name, azimuth degrees), ...)
VIEW_PRESETS: dict[str, tuple[tuple[str, float], ...]] = {
    # the paper: front, left, right, back (docs/method.md#render)
    "paper": (("front", 0.0), ("left", 90.0), ("right", -90.0), ("back", 180.0)),
    # the authors' research code: front, front +-5 deg, back at front - 179 deg
    "research": (("front", 0.0), ("front+5", 5.0), ("front-5", -5.0), ("back", -179.0)),
    "front": (("front", 0.0),),
}


def check_size(width: int, height: int) -> None:
    """Render sizes must be positive and at most MAX_SIZE on each side."""
    if int(width) != width or int(height) != height:
        raise AnymoleError(f"render size must be whole pixels, got {width}x{height}")
    if width < 1 or height < 1:
        raise AnymoleError(f"render size must be at least 1x1 pixel, got width {width} x height {height}")
    if width > MAX_SIZE or height > MAX_SIZE:
        raise AnymoleError(f"render size {width}x{height} is too large: at most {MAX_SIZE} pixels per side")


def look_at_matrix(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """world_to_camera (4x4) for an OpenGL camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(a, np.float64).reshape(3) for a in (eye, target, up))
    back = eye - target
    n = np.linalg.norm(back)
    if n < 1e-12:
        raise AnymoleError("camera eye and look-at point coincide")
    back = back / n
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`
        right = np.cross(np.array([0.0, 0.0, 1.0]) if abs(back[2]) < 0.9 else np.array([1.0, 0, 0]), back)
    right /= np.linalg.norm(right)
    cam_up = np.cross(back, right)
    rot = np.stack([right, cam_up, back])  # rows: camera axes in world
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = -rot @ eye
    return m


def perspective_matrix(fov_y_deg: float, aspect: float, near: float, far: float) -> np.ndarray:
    """pyrender's PerspectiveCamera projection matrix (finite far plane)."""
    t = math.tan(math.radians(fov_y_deg) / 2.0)
    p = np.zeros((4, 4))
    p[0, 0] = 1.0 / (aspect * t)
    p[1, 1] = 1.0 / t
    p[2, 2] = (far + near) / (near - far)
    p[2, 3] = 2.0 * far * near / (near - far)
    p[3, 2] = -1.0
    return p


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: image size in pixels, vertical field of view (degrees), world_to_camera 4x4
    (OpenGL camera frame), near/far clip distances (`auto_frame` places them around a motion)."""

    width: int
    height: int
    fov_y: float
    world_to_camera: np.ndarray
    near: float = 0.05
    far: float = 100.0

    def __post_init__(self) -> None:
        check_size(self.width, self.height)
        if not 0.0 < self.fov_y < 180.0:
            raise AnymoleError(f"camera field of view must be between 0 and 180 degrees, got {self.fov_y}")
        if not 0.0 < self.near < self.far:
            raise AnymoleError(f"camera needs 0 < near < far, got near {self.near}, far {self.far}")
        m = np.array(self.world_to_camera, dtype=np.float64).reshape(4, 4)
        m.setflags(write=False)
        object.__setattr__(self, "world_to_camera", m)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))


    # --- geometry ---------------------------------------------------------------------------------
    @property
    def camera_to_world(self) -> np.ndarray:
        """The camera pose (what pyrender's scene.add(camera, pose=...) takes)."""
        return np.linalg.inv(self.world_to_camera)

    @property
    def eye(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction in world space."""
        return -self.world_to_camera[2, :3].copy()

    @property
    def aspect(self) -> float:
        return self.width / self.height

    def projection_matrix(self) -> np.ndarray:
        """Equal to pyrender.PerspectiveCamera(yfov, znear, zfar, aspectRatio=W/H).get_projection_matrix()."""
        return perspective_matrix(self.fov_y, self.aspect, self.near, self.far)

    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels under the pixel convention of this module (square pixels)."""
        fy = 0.5 * self.height / math.tan(math.radians(self.fov_y) / 2.0)
        return fy, fy, 0.5 * self.width, 0.5 * self.height

    def matrices(self, dtype: torch.dtype = torch.float32, device: Device = None) -> tuple[Tensor, Tensor]:
        """(world_to_camera, projection) as torch tensors."""
        return (torch.tensor(self.world_to_camera, dtype=dtype, device=device),
                torch.as_tensor(self.projection_matrix(), dtype=dtype, device=device))

    def project(self, points) -> tuple[Tensor, Tensor]:
        """points [...,3] (world) -> (xy pixels [...,2], NDC depth [...]); differentiable in torch."""
        pts = torch.as_tensor(points)
        if not pts.is_floating_point():
            pts = pts.to(torch.float64)
        w2c, proj = self.matrices(pts.dtype, pts.device)
        return project_points(pts, w2c, proj, self.width, self.height)


    def replace(self, **kw) -> "Camera":
        import dataclasses

        return dataclasses.replace(self, **kw)

    def resized(self, width: int, height: int) -> "Camera":
        """Same pose and vertical field of view at another image size."""
        return self.replace(width=width, height=height)

    def to_dict(self) -> dict:
        fx, fy, cx, cy = self.intrinsics()
        return {"width": self.width, "height": self.height, "fov_y_deg": self.fov_y, "near": self.near,
                "far": self.far, "world_to_camera": self.world_to_camera.tolist(),
                "projection": self.projection_matrix().tolist(), "fx": fx, "fy": fy, "cx": cx, "cy": cy}


def project_points(points: Tensor, world_to_camera: Tensor, projection: Tensor, width: int, height: int,
                   eps: float = 1e-9) -> tuple[Tensor, Tensor]:
    """Batched projection: points [...,N,3], matrices [...,4,4] broadcast over the leading dims.

    Returns (xy pixels [...,N,2], NDC depth [...,N]). Points behind the camera get w <= 0; they are
    clamped to a tiny positive w (their pixels are then meaningless, and far outside the image).
    """
    m = projection @ world_to_camera  # [...,4,4]
    clip = points @ m[..., :3, :3].transpose(-1, -2) + m[..., None, :3, 3]
    w = points @ m[..., 3:4, :3].transpose(-1, -2) + m[..., None, 3:4, 3]
    w = w[..., 0]
    w = torch.where(w.abs() < eps, torch.full_like(w, eps), w)
    ndc = clip / w[..., None]
    x = (ndc[..., 0] + 1.0) * (0.5 * width)
    y = (1.0 - ndc[..., 1]) * (0.5 * height)
    return torch.stack([x, y], -1), ndc[..., 2]


def camera_stack(cameras: Sequence[Camera], dtype: torch.dtype = torch.float32,
                 device: Device = None) -> tuple[Tensor, Tensor]:
    """(world_to_camera [V,4,4], projection [V,4,4]) for a list of same-size cameras."""
    if not cameras:
        raise AnymoleError("no cameras given")
    sizes = {(c.width, c.height) for c in cameras}
    if len(sizes) > 1:
        raise AnymoleError(f"all cameras of one render must share an image size, got {sorted(sizes)}")
    w2c = torch.stack([torch.tensor(c.world_to_camera, dtype=dtype, device=device) for c in cameras])
    proj = torch.stack([torch.as_tensor(c.projection_matrix(), dtype=dtype, device=device) for c in cameras])
    return w2c, proj


def project_joints(cameras: Sequence[Camera], joints_world) -> tuple[Tensor, Tensor]:
    """Joint world positions [F,J,3] -> (pixels [V,F,J,2], NDC depth [V,F,J]) for every camera (float32,
    projected in float64)."""
    j = torch.as_tensor(np.asarray(joints_world), dtype=torch.float64)
    w2c, proj = camera_stack(list(cameras), torch.float64)
    xy, d = project_points(j[None], w2c[:, None], proj[:, None], cameras[0].width, cameras[0].height)
    return xy.float(), d.float()


# --- views and framing -----------------------------------------------------------------------------

def resolve_views(views: str | Sequence = "paper", azimuth_offset_deg: float = 0.0) -> tuple[tuple[str, float], ...]:
    """A preset name ("paper", "research", "front"), a comma-separated list of azimuths ("0,90,180"),
    or a sequence of azimuths / (name, azimuth) pairs -> ((name, azimuth degrees), ...)."""
    if isinstance(views, str):
        key = views.strip().lower()
        if key in VIEW_PRESETS:
            out = VIEW_PRESETS[key]
        else:
            try:
                azs = [float(s) for s in key.split(",") if s.strip()]
            except ValueError:
                raise AnymoleError(f"unknown view preset {views!r}: use one of {', '.join(VIEW_PRESETS)} "
                                   "or a comma-separated list of azimuths in degrees") from None
            out = tuple((f"az{a:g}", a) for a in azs)
    else:
        out = tuple((str(v[0]), float(v[1])) if isinstance(v, (tuple, list)) else (f"az{float(v):g}", float(v))
                    for v in views)
    if not out:
        raise AnymoleError("no views given")
    return tuple((n, a + azimuth_offset_deg) for n, a in out)


def view_axes(azimuth_deg: float, elevation_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, back) unit vectors of a camera at this azimuth/elevation (back points at the camera)."""
    el = math.radians(float(np.clip(elevation_deg, -89.0, 89.0)))
    az = math.radians(azimuth_deg)
    back = np.array([math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)])
    right = np.cross([0.0, 1.0, 0.0], back)
    right /= np.linalg.norm(right)
    up = np.cross(back, right)
    return right, up, back


def _frame_one(pts: np.ndarray, azimuth: float, elevation: float, fov_y: float, width: int, height: int,
               margin: float, distance: Optional[float], look_at: Optional[np.ndarray]) -> Camera:
    """Tightest camera of this orientation that keeps every point inside the image with `margin`.

    With camera axes (r, u, b) and eye e, a point p has image coordinates (r.(p-e), u.(p-e)) / depth,
    depth = b.(e-p). Keeping |x| <= tx depth is linear in e, so the smallest distance and the
    centring offsets have a closed form (per axis: distance >= (max(a + t z) - min(a - t z)) / 2t).
    """
    r, u, b = view_axes(azimuth, elevation)
    ty = math.tan(math.radians(fov_y) / 2.0) * (1.0 - margin)
    tx = ty * width / height
    a_x, a_y, z = pts @ r, pts @ u, pts @ b
    size = float(max(np.ptp(pts, axis=0).max(), 1e-6))
    if look_at is not None:
        sx, sy = float(look_at @ r), float(look_at @ u)
        sz_fit = float(max(np.max(z + np.abs(a_x - sx) / tx), np.max(z + np.abs(a_y - sy) / ty)))
        centre_z = float(look_at @ b)
    else:
        hx, lx = np.max(a_x + tx * z), np.min(a_x - tx * z)
        hy, ly = np.max(a_y + ty * z), np.min(a_y - ty * z)
        sz_fit = float(max((hx - lx) / (2 * tx), (hy - ly) / (2 * ty)))
        sx, sy = 0.5 * (hx + lx), 0.5 * (hy + ly)
        centre_z = float(0.5 * (z.max() + z.min()))
    # keep the nearest point a little in front of the camera
    sz_fit = max(sz_fit, float(z.max()) + 0.02 * size)
    sz = centre_z + distance if distance is not None else sz_fit
    eye = sx * r + sy * u + sz * b
    depth_min, depth_max = sz - float(z.max()), sz - float(z.min())
    if depth_max <= 0:
        raise AnymoleError(f"camera at distance {distance} is behind the whole character: increase the distance")
    near = max(1e-3 * size, 0.5 * depth_min) if depth_min > 0 else 1e-3 * size
    far = depth_max + 20.0 * size + (sz - centre_z) * 2.0
    target = eye - (sz - centre_z) * b
    return Camera(width, height, fov_y, look_at_matrix(eye, target, (0.0, 1.0, 0.0)), near, far)


def auto_frame(points_over_time, azimuths: Sequence[float], elevation_deg: float = 20.0, fov_y_deg: float = 40.0,
               width: int = 512, height: int = 320, margin: float = 0.06, distance: Optional[float] = None,
               look_at=None) -> list[Camera]:
    """Cameras (one per azimuth, fixed over time) that keep every point of every frame in view.

    points_over_time: [T,N,3] or [N,3] (joints and skinned vertices over the frames to be shown).
    The character fills the image up to `margin` (a fraction of the half-extent) on its limiting axis.
    Overrides: `distance` (from the look-at point along the viewing axis), `look_at` (world point the
    camera aims at), `fov_y_deg`. With an override the framing may no longer contain everything.
    """
    check_size(width, height)
    pts = np.asarray(points_over_time, np.float64).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        raise AnymoleError("nothing to frame: the character has no joints or vertices")
    if not 0.0 <= margin < 0.9:
        raise AnymoleError(f"framing margin must be in [0, 0.9), got {margin}")
    if distance is not None and distance <= 0:
        raise AnymoleError(f"camera distance must be positive, got {distance}")
    la = None if look_at is None else np.asarray(look_at, np.float64).reshape(3)
    return [_frame_one(pts, float(a), float(elevation_deg), float(fov_y_deg), int(width), int(height),
                       float(margin), distance, la) for a in azimuths]


def points_in_view(camera: Camera, points) -> np.ndarray:
    """Boolean [...] per point: in front of the camera and inside the image rectangle."""
    xy, ndc = camera.project(torch.as_tensor(np.asarray(points, np.float64)))
    xy, ndc = xy.numpy(), ndc.numpy()
    return ((xy[..., 0] >= 0) & (xy[..., 0] <= camera.width) & (xy[..., 1] >= 0) & (xy[..., 1] <= camera.height)
            & (ndc > -1) & (ndc < 1))
