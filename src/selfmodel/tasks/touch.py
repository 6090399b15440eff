"""Touch a sphere: batched gradient descent on the joint angles through a self-model.

The paper's tasks 1 and 3 ("touch a 3D sphere with any part of the body", "... with the end
effector"). From ``starts`` initial joint sets at once (the lowest objective of ``pool`` joint
sets: the home pose and seeded uniform draws within the joint limits) Adam descends on the
joints of

    L(q) = lambda_EE * | ||E(q) - c|| - r |
           + lambda_SDF * ( (|min_p f(T_p, q)| + |f(c, q) - r|) / 2 + mean_p relu(-f(T_p, q)) )

where ``f`` is the self-model's SDF, ``T_p`` are ``points`` points spread on the sphere's
surface (centre ``c``, radius ``r``) and ``E`` an end-effector predictor (see
:mod:`selfmodel.tasks.ee_head`). The body term is zero exactly when the body touches the
sphere without entering it: its closest sample point is on the surface, none is inside, and
the body is ``r`` from the centre (for an exact SDF, ``f(c, q) - r`` is the exact distance
between the body and the ball: it catches an edge poking between the sample points). (The
paper minimizes the plain sum of ``f`` over the sphere points; that sum keeps falling as the
body pushes into the sphere, so we use the touching form.) The EE term is the distance from
the predicted EE point to the sphere's surface. Touch-any is ``lambda_EE = 0, lambda_SDF = 1``.
After every step the joints are clamped to the joint limits (the paper clamps to [-pi, pi]);
with an EE term, a start whose EE point is near the sphere's surface also takes a Gauss-Newton
step on that distance (``newton_m``).
The learning rate decays on a cosine from ``lr`` to ``lr / 50``; after ``prune_after`` steps only
the ``keep`` starts with the lowest objective so far go on descending (the others keep the best
joints they reached); the loop stops early once the best start's predicted distance is below
``early_stop_m`` (with ``feasible``: once one of the eight best starts that close passes the test;
with ``early_stop_count`` n > 1, once n starts are that close and pass).

Every start keeps the best joints it visited. The answer is the start with the lowest objective (touch-EE: the lowest predicted EE distance;
on the wx200 the EE point is the centre of the palm, so the fingers straddle a touched sphere
and the body term cannot reach 0) among those ``feasible`` accepts, when given (the avoid task
passes its collision rule). The early stop looks at the predicted distance of the start with
the lowest objective. ``status`` is ``"touched"`` when the
predicted distance (of the body, or of the EE point, to the sphere's surface) is within
``tolerance_m``, else ``"unreachable"`` with the best attempt: the model believes the sphere
cannot be reached.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Callable

import numpy as np
import torch

from ..errors import SelfModelError
from ..query.base import SelfModel
from .geometry import check_center, check_radius, home_pose, sphere_surface_points


@dataclass(frozen=True)
class TouchOptions:
    """Settings of the joint-space descent."""

    starts: int | None = None
    """Initial joint sets optimized at once: the best of ``pool`` by what ranks the answers
    (touch-any: the objective; touch-EE: the predicted EE distance, which needs no SDF). None:
    the task's own (:data:`TASK_DEFAULTS`: touch-any 16, touch-EE 32, avoid's goal search 32)."""
    pool: int | None = None
    """Joint sets drawn (the home pose and seeded uniform draws) and scored once, without
    gradients, to choose the ``starts`` (a pool no larger than ``starts``: all of them start).
    None: the task's own (touch-any 512, touch-EE 256, avoid's goal search 1024)."""
    iterations: int = 150
    """Adam steps at most (the paper: 500)."""
    lr: float = 0.05
    """Initial Adam learning rate, radians; cosine decay to lr / 50."""
    points: int = 32
    """Points on the sphere's surface where the SDF is queried."""
    tolerance_m: float = 0.005
    """Predicted distance above which the answer is reported 'unreachable'."""
    early_stop_m: float | None = None
    """Stop once the best start's predicted distance is below this (checked after every step;
    the ``feasible`` test only when the set of close starts has changed); 0: never. None: the
    task's own (touch-any 0.5 mm, touch-EE 0.2 mm; avoid: its ``goal_tolerance_m``)."""
    early_stop_count: int = 1
    """... once this many starts are that close (and, with ``feasible``, pass the test): the
    avoid task asks for several, as goals for its planner."""
    newton_m: float = 0.02
    """Touch-EE: a start whose predicted EE point is within this of the sphere's surface also
    takes, after each Adam step, the smallest joint step that zeroes that distance to first
    order (Gauss-Newton on the one residual); Adam alone circles the last millimetres. 0: never."""
    keep: int = 16
    """After ``prune_after`` steps only this many starts (those with the lowest objective so
    far; at least four times ``early_stop_count``: the avoid task's goals need the spread) go on
    descending; 0: all of them to the end."""
    prune_after: int | None = None
    """Steps every start descends before the pruning to ``keep``. None: the task's own
    (touch-any and avoid's goal search 5, touch-EE 2)."""
    seed: int = 0
    """Seed of the initial joint sets."""

    def for_task(self, task: str) -> "TouchOptions":
        """These options with every setting left at None filled by ``task``'s own
        (:data:`TASK_DEFAULTS`; ``task``: 'any', 'ee' or 'avoid')."""
        if task not in TASK_DEFAULTS:
            raise SelfModelError(f"touch task must be one of {sorted(TASK_DEFAULTS)}; got {task!r}")
        fill = {k: v for k, v in TASK_DEFAULTS[task].items() if getattr(self, k) is None}
        return replace(self, **fill) if fill else self

    def __post_init__(self) -> None:
        for name in ("keep", "prune_after"):
            v = getattr(self, name)
            if v is None and name in TASK_DEFAULTS["any"]:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise SelfModelError(f"touch option {name} must be an integer >= 0; got {v!r}")
        for name in ("starts", "pool", "iterations", "points", "early_stop_count"):
            v = getattr(self, name)
            if v is None and name in TASK_DEFAULTS["any"]:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise SelfModelError(f"touch option {name} must be a positive integer; got {v!r}")
        for name in ("lr", "tolerance_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SelfModelError(f"touch option {name} must be a positive number; got {v!r}")
        if not (isinstance(self.newton_m, (int, float)) and math.isfinite(self.newton_m) and self.newton_m >= 0):
            raise SelfModelError(f"touch option newton_m must be >= 0; got {self.newton_m!r}")
        if self.early_stop_m is not None and not (isinstance(self.early_stop_m, (int, float)) and not isinstance(
                self.early_stop_m, bool) and math.isfinite(self.early_stop_m) and self.early_stop_m >= 0):
            raise SelfModelError(f"touch option early_stop_m must be >= 0; got {self.early_stop_m!r}")


#: Each task's own starts, pool and early stop (where :class:`TouchOptions` leaves them None).
#: Measured on the wx200 fast model (40 touch-any and 20 avoid tasks of seed 777, one thread,
#: busy host; the benchmarks use seed 0): touch-any with 16 of 512 and a 0.5 mm stop, mean 0.151 ->
#: 0.093 s against 64 of 256 and 0.2 mm, true error 0.94 -> 0.72 mm; avoid's goal search with 32
#: of 1024, mean 0.42 -> 0.33 s, 20 of 20 proposed and collision-free either way. Touch-EE ranks its
#: pool of 256 without the SDF (so a larger pool buys little) and stops within about five steps (its
#: Gauss-Newton step): with 32 starts pruned to 16 after 2 steps instead of 64 after 5, the SDF is
#: asked for about a third as many joint sets (40 tasks of seed 777, lambda 0.8/0.2, baked: the
#: same true error, mean 0.23 mm, max 1.2 mm; the same iterations, 5.4 a task). The time falls
#: less than the work: 13-16% in an interleaved A/B in one process (60 tasks; a step's time is
#: mostly its fixed number of small operations, not the batch).
TASK_DEFAULTS: dict[str, dict] = {
    "any": {"starts": 16, "pool": 512, "early_stop_m": 5e-4, "prune_after": 5},
    "ee": {"starts": 32, "pool": 256, "early_stop_m": 2e-4, "prune_after": 2},
    "avoid": {"starts": 32, "pool": 1024, "early_stop_m": 2e-4, "prune_after": 5},
}


@dataclass
class TouchResult:
    """The answer of a touch task and its diagnostics (all predicted figures are the model's)."""

    q_rad: np.ndarray
    """(dof,) the chosen joint angles."""
    status: str
    """'touched' or 'unreachable' (predicted distance above the tolerance)."""
    predicted_distance_m: float
    """The model's distance of the body (touch-any: min of the sample points' SDF and f(c) - r)
    or of the EE point (touch-EE) to the sphere's surface."""
    objective: float
    """L(q) of the answer (metres)."""
    iterations: int
    """Adam steps run."""
    seconds: float
    """Wall time of the search."""
    starts: int
    """Initial joint sets."""
    feasible_starts: int = -1
    """Starts the ``feasible`` test accepted at the end (-1: no test). Only the starts within
    the tolerance are tested when one of them passes; the untested count as not accepted."""
    lambda_ee: float = 0.0
    lambda_sdf: float = 1.0
    candidates_q_rad: np.ndarray | None = field(default=None, repr=False)
    """(starts, dof) every start's final joints, in the ranking order (feasible first)."""
    candidates_predicted_m: np.ndarray | None = field(default=None, repr=False)
    """(starts,) their predicted distances."""
    candidates_feasible: np.ndarray | None = field(default=None, repr=False)
    """(starts,) bool: whether ``feasible`` accepted each (all True without a test; False for
    a start outside the tolerance that was not tested, see :attr:`feasible_starts`)."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["q_rad"] = [float(x) for x in self.q_rad]
        for k in ("candidates_q_rad", "candidates_predicted_m", "candidates_feasible"):
            d.pop(k)
        return d


def initial_joints(lower: np.ndarray, upper: np.ndarray, n: int, seed: int) -> np.ndarray:
    """The home pose and ``n - 1`` seeded uniform draws within the limits, (n, dof)."""
    rng = np.random.default_rng(seed)
    q = rng.uniform(lower, upper, size=(n, len(lower)))
    q[0] = home_pose(lower, upper)
    return q


def _body_term(d: torch.Tensor, d_center: torch.Tensor, r: float) -> torch.Tensor:
    """SDF (B, P) at the sphere points and (B,) at its centre -> (B,) touching error."""
    return 0.5 * (d.amin(dim=1).abs() + (d_center - r).abs()) + torch.relu(-d).mean(dim=1)


def _newton_ee(q: torch.Tensor, ee, c: torch.Tensor, r: float, within_m: float, lo: torch.Tensor, hi: torch.Tensor) -> None:
    """In place: the starts whose predicted EE point is within ``within_m`` of the sphere's
    surface take the least-norm joint step that zeroes ``rho = |E(q) - c| - r`` to first order,
    ``dq = -rho g / |g|^2`` (g the gradient of rho), clamped to the limits."""
    with torch.enable_grad():
        qq = q.detach().requires_grad_(True)
        rho = (ee(qq).to(q.dtype) - c).norm(dim=-1) - r
        (g,) = torch.autograd.grad(rho.sum(), qq)
    with torch.no_grad():
        gg = (g * g).sum(-1)
        ok = (rho.abs() < within_m) & (gg > 1e-12) & torch.isfinite(rho)
        step = torch.where(ok.unsqueeze(-1), -(rho / gg.clamp_min(1e-12)).unsqueeze(-1) * g, torch.zeros_like(g))
        q.add_(step)
        q.copy_(torch.maximum(torch.minimum(q, hi), lo))


class _Adam:
    """Adam on one tensor: the update of ``torch.optim.Adam`` (defaults: betas 0.9, 0.999, eps
    1e-8), the same operations in the same order, so the same values; without the optimizer
    machinery, whose first use in a process imports ``torch._dynamo`` (1.5-4 s here, paid by the
    first touch task of every process), and with the starts' moments selectable (the pruning)."""

    BETA1, BETA2, EPS = 0.9, 0.999, 1e-8

    def __init__(self, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor, step: int = 0) -> None:
        self.exp_avg, self.exp_avg_sq, self.t = exp_avg, exp_avg_sq, step

    @classmethod
    def like(cls, param: torch.Tensor) -> "_Adam":
        """A fresh optimizer for ``param`` (zero moments, as torch's)."""
        return cls(torch.zeros_like(param, memory_format=torch.preserve_format),
                   torch.zeros_like(param, memory_format=torch.preserve_format))

    @torch.no_grad()
    def step(self, param: torch.Tensor, lr: float) -> None:
        """One update of ``param`` in place from its ``.grad``, at learning rate ``lr``."""
        b1, b2 = self.BETA1, self.BETA2
        grad = param.grad
        self.t += 1
        self.exp_avg.lerp_(grad, 1 - b1)
        self.exp_avg_sq.mul_(b2).addcmul_(grad, grad, value=1 - b2)
        step = float(self.t)
        step_size = lr / (1 - b1**step)
        denom = (self.exp_avg_sq.sqrt() / (1 - b2**step) ** 0.5).add_(self.EPS)
        param.addcdiv_(self.exp_avg, denom, value=-step_size)

    def select(self, rows: torch.Tensor) -> "_Adam":
        """The optimizer of the starts ``rows`` alone, each with its moments."""
        return _Adam(self.exp_avg[rows].clone(), self.exp_avg_sq[rows].clone(), self.t)


def touch(
    model: SelfModel,
    center_m,
    radius_m: float = 0.02,
    *,
    ee: Callable[[torch.Tensor], torch.Tensor] | None = None,
    lambda_ee: float = 0.0,
    lambda_sdf: float = 1.0,
    options: TouchOptions = TouchOptions(),
    limits: tuple[np.ndarray, np.ndarray] | None = None,
    feasible: Callable[[np.ndarray], np.ndarray] | None = None,
) -> TouchResult:
    """Minimize ``L(q)`` (module docstring) from many starts at once and return the best.

    Args:
        model: the self-model (its SDF must be differentiable w.r.t. the joints: a learned
            model, or :class:`~selfmodel.query.oracle.DifferentiableOracle`).
        center_m, radius_m: the sphere, world metres.
        ee: end-effector predictor, torch (B, dof) radians -> (B, 3) world metres; needed
            when ``lambda_ee > 0``.
        lambda_ee, lambda_sdf: weights of the EE term and the body term.
        options: the descent's settings.
        limits: joint limits (default the model's :attr:`~selfmodel.query.SelfModel.joint_limits_rad`).
        feasible: optional test (n, dof) numpy -> (n,) bool; the answer is the best start it accepts.
    """
    c = check_center(center_m)
    r = check_radius(radius_m)
    for name, v in (("lambda_ee", lambda_ee), ("lambda_sdf", lambda_sdf)):
        if not (math.isfinite(v) and v >= 0):
            raise SelfModelError(f"{name} must be a finite number >= 0; got {v!r}")
    if lambda_ee + lambda_sdf <= 0:
        raise SelfModelError("lambda_ee and lambda_sdf cannot both be 0")
    if lambda_ee > 0 and ee is None:
        raise SelfModelError("touching with the end effector needs an end-effector predictor (ee=...)")
    lo, hi = limits if limits is not None else model.joint_limits_rad
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    if lo.shape != (model.dof,) or hi.shape != (model.dof,):
        raise SelfModelError(f"joint limits must have {model.dof} values each")
    o = options.for_task("any" if lambda_ee == 0 else "ee")
    t0 = time.perf_counter()
    dtype = torch.float64 if model.compute_dtype == torch.float64 else torch.float32
    dev = model.device
    pts = torch.as_tensor(np.concatenate([c[None], sphere_surface_points(c, r, o.points)]), dtype=dtype, device=dev)
    c_t = torch.as_tensor(c, dtype=dtype, device=dev)
    lo_t, hi_t = torch.as_tensor(lo, dtype=dtype, device=dev), torch.as_tensor(hi, dtype=dtype, device=dev)
    q0 = torch.as_tensor(initial_joints(lo, hi, max(o.pool, o.starts), o.seed), dtype=dtype, device=dev)

    def objective(qq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B,) objective and (B,) predicted distance."""
        L = torch.zeros(qq.shape[0], dtype=dtype, device=dev)
        pred = None
        if lambda_sdf > 0 or lambda_ee == 0:
            d = model.sdf(pts, qq)
            body = _body_term(d[:, 1:], d[:, 0], r)
            L = L + lambda_sdf * body
            pred = torch.minimum(d[:, 1:].amin(dim=1), d[:, 0] - r)
        if lambda_ee > 0:
            e = ee(qq).to(dtype)
            e_err = ((e - c_t).norm(dim=-1) - r).abs()
            L = L + lambda_ee * e_err
            pred = e_err
        return L, pred

    def rank_key(L: torch.Tensor, pred: torch.Tensor) -> torch.Tensor:
        return pred.abs() if lambda_ee > 0 else L

    if len(q0) > o.starts:  # the starts: the lowest objective of the pool (the home pose first on ties)
        with torch.no_grad():
            if lambda_ee > 0:  # ranked by the predicted EE distance alone: no SDF to ask
                kp = ((ee(q0).to(dtype) - c_t).norm(dim=-1) - r).abs()
            else:
                kp = rank_key(*objective(q0))
            kp = torch.where(torch.isfinite(kp), kp, torch.full_like(kp, float("inf")))
            q0 = q0[torch.argsort(kp, stable=True)[: o.starts]]
    q = q0.clone().requires_grad_(True)
    opt = _Adam.like(q)
    # every start keeps the best joints it has visited (Adam may step away from a minimum);
    # ``active`` are the starts still descending (all of them until the pruning)
    best_q = q0.clone()
    best_key = torch.full((o.starts,), float("inf"), dtype=dtype, device=dev)
    best_L = torch.full_like(best_key, float("inf"))
    best_pred = torch.full_like(best_key, float("inf"))
    active = torch.arange(o.starts, device=dev)
    need = o.early_stop_count
    keep = max(o.keep, 4 * need) if o.keep > 0 else o.starts
    tested: tuple | None = None  # the close starts the feasible test last saw
    it = 0
    for it in range(1, o.iterations + 2):
        L, pred = objective(q)
        if not bool(torch.isfinite(L).all()):
            raise SelfModelError("the self-model returned NaN or infinity during the search (corrupted model?)")
        with torch.no_grad():
            key = rank_key(L, pred)
            better = key < best_key[active]
            idx = active[better]
            best_q[idx], best_key[idx] = q.detach()[better], key[better]
            best_L[idx], best_pred[idx] = L.detach()[better], pred.detach()[better]
        if it > o.iterations:
            it -= 1
            break
        if o.early_stop_m > 0:
            with torch.no_grad():
                if feasible is None:
                    if need == 1 and float(best_pred[torch.argmin(best_key)].abs()) < o.early_stop_m:
                        break
                    if need > 1 and int((best_pred.abs() < o.early_stop_m).sum()) >= need:
                        break
                else:  # the few best that are close enough, if (need of) them pass the test
                    close = torch.nonzero(best_pred.abs() < o.early_stop_m).flatten()
                    close = close[torch.argsort(best_key[close])][: max(8, 2 * need)].cpu().numpy()
                    if len(close) >= need and tuple(close) != tested:
                        tested = tuple(close)
                        if int(np.asarray(feasible(np.clip(best_q.cpu().double().numpy()[close], lo, hi))).sum()) >= need:
                            break
        q.grad = None
        L.sum().backward()
        opt.step(q, o.lr * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * (it - 1) / o.iterations))))
        with torch.no_grad():
            q.copy_(torch.maximum(torch.minimum(q, hi_t), lo_t))
        if lambda_ee > 0 and o.newton_m > 0:
            _newton_ee(q, ee, c_t, r, o.newton_m, lo_t, hi_t)
        if it == o.prune_after and keep < len(active):
            # descend on with the starts that are best so far, each with its Adam moments
            with torch.no_grad():
                sel = torch.argsort(best_key[active], stable=True)[:keep]
                active = active[sel]
                q = q.detach()[sel].clone().requires_grad_(True)
                opt = opt.select(sel)
    q, L, pred = best_q, best_L, best_pred
    # in float64 within the limits: a float32 model's clamp can round past a limit (by 1e-8),
    # and a goal a hair outside its box is no goal for the planner
    q_np = np.clip(q.detach().cpu().double().numpy(), lo, hi)
    L_np = L.detach().cpu().double().numpy()
    pred_np = pred.detach().cpu().double().numpy()
    if not np.all(np.isfinite(L_np)):
        raise SelfModelError("the self-model returned NaN or infinity during the search (corrupted model?)")
    n_feasible = -1
    ok = np.ones(len(q_np), dtype=bool)
    # touch-EE answers are ranked by the predicted EE distance (the task's figure), touch-any by L
    order_key = np.abs(pred_np) if lambda_ee > 0 else L_np.copy()
    if feasible is not None:
        # the starts within the tolerance are tested first; the others only when none of those
        # passes (an answer outside the tolerance is 'unreachable' whichever it is)
        near = np.abs(pred_np) <= o.tolerance_m
        ok = np.zeros(len(q_np), dtype=bool)
        if near.any():
            ok[near] = np.asarray(feasible(q_np[near]), dtype=bool)
        if not ok.any() and (~near).any():
            ok[~near] = np.asarray(feasible(q_np[~near]), dtype=bool)
        n_feasible = int(ok.sum())
        order_key = np.where(ok, order_key, order_key + 1e6)
    order = np.argsort(order_key, kind="stable")
    b = int(order[0])
    pred_b = float(pred_np[b])
    touched = abs(pred_b) <= o.tolerance_m and (feasible is None or n_feasible > 0)
    return TouchResult(
        q_rad=q_np[b],
        status="touched" if touched else "unreachable",
        predicted_distance_m=pred_b,
        objective=float(L_np[b]),
        iterations=it,
        seconds=time.perf_counter() - t0,
        starts=o.starts,
        feasible_starts=n_feasible,
        lambda_ee=float(lambda_ee),
        lambda_sdf=float(lambda_sdf),
        candidates_q_rad=q_np[order],
        candidates_predicted_m=pred_np[order],
        candidates_feasible=ok[order],
    )


def touch_any(model: SelfModel, center_m, radius_m: float = 0.02, options: TouchOptions = TouchOptions(),
              limits=None) -> TouchResult:
    """Touch the sphere with any part of the body (the paper's task 1)."""
    return touch(model, center_m, radius_m, options=options, limits=limits)


def touch_ee(model: SelfModel, center_m, radius_m: float = 0.02, *, ee, lambda_ee: float = 0.8,
             lambda_sdf: float = 0.2, options: TouchOptions = TouchOptions(), limits=None,
             feasible=None) -> TouchResult:
    """Touch the sphere with the end effector (the paper's task 3; its best weights 0.8 / 0.2)."""
    return touch(model, center_m, radius_m, ee=ee, lambda_ee=lambda_ee, lambda_sdf=lambda_sdf,
                 options=options, limits=limits, feasible=feasible)
