"""Training targets from observed clouds only: signed distances to the observed surface.

For each pose, query points are drawn near the cloud (cloud points pushed along their
normals by a random signed offset) and uniformly in the scene bounds, and each gets a
target: the signed distance to the observed surface, estimated from the nearest observed
point ``p`` with normal ``n``: within ``plane_radius_m`` of ``p`` the point-to-plane distance
``n . (x - p)`` (accurate where the cloud is locally flat, exact on the cloud), farther away
``sign(n . (x - p)) * |x - p|``. The cloud points themselves are targets of 0. No true
geometry is read: only the dataset's points and normals.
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


def signed_distance_to_cloud(x_m: np.ndarray, cloud_m: np.ndarray, normals: np.ndarray, plane_radius_m: float, tree=None):
    """Estimated signed distance (M,) from points (M, 3) to the surface seen as a cloud."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cloud_m) if tree is None else tree
    d, i = tree.query(x_m)
    diff = x_m - cloud_m[i]
    plane = np.sum(diff * normals[i], axis=1)
    return np.where(d <= plane_radius_m, plane, np.sign(plane) * d)


def pose_samples(cloud_m: np.ndarray, normals: np.ndarray, bounds_min_m, bounds_max_m, cfg: SampleConfig,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Query points (S, 3) in world metres and their targets (S,) for one pose."""
    from scipy.spatial import cKDTree

    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    n_pts = len(cloud_m)
    surf = cloud_m[rng.integers(0, n_pts, cfg.surface)]
    k = rng.integers(0, n_pts, cfg.near)
    sig = np.asarray(cfg.near_sigma_m)[rng.integers(0, len(cfg.near_sigma_m), cfg.near)]
    near = cloud_m[k] + normals[k] * (rng.normal(size=cfg.near) * sig)[:, None]
    uni = rng.uniform(lo, hi, (cfg.uniform, 3))
    q = np.clip(np.concatenate([near, uni]), lo, hi)
    tree = cKDTree(cloud_m)
    t = signed_distance_to_cloud(q, cloud_m, normals, cfg.plane_radius_m, tree)
    return np.concatenate([surf, q]), np.concatenate([np.zeros(cfg.surface), t])
