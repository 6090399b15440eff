"""Identify: which damage explains the observations? The paper's second step.

**Inverse problem by random search** (no gradients: only large batches of forward passes).
For one observation, the joints ``q`` that best explain its cloud minimise the truncated mean
``mean_p min(|sdf(p, q)|, truncation_m)`` over a subset of its points (the truncation keeps
points no joint angles can explain, such as a new tool, from pulling the search). Candidates:

1. the commanded joints; for every joint a sweep of ``sweep`` evenly spaced angles over its
   limits with the other joints at their commanded values (a single joint off is the damage
   the search looks for first); ``uniform`` configurations drawn uniformly in the limits;
   all scored on ``coarse_points`` points;
2. ``rounds`` rounds of refinement on ``points`` points: ``per_round`` Gaussian perturbations
   of all joints around the ``elites`` best so far, sigma ``sigma0_deg`` halved every round;
3. snapping back: a joint whose departure from its command lowers the score by less than
   ``snap_fraction`` of the intact median prediction error takes its commanded value again
   (an imperfect model has shallow spurious minima; a broken motor moves far more).

**Diagnosis over several observations.** With ``d_j`` the inferred minus the commanded angle
of joint ``j`` (wrapped to +-180 deg), joint ``j`` is *off* in an observation when
``|d_j| > angle_tol_deg``. A prismatic joint's value is a length (metres, see
:attr:`selfmodel.query.SelfModel.joint_kinds`): it is not wrapped, it is off beyond
``offset_tol_m``, searched with ``sigma0_m`` and probed by sliding it ``probe_slide_m``. When a
set of observations is detected as changed:

- the joint off in the largest share of observations, if that share is at least
  ``off_share`` and no other joint is off as often: a **broken motor**. If its inferred angles
  stay within ``constant_tol_deg`` (median absolute deviation; ``constant_tol_m`` for a
  prismatic joint) of their median, the motor is *stuck* at that median (a prismatic joint: at
  that position); otherwise it does not follow its commands (*joint fault*).
- otherwise (every joint follows its commands, yet the error stays): a **topology change**.
  Points still unexplained at the inferred joints (``|sdf|`` above the larger of
  ``unexplained_m`` and twice the intact 99th percentile) are localized through the model
  alone: the explained points nearest to them (where the change attaches) are probed by
  turning each joint by ``+-probe_deg`` (sliding a prismatic one by ``+-probe_slide_m``); the joints that move them (``|sdf|`` growing by more
  than ``probe_m``) tell which part of the chain carries the change. Moved by every joint:
  "near the end effector".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from ..errors import SelfModelError
from ..query.base import SelfModel
from .detect import Calibration, DetectConfig, Detection, Observations, point_errors, prediction_errors, subsample


@dataclass(frozen=True)
class SearchConfig:
    """The random search of the joints that explain one observation."""

    coarse_points: int = 256
    """Cloud points scoring the first candidates."""
    points: int = 512
    """Cloud points scoring the refinement."""
    sweep: int = 48
    """Angles per joint in the one-joint sweeps."""
    uniform: int = 256
    """Configurations drawn uniformly within the limits."""
    elites: int = 4
    """Best candidates kept between rounds."""
    rounds: int = 5
    """Refinement rounds."""
    per_round: int = 128
    """Candidates per refinement round."""
    sigma0_deg: float = 4.0
    """Perturbation of the first refinement round (halved every round)."""
    sigma0_m: float = 0.004
    """... of a prismatic joint, metres (halved every round)."""
    truncation_m: float = 0.02
    """Per-point cap of |sdf| in the score."""
    batch: int = 512
    """Candidates per forward pass."""
    seed: int = 0
    """Seed of the points and the candidates."""


@dataclass(frozen=True)
class IdentifyConfig:
    """How inferred angles are turned into a diagnosis."""

    search: SearchConfig = field(default_factory=SearchConfig)
    """The search of each observation's joints."""
    angle_tol_deg: float = 3.0
    """A joint is off when its inferred angle differs from the commanded one by more."""
    offset_tol_m: float = 0.003
    """A prismatic joint is off when its inferred position differs from the commanded one by more (metres)."""
    constant_tol_deg: float = 3.0
    """A broken motor is stuck when its inferred angles stay this close to their median (MAD)."""
    constant_tol_m: float = 0.003
    """... a prismatic one, when its inferred positions do (metres)."""
    off_share: float = 0.5
    """Share of the observations where a joint must be off to be blamed."""
    unexplained_m: float = 0.01
    """A point is unexplained when its |sdf| at the inferred joints exceeds this (at least)."""
    residual_points: int = 4096
    """Cloud points checked for unexplained points."""
    snap_fraction: float = 0.1
    """After the search, a joint keeps its commanded value unless departing from it lowers the
    search score by at least this fraction of the intact median prediction error."""
    probe_deg: float = 10.0
    """Joint turn of the localization probe."""
    probe_slide_m: float = 0.01
    """Slide of a prismatic joint in the localization probe (metres)."""
    probe_m: float = 0.003
    """A joint moves the attachment region when its |sdf| grows by more than this."""
    attach_points: int = 32
    """Explained points nearest to the unexplained ones that form the attachment region."""


# ----------------------------------------------------------------------------------------
def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _prismatic(model: SelfModel) -> np.ndarray:
    """(dof,) bool: which joints slide (their values are metres)."""
    return np.array([k == "prismatic" for k in model.joint_kinds], dtype=bool)


def _difference(a: np.ndarray, b: np.ndarray, prismatic: np.ndarray) -> np.ndarray:
    """a - b per joint: wrapped to +-pi for a revolute joint, plain (metres) for a prismatic one."""
    d = np.asarray(a, float) - np.asarray(b, float)
    return np.where(prismatic, d, _wrap(d))


def _scores(model: SelfModel, points: np.ndarray, Q: np.ndarray, cap: float, batch: int) -> np.ndarray:
    out = np.empty(len(Q))
    p = torch.as_tensor(points, dtype=torch.float32)
    with torch.no_grad():
        for s in range(0, len(Q), batch):
            d = model.sdf(p, torch.as_tensor(Q[s : s + batch], dtype=torch.float32))
            out[s : s + batch] = d.abs().clamp(max=cap).mean(dim=-1).double().numpy()
    return out


def infer_joints(model: SelfModel, points_m: np.ndarray, q_commanded: np.ndarray, cfg: SearchConfig = SearchConfig(),
                 limits: tuple[np.ndarray, np.ndarray] | None = None, seed: int | None = None,
                 snap_margin_m: float | None = None) -> tuple[np.ndarray, float]:
    """The joints (dof,) that best explain one cloud (N, 3), and their score (truncated mean |sdf|, metres).

    ``snap_margin_m``: afterwards, put back the commanded value of every joint whose own
    departure from it improves the score by less than this (one joint at a time, the least
    useful first): a joint is called off only when that explains clearly more of the cloud."""
    lo, hi = (np.asarray(b, dtype=np.float64) for b in (limits if limits is not None else model.joint_limits_rad))
    dof = len(lo)
    q0 = np.clip(np.asarray(q_commanded, float), lo, hi)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed if seed is None else seed, 41]))
    coarse = subsample(points_m, cfg.coarse_points, rng)
    fine = subsample(points_m, cfg.points, rng)
    cands = [q0[None]]
    for j in range(dof):
        c = np.repeat(q0[None], cfg.sweep, 0)
        c[:, j] = np.linspace(lo[j], hi[j], cfg.sweep)
        cands.append(c)
    cands.append(rng.uniform(lo, hi, (cfg.uniform, dof)))
    Q = np.concatenate(cands)
    s = _scores(model, coarse, Q, cfg.truncation_m, cfg.batch)
    elite = Q[np.argsort(s)[: cfg.elites]]
    es = _scores(model, fine, elite, cfg.truncation_m, cfg.batch)
    sigma = np.where(_prismatic(model), cfg.sigma0_m, math.radians(cfg.sigma0_deg))
    for _ in range(cfg.rounds):
        k = np.arange(cfg.per_round) % len(elite)
        C = np.clip(elite[k] + rng.normal(0.0, sigma, (cfg.per_round, dof)), lo, hi)
        cs = _scores(model, fine, C, cfg.truncation_m, cfg.batch)
        allq, alls = np.concatenate([elite, C]), np.concatenate([es, cs])
        o = np.argsort(alls)[: cfg.elites]
        elite, es = allq[o], alls[o]
        sigma *= 0.5
    q, score = elite[0], float(es[0])
    if snap_margin_m is not None:
        while True:
            off = [j for j in range(dof) if q[j] != q0[j]]
            if not off:
                break
            trial = np.repeat(q[None], len(off), 0)
            trial[np.arange(len(off)), off] = q0[off]
            ts = _scores(model, fine, trial, cfg.truncation_m, cfg.batch)
            k = int(np.argmin(ts))
            if ts[k] - score >= snap_margin_m:
                break
            q, score = trial[k], float(ts[k])
    return q, score


# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Localization:
    """Where the points no joint angles explain are, told through the model."""

    region: str
    """In words: 'near the end effector', 'on the part moved by joint X (...)', 'on the base'."""
    last_moving_joint: int
    """Index of the moving joint farthest from the base along the kinematic tree: the attachment
    region is on the part it moves (-1: none)."""
    moving_joints: tuple[str, ...]
    """The joints that move it."""
    unexplained_share: float
    """Share of the observed points unexplained at the inferred joints."""
    reach_m: float
    """How far the unexplained points reach from the explained body (95th percentile)."""
    centroid_m: tuple[float, float, float]
    """Centroid of the unexplained points, world metres (of the first localized observation)."""


def _parents(model: SelfModel) -> list[int]:
    """Each joint's parent joint in the model's kinematic tree (-1: the base). A model without a
    tree (the paper's network) reads the joint vector as a serial chain, as it was trained."""
    try:
        return [s.parent for s in model.structure().joints]
    except SelfModelError:
        return list(range(-1, model.dof - 1))


def _deepest(moving: list[int], parents: list[int]) -> int:
    """The moving joint farthest from the base (-1: none): the part it moves is where the change is."""
    def depth(j: int) -> int:
        d = 0
        while j >= 0:
            j, d = parents[j], d + 1
        return d

    return max(moving, key=lambda j: (depth(j), j), default=-1)


def _region_words(last: int, names: tuple[str, ...], parents: list[int]) -> str:
    if last < 0:
        return "on the base (moved by no joint)"
    children = [k for k, p in enumerate(parents) if p == last]
    leaves = [k for k in range(len(parents)) if k not in parents]
    if not children:
        if len(leaves) == 1:
            return "near the end effector"
        return f"at the end of the branch moved by joint {names[last]}"
    return f"on the part moved by joint {names[last]} (between joints {names[last]} and {', '.join(names[k] for k in children)})"


def localize(model: SelfModel, points_m: np.ndarray, q: np.ndarray, unexplained_m: float, cfg: IdentifyConfig, seed: int = 0) -> dict | None:
    """Localize one observation's unexplained points at joints ``q``; None when there are too few."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(np.random.SeedSequence([seed, 43]))
    P = subsample(points_m, cfg.residual_points, rng)
    r = point_errors(model, P, q)
    U, E = P[r > unexplained_m], P[r < unexplained_m / 2]
    if len(U) < 10 or len(E) < cfg.attach_points:
        return None
    d, nn = cKDTree(E).query(U)
    # the attachment region: the explained points closest to the unexplained ones
    best = np.unique(nn[np.argsort(d)])
    order = np.argsort(cKDTree(U).query(E[best])[0])
    A = E[best[order[: cfg.attach_points]]] if len(best) >= 4 else E[nn[np.argsort(d)[: cfg.attach_points]]]
    base = point_errors(model, A, q).mean()
    moved = []
    dof = len(q)
    step = np.where(_prismatic(model), cfg.probe_slide_m, math.radians(cfg.probe_deg))
    for j in range(dof):
        grow = 0.0
        for sgn in (1.0, -1.0):
            qq = np.array(q, float)
            qq[j] += sgn * step[j]
            grow = max(grow, point_errors(model, A, qq).mean() - base)
        moved.append(grow > cfg.probe_m)
    last = _deepest([j for j in range(dof) if moved[j]], _parents(model))
    return {"last": last, "moving": [j for j in range(dof) if moved[j]], "share": float(len(U) / len(P)),
            "reach_m": float(np.percentile(d, 95)), "centroid_m": U.mean(0).tolist()}


# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Diagnosis:
    """What the self-model concludes from a set of observations."""

    kind: str
    """'intact', 'stuck' (broken motor at a fixed angle), 'joint_fault' (a motor not following its
    commands, not at one angle), 'topology' (the body changed shape)."""
    summary: str
    """One sentence a person can read."""
    detection: Detection
    calibration: Calibration
    joint_names: tuple[str, ...]
    joint_kinds: tuple[str, ...] = ()
    """'revolute' or 'prismatic' per joint (empty: all revolute, records made before it existed)."""
    commanded_rad: tuple[tuple[float, ...], ...] = ()
    """(B, dof) commanded joints (radians; metres for a prismatic joint)."""
    inferred_rad: tuple[tuple[float, ...], ...] = ()
    """(B, dof) inferred joints (empty when identification did not run)."""
    residual_m: tuple[float, ...] = ()
    """Prediction error of each observation at its inferred joints."""
    off_share: tuple[float, ...] = ()
    """Per joint: share of the observations where it is off."""
    joint: str | None = None
    """The broken motor's joint."""
    joint_index: int | None = None
    angle_deg: float | None = None
    """The stuck angle (median of the inferred angles), degrees (None for a prismatic joint)."""
    angle_spread_deg: float | None = None
    """Median absolute deviation of the broken motor's inferred angles, degrees."""
    position_m: float | None = None
    """A broken prismatic joint: the stuck position (median of the inferred ones), metres."""
    position_spread_m: float | None = None
    """... and the median absolute deviation of its inferred positions, metres."""
    localization: Localization | None = None
    indices: tuple[int, ...] = ()
    """Pose indices of the observations in their dataset."""
    seconds: float = 0.0
    """Time of the diagnosis."""

    @property
    def joint_units(self) -> tuple[str, ...]:
        """How the record and the text give each joint: 'deg', or 'mm' for a prismatic joint."""
        kinds = self.joint_kinds or ("revolute",) * len(self.joint_names)
        return tuple("mm" if k == "prismatic" else "deg" for k in kinds)

    def _display(self, rows) -> list[list[float]]:
        """Joint values (rad / m) in :attr:`joint_units`."""
        f = [1e3 if u == "mm" else 180.0 / math.pi for u in self.joint_units]
        return [[x * k for x, k in zip(r, f)] for r in rows]

    def to_dict(self) -> dict:
        """JSON-ready; ``commanded_deg`` and ``inferred_deg`` hold degrees, and millimetres for a
        prismatic joint (``joint_units`` says which)."""
        d = asdict(self)
        d["joint_units"] = list(self.joint_units)
        d["inferred_deg"] = self._display(self.inferred_rad)
        d["commanded_deg"] = self._display(self.commanded_rad)
        return d

    def text(self) -> str:
        """The diagnosis as a person reads it: the verdict, the evidence, a table."""
        det, cal = self.detection, self.calibration
        mm = lambda x: f"{x * 1e3:.2f} mm"  # noqa: E731
        lines = [f"diagnosis: {self.summary}", ""]
        n_paired = sum(det.paired)
        ref = f"{n_paired} paired intact observation(s) with the same commands" if n_paired else "the intact median"
        lines.append(
            f"detect    prediction error {mm(det.median_error_m)} (median of {len(det.errors_m)} observations) vs "
            f"{mm(float(np.median(det.reference_m)))} intact; gap {mm(det.gap_m)} against {ref}; "
            f"threshold {mm(det.threshold_m)}: {'CHANGED' if det.damaged else 'no change'}"
        )
        lines.append(f"          rule: {cal.rule}")
        if self.inferred_rad:
            shares = ", ".join(f"{n} {s:.0%}" for n, s in zip(self.joint_names, self.off_share))
            lines.append(f"identify  joints off (inferred vs commanded > tolerance) in: {shares}")
            if self.localization is not None:
                L = self.localization
                lines.append(
                    f"locate    {L.unexplained_share:.1%} of the observed points are unexplained at the inferred joints; they "
                    f"attach {L.region} (moved by {', '.join(L.moving_joints) or 'no joint'}) and reach {L.reach_m * 100:.1f} cm "
                    f"from the modelled body"
                )
            lines.append("")
            head = ["obs", "error (mm)", "at inferred (mm)"] + [f"{n} cmd -> inferred ({u})"
                                                                 for n, u in zip(self.joint_names, self.joint_units)]
            rows = []
            for i, (qc, qi) in enumerate(zip(self._display(self.commanded_rad), self._display(self.inferred_rad))):
                rows.append(
                    [str(self.indices[i] if i < len(self.indices) else i), f"{det.errors_m[i] * 1e3:.2f}",
                     f"{self.residual_m[i] * 1e3:.2f}"]
                    + [f"{a:7.1f} -> {b:7.1f}" for a, b in zip(qc, qi)]
                )
            widths = [max(len(x) for x in col) for col in zip(head, *rows)]
            lines.append("  ".join(h.ljust(w) for h, w in zip(head, widths)))
            lines.extend("  ".join(x.ljust(w) for x, w in zip(r, widths)) for r in rows)
        return "\n".join(lines)


def _circular_median(a: np.ndarray) -> float:
    """The median of angles (rad), taken around their circular mean."""
    c = math.atan2(float(np.sin(a).mean()), float(np.cos(a).mean()))
    return float(_wrap(c + np.median(_wrap(a - c))))


def identify(model: SelfModel, obs: Observations, detection: Detection, calibration: Calibration,
             cfg: IdentifyConfig = IdentifyConfig(), *, run_search: bool | None = None,
             limits: tuple[np.ndarray, np.ndarray] | None = None) -> Diagnosis:
    """Infer every observation's joints, compare them with the commands, and conclude.

    ``run_search``: None searches only when the detection found a change; True always."""
    import time

    t0 = time.perf_counter()
    names = tuple(model.joint_names)
    pri = _prismatic(model)
    det, cal = detection, calibration
    common = dict(detection=det, calibration=cal, joint_names=names, joint_kinds=tuple(model.joint_kinds),
                  indices=tuple(obs.indices), commanded_rad=tuple(tuple(map(float, q)) for q in obs.joints_rad))
    search = det.damaged if run_search is None else run_search
    if not search:
        return Diagnosis(kind="intact", summary=_intact_summary(det), seconds=time.perf_counter() - t0, **common)
    Qi, res = [], []
    for i in range(len(obs)):
        q, _ = infer_joints(model, obs.points_m[i], obs.joints_rad[i], cfg.search, limits, seed=cfg.search.seed + 1000 * i,
                            snap_margin_m=cfg.snap_fraction * cal.median_m)
        Qi.append(q)
    Qi = np.asarray(Qi)
    res = prediction_errors(model, Observations(Qi, obs.points_m), DetectConfig())
    delta = _difference(Qi, obs.joints_rad, pri)
    off = np.abs(delta) > np.where(pri, cfg.offset_tol_m, math.radians(cfg.angle_tol_deg))
    share = off.mean(axis=0)
    common.update(inferred_rad=tuple(tuple(map(float, q)) for q in Qi), residual_m=tuple(map(float, res)),
                  off_share=tuple(map(float, share)))
    if not det.damaged:
        return Diagnosis(kind="intact", summary=_intact_summary(det), seconds=time.perf_counter() - t0, **common)
    order = np.argsort(-share)
    j = int(order[0])
    second = float(share[order[1]]) if len(share) > 1 else 0.0
    if share[j] >= cfg.off_share and share[j] > second:
        if pri[j]:  # a slide: positions in metres, neither wrapped nor circular
            a = float(np.median(Qi[:, j]))
            spread = float(np.median(np.abs(Qi[:, j] - a)))
            stuck = spread <= cfg.constant_tol_m
            at, by = f"{a * 1e3:.1f} mm", f"{spread * 1e3:.1f} mm"
            values = dict(position_m=a, position_spread_m=spread)
        else:
            a = _circular_median(Qi[:, j])
            spread = float(np.median(np.abs(_wrap(Qi[:, j] - a))))
            stuck = math.degrees(spread) <= cfg.constant_tol_deg
            at, by = f"{math.degrees(a):.1f} deg", f"{math.degrees(spread):.1f} deg"
            values = dict(angle_deg=math.degrees(a), angle_spread_deg=math.degrees(spread))
        if stuck:
            summary = f"joint {names[j]} is stuck at {at}"
            kind = "stuck"
        else:
            what = "positions" if pri[j] else "angles"
            summary = f"joint {names[j]} does not follow its commands (inferred {what} vary by {by} around {at})"
            kind = "joint_fault"
        return Diagnosis(kind=kind, summary=summary, joint=names[j], joint_index=j, seconds=time.perf_counter() - t0,
                         **values, **common)
    # every joint follows its commands: the body itself changed
    u = max(cfg.unexplained_m, 2.0 * cal.point_p99_m)
    locs = [localize(model, obs.points_m[i], Qi[i], u, cfg, seed=i) for i in range(len(obs))]
    locs = [l for l in locs if l is not None]
    loc = None
    if locs:
        lasts = [l["last"] for l in locs]
        last = max(set(lasts), key=lasts.count)
        moving = sorted({k for l in locs if l["last"] == last for k in l["moving"]})
        loc = Localization(
            region=_region_words(last, names, _parents(model)),
            last_moving_joint=last,
            moving_joints=tuple(names[k] for k in moving),
            unexplained_share=float(np.median([l["share"] for l in locs])),
            reach_m=float(np.median([l["reach_m"] for l in locs])),
            centroid_m=tuple(locs[0]["centroid_m"]),
        )
        summary = f"the body changed shape {loc.region}"
    else:
        summary = "the body changed shape (the joints follow their commands; the change could not be localized)"
    return Diagnosis(kind="topology", summary=summary, localization=loc, seconds=time.perf_counter() - t0, **common)


def _intact_summary(det: Detection) -> str:
    return (f"no change detected (prediction error {det.median_error_m * 1e3:.2f} mm is within the intact threshold "
            f"{det.threshold_m * 1e3:.2f} mm)")


__all__ = ["Diagnosis", "IdentifyConfig", "Localization", "SearchConfig", "identify", "infer_joints", "localize"]
