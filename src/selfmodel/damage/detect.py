"""Detect: has the body changed? The paper's first step.

The **prediction error** of a self-model on one observation is the mean ``|sdf(p, q)|`` over
the observed cloud points ``p`` at the commanded joints ``q`` (metres; ``points`` cloud points
drawn without replacement, seeded): zero when the belief explains the cloud exactly. On the
intact robot it is the model's own error; after a damage it grows.

**Calibration rule** (on intact observations the model did not train on, at least
``min_reference``): with ``E`` the intact prediction errors,

    threshold = max(factor * max(E), median(E) + mad_k * 1.4826 * MAD(E))

(defaults ``factor = 1.5``, ``mad_k = 5``): well above every intact error seen and above
the intact spread measured robustly. An observation is **flagged** when its error exceeds
the threshold; a set of observations is **damaged** when the median of their errors does
(a majority is flagged). The **gap** of an observation is its error minus the error on the
intact observation with the same commanded joints when the reference holds one (a
collection with the same seed draws the same commands), else minus ``median(E)``.

The per-point 99th percentile of ``|sdf|`` over the intact references is kept too: the
identification calls a point unexplained only beyond that (and at least 1 cm).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..errors import SelfModelError
from ..query.base import SelfModel

#: Fewest points an observation must hold to be diagnosed.
MIN_POINTS = 256


@dataclass(frozen=True)
class DetectConfig:
    """How the prediction error is measured and the threshold calibrated."""

    points: int = 4096
    """Cloud points per observation for the prediction error (fewer: all)."""
    min_reference: int = 3
    """Fewest intact reference observations to calibrate on."""
    max_reference: int = 20
    """Most intact reference observations used."""
    factor: float = 1.5
    """Threshold: at least this times the largest intact error."""
    mad_k: float = 5.0
    """Threshold: at least the intact median plus this many robust standard deviations."""
    seed: int = 0
    """Seed of the point subsets."""


@dataclass
class Observations:
    """Observations to diagnose: commanded joints and the clouds seen there."""

    joints_rad: np.ndarray
    """(B, dof) commanded joint angles."""
    points_m: np.ndarray
    """(B, N, 3) observed points, world metres."""
    indices: list[int] = field(default_factory=list)
    """Pose indices in the source dataset (for reports)."""
    source: str = ""
    """Where they came from (a dataset path)."""

    def __len__(self) -> int:
        return len(self.joints_rad)

    @classmethod
    def from_dataset(cls, ds, indices) -> "Observations":
        idx = [int(i) for i in indices]
        if not idx:
            raise SelfModelError(f"no observations selected from {ds.path}")
        return cls(ds.joints_rad[idx], ds.gather("points_m", idx), idx, str(ds.path))


def subsample(points_m: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points of a cloud (N, 3), without replacement (all when it has fewer)."""
    if len(points_m) <= n:
        return points_m
    return points_m[np.sort(rng.choice(len(points_m), n, replace=False))]


def point_errors(model: SelfModel, points_m: np.ndarray, joints_rad: np.ndarray) -> np.ndarray:
    """``|sdf|`` (N,) of one observation's points at one pose, metres."""
    with torch.no_grad():
        return np.abs(np.asarray(model.sdf(points_m, joints_rad), dtype=np.float64))


def prediction_errors(model: SelfModel, obs: Observations, cfg: DetectConfig = DetectConfig()) -> np.ndarray:
    """Prediction error (B,) of each observation: mean |sdf| of its points at its commanded joints."""
    out = np.empty(len(obs))
    for i in range(len(obs)):
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 31, i]))
        out[i] = point_errors(model, subsample(obs.points_m[i], cfg.points, rng), obs.joints_rad[i]).mean()
    return out


@dataclass(frozen=True)
class Calibration:
    """The intact reference: errors and the decision threshold."""

    reference_errors_m: tuple[float, ...]
    """Prediction errors on the intact reference observations."""
    median_m: float
    """Their median."""
    threshold_m: float
    """Errors above this flag an observation."""
    point_p99_m: float
    """99th percentile of |sdf| over the reference points."""
    rule: str
    """The rule, in words, with its numbers."""

    def to_dict(self) -> dict:
        return asdict(self)


def calibrate(model: SelfModel, reference: Observations, cfg: DetectConfig = DetectConfig()) -> Calibration:
    """The threshold from intact observations (see the module docstring)."""
    if len(reference) < cfg.min_reference:
        raise SelfModelError(
            f"no intact reference: {len(reference)} intact observation(s) given, at least {cfg.min_reference} are needed"
        )
    E = prediction_errors(model, reference, cfg)
    med = float(np.median(E))
    mad = float(np.median(np.abs(E - med)))
    t_max, t_mad = cfg.factor * float(E.max()), med + cfg.mad_k * 1.4826 * mad
    thr = max(t_max, t_mad)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 32]))
    pts = np.concatenate([
        point_errors(model, subsample(reference.points_m[i], 1024, rng), reference.joints_rad[i]) for i in range(len(reference))
    ])
    rule = (
        f"threshold = max({cfg.factor:g} x max intact error ({E.max() * 1e3:.2f} mm), intact median ({med * 1e3:.2f} mm) "
        f"+ {cfg.mad_k:g} x 1.4826 x MAD ({mad * 1e3:.2f} mm)) = {thr * 1e3:.2f} mm over {len(E)} intact observations"
    )
    return Calibration(tuple(float(e) for e in E), med, float(thr), float(np.percentile(pts, 99)), rule)


@dataclass(frozen=True)
class Detection:
    """The decision on a set of observations."""

    errors_m: tuple[float, ...]
    """Prediction error of each observation at its commanded joints."""
    reference_m: tuple[float, ...]
    """The intact error each is compared with (paired, or the intact median)."""
    paired: tuple[bool, ...]
    """Whether that intact error is of an intact observation with the same commanded joints."""
    gaps_m: tuple[float, ...]
    """errors - reference."""
    flagged: tuple[bool, ...]
    """Error above the threshold."""
    median_error_m: float
    """Median of the errors."""
    gap_m: float
    """Median of the gaps."""
    threshold_m: float
    damaged: bool
    """The median error is above the threshold."""

    def to_dict(self) -> dict:
        return asdict(self)


def detect(model: SelfModel, obs: Observations, cal: Calibration, cfg: DetectConfig = DetectConfig(),
           paired_errors_m: np.ndarray | None = None) -> Detection:
    """Compare the observations' prediction errors with the intact reference.

    ``paired_errors_m`` (B,): the error on the intact observation with the same commanded
    joints, NaN where there is none."""
    E = prediction_errors(model, obs, cfg)
    ref = np.full(len(E), cal.median_m)
    paired = np.zeros(len(E), bool)
    if paired_errors_m is not None:
        pe = np.asarray(paired_errors_m, float)
        paired = np.isfinite(pe)
        ref[paired] = pe[paired]
    gaps = E - ref
    med = float(np.median(E))
    return Detection(
        errors_m=tuple(map(float, E)),
        reference_m=tuple(map(float, ref)),
        paired=tuple(map(bool, paired)),
        gaps_m=tuple(map(float, gaps)),
        flagged=tuple(bool(e > cal.threshold_m) for e in E),
        median_error_m=med,
        gap_m=float(np.median(gaps)),
        threshold_m=cal.threshold_m,
        damaged=bool(med > cal.threshold_m),
    )


def paired_reference(model: SelfModel, obs: Observations, intact_ds, cfg: DetectConfig = DetectConfig()) -> np.ndarray:
    """(B,) prediction errors on the intact dataset's observations with the same commanded
    joints as ``obs`` (NaN where the intact dataset has none)."""
    Q = intact_ds.joints_rad
    out = np.full(len(obs), np.nan)
    for i, q in enumerate(obs.joints_rad):
        hit = np.flatnonzero(np.max(np.abs(Q - q), axis=1) < 1e-9)
        if len(hit):
            ref = Observations.from_dataset(intact_ds, [int(hit[0])])
            out[i] = prediction_errors(model, ref, cfg)[0]
    return out


__all__ = [
    "Calibration",
    "DetectConfig",
    "Detection",
    "MIN_POINTS",
    "Observations",
    "calibrate",
    "detect",
    "paired_reference",
    "point_errors",
    "prediction_errors",
    "subsample",
]
