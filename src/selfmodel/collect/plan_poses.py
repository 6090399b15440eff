"""Joint sets to command on a real robot while its cameras record (``selfmodel plan-poses``).

The first step of recording a real robot: ``n`` valid configurations (within the joint
limits, free of self-collision, nothing below the floor, the whole body inside the scene
bounds: :meth:`~selfmodel.robots.Robot.sample_valid`), put in an order that keeps the motion
between consecutive poses short, so that the robot spends its time being seen rather than
travelling.

The order minimizes the *range-weighted* joint travel, the sum over moves of
``sum_j |dq_j| / range_j`` (each joint's motion as a share of its range, so that a joint with
a wide range does not decide the order alone): a nearest-neighbour tour from the pose closest
to the home configuration, then 2-opt moves (reversing a stretch of the tour when that
shortens it) on a bounded budget of pair evaluations, so the result depends only on the seed.

Each straight joint-space move between consecutive poses is also checked, at steps of at
most ``check_step_rad`` per joint, with the same validity test; the moves that pass through
an invalid configuration are reported (a robot that interpolates joints linearly would hit
itself, the floor or leave the bounds there: let a motion planner make those moves).
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..robots import Robot

#: Default budget of 2-opt pair evaluations (about 100 passes over 3,000 poses).
TWO_OPT_BUDGET = 500_000_000
#: Default largest joint step when checking the straight moves between poses, radians.
CHECK_STEP_RAD = 0.05


@dataclass(frozen=True)
class PosePlan:
    """Joint sets in the order to command them, with the travel they cost."""

    joint_names: tuple[str, ...]
    """The robot's active joints, the columns of ``q_rad``."""
    q_rad: np.ndarray
    """(n, dof) joint angles in radians, in visiting order (row 0 is nearest to the home pose)."""
    travel_sampled_rad: float
    """Total joint travel (sum over moves of sum_j |dq_j|) in the order the poses were drawn."""
    travel_nearest_rad: float
    """The same after the nearest-neighbour tour."""
    travel_rad: float
    """The same after 2-opt: the plan's travel."""
    weighted_sampled: float
    """Range-weighted travel (sum over moves of sum_j |dq_j| / range_j) in the order drawn."""
    weighted: float
    """Range-weighted travel of the plan (what the order minimizes)."""
    two_opt_passes: int
    """2-opt passes done (the last finds no improvement unless the budget ran out)."""
    two_opt_converged: bool
    """True when 2-opt stopped because no reversal shortened the tour (not the budget)."""
    blocked_moves: tuple[int, ...]
    """Moves i -> i + 1 (row indices i) whose straight joint-space path passes an invalid
    configuration; empty when the moves were not checked or all are free."""
    moves_checked: bool
    """Whether the straight moves were checked."""

    @property
    def n(self) -> int:
        return len(self.q_rad)


def _weighted_travel(x: np.ndarray) -> float:
    return float(np.abs(np.diff(x, axis=0)).sum()) if len(x) > 1 else 0.0


def nearest_neighbour_order(x: np.ndarray, start: int) -> np.ndarray:
    """A tour (permutation of the rows of ``x`` (n, d)) that starts at ``start`` and always
    moves to the nearest unvisited row (L1 distance)."""
    n = len(x)
    order = np.empty(n, dtype=np.int64)
    unvisited = np.ones(n, dtype=bool)
    cur = start
    for k in range(n):
        order[k] = cur
        unvisited[cur] = False
        if k == n - 1:
            break
        cand = np.flatnonzero(unvisited)
        d = np.abs(x[cand] - x[cur]).sum(axis=1)
        cur = int(cand[np.argmin(d)])
    return order


def two_opt(x: np.ndarray, order: np.ndarray, budget: int = TWO_OPT_BUDGET) -> tuple[np.ndarray, int, bool]:
    """Improve an open tour (fixed first row) by 2-opt reversals under the L1 distance.

    For each position ``i`` the best reversal of ``order[i..j]`` is applied when it shortens
    the tour; passes repeat until none does or ``budget`` pair evaluations are spent.
    Returns (order, passes, converged)."""
    order = order.copy()
    n = len(order)
    if n < 3:
        return order, 0, True
    p = x[order].copy()
    spent, passes = 0, 0
    while True:
        passes += 1
        improved = False
        for i in range(1, n - 1):
            m = n - 1 - i  # candidate ends j = i + 1 .. n - 1
            if spent + m > budget:
                return order, passes, False
            spent += m
            a, b = p[i - 1], p[i]
            js = slice(i + 1, n)
            old_first = np.abs(a - b).sum()
            new_first = np.abs(p[js] - a).sum(axis=1)
            # the edge after j: (p[j], p[j + 1]) becomes (p[i], p[j + 1]); none after the last
            nxt = np.zeros(m)
            old_next = np.zeros(m)
            if m > 1:
                old_next[:-1] = np.abs(p[i + 2 :] - p[i + 1 : n - 1]).sum(axis=1)
                nxt[:-1] = np.abs(p[i + 2 :] - b).sum(axis=1)
            gain = (old_first + old_next) - (new_first + nxt)
            k = int(np.argmax(gain))
            if gain[k] > 1e-12:
                j = i + 1 + k
                order[i : j + 1] = order[i : j + 1][::-1].copy()
                p[i : j + 1] = p[i : j + 1][::-1].copy()
                improved = True
        if not improved:
            return order, passes, True


def blocked_moves(robot: Robot, q_rad: np.ndarray, bounds, step_rad: float = CHECK_STEP_RAD) -> list[int]:
    """Indices ``i`` of the moves ``q_rad[i] -> q_rad[i + 1]`` whose straight joint-space path,
    sampled at steps of at most ``step_rad`` per joint, passes an invalid configuration."""
    if not step_rad > 0:
        raise SelfModelError(f"the move check step must be positive; got {step_rad}")
    out = []
    for i in range(len(q_rad) - 1):
        a, b = q_rad[i], q_rad[i + 1]
        steps = max(1, math.ceil(float(np.abs(b - a).max()) / step_rad))
        for t in np.arange(1, steps) / steps:
            if not robot.is_valid(a + t * (b - a), bounds):
                out.append(i)
                break
    return out


def plan_poses(
    robot: Robot,
    n: int,
    *,
    seed: int = 0,
    bounds_m: tuple[np.ndarray, np.ndarray] | None = None,
    two_opt_budget: int = TWO_OPT_BUDGET,
    check_step_rad: float | None = CHECK_STEP_RAD,
) -> PosePlan:
    """``n`` valid joint sets of ``robot`` (seeded), ordered to keep the motion short.

    ``bounds_m`` (min (3,), max (3,)) default to the robot's scene bounds. With
    ``check_step_rad`` (radians; None skips it) the straight moves between consecutive poses
    are checked for validity (see :func:`blocked_moves`)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SelfModelError(f"the number of poses must be a whole number of at least 1; got {n!r}")
    if two_opt_budget < 0:
        raise SelfModelError(f"the 2-opt budget must be >= 0; got {two_opt_budget}")
    if check_step_rad is not None and not check_step_rad > 0:
        raise SelfModelError(f"the move check step must be positive; got {check_step_rad}")
    bounds = robot.scene_bounds() if bounds_m is None else _check_bounds(bounds_m)
    q = robot.sample_valid(int(n), np.random.default_rng(seed), bounds)
    rng_rad = np.asarray(robot.q_upper_rad, float) - np.asarray(robot.q_lower_rad, float)
    x = q / np.maximum(rng_rad, 1e-9)
    home = np.clip(np.zeros(robot.dof), robot.q_lower_rad, robot.q_upper_rad) / np.maximum(rng_rad, 1e-9)
    start = int(np.argmin(np.abs(x - home).sum(axis=1)))
    nn = nearest_neighbour_order(x, start)
    order, passes, converged = two_opt(x, nn, two_opt_budget)
    planned = q[order]
    blocked = [] if check_step_rad is None else blocked_moves(robot, planned, bounds, check_step_rad)
    return PosePlan(
        joint_names=tuple(robot.joint_names),
        q_rad=planned,
        travel_sampled_rad=float(np.abs(np.diff(q, axis=0)).sum()),
        travel_nearest_rad=float(np.abs(np.diff(q[nn], axis=0)).sum()),
        travel_rad=float(np.abs(np.diff(planned, axis=0)).sum()),
        weighted_sampled=_weighted_travel(x),
        weighted=_weighted_travel(x[order]),
        two_opt_passes=passes,
        two_opt_converged=converged,
        blocked_moves=tuple(blocked),
        moves_checked=check_step_rad is not None,
    )


def _check_bounds(bounds_m) -> tuple[np.ndarray, np.ndarray]:
    try:
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds_m)
    except (TypeError, ValueError):
        raise SelfModelError("bounds must be (min xyz, max xyz) in metres") from None
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise SelfModelError("bounds must be (min xyz, max xyz): two finite 3-vectors, metres")
    if np.any(lo >= hi):
        raise SelfModelError(f"bounds need min < max on every axis; got min {lo.tolist()} max {hi.tolist()}")
    return lo, hi


# ----------------------------------------------------------------------------------------
# the CSV file
# ----------------------------------------------------------------------------------------
def poses_csv_text(joint_names, q_rad: np.ndarray) -> str:
    """CSV text: a header of joint names, then one row of radians per pose (exact floats)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(joint_names))
    for row in np.asarray(q_rad, dtype=np.float64):
        w.writerow([repr(float(v)) for v in row])
    return buf.getvalue()


def write_poses_csv(path: str | os.PathLike, plan: PosePlan, *, overwrite: bool = False) -> Path:
    """Write ``plan`` as CSV (header: joint names; radians), atomically. An existing file is
    refused unless ``overwrite``."""
    path = Path(path)
    if path.is_dir():
        raise SelfModelError(f"output path is a folder: {path}")
    if path.exists() and not overwrite:
        raise SelfModelError(f"output file exists: {path} (use --overwrite to replace it)")
    atomic_write_bytes(path, poses_csv_text(plan.joint_names, plan.q_rad).encode())
    return path


def read_poses_csv(path: str | os.PathLike, joint_names=None) -> tuple[tuple[str, ...], np.ndarray]:
    """Read a poses CSV: (joint names of the header, (n, dof) radians). With ``joint_names``
    the columns are checked against (and reordered to) those names."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if any(c.strip() for c in r)]
    except FileNotFoundError:
        raise SelfModelError(f"poses file not found: {path}") from None
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise SelfModelError(f"cannot read {path}: {e}") from None
    if len(rows) < 2:
        raise SelfModelError(f"{path} needs a header of joint names and at least one row")
    header = tuple(h.strip() for h in rows[0])
    try:
        q = np.array([[float(c) for c in r] for r in rows[1:]], dtype=np.float64)
    except ValueError:
        raise SelfModelError(f"{path}: every value must be a number (radians)") from None
    if q.ndim != 2 or q.shape[1] != len(header):
        raise SelfModelError(f"{path}: every row must hold {len(header)} values, one per joint of the header")
    if not np.all(np.isfinite(q)):
        raise SelfModelError(f"{path} contains NaN or infinity")
    if joint_names is not None:
        names = tuple(joint_names)
        missing = [j for j in names if j not in header]
        if missing:
            raise SelfModelError(f"{path} lacks the joint column(s) {', '.join(missing)}")
        q = q[:, [header.index(j) for j in names]]
        header = names
    return header, q


__all__ = [
    "PosePlan",
    "blocked_moves",
    "nearest_neighbour_order",
    "plan_poses",
    "poses_csv_text",
    "read_poses_csv",
    "two_opt",
    "write_poses_csv",
]
