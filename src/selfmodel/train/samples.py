"""Training targets from observed clouds only: signed distances to the observed surface.

For each pose, query points are drawn near the cloud (cloud points pushed along their
normals by a random signed offset) and uniformly in the scene bounds, and each gets a
target: the signed distance to the observed surface, estimated from the nearest observed
point ``p`` with normal ``n``: within ``plane_radius_m`` of ``p`` the point-to-plane distance
``n . (x - p)`` (accurate where the cloud is locally flat, exact on the cloud), farther away
``sign(n . (x - p)) * |x - p|``. The cloud points themselves are targets of 0. No true
geometry is read: only the dataset's points and normals, and the cameras' nominal poses.

**What the cameras saw through.** A pose's cloud only shows the surfaces some camera saw; a
target "distance to the cloud" is wrong near surfaces that no camera saw (faces between links,
under a turret): there the nearest observed point is far, and its normal gives an arbitrary
sign. When the rig's cameras are known, every sample is tested against each camera's depth
(the cloud splatted into a coarse z-buffer, dilated by a pixel so that small holes do not
count): a sample in front of the observed depth by more than ``free_margin_m`` in some camera
lies on a ray that camera saw through, so it is outside the body (its target is made
positive). A sample that no camera saw through and that lies farther than ``unseen_band_m``
from the cloud is *unknown*: what is known there is that the body's surface is no farther than
the nearest observed point, and (less surely) on which side of that point's surface the sample
lies, so the loss asks only that the SDF lie between 0 and the target (``[min(0, t), max(0, t)]``)
instead of equal to it. Each
part's network is shared by all poses, in the part's own frame, so a side that one pose hides
is learned from the poses that show it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SampleConfig:
    """How many training points per pose, and where."""

    surface: int = 1024
    """Cloud points per pose (target 0)."""
    near: int = 2048
    """Points near the cloud per pose."""
    near_sigma_m: tuple[float, ...] = (0.002, 0.01, 0.03, 0.06)
    """Standard deviations of the signed offsets along the normal (equal shares)."""
    uniform: int = 1536
    """Points uniform in the scene bounds per pose."""
    plane_radius_m: float = 0.004
    """Within this distance of the nearest observed point, use the point-to-plane distance."""
    free_space: bool = True
    """Label samples by what the cameras saw through (needs the rig's cameras; see above)."""
    free_margin_m: float = 0.015
    """A sample this far in front of a camera's observed depth is on a ray it saw through."""
    unseen_band_m: float = 0.01
    """Samples that no camera saw through and farther than this from the cloud are unknown."""
    zbuffer_width: int = 160
    """Width (pixels) of the coarse z-buffers of the visibility test."""


#: Sample kinds: a signed target (regressed near the surface, a hinge far away), or an
#: interval only (the SDF between 0 and the target, where no camera saw).
KIND_TARGET, KIND_BOUND = 0, 1


class _ZBuffers:
    """The cloud of one pose splatted into a coarse depth image per camera (OpenCV axes)."""

    def __init__(self, cloud_m: np.ndarray, cameras, width: int):
        from scipy.ndimage import minimum_filter

        self.cams = []
        for cam in cameras:
            scale = min(1.0, width / cam.width)
            w, h = max(int(round(cam.width * scale)), 1), max(int(round(cam.height * scale)), 1)
            T = cam.T_world_camera()
            R, c = T[:3, :3], T[:3, 3]
            cx, cy = cam.principal_point
            K = (cam.fx * scale, cam.fy * scale, cx * scale, cy * scale)
            u, v, z = self._project(cloud_m, R, c, K)
            ok = (z > cam.near_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            zb = np.full(h * w, np.inf)
            np.minimum.at(zb, v[ok] * w + u[ok], z[ok])
            zb = minimum_filter(zb.reshape(h, w), size=3, mode="nearest")
            self.cams.append((R, c, K, w, h, cam.near_m, zb))

    @staticmethod
    def _project(x, R, c, K):
        p = (x - c) @ R  # world -> camera: R^T (x - c)
        z = p[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        u = np.floor(K[0] * p[:, 0] / zs + K[2]).astype(np.int64)
        v = np.floor(K[1] * p[:, 1] / zs + K[3]).astype(np.int64)
        return u, v, z

    def seen_through(self, x_m: np.ndarray, margin_m: float) -> np.ndarray:
        """(M,) bool: some camera saw through the point (it lies in front of the observed depth)."""
        free = np.zeros(len(x_m), bool)
        for R, c, K, w, h, near, zb in self.cams:
            u, v, z = self._project(x_m, R, c, K)
            ok = (z > near) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            i = np.flatnonzero(ok)
            free[i] |= z[i] < zb[v[i], u[i]] - margin_m
        return free


def signed_distance_to_cloud(x_m: np.ndarray, cloud_m: np.ndarray, normals: np.ndarray, plane_radius_m: float, tree=None):
    """Estimated signed distance (M,) from points (M, 3) to the surface seen as a cloud."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cloud_m) if tree is None else tree
    d, i = tree.query(x_m)
    diff = x_m - cloud_m[i]
    plane = np.sum(diff * normals[i], axis=1)
    return np.where(d <= plane_radius_m, plane, np.sign(plane) * d)


def pose_samples(cloud_m: np.ndarray, normals: np.ndarray, bounds_min_m, bounds_max_m, cfg: SampleConfig,
                 rng: np.random.Generator, cameras=None, camera_of_point: np.ndarray | None = None):
    """Query points (S, 3) in world metres, their targets (S,), their kinds (S,) int8
    (:data:`KIND_TARGET` or :data:`KIND_BOUND`) and the camera (S,) int8 whose point each
    sample was drawn from (-1: a uniform sample, or cameras unknown), for one pose.

    ``cameras``: the rig's :class:`~selfmodel.collect.rig.CameraConfig` s (nominal poses), for
    the visibility test; None: every sample gets a signed target. ``camera_of_point`` (N,):
    the camera that saw each cloud point, when the dataset knows it."""
    from scipy.spatial import cKDTree

    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    n_pts = len(cloud_m)
    ks = rng.integers(0, n_pts, cfg.surface)
    surf = cloud_m[ks]
    k = rng.integers(0, n_pts, cfg.near)
    sig = np.asarray(cfg.near_sigma_m)[rng.integers(0, len(cfg.near_sigma_m), cfg.near)]
    near = cloud_m[k] + normals[k] * (rng.normal(size=cfg.near) * sig)[:, None]
    uni = rng.uniform(lo, hi, (cfg.uniform, 3))
    q = np.clip(np.concatenate([near, uni]), lo, hi)
    tree = cKDTree(cloud_m)
    t = signed_distance_to_cloud(q, cloud_m, normals, cfg.plane_radius_m, tree)
    kind = np.full(len(q), KIND_TARGET, np.int8)
    if cfg.free_space and cameras:
        free = _ZBuffers(cloud_m, cameras, cfg.zbuffer_width).seen_through(q, cfg.free_margin_m)
        t = np.where(free, np.abs(t), t)
        kind[~free & (np.abs(t) > cfg.unseen_band_m)] = KIND_BOUND
    cam = np.full(cfg.surface + len(q), -1, np.int8)
    if camera_of_point is not None:
        cam[: cfg.surface] = camera_of_point[ks]
        cam[cfg.surface : cfg.surface + cfg.near] = camera_of_point[k]
    x = np.concatenate([surf, q])
    return x, np.concatenate([np.zeros(cfg.surface), t]), np.concatenate([np.zeros(cfg.surface, np.int8), kind]), cam
