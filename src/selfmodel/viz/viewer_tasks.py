"""What the web viewer asks of the later stages: the planning tasks of :mod:`selfmodel.tasks`
on the viewer's target and obstacle, and the damage stage's diagnosis beside the run.

:func:`run_task` calls :func:`~selfmodel.tasks.touch_any`, :func:`~selfmodel.tasks.touch_ee`
or :func:`~selfmodel.tasks.avoid` (with a :class:`~selfmodel.tasks.CollisionChecker` on the
obstacle box's points) and returns a :class:`TaskOutcome` read from their
:class:`~selfmodel.tasks.TouchResult` / :class:`~selfmodel.tasks.AvoidResult`.
:func:`damage_summary` reads the damage stage's records by name.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.learned import LearnedSelfModel
from ..query.oracle import DifferentiableOracle
from ..robots.damage import Damage
from ..run import RunFolder
from ..tasks import (Box, CollisionChecker, EEPredictor, TouchOptions, avoid, box_surface_points, touch_any,
                     touch_ee)
from .figures import field_of, read_json

#: The viewer's tasks: touch with any part, touch with the end effector, plan around the obstacle.
TASKS = ("touch_any", "touch_ee", "avoid")
#: Obstacle point spacing and interior spacing of the avoid task (as ``selfmodel task avoid``).
OBSTACLE_SPACING_M, OBSTACLE_INTERIOR_M = 0.02, 0.05


@dataclass
class TaskOutcome:
    """A task's answer as the viewer shows and plays it."""

    task: str
    """One of :data:`TASKS`."""
    status: str
    """The task's status: 'touched' / 'unreachable' (touch), 'proposed' / 'unreachable' /
    'timeout' / 'invalid_goal' (avoid)."""
    seconds: float
    """Wall time of the task."""
    q_rad: np.ndarray
    """(dof,) the answer's joints (avoid: the goal the search found)."""
    path_rad: np.ndarray | None
    """(K, dof) waypoints to play from the start: the straight joint-space segment to a touch
    answer, the planned trajectory of avoid; None when there is nothing to execute."""
    predicted_distance_m: float
    """The model's distance of the body (touch-any) or of the EE point to the sphere's surface."""

    def to_dict(self) -> dict:
        return {"task": self.task, "status": self.status, "seconds": self.seconds,
                "q_rad": [float(x) for x in self.q_rad], "predicted_distance_m": float(self.predicted_distance_m),
                "waypoints": 0 if self.path_rad is None else int(len(self.path_rad))}


def run_task(task: str, model: SelfModel, center_m, radius_m: float, q_start_rad, *, ee: EEPredictor | None = None,
             obstacle: Box | None = None, margin_m: float | str = 0.02, options: TouchOptions = TouchOptions(),
             time_limit_s: float = 2.0) -> TaskOutcome:
    """Run one of :data:`TASKS` on the sphere (``center_m``, ``radius_m``) from ``q_start_rad``.

    ``ee``: the end-effector predictor (touch_ee and avoid need it); ``obstacle`` and
    ``margin_m`` (metres, or ``"bound"``: the model's error bound): avoid's box and the min
    rule's margin of its collision checker."""
    if task not in TASKS:
        raise SelfModelError(f"unknown task {task!r}; tasks: {', '.join(TASKS)}")
    q0 = np.asarray(q_start_rad, dtype=np.float64).reshape(model.dof)
    if task != "touch_any" and ee is None:
        raise SelfModelError(f"{task} needs an end-effector predictor: train the run's EE head with "
                             "`selfmodel ee-head --run RUN`")
    t0 = time.perf_counter()
    if task == "touch_any":
        res = touch_any(model, center_m, radius_m, options=options)
        return TaskOutcome(task, res.status, time.perf_counter() - t0, res.q_rad, np.stack([q0, res.q_rad]),
                           res.predicted_distance_m)
    if task == "touch_ee":
        res = touch_ee(model, center_m, radius_m, ee=ee, options=options)
        return TaskOutcome(task, res.status, time.perf_counter() - t0, res.q_rad, np.stack([q0, res.q_rad]),
                           res.predicted_distance_m)
    if obstacle is None:
        raise SelfModelError("avoid needs an obstacle box")
    checker = CollisionChecker(model, box_surface_points(obstacle, OBSTACLE_SPACING_M, OBSTACLE_INTERIOR_M),
                               margin_m=margin_m)
    res = avoid(model, center_m, radius_m, checker, ee=ee, q_start=q0, touch_options=options, time_limit_s=time_limit_s)
    return TaskOutcome(task, res.status, time.perf_counter() - t0, res.goal.q_rad, res.path_rad,
                       res.goal.predicted_distance_m)


def resample_path(path_rad: np.ndarray, steps: int = 30) -> np.ndarray:
    """``steps`` joint sets evenly spaced (in joint space) along a waypoint path (K, dof), for
    a smooth playback; a path of one point, or of zero length, is returned as it is."""
    path = np.asarray(path_rad, dtype=np.float64)
    seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    if len(path) < 2 or seg[-1] <= 0:
        return path
    t = np.linspace(0.0, seg[-1], max(int(steps), len(path)))
    return np.stack([np.interp(t, seg, path[:, j]) for j in range(path.shape[1])], axis=1)


def load_ee_predictor(run_dir: Path | None, model: SelfModel) -> EEPredictor | None:
    """The end-effector predictor of the tasks: for the differentiable oracle its exact EE
    point, for a learned model the run's EE head (``selfmodel ee-head``); None when there is
    neither."""
    if isinstance(model, DifferentiableOracle):
        return EEPredictor.exact(model)
    if isinstance(model, LearnedSelfModel) and run_dir is not None and RunFolder(run_dir).ee_head.exists():
        return EEPredictor.from_run(run_dir, model=model, record=model.record)
    return None


def damage_summary(run_dir: Path | None) -> str:
    """Markdown of the damage stage's conclusions beside the run (empty when there are none):
    each case of ``RUN-damage/experiment.json``, the demo's ``RUN-damage/diagnosis.json`` and
    the recoveries of ``RUN-damage/*/adapt.json``. A file that is not what its stage writes is
    named with the reason."""
    if run_dir is None:
        return ""
    run = RunFolder(run_dir)
    lines = []

    def named(damage: dict | None) -> str:
        return Damage.from_dict(damage).describe()

    try:
        if run.damage_experiment.exists():
            p = run.damage_experiment
            for row in field_of(read_json(p), p, "cases"):
                lines.append(f"**{named(field_of(row, p, 'damage'))}** (damage experiment): "
                             f"{field_of(row, p, 'summary')}")
        if run.damage_diagnosis.exists():
            p = run.damage_diagnosis
            rec = read_json(p)
            lines.append(f"**Diagnosis** of {Path(str(field_of(rec, p, 'observations'))).name}: "
                         f"{field_of(rec, p, 'diagnosis', 'summary')} "
                         f"(the simulation recorded: {named(field_of(rec, p, 'recorded_damage'))})")
        for ad in run.adapted_runs():
            p = RunFolder(ad).adapt
            rec = read_json(p)
            lines.append(f"**Recovery** ({named(field_of(rec, p, 'damage'))}) on {field_of(rec, p, 'observations')} "
                         f"new observations: Chamfer-L1 {1e3 * field_of(rec, p, 'before_m'):.1f} mm before, "
                         f"{1e3 * field_of(rec, p, 'after_m'):.1f} mm after")
    except SelfModelError as e:
        lines.append(f"_{e}_")
    return "\n\n".join(lines)


__all__ = ["OBSTACLE_INTERIOR_M", "OBSTACLE_SPACING_M", "TASKS", "TaskOutcome", "damage_summary", "load_ee_predictor",
           "resample_path", "run_task"]
