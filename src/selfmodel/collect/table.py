"""The table under a real robot: a RANSAC plane fit, and its removal from the clouds.

A real robot stands on a table that every camera sees. In the world frame (the robot's base
frame, z up) the table is a horizontal plane near z = 0; walls and other background lie
outside the scene bounds and are clipped with them. :func:`fit_table` finds the table in
points pooled from several poses (each pose's points thinned to one per ``pool_voxel_m``
voxel, so a static table counts once per pose while a moving link spreads out):

1. RANSAC (seeded) over plane candidates through three points whose normal lies within
   ``max_tilt_deg`` of the world's +z; the candidate with the most points within
   ``distance_m`` wins and is refined by a least-squares fit of those points.
2. It is taken as the table only when its points cover at least ``min_area_share`` of the
   bounds' floor area (x-y footprint on a 2 cm grid): a flat face of the robot covers
   little of it.

:meth:`TablePlane.removes` marks what is taken away: every point on the plane (within
``distance_m`` above it) and below it, so the table's edges and legs go too. The lowest
``distance_m`` of the robot's base goes with the table. Depth noise lifts a few table pixels
out of that slab; up to ``straggler_band_m`` above the plane, points with almost no
neighbours are such stragglers and go too (:func:`stragglers`).

A fit that would take away most of the body is refused (:func:`check_body`): of the points
inside the bounds that are off the plane (farther than ``distance_m``), those below it are
body the table would hide, since under a real table nothing inside the bounds can be seen.
When more than ``max_body_share`` of them lie below, the plane is a flat part of the robot
or the world frame is wrong, and the ingest stops with that reason. (The share of all
points inside the bounds is no test: a table filling the bounds' footprint is itself most
of them.)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class TableConfig:
    """Finding and removing the table plane."""

    enabled: bool = True
    """Fit and remove a table plane (False: keep every point inside the bounds)."""
    distance_m: float = 0.01
    """Points within this distance of the plane are its inliers; points below the plane or
    less than this above it are removed."""
    max_tilt_deg: float = 10.0
    """Largest angle between the table's normal and the world's +z (the robot's base frame)."""
    min_area_share: float = 0.1
    """Least share of the bounds' x-y footprint the plane's inliers must cover to be the table."""
    max_body_share: float = 0.5
    """Refuse a plane below which lies more than this share of a pose's off-plane points
    inside the bounds."""
    iterations: int = 512
    """RANSAC candidate planes."""
    search_below_m: float = 0.05
    """The fit also looks this far below the bounds' floor (a table just under z_min)."""
    pool_voxel_m: float = 0.01
    """Each pose's points are thinned to one per voxel of this size before pooling."""
    pool_poses: int = 16
    """Poses (spread over the recording) whose points are pooled for the fit."""
    straggler_band_m: float = 0.03
    """Above the removed slab, up to this height over the plane, isolated points are the table's
    depth noise, not the body, and are removed too (see :func:`stragglers`)."""
    straggler_radius_m: float = 0.006
    """A point in that band is isolated with fewer than ``straggler_min_neighbours`` other points
    this close (at least; the radius grows to 2.5 times the cloud's median point spacing)."""
    straggler_min_neighbours: int = 3
    """See ``straggler_radius_m``."""

    def validate(self) -> None:
        if not (self.distance_m > 0 and math.isfinite(self.distance_m)):
            raise SelfModelError(f"the table distance must be a positive number of metres; got {self.distance_m}")
        if not 0 <= self.max_tilt_deg < 90:
            raise SelfModelError(f"the table's largest tilt must be in [0, 90) degrees; got {self.max_tilt_deg}")
        if not 0 < self.max_body_share <= 1 or not 0 <= self.min_area_share <= 1:
            raise SelfModelError("the table's body and area shares must lie in (0, 1]")
        if self.iterations < 1 or self.pool_poses < 1 or not self.pool_voxel_m > 0 or self.search_below_m < 0:
            raise SelfModelError("table fit settings: iterations >= 1, pool_poses >= 1, pool_voxel_m > 0, search_below_m >= 0")
        if self.straggler_band_m < 0 or not self.straggler_radius_m > 0 or self.straggler_min_neighbours < 0:
            raise SelfModelError("table straggler settings: band >= 0, radius > 0, min_neighbours >= 0")


@dataclass(frozen=True)
class TablePlane:
    """A fitted table: the points p with ``normal . p = offset_m`` (normal unit, upwards)."""

    normal: tuple[float, float, float]
    """Unit normal, pointing up (positive z)."""
    offset_m: float
    """``normal . p`` on the plane, metres."""
    inliers: int
    """Pooled points within the inlier distance."""
    area_share: float
    """Share of the bounds' x-y footprint its inliers cover."""

    @property
    def tilt_deg(self) -> float:
        return math.degrees(math.acos(min(1.0, abs(self.normal[2]))))

    def height_at_m(self, x: float = 0.0, y: float = 0.0) -> float:
        """The plane's z above (x, y)."""
        n = self.normal
        return (self.offset_m - n[0] * x - n[1] * y) / n[2]

    def signed_distance_m(self, points_m: np.ndarray) -> np.ndarray:
        """(N,) distance above the plane (negative below)."""
        return np.asarray(points_m, float) @ np.asarray(self.normal) - self.offset_m

    def removes(self, points_m: np.ndarray, distance_m: float) -> np.ndarray:
        """(N,) True for points on the plane (less than ``distance_m`` above it) or below it."""
        return self.signed_distance_m(points_m) < distance_m

    def record(self) -> dict:
        return {**asdict(self), "tilt_deg": self.tilt_deg, "height_at_origin_m": self.height_at_m()}

    def describe(self) -> str:
        return (f"plane z = {self.height_at_m():.3f} m at the origin, tilted {self.tilt_deg:.1f} deg, "
                f"covering {self.area_share:.0%} of the bounds' footprint")


def pool_points(points_m: np.ndarray, bounds_m, config: TableConfig) -> np.ndarray:
    """One pose's contribution to the fit: its points inside the search box (the bounds,
    reaching ``search_below_m`` below their floor), one per ``pool_voxel_m`` voxel."""
    P = np.asarray(points_m, float)
    lo, hi = np.array(bounds_m[0], float), np.asarray(bounds_m[1], float)
    lo[2] -= config.search_below_m
    P = P[np.all(np.isfinite(P), axis=1) & np.all((P >= lo) & (P <= hi), axis=1)]
    if len(P) == 0:
        return P
    keys = np.floor((P - lo) / config.pool_voxel_m).astype(np.int64)
    dims = keys.max(axis=0) + 1
    flat = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(flat, return_index=True)
    return P[np.sort(first)]


def _footprint_share(points_m: np.ndarray, bounds_m, cell_m: float = 0.02) -> float:
    lo, hi = np.asarray(bounds_m[0], float)[:2], np.asarray(bounds_m[1], float)[:2]
    if len(points_m) == 0:
        return 0.0
    cells = np.floor((points_m[:, :2] - lo) / cell_m).astype(np.int64)
    flat = cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]
    n_cells = np.prod(np.maximum(np.ceil((hi - lo) / cell_m), 1))
    return float(min(1.0, len(np.unique(flat)) / n_cells))


def fit_table(pooled_m: np.ndarray, bounds_m, config: TableConfig, rng: np.random.Generator) -> TablePlane | None:
    """The table plane in pooled points (M, 3) (see :func:`pool_points`), or None when no
    near-horizontal plane covers ``min_area_share`` of the bounds' footprint."""
    config.validate()
    P = np.asarray(pooled_m, float)
    if len(P) < 3:
        return None
    min_cos = math.cos(math.radians(config.max_tilt_deg))
    best_count, best = 0, None
    done = 0
    while done < config.iterations:
        k = min(128, config.iterations - done)
        done += k
        idx = np.stack([rng.choice(len(P), 3, replace=False) for _ in range(k)])
        a, b, c = P[idx[:, 0]], P[idx[:, 1]], P[idx[:, 2]]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n, axis=1)
        ok = norm > 1e-12
        n[ok] /= norm[ok, None]
        n[n[:, 2] < 0] *= -1
        ok &= n[:, 2] >= min_cos
        if not ok.any():
            continue
        n, a = n[ok], a[ok]
        d = np.einsum("kd,kd->k", n, a)
        counts = (np.abs(P @ n.T - d) < config.distance_m).sum(axis=0)
        j = int(np.argmax(counts))
        if counts[j] > best_count:
            best_count, best = int(counts[j]), (n[j], float(d[j]))
    if best is None or best_count < 3:
        return None
    n, d = best
    for _ in range(2):  # refine on the inliers: least squares (the smallest principal axis)
        inl = P[np.abs(P @ n - d) < config.distance_m]
        if len(inl) < 3:
            break
        c = inl.mean(axis=0)
        _, _, vt = np.linalg.svd(inl - c, full_matrices=False)
        m = vt[2] if vt[2][2] >= 0 else -vt[2]
        if m[2] < min_cos:
            break
        n, d = m, float(m @ c)
    inl = P[np.abs(P @ n - d) < config.distance_m]
    share = _footprint_share(inl, bounds_m)
    if share < config.min_area_share:
        return None
    return TablePlane(tuple(map(float, n)), float(d), int(len(inl)), share)


def stragglers(plane: TablePlane, points_m: np.ndarray, config: TableConfig) -> np.ndarray:
    """(N,) True for the table's depth noise among points already cleared of the slab: points
    less than ``straggler_band_m`` above the plane with fewer than ``straggler_min_neighbours``
    others within a radius of ``straggler_radius_m`` or 2.5 times the median point spacing,
    whichever is larger (a surface of the body there is sampled densely; a noisy table pixel
    that rose out of the slab stands alone)."""
    from scipy.spatial import cKDTree

    P = np.asarray(points_m, float)
    out = np.zeros(len(P), dtype=bool)
    if len(P) < 2 or config.straggler_band_m <= config.distance_m:
        return out
    band = np.flatnonzero(plane.signed_distance_m(P) < config.straggler_band_m)
    if len(band) == 0:
        return out
    tree = cKDTree(P)
    spacing = float(np.median(tree.query(P[:: max(1, len(P) // 2000)], k=2)[0][:, 1]))
    radius = max(config.straggler_radius_m, 2.5 * spacing)
    counts = tree.query_ball_point(P[band], radius, return_length=True)
    out[band] = counts - 1 < config.straggler_min_neighbours  # the point itself is counted
    return out


def body_share_below(plane: TablePlane, points_m: np.ndarray, bounds_m, distance_m: float) -> tuple[float, int]:
    """Of one pose's points inside the bounds that are off the plane (farther than
    ``distance_m``), the share below it, and how many are off the plane."""
    P = np.asarray(points_m, float)
    lo, hi = np.asarray(bounds_m[0], float), np.asarray(bounds_m[1], float)
    P = P[np.all((P >= lo) & (P <= hi), axis=1)]
    sd = plane.signed_distance_m(P)
    below, above = int((sd <= -distance_m).sum()), int((sd >= distance_m).sum())
    off = below + above
    return (below / off if off else 0.0), off


def check_body(plane: TablePlane, points_m: np.ndarray, bounds_m, config: TableConfig, label: str = "") -> None:
    """Refuse (SelfModelError, with the reason; prefixed by ``label``) a plane that would remove
    most of a pose's body."""
    share, off = body_share_below(plane, points_m, bounds_m, config.distance_m)
    if off and share > config.max_body_share:
        raise SelfModelError(
            f"{label + ': ' if label else ''}the table plane fit ({plane.describe()}) would remove most of the body: "
            f"{share:.0%} of the points inside the scene bounds off the plane lie below it, and under a real "
            f"table nothing inside the bounds can be seen. It found a flat part of the robot or the world frame "
            f"is wrong, not the table: check the extrinsics and the world frame, tighten --bounds, or turn the "
            f"table removal off (--table none) if there is no table"
        )


__all__ = ["TableConfig", "TablePlane", "body_share_below", "check_body", "fit_table", "pool_points", "stragglers"]
