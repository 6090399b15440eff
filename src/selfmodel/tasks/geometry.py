"""Geometry the tasks share: the box obstacle, the home pose, checked sphere arguments and
points spread on spheres and boxes (world metres).

:mod:`selfmodel.tasks.problems` draws tasks from these, :mod:`selfmodel.tasks.scoring` scores
against them, and the planners (:mod:`selfmodel.tasks.touch`, :mod:`selfmodel.tasks.planning`)
query the self-model at their points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class Box:
    """An axis-aligned box obstacle, world metres."""

    center_m: tuple[float, float, float]
    size_m: tuple[float, float, float]

    @property
    def lower(self) -> np.ndarray:
        return np.asarray(self.center_m) - np.asarray(self.size_m) / 2

    @property
    def upper(self) -> np.ndarray:
        return np.asarray(self.center_m) + np.asarray(self.size_m) / 2

    def to_dict(self) -> dict:
        return {"center_m": list(self.center_m), "size_m": list(self.size_m)}


def home_pose(q_lower_rad, q_upper_rad) -> np.ndarray:
    """All joints 0, clipped to the limits."""
    lo, hi = np.asarray(q_lower_rad, float), np.asarray(q_upper_rad, float)
    return np.clip(np.zeros_like(lo), lo, hi)


def check_center(center_m, what: str = "sphere centre") -> np.ndarray:
    """A finite (3,) point, or a one-line SelfModelError."""
    try:
        c = np.asarray(center_m, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise SelfModelError(f"the {what} must be three numbers (metres)") from None
    if c.shape != (3,):
        raise SelfModelError(f"the {what} must be three numbers (metres); got {c.size}")
    if not np.all(np.isfinite(c)):
        raise SelfModelError(f"the {what} contains NaN or infinity")
    return c


def check_radius(radius_m) -> float:
    try:
        r = float(radius_m)
    except (TypeError, ValueError):
        raise SelfModelError(f"the sphere radius must be a number of metres; got {radius_m!r}") from None
    if not (np.isfinite(r) and r > 0):
        raise SelfModelError(f"the sphere radius must be a positive finite number of metres; got {radius_m!r}")
    return r


def sphere_surface_points(center_m, radius_m: float, n: int) -> np.ndarray:
    """``n`` points spread evenly on a sphere's surface (Fibonacci lattice), (n, 3) metres."""
    c = check_center(center_m)
    r = check_radius(radius_m)
    if n < 1:
        raise SelfModelError(f"the number of points on the sphere must be >= 1; got {n}")
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = np.pi * (1.0 + 5.0**0.5) * i
    rho = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return c + r * np.stack([rho * np.cos(phi), rho * np.sin(phi), z], 1)


def box_surface_points(box: Box, spacing_m: float = 0.02, interior_m: float | None = None) -> np.ndarray:
    """Points on the six faces of a box on a grid of about ``spacing_m`` (edges and corners
    included, each once), (N, 3) metres; with ``interior_m``, also the points strictly inside
    the box of a grid of about that spacing (they catch a body part wholly inside the box,
    which no face point sees)."""
    if not spacing_m > 0:
        raise SelfModelError(f"the obstacle point spacing must be positive; got {spacing_m!r}")
    lo, hi = box.lower, box.upper
    inner = np.zeros((0, 3))
    if interior_m is not None:
        if not interior_m > 0:
            raise SelfModelError(f"the interior point spacing must be positive; got {interior_m!r}")
        g = [np.linspace(lo[k], hi[k], max(2, int(np.ceil((hi[k] - lo[k]) / interior_m)) + 1))[1:-1] for k in range(3)]
        inner = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    axes = [np.linspace(lo[k], hi[k], max(2, int(np.ceil((hi[k] - lo[k]) / spacing_m)) + 1)) for k in range(3)]
    pts = []
    for k in range(3):
        a, b = [axes[m] for m in range(3) if m != k]
        A, Bm = np.meshgrid(a, b, indexing="ij")
        for v in (lo[k], hi[k]):
            P = np.empty(A.shape + (3,))
            others = [m for m in range(3) if m != k]
            P[..., k] = v
            P[..., others[0]] = A
            P[..., others[1]] = Bm
            pts.append(P.reshape(-1, 3))
    P = np.concatenate(pts)
    return np.concatenate([np.unique(np.round(P, 9), axis=0), inner])


__all__ = ["Box", "box_surface_points", "check_center", "check_radius", "home_pose", "sphere_surface_points"]
