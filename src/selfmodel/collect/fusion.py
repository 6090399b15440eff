"""Fusion of depth views into one cloud with outward normals.

The same code path serves the simulator and real recordings (``selfmodel ingest`` of depth
images): :func:`fuse_depth_views` takes metric depth images with their cameras and believed
camera poses, and returns a fixed number of world points with unit normals that point out
of the body (towards the camera that saw them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError
from .rig import PIXEL_CENTER_OFFSET, CameraConfig, FusionConfig, NoiseConfig, backproject, image_normals


@dataclass
class DepthView:
    """One depth image and the camera that took it."""

    depth_m: np.ndarray
    """(height, width) metric depth along the optical axis, 0 or NaN where missing."""
    camera: CameraConfig
    """Intrinsics (and nominal pose)."""
    T_world_camera: np.ndarray
    """(4, 4) camera-to-world, OpenCV axes, as believed (calibrated)."""
    pixel_offset: tuple[float, float] = PIXEL_CENTER_OFFSET
    """Image point sampled by pixel (u, v), relative to its corner (see ``rig.backproject``)."""


def _crop_box(valid: np.ndarray) -> tuple[slice, slice] | None:
    rows, cols = np.flatnonzero(valid.any(1)), np.flatnonzero(valid.any(0))
    if len(rows) == 0:
        return None
    return slice(max(rows[0] - 1, 0), rows[-1] + 2), slice(max(cols[0] - 1, 0), cols[-1] + 2)


def _view_points(view: DepthView, noise: NoiseConfig | None, rng: np.random.Generator | None):
    full = np.asarray(view.depth_m, dtype=np.float64)
    if full.shape != (view.camera.height, view.camera.width):
        raise SelfModelError(
            f"depth image is {full.shape[1]} x {full.shape[0]} but its camera is {view.camera.width} x {view.camera.height}"
        )
    full_valid = np.isfinite(full) & (full > view.camera.near_m) & (full < view.camera.far_m)
    box = _crop_box(full_valid)
    if box is None:
        return np.zeros((0, 3)), np.zeros((0, 3))
    rs, cs = box
    origin = (cs.start, rs.start)
    depth = np.where(full_valid[rs, cs], full[rs, cs], 0.0)
    valid = full_valid[rs, cs].copy()
    p_cam = backproject(depth, view.camera, view.pixel_offset, origin)
    n_cam, ok = image_normals(p_cam, valid)
    if noise is not None and noise.enabled:
        assert rng is not None
        # missing pixels at grazing angles (from the true geometry, as in a real sensor)
        ray = p_cam / np.maximum(np.linalg.norm(p_cam, axis=-1, keepdims=True), 1e-12)
        cos = np.clip(-np.sum(ray * n_cam, axis=-1), 0.0, 1.0)
        ang = np.degrees(np.arccos(cos))
        span = max(noise.grazing_full_deg - noise.grazing_start_deg, 1e-6)
        p_drop = np.clip((ang - noise.grazing_start_deg) / span, 0.0, 1.0)
        valid &= rng.random(depth.shape) >= p_drop
        # depth noise growing with the square of the distance
        depth = depth + rng.normal(0.0, 1.0, depth.shape) * noise.depth_sigma_per_m2 * depth**2
        depth[~valid] = 0.0
        p_cam = backproject(depth, view.camera, view.pixel_offset, origin)
        n_cam, ok = image_normals(p_cam, valid)
    sel = valid & ok
    p = p_cam[sel]
    n = n_cam[sel]
    T = view.T_world_camera
    p_world = p @ T[:3, :3].T + T[:3, 3]
    n_world = n @ T[:3, :3].T
    return p_world, n_world


def voxel_pick(points: np.ndarray, voxel_m: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of one randomly chosen point per occupied voxel (evens out the density)."""
    if voxel_m <= 0 or len(points) == 0:
        return np.arange(len(points))
    perm = rng.permutation(len(points))
    keys = np.floor((points[perm] - points.min(0)) / voxel_m).astype(np.int64)
    dims = keys.max(0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return perm[first]


def cloud_normals(points: np.ndarray, viewpoints: np.ndarray, k: int = 16) -> np.ndarray:
    """Unit normals by PCA over the ``k`` nearest neighbours, flipped towards ``viewpoints``
    ((N, 3): the position of the camera that saw each point)."""
    from scipy.spatial import cKDTree

    if len(points) < 3:
        raise SelfModelError(f"a cloud needs at least 3 points to estimate normals; got {len(points)}")
    k = min(k, len(points))
    _, idx = cKDTree(points).query(points, k=k)
    nb = points[idx]  # (N, k, 3)
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    flip = np.sum(n * (viewpoints - points), axis=-1) < 0
    n[flip] *= -1
    return n


def select_fixed_count(n_available: int, n_out: int, rng: np.random.Generator) -> np.ndarray:
    """``n_out`` indices: without replacement while enough, then repeats."""
    if n_available == 0:
        raise SelfModelError("the cloud is empty: no point of the robot was observed inside the scene bounds")
    if n_available >= n_out:
        return np.sort(rng.choice(n_available, n_out, replace=False))
    extra = rng.choice(n_available, n_out - n_available, replace=True)
    return np.concatenate([np.arange(n_available), extra])


def fuse_depth_views(
    views: list[DepthView],
    bounds_min_m,
    bounds_max_m,
    fusion: FusionConfig,
    rng: np.random.Generator,
    noise: NoiseConfig | None = None,
    return_camera: bool = False,
):
    """Fuse depth views into ``fusion.points_per_pose`` world points with outward normals.

    Returns (points (N, 3) float64, normals (N, 3) float64, number of distinct voxels seen),
    and with ``return_camera`` also the index (N,) uint8 of the view that saw each point."""
    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    if len(views) > 255:
        raise SelfModelError(f"at most 255 views can be fused into one pose; got {len(views)}")
    pts, nrm, eye, cam = [], [], [], []
    for c, v in enumerate(views):
        p, n = _view_points(v, noise, rng)
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        pts.append(p[inside])
        nrm.append(n[inside])
        eye.append(np.broadcast_to(v.T_world_camera[:3, 3], (int(inside.sum()), 3)))
        cam.append(np.full(int(inside.sum()), c, np.uint8))
    P, N, E, C = np.concatenate(pts), np.concatenate(nrm), np.concatenate(eye), np.concatenate(cam)
    keep = voxel_pick(P, fusion.voxel_m, rng)
    P, N, E, C = P[keep], N[keep], E[keep], C[keep]
    mode = fusion.normals
    if mode == "auto":
        mode = "cloud" if (noise is not None and noise.enabled) else "image"
    if mode == "cloud" and len(P) >= 3:
        N = cloud_normals(P, E, fusion.cloud_normal_k)
    sel = select_fixed_count(len(P), fusion.points_per_pose, rng)
    if return_camera:
        return P[sel], N[sel], len(P), C[sel]
    return P[sel], N[sel], len(P)


def fuse_clouds(
    points: np.ndarray,
    normals: np.ndarray | None,
    bounds_min_m,
    bounds_max_m,
    fusion: FusionConfig,
    rng: np.random.Generator,
    viewpoint_m=None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """The cloud branch of fusion, for clouds that arrive already fused (ingest): clip to
    the bounds, even out the density, estimate normals when missing, keep a fixed count.
    Normals are estimated by PCA and flipped away from the cloud's centroid when no
    ``viewpoint_m`` is known (right for a convex-ish body)."""
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise SelfModelError(f"a cloud must be an (N, 3) array; got shape {P.shape}")
    finite = np.all(np.isfinite(P), axis=1)
    if normals is not None:
        Nn = np.asarray(normals, dtype=np.float64)
        if Nn.shape != P.shape:
            raise SelfModelError(f"normals shape {Nn.shape} does not match points shape {P.shape}")
        finite &= np.all(np.isfinite(Nn), axis=1)
    if not finite.any():
        raise SelfModelError("the cloud is empty or all NaN")
    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    inside = finite & np.all((P >= lo) & (P <= hi), axis=1)
    P = P[inside]
    Nn = None if normals is None else Nn[inside]
    keep = voxel_pick(P, fusion.voxel_m, rng)
    P = P[keep]
    if Nn is None:
        if viewpoint_m is None:
            c = P.mean(0) if len(P) else np.zeros(3)
            E = P + (P - c)  # a point outside along the outward radial direction
        else:
            E = np.broadcast_to(np.asarray(viewpoint_m, float), P.shape)
        Nn = cloud_normals(P, E, fusion.cloud_normal_k)
    else:
        Nn = Nn[keep]
        norm = np.linalg.norm(Nn, axis=1, keepdims=True)
        if np.any(norm < 1e-9):
            raise SelfModelError("the cloud's normals contain zero vectors")
        Nn = Nn / norm
    sel = select_fixed_count(len(P), fusion.points_per_pose, rng)
    return P[sel], Nn[sel], len(P)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


__all__ = [
    "DepthView",
    "angle_deg",
    "cloud_normals",
    "fuse_clouds",
    "fuse_depth_views",
    "select_fixed_count",
    "voxel_pick",
]
