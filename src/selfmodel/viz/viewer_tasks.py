"""What the web viewer asks of the later stages: the planning tasks of :mod:`selfmodel.tasks`
on the viewer's target and obstacle, and the damage stage's diagnosis beside the run.

:class:`TaskPanel` is the viewer's "Tasks" folder: the target sphere and the obstacle box in
the scene, one button per task, and the playback of an answer's trajectory through the
viewer's sliders. :func:`run_task` calls :func:`~selfmodel.tasks.touch_any`, :func:`~selfmodel.tasks.touch_ee`
or :func:`~selfmodel.tasks.avoid` (with a :class:`~selfmodel.tasks.CollisionChecker` on the
obstacle box's points) and returns a :class:`TaskOutcome` read from their
:class:`~selfmodel.tasks.TouchResult` / :class:`~selfmodel.tasks.AvoidResult`.
:func:`damage_summary` reads the damage stage's records by name.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.learned import LearnedSelfModel
from ..query.oracle import DifferentiableOracle
from ..robots.damage import Damage
from ..run import RunFolder
from ..tasks import (Box, CollisionChecker, EEPredictor, TouchOptions, avoid, box_surface_points, paper_obstacle,
                     touch_any, touch_ee)
from .figures import field_of, read_json

if TYPE_CHECKING:
    from .viewer import SelfModelViewer

#: The viewer's tasks: touch with any part, touch with the end effector, plan around the obstacle.
TASKS = ("touch_any", "touch_ee", "avoid")
#: The buttons of :data:`TASKS`.
TASK_LABELS = {"touch_any": "touch with any part", "touch_ee": "touch with the end effector",
               "avoid": "plan around the obstacle"}
TARGET_RGB = (26, 191, 64)
OBSTACLE_RGB = (217, 38, 38)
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


def default_obstacle(model: SelfModel, robot=None) -> Box:
    """The paper's obstacle for ``robot`` (scaled to its bounds), or, without a robot, one over
    the middle of the model's scene bounds."""
    if robot is not None:
        return paper_obstacle(robot)
    lo, hi = (np.asarray(b, float) for b in model.bounds_m)
    edge = 0.2 * (hi[2] - lo[2]) / 0.84
    c = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.4 * (hi[2] - lo[2]) / 0.84 + edge / 2)
    return Box(tuple(float(x) for x in c), (edge, edge, edge))


class TaskPanel:
    """The "Tasks" folder of a :class:`~selfmodel.viz.viewer.SelfModelViewer`: its controls go
    into the viewer's ``gui``, the target and obstacle into its ``handles``; an answer's
    trajectory plays through the viewer's sliders (:meth:`SelfModelViewer.set_joints`)."""

    def __init__(self, viewer: "SelfModelViewer") -> None:
        self.viewer = viewer
        self.trajectory: np.ndarray | None = None
        """(K, dof) the last answer's joints to play, or None."""
        self.last_task: dict | None = None
        """The summary of the last task run (see :meth:`run`)."""
        self._play_thread: threading.Thread | None = None

    def build(self) -> None:
        """Add the folder's controls and draw the target and the obstacle."""
        v = self.viewer
        s, gui = v.server, v.gui
        lo, hi = (np.asarray(b, float) for b in v.model.bounds_m)
        tgt0 = lo + (hi - lo) * np.array([0.75, 0.5, 0.3])
        box = v.default_obstacle()
        no_ee = v.ee_predictor is None
        with s.gui.add_folder("Tasks"):
            gui["target"] = s.gui.add_vector3("target (m)", tuple(float(x) for x in tgt0), step=0.01)
            gui["radius"] = s.gui.add_number("radius (m)", 0.02, min=0.005, max=0.2, step=0.005)
            gui["show_obstacle"] = s.gui.add_checkbox("obstacle", False)
            gui["obstacle"] = s.gui.add_vector3("obstacle centre (m)", tuple(float(x) for x in box.center_m), step=0.01)
            gui["obstacle_size"] = s.gui.add_number("obstacle size (m)", float(box.size_m[0]), min=0.02, max=1.0,
                                                    step=0.01)
            gui["margin"] = s.gui.add_number("collision margin (m)", 0.02, min=0.0, max=0.2, step=0.005)
            gui["margin_bound"] = s.gui.add_checkbox("margin: the error bound", False, disabled=not v.model.has_bound,
                                                     hint=None if v.model.has_bound else "this model has no error bound")
            for t in TASKS:
                gui[t] = s.gui.add_button(TASK_LABELS[t], disabled=t != "touch_any" and no_ee)
            gui["play"] = s.gui.add_button("play the trajectory", disabled=True)
            note = v.ee_note or ("touching with the end effector and planning need the run's EE head "
                                 "(`selfmodel ee-head --run RUN`)" if no_ee else "")
            gui["task_note"] = s.gui.add_markdown(f"_{note}_" if note else "")
        for k in ("target", "radius", "show_obstacle", "obstacle", "obstacle_size"):
            gui[k].on_update(lambda _e: self.draw_objects())
        for t in TASKS:
            gui[t].on_click(lambda _e, t=t: v.run_task(t))
        gui["play"].on_click(lambda _e: v.play())
        self.draw_objects()

    def obstacle(self) -> Box:
        """The obstacle box the panel describes (a cube)."""
        gui = self.viewer.gui
        size = float(gui["obstacle_size"].value)
        return Box(tuple(float(x) for x in gui["obstacle"].value), (size, size, size))

    def draw_objects(self) -> None:
        """(Re)draw the target sphere and the obstacle box as the panel describes them."""
        v = self.viewer
        s, gui = v.server, v.gui
        c = np.asarray(gui["target"].value, float)
        r = float(gui["radius"].value)
        box = self.obstacle()
        with s.atomic():
            v.handles["target"] = s.scene.add_icosphere("/target", radius=r, color=TARGET_RGB, position=tuple(c))
            v.handles["obstacle"] = s.scene.add_box("/obstacle", color=OBSTACLE_RGB, dimensions=box.size_m,
                                                    position=box.center_m, opacity=0.6,
                                                    visible=bool(gui["show_obstacle"].value))

    def run(self, task: str) -> dict:
        """Run one of :data:`TASKS` on the panel's target (and obstacle) from the viewer's
        joints and play its trajectory. Returns a summary dict (also :attr:`last_task`); a task
        that fails says why in the panel and in ``error``."""
        v = self.viewer
        gui = v.gui
        gui["task_note"].content = f"running {TASK_LABELS.get(task, task)}..."
        try:
            if task == "avoid" and not gui["show_obstacle"].value:
                gui["show_obstacle"].value = True
            margin = "bound" if gui["margin_bound"].value else float(gui["margin"].value)
            out: TaskOutcome = run_task(task, v.model, np.asarray(gui["target"].value, float), float(gui["radius"].value),
                                        v.q.copy(), ee=v.ee_predictor, obstacle=self.obstacle(), margin_m=margin)
        except SelfModelError as e:
            gui["task_note"].content = f"**{TASK_LABELS.get(task, task)} failed**: {e}"
            self.last_task = {"task": task, "error": str(e)}
            return self.last_task
        path = resample_path(out.path_rad) if out.path_rad is not None else None
        self.trajectory = path
        gui["play"].disabled = path is None
        msg = f"{TASK_LABELS[task]}: {out.status} in {out.seconds:.2f} s"
        if np.isfinite(out.predicted_distance_m):
            msg += f", predicted distance {1e3 * out.predicted_distance_m:.1f} mm"
        if path is None:
            msg += " (no trajectory to play)"
        gui["task_note"].content = msg
        self.last_task = {**out.to_dict(), "steps": 0 if path is None else len(path)}
        self.play()
        return self.last_task

    def play(self, seconds_per_step: float = 0.05, wait: bool = False) -> None:
        """Play :attr:`trajectory` through the viewer's sliders (the belief follows at preview
        resolution); with ``wait``, return once it is played and meshed."""
        if self.trajectory is None:
            return
        v, traj = self.viewer, self.trajectory

        def run():
            for q in traj:
                if v.stopped:
                    return
                v.set_joints(q)
                time.sleep(seconds_per_step)

        if self._play_thread is None or not self._play_thread.is_alive():
            self._play_thread = threading.Thread(target=run, name="selfmodel-viewer-play", daemon=True)
            self._play_thread.start()
        if wait:
            self._play_thread.join()
            v.wait_idle()

    def join(self, timeout: float = 30.0) -> None:
        """Wait for a playback to end (the viewer stops it)."""
        t = self._play_thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=timeout)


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


__all__ = ["OBSTACLE_INTERIOR_M", "OBSTACLE_RGB", "OBSTACLE_SPACING_M", "TARGET_RGB", "TASKS", "TASK_LABELS",
           "TaskOutcome", "TaskPanel", "damage_summary", "default_obstacle", "load_ee_predictor", "resample_path",
           "run_task"]
