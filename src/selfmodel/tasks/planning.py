"""Motion planning through the self-model: a batched collision checker and an OMPL adapter.

:class:`CollisionChecker` decides, from the self-model alone, whether a configuration collides
with an obstacle given as points sampled on its surface (:func:`~selfmodel.tasks.problems.box_surface_points`).
Two rules:

* ``"sum"`` (the paper's): collision when ``sum_i f(O_i, q) <= tau``. The paper calls tau "a
  small threshold" and gives no value; a sum of distances is small only when most obstacle
  points are near the body, so we calibrate tau on the model itself when it is not given:
  the largest sum over ``calibration_samples`` seeded random configurations that the model
  believes touch the obstacle (``min_i f(O_i, q) <= 0``), i.e. the smallest tau that flags
  every sampled contact.
* ``"min"``: collision when ``min_i f(O_i, q) <= margin_m``. With points every ``s`` metres
  on the faces a body crossing a face is within ``s / sqrt(2)`` of one of them, so the margin
  must cover that, the travel between checked states along an edge, and the model's error.
  With ``margin_m="bound"`` the model's own calibrated error bound takes the place of a fixed
  allowance for its error: collision when ``min_i (f(O_i, q) - bound(O_i, q)) <= bound_floor_m``,
  where the floor covers only the point spacing and the travel. The body is then kept away
  from the obstacle by more where it was never observed, and by less where it was.

Every query is batched: a state is one model call with all obstacle points; an edge (motion)
is one call with every interpolated state (no joint moves more than ``resolution_rad`` between
them) and all the points; :meth:`CollisionChecker.in_collision` takes any batch. With
``prefilter`` (default) each batch first asks the SDF at the obstacle's centre only: a state
whose body is farther from the centre than the obstacle's radius + margin + ``prefilter_slack_m``
cannot be in collision under either rule (an SDF is 1-Lipschitz; for a learned model the
slack absorbs its error), and only the other states are asked at every point: two model calls
per batch, most states settled by one point.

The OMPL side (``import ompl``, 2.x nanobind bindings): :meth:`CollisionChecker.attach` installs
the checker in a user's ``ompl.base.SpaceInformation`` (a state validity checker and a motion
validator that checks the whole interpolated edge in one call), so it drops into any OMPL
setup; :func:`plan` is the ready-made one (RRT* as in the paper, or RRTConnect; then OMPL's
path simplification).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import torch

from ..errors import SelfModelError
from ..query.base import SelfModel
from .geometry import home_pose
from .touch import TouchOptions, TouchResult, touch

RULES = ("min", "sum")


class CollisionChecker:
    """Collision of configurations with an obstacle, judged by a self-model (module docstring).

    Args:
        model: the self-model.
        obstacle_points_m: (N, 3) points on the obstacle's surface, world metres.
        rule: ``"min"`` or ``"sum"``.
        margin_m: the min rule's safety margin, metres, or ``"bound"``: the model's error bound
            at each obstacle point plus ``bound_floor_m`` (needs a model with a bound).
        bound_floor_m: with ``margin_m="bound"``, the part of the margin that covers the
            obstacle's point spacing and the travel between checked states.
        tau: the sum rule's threshold (sum of SDF over the points, metres); None calibrates it.
        limits: joint limits (default the model's).
        resolution_rad: largest joint step between the states checked along an edge (radians;
            metres for a prismatic joint: a step of either moves a point of a metre-long arm
            by about as much, which the margin covers).
        max_states_per_call: states evaluated per model call at most (bigger batches are split).
        calibration_samples, seed: the sum rule's calibration.
    """

    def __init__(
        self,
        model: SelfModel,
        obstacle_points_m,
        rule: str = "min",
        margin_m: float | str = 0.02,
        tau: float | None = None,
        limits: tuple[np.ndarray, np.ndarray] | None = None,
        resolution_rad: float = 0.01,
        max_states_per_call: int = 256,
        calibration_samples: int = 1000,
        seed: int = 0,
        prefilter: bool = True,
        prefilter_slack_m: float = 0.02,
        bound_floor_m: float = 0.015,
    ) -> None:
        if rule not in RULES:
            raise SelfModelError(f"unknown collision rule {rule!r}; rules: {', '.join(RULES)}")
        try:
            pts = np.asarray(obstacle_points_m, dtype=np.float64)
        except (TypeError, ValueError):
            raise SelfModelError("obstacle points must be numbers") from None
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
            raise SelfModelError(f"obstacle points must have shape (N, 3) with N >= 1; got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise SelfModelError("obstacle points contain NaN or infinity")
        self.use_bound = isinstance(margin_m, str)
        if self.use_bound:
            if margin_m != "bound":
                raise SelfModelError(f"the collision margin must be a number of metres or 'bound'; got {margin_m!r}")
            if not model.has_bound:
                raise SelfModelError(f"margin 'bound' needs a self-model with an error bound; {type(model).__name__} "
                                     "of this run has none (a paper-preset run, or one trained before bounds existed)")
            margin_m = bound_floor_m
        if not (isinstance(margin_m, (int, float)) and math.isfinite(margin_m) and margin_m >= 0):
            raise SelfModelError(f"the collision margin must be a finite number >= 0; got {margin_m!r}")
        if not (math.isfinite(resolution_rad) and resolution_rad > 0):
            raise SelfModelError(f"the edge resolution must be positive; got {resolution_rad!r}")
        self.model = model
        self.rule = rule
        self.margin_m = float(margin_m)
        self.resolution_rad = float(resolution_rad)
        self.max_states_per_call = int(max_states_per_call)
        lo, hi = limits if limits is not None else model.joint_limits_rad
        self.lower, self.upper = np.asarray(lo, float), np.asarray(hi, float)
        self.dof = model.dof
        dtype = torch.float64 if model.compute_dtype == torch.float64 else torch.float32
        self._dtype = dtype
        self.points = torch.as_tensor(pts, dtype=dtype, device=model.device)
        c = (pts.min(0) + pts.max(0)) / 2
        self._center = torch.as_tensor(c[None], dtype=dtype, device=model.device)
        self._reach_m = float(np.linalg.norm(pts - c, axis=1).max())
        self.prefilter = bool(prefilter)
        self.prefilter_slack_m = float(prefilter_slack_m)
        self.model_calls = 0
        self.states_checked = 0
        if rule == "sum":
            if tau is None:
                tau = self.calibrate_tau(calibration_samples, seed)
            if not math.isfinite(tau):
                raise SelfModelError(f"tau must be finite; got {tau!r}")
        self.tau = None if tau is None else float(tau)

    # ----- the rules ------------------------------------------------------------------------
    def _sdf_stats(self, q: np.ndarray, far_ok: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(min, sum) of the SDF over the obstacle points, each (B,), one model call per chunk.

        With ``far_ok`` (and :attr:`prefilter`), a first call asks only the obstacle's centre:
        states whose SDF there exceeds the obstacle's radius + margin + slack are far from
        every obstacle point (an SDF is 1-Lipschitz) and get lower bounds instead of exact
        figures (min: SDF(centre) - radius; sum: N times that); only the rest are asked at
        every point."""
        q = np.asarray(q, dtype=np.float64)
        n_pts = len(self.points)
        mins, sums = np.empty(len(q)), np.empty(len(q))
        todo = np.arange(len(q))
        if far_ok and self.prefilter and len(q):
            dc = self._query(self._center, q)[:, 0]
            lower = dc - self._reach_m
            far = lower > self.margin_m + self.prefilter_slack_m
            if self.rule == "sum":
                far &= n_pts * lower > self.tau
            mins[far], sums[far] = lower[far], n_pts * lower[far]
            todo = np.flatnonzero(~far)
        if len(todo):
            d = self._query(self.points, q[todo])
            mins[todo], sums[todo] = d.min(axis=1), d.sum(axis=1)
        self.states_checked += len(q)
        return mins, sums

    def _query(self, points: torch.Tensor, q: np.ndarray) -> np.ndarray:
        out = []
        with torch.no_grad():
            for s in range(0, len(q), self.max_states_per_call):
                qq = torch.as_tensor(q[s : s + self.max_states_per_call], dtype=self._dtype, device=self.model.device)
                if self.use_bound:
                    d, b = self.model.sdf(points, qq, return_bound=True)
                    d = d - b
                else:
                    d = self.model.sdf(points, qq)
                if not bool(torch.isfinite(d).all()):
                    raise SelfModelError("the self-model returned NaN or infinity for the obstacle (corrupted model?)")
                out.append(d.double().cpu().numpy())
                self.model_calls += 1
        return np.concatenate(out)

    def calibrate_tau(self, samples: int = 1000, seed: int = 0) -> float:
        """The smallest tau that flags every sampled configuration the model believes touches the
        obstacle (min SDF <= 0); see the module docstring."""
        rng = np.random.default_rng(seed)
        q = rng.uniform(self.lower, self.upper, size=(samples, self.dof))
        mn, sm = self._sdf_stats(q)
        touching = mn <= 0.0
        if not touching.any():
            raise SelfModelError(
                f"cannot calibrate tau: none of {samples} random configurations touches the obstacle; give tau"
            )
        return float(sm[touching].max())

    def _check(self, q) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise SelfModelError(f"configurations must have {self.dof} joint values")
        if not np.all(np.isfinite(q)):
            raise SelfModelError("joint values contain NaN or infinity")
        return q

    def in_collision(self, q_rad) -> np.ndarray:
        """(B,) bool: the rule's verdict for configurations (B, dof) or (dof,)."""
        q = self._check(q_rad)
        mn, sm = self._sdf_stats(q, far_ok=True)
        return (mn <= self.margin_m) if self.rule == "min" else (sm <= self.tau)

    def valid(self, q_rad) -> np.ndarray:
        """(B,) bool: within the joint limits and not in collision."""
        q = self._check(q_rad)
        inside = np.all((q >= self.lower - 1e-9) & (q <= self.upper + 1e-9), axis=1)
        out = np.zeros(len(q), dtype=bool)
        if inside.any():
            out[inside] = ~self.in_collision(q[inside])
        return out

    def edge_states(self, q1, q2) -> np.ndarray:
        """The states checked along the straight edge q1 -> q2, both ends included, (K, dof)."""
        a, b = np.asarray(q1, float), np.asarray(q2, float)
        k = max(1, int(np.ceil(np.max(np.abs(b - a)) / self.resolution_rad)))
        t = np.linspace(0.0, 1.0, k + 1)[:, None]
        return a + t * (b - a)

    def motion_valid(self, q1, q2) -> bool:
        """Whether the whole straight edge is free: one batched check of all its states."""
        return bool(self.valid(self.edge_states(q1, q2)).all())

    def motions_valid(self, edges) -> np.ndarray:
        """(E,) bool for a list of edges (q1, q2): every state of every edge in one batch."""
        states = [self.edge_states(a, b) for a, b in edges]
        if not states:
            return np.zeros(0, dtype=bool)
        ok = self.valid(np.concatenate(states))
        ends = np.cumsum([len(s) for s in states])
        return np.array([ok[e - len(s) : e].all() for s, e in zip(states, ends)])

    def first_valid_motion(self, q_from, q_to, coarse: int = 8) -> int | None:
        """Index of the first of the edges ``q_from`` -> ``q_to[i]`` (i in order) that is free,
        or None: every edge is first checked at ``coarse`` times the resolution (one batch;
        a blocked edge is usually blocked over a stretch), then the survivors in order at
        full resolution, one call each, up to the first free one."""
        a = self._check(q_from)[0]
        goals = self._check(q_to)
        res = self.resolution_rad
        try:
            self.resolution_rad = res * max(int(coarse), 1)
            maybe = self.motions_valid([(a, g) for g in goals])
        finally:
            self.resolution_rad = res
        for i in np.flatnonzero(maybe):
            if self.motion_valid(a, goals[i]):
                return int(i)
        return None

    def path_valid(self, path_rad) -> bool:
        path = self._check(path_rad)
        if len(path) == 1:
            return bool(self.valid(path)[0])
        return bool(self.motions_valid(list(zip(path[:-1], path[1:]))).all())

    def describe(self) -> dict:
        return {"rule": self.rule, "margin_m": "bound" if self.use_bound else self.margin_m,
                "bound_floor_m": self.margin_m if self.use_bound else None, "tau": self.tau, "points": int(len(self.points)),
                "resolution_rad": self.resolution_rad}

    # ----- OMPL -----------------------------------------------------------------------------
    def attach(self, si) -> None:
        """Install this checker in an ``ompl.base.SpaceInformation`` over a RealVectorStateSpace
        of the joints: a state validity checker and a batched motion validator."""
        si.setStateValidityChecker(lambda s: bool(self.valid(_to_np(s, self.dof))[0]))
        mv = _batched_motion_validator(si, self)
        si.setMotionValidator(mv)
        keep = getattr(self, "_keep_alive", [])
        keep.append(mv)
        self._keep_alive = keep


def _to_np(state, dof: int) -> np.ndarray:
    return np.fromiter((state[i] for i in range(dof)), dtype=np.float64, count=dof)


def _ompl():
    try:
        from ompl import base as ob
        from ompl import geometric as og
        from ompl import util as ou
    except ImportError:
        raise SelfModelError("planning needs OMPL: pip install 'selfmodel[plan]' (ompl >= 2.0.1)") from None
    return ob, og, ou


def _batched_motion_validator(si, checker: CollisionChecker):
    ob, _, _ = _ompl()

    class BatchedMotionValidator(ob.MotionValidator):
        """Checks the whole interpolated edge in one model call."""

        def __init__(self, si_) -> None:
            super().__init__(si_)
            self.checker = checker

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802 (OMPL's name)
            return checker.motion_valid(_to_np(s1, checker.dof), _to_np(s2, checker.dof))

    return BatchedMotionValidator(si)


@dataclass
class PlanResult:
    """A planner's answer."""

    status: str
    """'exact' (a path), 'timeout' (no path within the time limit) or 'invalid_goal'."""
    path_rad: np.ndarray | None
    """(K, dof) waypoints from the start to the goal (None without a path)."""
    seconds: float
    planner: str
    simplified: bool
    model_calls: int
    states_checked: int
    path_length_rad: float = float("nan")
    checker: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["path_rad"] = None if self.path_rad is None else self.path_rad.tolist()
        return d


PLANNERS = ("rrtstar", "rrtconnect")


def plan(
    checker: CollisionChecker,
    q_start,
    q_goal,
    planner: str = "rrtconnect",
    time_limit_s: float = 2.0,
    simplify: bool = True,
    seed: int | None = 0,
    range_rad: float | None = None,
    rrtstar_full_time: bool = False,
    goal_bias: float = 0.2,
) -> PlanResult:
    """Plan a collision-free joint path from ``q_start`` to ``q_goal`` with OMPL, the self-model
    as the collision checker. ``q_goal``: one goal (dof,) or several (G, dof), any of which
    will do: the first (in order) with a free straight edge from the start is the path (see
    :meth:`CollisionChecker.first_valid_motion`); otherwise OMPL's GoalStates (RRTConnect grows
    a tree from each; the path ends at one of them).

    ``planner``: ``"rrtstar"`` (the paper's; stops at its first solution unless
    ``rrtstar_full_time``) or ``"rrtconnect"``; ``simplify`` runs OMPL's path simplifier
    (shortcutting, with the same batched edge checks). RRT*'s goal bias is raised from OMPL's
    0.05 to ``goal_bias`` (it has no greedy connection step, and every edge costs a model call). A start in collision raises
    :class:`SelfModelError`; goals in collision are dropped ('invalid_goal' when none is
    left); no path within ``time_limit_s`` gives 'timeout'.
    """
    ob, og, ou = _ompl()
    if planner not in PLANNERS:
        raise SelfModelError(f"unknown planner {planner!r}; planners: {', '.join(PLANNERS)}")
    if not (math.isfinite(time_limit_s) and time_limit_s > 0):
        raise SelfModelError(f"the planning time limit must be positive; got {time_limit_s!r}")
    qs = checker._check(q_start)[0]
    qg_all = checker._check(q_goal)
    t0 = time.perf_counter()
    calls0, states0 = checker.model_calls, checker.states_checked
    if not checker.valid(qs)[0]:
        raise SelfModelError("the obstacle overlaps the robot at the start pose (per the self-model): no plan can start")

    def result(status, path, simplified=False):
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if path is not None else float("nan")
        return PlanResult(status, path, time.perf_counter() - t0, planner, simplified,
                          checker.model_calls - calls0, checker.states_checked - states0, length, checker.describe())

    qg_all = qg_all[checker.valid(qg_all)]
    if len(qg_all) == 0:
        return result("invalid_goal", None)
    # a free straight edge to a goal is the path: nothing to plan
    if len(qg_all) == 1:
        free = 0 if checker.motion_valid(qs, qg_all[0]) else None
    else:
        free = checker.first_valid_motion(qs, qg_all)
    if free is not None:
        return result("exact", np.stack([qs, qg_all[free]]), simplify)
    ou.setLogLevel(ou.LOG_NONE)
    if seed is not None:
        ou.RNG.setSeed(int(seed) + 1)  # OMPL refuses seed 0
    dof = checker.dof
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    for i in range(dof):
        bounds.setLow(i, float(checker.lower[i]))
        bounds.setHigh(i, float(checker.upper[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    checker.attach(si)
    si.setup()
    ss = og.SimpleSetup(si)
    start = si.allocState()
    for i in range(dof):
        start[i] = float(qs[i])
    ss.setStartState(start)
    goals = ob.GoalStates(si)
    for qg in qg_all:
        g = si.allocState()
        for i in range(dof):
            g[i] = float(qg[i])
        goals.addState(g)
    ss.setGoal(goals)
    if planner == "rrtstar":
        p = og.RRTstar(si)
        p.setGoalBias(goal_bias)
        obj = ob.PathLengthOptimizationObjective(si)
        if not rrtstar_full_time:
            obj.setCostThreshold(obj.infiniteCost())  # any solution satisfies: stop at the first
        ss.setOptimizationObjective(obj)
    else:
        p = og.RRTConnect(si)
    if range_rad is not None:
        p.setRange(float(range_rad))
    ss.setPlanner(p)
    remaining = time_limit_s - (time.perf_counter() - t0)
    status = ss.solve(max(remaining, 1e-3))
    if not ss.haveExactSolutionPath():
        return result("timeout", None)
    simplified = False
    path = ss.getSolutionPath()
    if simplify:
        # shortcutting only: OMPL's simplifySolution would also spend the time looking for a
        # better goal among several
        left = time_limit_s - (time.perf_counter() - t0)
        og.PathSimplifier(si).simplify(path, max(min(left, 0.5 * time_limit_s), 0.05))
        simplified = True
    wp = np.array([_to_np(path.getState(i), dof) for i in range(path.getStateCount())])
    del status
    if not checker.path_valid(wp):  # the validator saw every edge; this guards against planner quirks
        return result("timeout", None)
    return result("exact", wp, simplified)


# ----------------------------------------------------------------------------------------
@dataclass
class AvoidResult:
    """Touch with the end effector while avoiding an obstacle: the goal and the trajectory."""

    status: str
    """'proposed' (a trajectory), 'unreachable' (no collision-free goal the model believes
    touches the sphere), 'timeout' (a goal but no path in time) or 'invalid_goal'."""
    path_rad: np.ndarray | None
    goal: TouchResult
    """The result of the goal search."""
    plan: PlanResult | None
    seconds: float
    """Goal search + planning."""
    escape_margin_m: float | None = None
    """When the self-model put the start pose within the checker's margin: the reduced margin
    (metres) under which the path's first edge leaves it for a nearby state that has the full
    margin (the rest of the path keeps the full margin); None when the start was clear."""

    def to_dict(self) -> dict:
        return {"status": self.status, "path_rad": None if self.path_rad is None else self.path_rad.tolist(),
                "goal": self.goal.to_dict(), "plan": None if self.plan is None else self.plan.to_dict(),
                "seconds": self.seconds, "escape_margin_m": self.escape_margin_m}


def escape_start(checker: CollisionChecker, q_start, seed: int | None = 0, radii_rad=(0.05, 0.1, 0.2, 0.4, 0.8),
                 samples: int = 128) -> tuple[np.ndarray, float]:
    """A nearby state that the checker accepts, reachable from ``q_start`` (which it does not
    accept: the self-model puts the obstacle within the margin there) by a straight edge on
    which the body never comes nearer the obstacle than half its clearance at the start.
    Returns (the state, that reduced margin in metres). Raises SelfModelError when the model
    believes the start already touches the obstacle, or no such state is found."""
    import copy

    qs = checker._check(q_start)[0]
    # the first edge is judged by the min rule on the model's distances alone (the robot stands
    # at the start, so its uncertainty there is no reason to refuse it), at half the start's clearance
    relaxed = copy.copy(checker)
    relaxed.rule, relaxed.use_bound = "min", False
    clearance = float(relaxed._sdf_stats(qs[None])[0][0])  # the body's distance to the nearest obstacle point
    if clearance <= 0:
        raise SelfModelError("the obstacle overlaps the robot at the start pose (per the self-model): no plan can start")
    relaxed.margin_m = 0.5 * clearance
    rng = np.random.default_rng(seed)
    for r in radii_rad:
        cand = np.clip(qs + rng.uniform(-r, r, (samples, checker.dof)), checker.lower, checker.upper)
        cand = cand[checker.valid(cand)]
        if not len(cand):
            continue
        cand = cand[np.argsort(np.linalg.norm(cand - qs, axis=1), kind="stable")]
        i = relaxed.first_valid_motion(qs, cand)
        if i is not None:
            return cand[i], relaxed.margin_m
    raise SelfModelError("the self-model puts the start pose in collision with the obstacle under the "
                         f"{checker.rule} rule{' with its error bound' if checker.use_bound else ''}, and no nearby "
                         "state clears it")


def avoid(
    model: SelfModel,
    center_m,
    radius_m: float,
    checker: CollisionChecker,
    *,
    ee,
    q_start=None,
    lambda_ee: float = 0.8,
    lambda_sdf: float = 0.2,
    touch_options: TouchOptions | None = None,
    planner: str = "rrtconnect",
    time_limit_s: float = 2.0,
    simplify: bool = True,
    seed: int | None = 0,
    max_goals: int = 16,
    goal_tolerance_m: float = 0.001,
    min_goals: int = 8,
) -> AvoidResult:
    """The paper's task 4: collision-free goals from the touch-EE search, then an OMPL
    trajectory from ``q_start`` (default the home pose) to one of them.

    The goal candidates are the final joint sets of the search that the checker accepts and
    the model believes touch the sphere: first those within ``goal_tolerance_m``, then (when
    no path reaches them in half the time) all within the search's tolerance; of each set the
    ``max_goals`` nearest the start in joint space. If the straight edge from the start to one
    of them is free (one batched check), that is the trajectory; otherwise one OMPL problem
    takes all of them as goals, and the path ends at whichever it reaches first. The goal
    search stops early (see :class:`~selfmodel.tasks.touch.TouchOptions`) only once
    ``min_goals`` collision-free starts are within ``goal_tolerance_m``."""
    t0 = time.perf_counter()
    qs = home_pose(checker.lower, checker.upper) if q_start is None else checker._check(q_start)[0]
    escape_m, q_first = None, None
    if not checker.valid(qs)[0]:
        # the belief puts the start within the margin: leave it under a reduced margin first
        q_first, qs = qs, None
        qs, escape_m = escape_start(checker, q_first, seed)
    topt = (touch_options or TouchOptions()).for_task("avoid")
    search = topt if topt.early_stop_m <= 0 else replace(
        topt, early_stop_m=max(topt.early_stop_m, goal_tolerance_m), early_stop_count=max(topt.early_stop_count, int(min_goals)))
    goal = touch(model, center_m, radius_m, ee=ee, lambda_ee=lambda_ee, lambda_sdf=lambda_sdf,
                 options=search, limits=(checker.lower, checker.upper), feasible=checker.valid)
    if goal.status != "touched":
        return AvoidResult("unreachable", None, goal, None, time.perf_counter() - t0, escape_m)
    # goals: the search's final joint sets that the checker accepts and the model believes
    # touch the sphere: first the tight ones (within goal_tolerance_m), then, if no path reaches
    # them in half the time, every one within the search's tolerance
    feasible = goal.candidates_feasible
    pred = np.abs(goal.candidates_predicted_m)
    tight = feasible & (pred <= min(goal_tolerance_m, topt.tolerance_m))
    loose = feasible & (pred <= topt.tolerance_m)
    stages = [m for m in (tight, loose) if m.any()]
    if len(stages) == 2 and not (loose & ~tight).any():
        stages = stages[:1]
    pr = None
    for k, sel in enumerate(stages):
        cands = goal.candidates_q_rad[sel]
        cands = cands[np.argsort(np.linalg.norm(cands - qs, axis=1), kind="stable")][:max_goals]
        left = time_limit_s - (time.perf_counter() - t0)
        if k > 0 and left <= 0.05 * time_limit_s:
            break
        budget = left if k == len(stages) - 1 else 0.5 * left
        # every candidate a goal: a free straight edge to one of them, else one OMPL problem
        pr = plan(checker, qs, cands, planner=planner, time_limit_s=max(budget, 0.1 * time_limit_s),
                  simplify=simplify, seed=seed)
        if pr.status == "exact":
            j = int(np.argmin(np.linalg.norm(goal.candidates_q_rad - pr.path_rad[-1], axis=1)))
            goal.q_rad = goal.candidates_q_rad[j]
            goal.predicted_distance_m = float(goal.candidates_predicted_m[j])
            break
    if pr is None:
        return AvoidResult("unreachable", None, goal, None, time.perf_counter() - t0, escape_m)
    status = "proposed" if pr.status == "exact" else pr.status
    path = pr.path_rad
    if q_first is not None and path is not None:
        path = np.concatenate([q_first[None], path])
    return AvoidResult(status, path, goal, pr, time.perf_counter() - t0, escape_m)
