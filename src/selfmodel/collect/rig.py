"""The depth rig: cameras, their intrinsics and extrinsics, depth rendering and back-projection.

Conventions. A camera looks from ``position_m`` at ``target_m``; its image has ``width``
columns (u, left to right) and ``height`` rows (v, top to bottom); pixel (u, v) covers
[u, u+1) x [v, v+1), so its centre is (u + 0.5, v + 0.5); where a renderer samples
elsewhere (TinyRenderer), back-projection is told so. The pinhole intrinsics are
``fx = fy = (width / 2) / tan(hfov / 2)`` and the principal point is the image centre unless
given. Depth is metric distance along the optical axis (metres), 0 where nothing was seen.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class CameraConfig:
    """One depth camera (defaults: an Intel RealSense D435i depth stream)."""

    position_m: tuple[float, float, float]
    """Optical centre in world metres."""
    target_m: tuple[float, float, float]
    """World point on the optical axis."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """World direction that appears upwards in the image."""
    width: int = 640
    """Image width, pixels."""
    height: int = 480
    """Image height, pixels."""
    hfov_deg: float = 69.4
    """Horizontal field of view, degrees."""
    near_m: float = 0.01
    """Near clipping plane, metres."""
    far_m: float = 4.0
    """Far clipping plane, metres (nothing beyond is seen)."""
    cx: float | None = None
    """Principal point, pixels from the left edge (None: the image centre)."""
    cy: float | None = None
    """Principal point, pixels from the top edge (None: the image centre)."""

    @property
    def fx(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def principal_point(self) -> tuple[float, float]:
        return (self.width / 2.0 if self.cx is None else self.cx, self.height / 2.0 if self.cy is None else self.cy)

    def K(self) -> np.ndarray:
        cx, cy = self.principal_point
        return np.array([[self.fx, 0, cx], [0, self.fy, cy], [0, 0, 1.0]])

    def T_world_camera(self) -> np.ndarray:
        """Camera-to-world transform, OpenCV axes (x right, y down, z forward)."""
        return look_at(np.asarray(self.position_m, float), np.asarray(self.target_m, float), np.asarray(self.up, float))

    def validate(self) -> None:
        p, t = np.asarray(self.position_m, float), np.asarray(self.target_m, float)
        if p.shape != (3,) or t.shape != (3,) or np.asarray(self.up, float).shape != (3,):
            raise SelfModelError("camera position, target and up must be 3-vectors")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
            raise SelfModelError("camera position and target must be finite")
        if np.linalg.norm(p - t) < 1e-6:
            raise SelfModelError("a camera's target equals its position")
        if np.linalg.norm(np.cross(t - p, np.asarray(self.up, float))) < 1e-9:
            raise SelfModelError("a camera's up vector is parallel to its viewing direction")
        if self.width < 2 or self.height < 2 or not (0 < self.hfov_deg < 179):
            raise SelfModelError("camera resolution must be at least 2 x 2 and the field of view in (0, 179) degrees")
        if not (0 < self.near_m < self.far_m):
            raise SelfModelError("camera clipping planes need 0 < near < far")


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Camera-to-world (4, 4) with OpenCV axes: z towards the target, y down in the image."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


#: World point at the centre of the paper's rig (where the side cameras look).
PAPER_RIG_CENTER_M = (0.0, 0.0, 0.42)


def paper_cameras() -> tuple[CameraConfig, ...]:
    """The paper's five cameras: four at the sides, one on top."""
    side = [
        CameraConfig(position_m=(sx * 1.0, sy * 1.0, 0.42), target_m=(0.0, 0.0, 0.42))
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1))
    ]
    top = CameraConfig(position_m=(0.0, 0.0, 1.5), target_m=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    return (*side, top)


@dataclass(frozen=True)
class NoiseConfig:
    """Sensor realism, all seeded. Off by default (``enabled=False``)."""

    enabled: bool = False
    """Turn every effect below on."""
    depth_sigma_per_m2: float = 0.002
    """Depth noise standard deviation per squared metre of depth (a D435 at ~1.4 m: ~4 mm)."""
    extrinsic_rot_deg: float = 0.3
    """Standard deviation of each camera's calibration error, rotation (degrees, per axis)."""
    extrinsic_trans_m: float = 0.002
    """Standard deviation of each camera's calibration error, translation (metres, per axis)."""
    grazing_start_deg: float = 65.0
    """Pixels viewed beyond this angle from the surface normal start to drop out."""
    grazing_full_deg: float = 85.0
    """Pixels viewed beyond this angle are always missing."""
    joint_lag_s: float = 0.0
    """The joint reading is taken this long before the depth frame while the arm moves (0: in
    sync). Applies whether or not ``enabled`` is set."""
    joint_speed_rad_s: float = 0.5
    """With a lag: each joint moves at a random speed up to this (rad/s, uniform, seeded per
    pose) when the frame is taken, so the body is seen at ``q + lag * speed``."""


@dataclass(frozen=True)
class FusionConfig:
    """How the views become one cloud."""

    voxel_m: float = 0.002
    """Voxel size for evening out the density: one observed point is kept per voxel."""
    points_per_pose: int = 16384
    """Points stored per pose (drawn from the voxels without replacement while there are
    enough, then repeated)."""
    normals: str = "auto"
    """'image' (from neighbouring pixels of each depth image), 'cloud' (PCA over the fused
    cloud's nearest neighbours) or 'auto' (image without noise, cloud with noise)."""
    cloud_normal_k: int = 32
    """Neighbours for 'cloud' normals."""


@dataclass(frozen=True)
class RigConfig:
    """The depth rig. The default is the paper's five-camera rig around the WidowX 200."""

    cameras: tuple[CameraConfig, ...] = field(default_factory=paper_cameras)
    """The cameras (at least one)."""
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    """Sensor realism (off by default)."""
    fusion: FusionConfig = field(default_factory=FusionConfig)
    """Fusion of the views into one cloud."""

    def validate(self) -> None:
        if not self.cameras:
            raise SelfModelError("a rig needs at least one camera")
        for c in self.cameras:
            c.validate()
        f = self.fusion
        if f.points_per_pose < 1 or f.voxel_m < 0 or f.normals not in ("auto", "image", "cloud") or f.cloud_normal_k < 3:
            raise SelfModelError("fusion settings: points_per_pose >= 1, voxel_m >= 0, normals in auto|image|cloud, k >= 3")

    def fitted_to(self, bounds_min_m, bounds_max_m, reference=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))) -> "RigConfig":
        """The same rig scaled and moved so that it frames ``bounds`` as the paper's rig frames
        the WidowX 200's bounds (``reference``)."""
        lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
        rlo, rhi = np.asarray(reference[0], float), np.asarray(reference[1], float)
        s = float(np.max(hi - lo) / np.max(rhi - rlo))
        c_new = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, 0.0])
        c_old = np.array([(rlo[0] + rhi[0]) / 2, (rlo[1] + rhi[1]) / 2, 0.0])
        cams = tuple(
            replace(
                c,
                position_m=tuple((np.asarray(c.position_m) - c_old) * s + c_new),
                target_m=tuple((np.asarray(c.target_m) - c_old) * s + c_new),
                far_m=c.far_m * max(1.0, s),
            )
            for c in self.cameras
        )
        return replace(self, cameras=cams)

    # ----- JSON ---------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RigConfig":
        try:
            cams = tuple(
                CameraConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in c.items()})
                for c in d.get("cameras", [asdict(c) for c in paper_cameras()])
            )
            rig = cls(
                cameras=cams,
                noise=NoiseConfig(**d.get("noise", {})),
                fusion=FusionConfig(**d.get("fusion", {})),
            )
        except TypeError as e:
            raise SelfModelError(f"malformed rig config: {e}") from None
        rig.validate()
        return rig

    @classmethod
    def from_json(cls, path: str | Path) -> "RigConfig":
        try:
            d = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise SelfModelError(f"rig config not found: {path}") from None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise SelfModelError(f"cannot read rig config {path}: {e}") from None
        if not isinstance(d, dict):
            raise SelfModelError(f"rig config {path} must hold a JSON object")
        return cls.from_dict(d)


# ----------------------------------------------------------------------------------------
# rendering (PyBullet TinyRenderer) and back-projection
# ----------------------------------------------------------------------------------------
def _gl_matrices(cam: CameraConfig, T_world_camera: np.ndarray) -> tuple[list[float], list[float]]:
    """PyBullet view and projection matrices (column-major lists) for a camera pose."""
    T_cv_gl = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL eye axes from OpenCV axes
    view = np.linalg.inv(T_world_camera @ T_cv_gl)
    w, h, n, f = cam.width, cam.height, cam.near_m, cam.far_m
    cx, cy = cam.principal_point
    proj = np.array(
        [
            [2 * cam.fx / w, 0, 1 - 2 * cx / w, 0],
            [0, 2 * cam.fy / h, 2 * cy / h - 1, 0],
            [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)],
            [0, 0, -1, 0],
        ]
    )
    return view.T.reshape(-1).tolist(), proj.T.reshape(-1).tolist()


def render_depth(pb_module, client_id: int, cam: CameraConfig, T_world_camera: np.ndarray) -> np.ndarray:
    """Metric depth (height, width) in metres, 0 where nothing lies within the far plane."""
    view, proj = _gl_matrices(cam, T_world_camera)
    _, _, _, zbuf, _ = pb_module.getCameraImage(
        cam.width,
        cam.height,
        viewMatrix=view,
        projectionMatrix=proj,
        renderer=pb_module.ER_TINY_RENDERER,
        flags=pb_module.ER_NO_SEGMENTATION_MASK,
        physicsClientId=client_id,
    )
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(cam.height, cam.width)
    n, f = cam.near_m, cam.far_m
    depth = f * n / (f - (f - n) * zbuf)
    depth[zbuf >= 1.0 - 1e-7] = 0.0
    return depth


#: Where PyBullet's TinyRenderer samples pixel (u, v), in image coordinates: at (u, v + 1),
#: not at the pixel centre (measured against a box at a known pose: with this offset the
#: back-projected points lie on the faces to 0.01 mm, with the centre offset to 0.4 mm).
TINYRENDERER_PIXEL_OFFSET = (0.0, 1.0)
#: Pixel centres: the usual convention of real depth cameras.
PIXEL_CENTER_OFFSET = (0.5, 0.5)


def backproject(
    depth_m: np.ndarray, cam: CameraConfig, pixel_offset=PIXEL_CENTER_OFFSET, origin: tuple[int, int] = (0, 0)
) -> np.ndarray:
    """Camera-frame points (OpenCV axes) of every pixel, (height, width, 3). Pixel (u, v)
    is taken to sample the ray through image point (u + offset[0], v + offset[1]).
    ``depth_m`` may be a crop whose top-left pixel is ``origin`` = (u0, v0) of the image."""
    h, w = depth_m.shape
    cx, cy = cam.principal_point
    u = (np.arange(w) + origin[0] + pixel_offset[0] - cx) / cam.fx
    v = (np.arange(h) + origin[1] + pixel_offset[1] - cy) / cam.fy
    pts = np.empty((h, w, 3))
    pts[..., 0] = u[None, :] * depth_m
    pts[..., 1] = v[:, None] * depth_m
    pts[..., 2] = depth_m
    return pts


def image_normals(p_cam: np.ndarray, valid: np.ndarray, max_jump: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Normals of a back-projected depth image, camera frame, facing the camera.

    Along each image axis the forward or backward neighbour is used, whichever lies closer
    in depth, so that faces meeting at an edge keep their own normals. Pixels whose both
    neighbours along an axis jump by more than ``max_jump`` metres (relative to depth) get
    no normal. Returns (normals (h, w, 3), ok (h, w))."""
    z = p_cam[..., 2]
    pad = np.pad(p_cam, ((1, 1), (1, 1), (0, 0)), mode="edge")
    vpad = np.pad(valid, 1, mode="constant", constant_values=False)

    def axis_diff(fwd, bwd, vf, vb):
        df, db = fwd - p_cam, p_cam - bwd
        jf = np.where(vf, np.abs(df[..., 2]), np.inf)
        jb = np.where(vb, np.abs(db[..., 2]), np.inf)
        use_f = jf <= jb
        d = np.where(use_f[..., None], df, db)
        ok = np.minimum(jf, jb) <= max_jump * np.maximum(z, 1e-6)
        return d, ok

    du, oku = axis_diff(pad[1:-1, 2:], pad[1:-1, :-2], vpad[1:-1, 2:], vpad[1:-1, :-2])
    dv, okv = axis_diff(pad[2:, 1:-1], pad[:-2, 1:-1], vpad[2:, 1:-1], vpad[:-2, 1:-1])
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1)
    ok = valid & oku & okv & (norm > 1e-12)
    n = n / np.maximum(norm, 1e-12)[..., None]
    # face the camera: the camera sits at the origin, so n . p must be negative
    flip = np.sum(n * p_cam, axis=-1) > 0
    n[flip] *= -1
    return n, ok


def perturb_pose(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_m: float) -> np.ndarray:
    """A rigid perturbation of a pose (small rotation about a random axis, then a shift)."""
    rv = rng.normal(0.0, math.radians(rot_deg), 3)
    angle = np.linalg.norm(rv)
    R = np.eye(3)
    if angle > 0:
        k = rv / angle
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = rng.normal(0.0, trans_m, 3)
    return T @ D
