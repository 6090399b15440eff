"""The one place that converts between world units (metres, radians) and network units.

Points: the scene bounds (an axis-aligned box in world metres) map isotropically onto the
cube [-1, 1]^3, so that a distance in network units times :attr:`Normalizer.metres_per_unit`
is a distance in metres (an SDF stays an SDF). The longest side of the bounds spans [-1, 1];
shorter sides span a sub-interval. Joint angles: each joint's limits map linearly onto [-1, 1].

A :class:`Normalizer` is stored with every dataset (``dataset.json``) and every trained run.
No other module holds a normalization constant.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .errors import SelfModelError


@dataclass(frozen=True)
class Normalizer:
    """Affine maps between world units and network units."""

    bounds_min_m: tuple[float, float, float]
    """Lower corner of the scene bounds, world frame, metres."""
    bounds_max_m: tuple[float, float, float]
    """Upper corner of the scene bounds, world frame, metres."""
    q_lower_rad: tuple[float, ...]
    """Lower joint limits, radians, one per active joint."""
    q_upper_rad: tuple[float, ...]
    """Upper joint limits, radians, one per active joint."""

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.bounds_min_m, float), np.asarray(self.bounds_max_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise SelfModelError("scene bounds must be two finite 3-vectors")
        if np.any(hi <= lo):
            raise SelfModelError(f"scene bounds are empty: min {lo.tolist()} max {hi.tolist()}")
        ql, qu = np.asarray(self.q_lower_rad, float), np.asarray(self.q_upper_rad, float)
        if ql.shape != qu.shape or ql.ndim != 1 or np.any(qu <= ql) or not np.all(np.isfinite(ql) & np.isfinite(qu)):
            raise SelfModelError("joint limits must be finite with lower < upper for every joint")

    # ----- derived quantities -------------------------------------------------------------
    @property
    def dof(self) -> int:
        return len(self.q_lower_rad)

    @property
    def center_m(self) -> np.ndarray:
        return (np.asarray(self.bounds_min_m) + np.asarray(self.bounds_max_m)) / 2.0

    @property
    def metres_per_unit(self) -> float:
        """Half of the longest side of the bounds: one network unit in metres."""
        return float(np.max(np.asarray(self.bounds_max_m) - np.asarray(self.bounds_min_m)) / 2.0)

    @property
    def bounds_min_net(self) -> np.ndarray:
        return self.points_to_net(np.asarray(self.bounds_min_m, float))

    @property
    def bounds_max_net(self) -> np.ndarray:
        return self.points_to_net(np.asarray(self.bounds_max_m, float))

    # ----- conversions (numpy or torch, any leading shape) ---------------------------------
    def points_to_net(self, p_world_m):
        # one new array, divided in place (a query's points are many; the subtraction's
        # gradient does not need its result)
        d = p_world_m - _like(self.center_m, p_world_m)
        d /= self.metres_per_unit
        return d

    def points_to_world(self, p_net):
        return p_net * self.metres_per_unit + _like(self.center_m, p_net)

    def distance_to_net(self, d_m):
        return d_m / self.metres_per_unit

    def distance_to_world(self, d_net):
        return d_net * self.metres_per_unit

    def joints_to_net(self, q_rad):
        lo = _like(np.asarray(self.q_lower_rad), q_rad)
        hi = _like(np.asarray(self.q_upper_rad), q_rad)
        return (q_rad - lo) / (hi - lo) * 2.0 - 1.0

    def joints_to_world(self, q_net):
        lo = _like(np.asarray(self.q_lower_rad), q_net)
        hi = _like(np.asarray(self.q_upper_rad), q_net)
        return (q_net + 1.0) / 2.0 * (hi - lo) + lo

    def inside_bounds(self, p_world_m) -> np.ndarray:
        p = np.asarray(p_world_m)
        return np.all((p >= np.asarray(self.bounds_min_m)) & (p <= np.asarray(self.bounds_max_m)), axis=-1)

    # ----- serialization -------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Normalizer":
        try:
            return cls(
                bounds_min_m=tuple(float(x) for x in d["bounds_min_m"]),
                bounds_max_m=tuple(float(x) for x in d["bounds_max_m"]),
                q_lower_rad=tuple(float(x) for x in d["q_lower_rad"]),
                q_upper_rad=tuple(float(x) for x in d["q_upper_rad"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise SelfModelError(f"malformed normalizer record: {e}") from None


def _like(a: np.ndarray, ref):
    """``a`` as the same array type (numpy or torch), dtype and device as ``ref``."""
    if isinstance(ref, np.ndarray) or np.isscalar(ref):
        return np.asarray(a, dtype=np.result_type(ref, np.float32) if np.asarray(ref).dtype.kind == "f" else np.float64)
    import torch

    if isinstance(ref, torch.Tensor):
        return torch.as_tensor(a, dtype=ref.dtype if ref.is_floating_point() else torch.float32, device=ref.device)
    return np.asarray(a, dtype=np.float64)
