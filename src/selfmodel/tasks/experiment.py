"""The three tasks on N seeded problems, scored in ground truth, with the paper's baselines.

Used by ``selfmodel task ...`` and by ``benchmarks/bench_plan.py``. Every ``run_*`` function
returns a JSON-able dict: ``rows`` (one per task), ``summary`` (per method: mean, std of the
true error in metres, mean seconds, statuses) and the settings; :func:`markdown` renders it
in the paper's layout with the paper's numbers beside ours.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from tqdm import tqdm

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.learned import LearnedSelfModel
from ..query.oracle import DifferentiableOracle
from ..robots import Robot, load_robot
from ..run import RunFolder
from .ee_head import EEPredictor, run_ee_data
from .geometry import Box, box_surface_points, home_pose
from .planning import CollisionChecker, avoid
from .problems import SPHERE_RADIUS_M, make_tasks, paper_obstacle
from .scoring import GroundTruth
from .touch import TouchOptions, touch

#: The paper's lambda_EE / lambda_SDF sweep.
PAPER_SWEEP = ((1.0, 0.0), (0.9, 0.1), (0.8, 0.2), (0.5, 0.5), (0.2, 0.8))

#: The paper's figures (metres, seconds; Chen et al. 2022, Fig. 5 and the tables of its text).
PAPER = {
    "any": {"initial": (0.1045, 0.0082), "random": (0.1413, 0.0108), "ours": (0.0207, 0.0076), "seconds": 2.92},
    "ee": {"initial": (0.3624, 0.0163), "random": (0.3731, 0.0191), "scratch": (0.2551, 0.0223),
           "1.0/0.0": (0.0647, 0.0164), "0.9/0.1": (0.0284, 0.0098), "0.8/0.2": (0.0274, 0.0070),
           "0.5/0.5": (0.0304, 0.0087), "0.2/0.8": (0.0410, 0.0110), "seconds": 4.93},
    "avoid": {"proposed": 95, "collision_free": 92, "seconds": 7.43},
    "ee_head": {"head_m": 0.005, "scratch_m": 0.013},
    # the rest of the paper's headline numbers, kept here so that every module quotes one copy
    "eval": {"accuracy": "about 1% of the workspace (physical robot)", "mesh_seconds": 2.4},
    "damage": {"observations": 50, "epochs": 100, "minutes": 8.13},
}


class Subject:
    """A self-model under test with what the tasks need: its EE predictor(s), a label, and the
    true robot the tasks are drawn on and scored against (default: the model's own robot), with
    its :class:`~selfmodel.tasks.scoring.GroundTruth` (default: built from the robot)."""

    def __init__(self, model: SelfModel, label: str, ee: EEPredictor | None, ee_scratch: EEPredictor | None = None,
                 train_ee_m: np.ndarray | None = None, robot: Robot | None = None,
                 ground_truth: GroundTruth | None = None) -> None:
        self.model, self.label, self.ee, self.ee_scratch, self.train_ee_m = model, label, ee, ee_scratch, train_ee_m
        self.robot = robot if robot is not None else load_robot(model.robot_spec)
        if ground_truth is not None and ground_truth.robot is not self.robot:
            raise SelfModelError("the subject's ground truth is of another robot than the one its tasks are drawn on")
        self._ground_truth = ground_truth

    @property
    def ground_truth(self) -> GroundTruth:
        """What the tasks are drawn and scored with (built on first use)."""
        if self._ground_truth is None:
            self._ground_truth = GroundTruth(self.robot)
        return self._ground_truth


def oracle_subject(robot_name: str = "wx200", device: str = "cpu") -> Subject:
    """The exact, differentiable oracle of the built-in robot ``robot_name`` (the upper bound)
    with its exact EE point, computing on ``device``."""
    robot = load_robot(robot_name)
    model = DifferentiableOracle(robot).to(device)
    return Subject(model, f"oracle ({robot_name})", EEPredictor.exact(model), robot=robot)


def load_subject(run: str | Path, device: str = "cpu", data: str | Path | None = None,
                 bake: bool | None = None) -> Subject:
    """The learned self-model of the run folder ``run`` (computing on ``device``), its EE head
    and scratch baseline when trained, and its training EE points (from its dataset; ``data``:
    that dataset moved elsewhere, which must open); the run's record is read once. ``bake``:
    answer from the part networks baked on grids (:meth:`LearnedSelfModel.bake`; about twice as
    fast, within about 0.1 mm of the networks, the bound widened by the difference); None (the
    default): bake a fast run, leave a paper run as it is; True: bake (a paper run has no part
    networks: SelfModelError); False: the networks. The exact oracle is :func:`oracle_subject`."""
    folder = RunFolder(run)
    if not folder.exists():
        raise SelfModelError(f"no run at {folder.path} (expected {folder.record}); or use the exact oracle (--oracle)")
    record = folder.read()
    model = LearnedSelfModel.load(folder.path, record=record).to(device)
    if bake or (bake is None and model.preset == "fast"):
        model.bake()
    ee = EEPredictor.from_run(folder.path, model, record=record) if folder.ee_head.exists() else None
    scratch = EEPredictor.from_run(folder.path, scratch=True, record=record) if folder.ee_scratch.exists() else None
    try:
        _, _, _, ee_sets = run_ee_data(folder.path, data, record)
        train_ee = ee_sets["train"]
    except SelfModelError:
        if data is not None:
            raise
        train_ee = None
    return Subject(model, f"{model.preset}{', baked' if model.baked else ''} ({folder.path})", ee, scratch, train_ee,
                   robot=load_robot(record.robot))


def _stats(x) -> dict:
    a = np.asarray([v for v in x if v is not None and np.isfinite(v)], dtype=np.float64)
    if len(a) == 0:
        return {"mean": None, "std": None, "median": None, "n": 0}
    return {"mean": float(a.mean()), "std": float(a.std()), "median": float(np.median(a)), "n": int(len(a))}


def _baselines(robot, tasks, gt: GroundTruth, seed: int, score) -> dict:
    rng = np.random.default_rng([seed, 99])
    q_home = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    q_rand = robot.sample_valid(len(tasks), rng, bounds=robot.scene_bounds())
    return {"initial": [score(q_home, t) for t in tasks], "random": [score(q, t) for q, t in zip(q_rand, tasks)]}


def _bar(tasks: list, label: str, progress: bool):
    """The tasks, with a progress bar on stderr when ``progress``."""
    return tqdm(tasks, desc=label, unit="task", disable=not progress, file=sys.stderr, mininterval=0.5)


def run_touch_any(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
                  progress: bool = False) -> dict:
    """Touch-any on ``n`` seeded problems; ``progress``: a bar on stderr."""
    robot = subject.robot
    gt = subject.ground_truth
    tasks = make_tasks(robot, n, seed, "any", ground_truth=gt)

    def score(q, t):
        return float(abs(gt.sphere_distance(q, t.center_m, t.radius_m)[0]))

    base = _baselines(robot, tasks, gt, seed, score)
    rows = []
    for i, t in enumerate(_bar(tasks, "touch-any", progress)):
        res = touch(subject.model, t.center_m, t.radius_m, options=options)
        rows.append({"task": t.to_dict(), "error_m": score(res.q_rad, t), "signed_distance_m":
                     float(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]),
                     "valid_pose": bool(robot.is_valid(res.q_rad)), "initial_m": base["initial"][i],
                     "random_m": base["random"][i], **res.to_dict()})
    summary = {"initial": _stats(base["initial"]), "random": _stats(base["random"]),
               "ours": _stats([r["error_m"] for r in rows]), "seconds": _stats([r["seconds"] for r in rows]),
               "touched": sum(r["status"] == "touched" for r in rows),
               "within_5mm": sum(r["error_m"] <= 0.005 for r in rows)}
    return {"kind": "touch-any", "subject": subject.label, "n": n, "seed": seed, "options": options.for_task("any").__dict__,
            "summary": summary, "rows": rows}


def run_touch_ee(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
                 sweep=PAPER_SWEEP, progress: bool = False) -> dict:
    """Touch-ee on ``n`` seeded problems, with every lambda of ``sweep`` and the scratch network;
    ``progress``: a bar on stderr."""
    if subject.ee is None:
        raise SelfModelError("touch-ee needs the run's EE head: train it with `selfmodel ee-head --run RUN`")
    robot = subject.robot
    gt = subject.ground_truth
    tasks = make_tasks(robot, n, seed, "ee", ground_truth=gt)

    def score(q, t):
        return float(gt.ee_sphere_distance(q, t.center_m, t.radius_m)[0])

    base = _baselines(robot, tasks, gt, seed, score)
    methods = [(f"{a:g}/{b:g}", subject.ee, a, b) for a, b in sweep]
    if subject.ee_scratch is not None:
        methods.append(("scratch", subject.ee_scratch, 1.0, 0.0))
    rows = []
    for i, t in enumerate(_bar(tasks, "touch-ee", progress)):
        row = {"task": t.to_dict(), "initial_m": base["initial"][i], "random_m": base["random"][i], "methods": {}}
        if subject.train_ee_m is not None:
            row["target_to_train_ee_m"] = float(np.min(np.linalg.norm(subject.train_ee_m - np.asarray(t.center_m), axis=1)))
        for name, ee, a, b in methods:
            res = touch(subject.model, t.center_m, t.radius_m, ee=ee, lambda_ee=a, lambda_sdf=b, options=options)
            row["methods"][name] = {"error_m": score(res.q_rad, t), **res.to_dict()}
        rows.append(row)
    summary = {"initial": _stats(base["initial"]), "random": _stats(base["random"])}
    for name, *_ in methods:
        summary[name] = _stats([r["methods"][name]["error_m"] for r in rows])
        summary[name]["seconds"] = _stats([r["methods"][name]["seconds"] for r in rows])["mean"]
        summary[name]["within_5mm"] = sum(r["methods"][name]["error_m"] <= 0.005 for r in rows)
    fits = {}
    if subject.train_ee_m is not None:
        x = np.array([r["target_to_train_ee_m"] for r in rows])
        for name in ("0.8/0.2", "scratch"):
            if name in summary and len(x) >= 2:
                y = np.array([r["methods"][name]["error_m"] for r in rows])
                slope, icpt = np.polyfit(x, y, 1)
                fits[name] = {"slope": float(slope), "intercept_m": float(icpt)}
    return {"kind": "touch-ee", "subject": subject.label, "n": n, "seed": seed, "options": options.for_task("ee").__dict__,
            "sweep": [list(s) for s in sweep], "summary": summary, "generalization_fits": fits, "rows": rows}


def run_avoid(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
              rules=("min", "sum"), planner: str = "rrtconnect", margin_m: float | str = 0.02, tau: float | None = None,
              bound_floor_m: float = 0.015, spacing_m: float = 0.02, interior_m: float | None = 0.05, time_limit_s: float = 2.0, obstacle: Box | None = None,
              progress: bool = False) -> dict:
    """Avoid on ``n`` seeded problems with each collision rule of ``rules``; ``progress``: a bar
    on stderr per rule."""
    if subject.ee is None:
        raise SelfModelError("avoid needs the run's EE head: train it with `selfmodel ee-head --run RUN`")
    robot = subject.robot
    gt = subject.ground_truth
    box = obstacle or paper_obstacle(robot)
    tasks = make_tasks(robot, n, seed, "avoid", obstacle=box, ground_truth=gt)
    pts = box_surface_points(box, spacing_m, interior_m)
    q_home = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    if gt.box_distance(q_home, box)[0] <= 0:
        raise SelfModelError("the obstacle overlaps the robot at the home pose (its start): move or shrink it")
    out = {"kind": "avoid", "subject": subject.label, "n": n, "seed": seed, "planner": planner,
           "obstacle": box.to_dict(), "obstacle_points": int(len(pts)), "options": options.for_task("avoid").__dict__, "rules": {}}
    for rule in rules:
        t0 = time.perf_counter()
        checker = CollisionChecker(subject.model, pts, rule=rule, margin_m=margin_m, tau=tau, bound_floor_m=bound_floor_m)
        setup_s = time.perf_counter() - t0
        rows = []
        for i, t in enumerate(_bar(tasks, f"avoid ({rule})", progress)):
            res = avoid(subject.model, t.center_m, t.radius_m, checker, ee=subject.ee, q_start=q_home,
                        touch_options=options, planner=planner, time_limit_s=time_limit_s, seed=seed + i)
            row = {"task": t.to_dict(), "status": res.status, "seconds": res.seconds,
                   "goal_seconds": res.goal.seconds, "plan_seconds": None if res.plan is None else res.plan.seconds,
                   "waypoints": None if res.path_rad is None else int(len(res.path_rad)),
                   "escape_margin_m": res.escape_margin_m,
                   "path_rad": None if res.path_rad is None else res.path_rad.tolist()}
            if res.path_rad is not None:
                ex = gt.execute(res.path_rad, box)
                row.update(collision_free=ex["collision_free"], min_distance_m=ex["min_distance_m"],
                           states_executed=ex["states_checked"],
                           ee_error_m=float(gt.ee_sphere_distance(res.path_rad[-1], t.center_m, t.radius_m)[0]))
            rows.append(row)
        proposed = [r for r in rows if r["status"] == "proposed"]
        out["rules"][rule] = {
            "checker": checker.describe(), "setup_seconds": setup_s,
            "proposed": len(proposed), "collision_free": sum(bool(r["collision_free"]) for r in proposed),
            "ee_error": _stats([r["ee_error_m"] for r in proposed]), "seconds": _stats([r["seconds"] for r in rows]),
            "min_distance": _stats([r["min_distance_m"] for r in proposed]),
            "statuses": {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})},
            "escaped_start": sum(r["escape_margin_m"] is not None for r in rows),
            "rows": rows,
        }
    return out


# ----------------------------------------------------------------------------------------
def _ms(s: dict | None) -> str:
    if not s or s.get("mean") is None:
        return "—"
    return f"{s['mean']:.4f} +- {s['std']:.4f}"


def _pp(t) -> str:
    return f"{t[0]:.4f} +- {t[1]:.4f}"


def markdown(res: dict) -> str:
    """A Markdown table of one ``run_*`` result in the paper's layout (metres)."""
    S = res["summary"] if "summary" in res else None
    kind = res["kind"]
    head = f"**{kind}**, {res['subject']}, {res['n']} tasks (seed {res['seed']}); true distances in metres, mean +- std\n\n"
    if kind == "touch-any":
        P = PAPER["any"]
        lines = ["| Method | Ours | Paper |", "|---|---|---|",
                 f"| Initial distance | {_ms(S['initial'])} | {_pp(P['initial'])} |",
                 f"| Random trial | {_ms(S['random'])} | {_pp(P['random'])} |",
                 f"| Visual self-model | {_ms(S['ours'])} | {_pp(P['ours'])} |",
                 f"| Seconds per task | {S['seconds']['mean']:.2f} | {P['seconds']} (GPU) |",
                 f"| Within 5 mm / predicted touched | {S['within_5mm']} / {S['touched']} of {res['n']} | — |"]
        return head + "\n".join(lines) + "\n"
    if kind == "touch-ee":
        P = PAPER["ee"]
        lines = ["| Method | Ours | s/task | Paper |", "|---|---|---|---|",
                 f"| Initial distance | {_ms(S['initial'])} | — | {_pp(P['initial'])} |",
                 f"| Random trial | {_ms(S['random'])} | — | {_pp(P['random'])} |"]
        if "scratch" in S:
            lines.append(f"| End-effector prediction (scratch net) | {_ms(S['scratch'])} | {S['scratch']['seconds']:.2f} | {_pp(P['scratch'])} |")
        for a, b in res["sweep"]:
            k = f"{a:g}/{b:g}"
            pk = f"{a:.1f}/{b:.1f}"
            lines.append(f"| Visual self-model, lambda_EE/lambda_SDF = {k} | {_ms(S[k])} | {S[k]['seconds']:.2f} | "
                         f"{_pp(P[pk]) if pk in P else '—'} |")
        out = head + "\n".join(lines) + "\n"
        if res.get("generalization_fits"):
            out += "\nError vs distance from the target to the nearest training EE point, linear fits: " + "; ".join(
                f"{k}: error = {v['intercept_m']:.4f} m + {v['slope']:.3f} x distance" for k, v in res["generalization_fits"].items()) + "\n"
        return out
    P = PAPER["avoid"]
    lines = ["| Rule | Proposed | Collision-free (executed) | Final EE distance (m) | Min clearance (m) | s/plan | Paper |",
             "|---|---|---|---|---|---|---|"]
    for rule, R in res["rules"].items():
        c = R["checker"]
        if rule == "sum":
            desc = f"sum SDF <= tau = {c['tau']:.2f}"
        elif c["margin_m"] == "bound":
            desc = f"min (SDF - error bound) <= {c['bound_floor_m']:.3f} m"
        else:
            desc = f"min SDF <= {c['margin_m']:.3f} m"
        free = R["collision_free"]
        pct = f"{100.0 * free / R['proposed']:.1f}%" if R["proposed"] else "—"
        lines.append(f"| {desc} | {R['proposed']} / {res['n']} | {free} / {R['proposed']} ({pct}) | {_ms(R['ee_error'])} | "
                     f"{_ms(R['min_distance'])} | {R['seconds']['mean']:.2f} | "
                     f"{P['proposed']} / 100, {P['collision_free']} / {P['proposed']} (96.84%), {P['seconds']} s |")
    return (head.replace("true distances", f"planner {res['planner']}, obstacle {res['obstacle']['size_m']} m at "
                         f"{res['obstacle']['center_m']}, {res['obstacle_points']} points; true distances")
            + "\n".join(lines) + "\n")


@dataclass(frozen=True)
class AvoidOptions:
    """The avoid task's collision check and planner (see :class:`~selfmodel.tasks.planning.CollisionChecker`)."""

    planner: Literal["rrtconnect", "rrtstar"] = "rrtconnect"
    """OMPL planner (RRT* as in the paper, or RRTConnect); the path is simplified."""
    rule: Literal["both", "min", "sum"] = "both"
    """Collision rule: 'min' (min SDF over the obstacle points <= margin), 'sum' (the
    paper's: sum of SDF <= tau) or both."""
    margin_m: float | Literal["bound"] = 0.02
    """Safety margin of the min rule, metres, or 'bound': the model's calibrated error bound at
    every obstacle point plus bound_floor_m (fast runs)."""
    bound_floor_m: float = 0.015
    """With margin_m 'bound': the part of the margin that covers the obstacle's point spacing
    and the travel between checked states, metres."""
    tau: float | None = None
    """Threshold of the sum rule (sum of SDF over the obstacle points, metres); default
    calibrated on the model."""
    time_limit_s: float = 2.0
    """Seconds per plan (goal search + planning)."""

    def __post_init__(self) -> None:
        if self.margin_m != "bound" and not (isinstance(self.margin_m, (int, float)) and math.isfinite(self.margin_m)
                                             and self.margin_m >= 0):
            raise SelfModelError(f"avoid option margin_m must be a number of metres >= 0 or 'bound'; got {self.margin_m!r}")
        if not (isinstance(self.bound_floor_m, (int, float)) and math.isfinite(self.bound_floor_m) and self.bound_floor_m >= 0):
            raise SelfModelError(f"avoid option bound_floor_m must be a number of metres >= 0; got {self.bound_floor_m!r}")
        if self.tau is not None and not (isinstance(self.tau, (int, float)) and math.isfinite(self.tau)):
            raise SelfModelError(f"avoid option tau must be a finite number of metres; got {self.tau!r}")
        if not (isinstance(self.time_limit_s, (int, float)) and math.isfinite(self.time_limit_s) and self.time_limit_s > 0):
            raise SelfModelError(f"avoid option time_limit_s must be a positive number of seconds; got {self.time_limit_s!r}")

    @property
    def rules(self) -> tuple[str, ...]:
        return ("min", "sum") if self.rule == "both" else (self.rule,)


#: The planning tasks, as ``selfmodel task KIND`` names them.
TASK_KINDS = ("touch-any", "touch-ee", "avoid")


def task_files(out: str | Path, kind: str, n: int, seed: int) -> tuple[Path, Path]:
    """Where :func:`run_task` writes a result: ``OUT/KIND-nN-sS.json`` and ``.md``."""
    key = {"kind": kind, "n": n, "seed": seed}
    return Path(out) / RunFolder.TASK_RESULT.format(**key), Path(out) / RunFolder.TASK_RESULT_MD.format(**key)


def run_task(subject: Subject, kind: str, out: str | Path, n: int = 100, seed: int = 0,
             options: TouchOptions = TouchOptions(), avoid_options: AvoidOptions = AvoidOptions(), *,
             overwrite: bool = False, progress: bool = False) -> tuple[dict, tuple[Path, Path]]:
    """Run the task ``kind`` (one of :data:`TASK_KINDS`) on ``n`` seeded problems through the
    subject and write the result (JSON) and its table (:func:`markdown`) to :func:`task_files`;
    existing files are refused (before any work) unless ``overwrite``. Returns the result and
    the two paths."""
    if kind not in TASK_KINDS:
        raise SelfModelError(f"unknown task {kind!r}; tasks: {', '.join(TASK_KINDS)}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise SelfModelError(f"--n must be at least 1; got {n}")
    files = task_files(out, kind, n, seed)
    for f in files:
        if f.exists() and not overwrite:
            raise SelfModelError(f"output file exists: {f} (use --overwrite)")
    if kind == "touch-any":
        res = run_touch_any(subject, n, seed, options, progress=progress)
    elif kind == "touch-ee":
        res = run_touch_ee(subject, n, seed, options, progress=progress)
    else:
        a = avoid_options
        res = run_avoid(subject, n, seed, options, rules=a.rules, planner=a.planner, margin_m=a.margin_m, bound_floor_m=a.bound_floor_m, tau=a.tau,
                        time_limit_s=a.time_limit_s, progress=progress)
    try:
        Path(out).mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SelfModelError(f"cannot create {out}: {e.strerror or e}") from None
    atomic_write_bytes(files[0], json.dumps(res, indent=1).encode())
    atomic_write_bytes(files[1], markdown(res).encode())
    return res, files


def set_threads(n: int = 1) -> None:
    torch.set_num_threads(n)


__all__ = ["PAPER", "PAPER_SWEEP", "SPHERE_RADIUS_M", "TASK_KINDS", "AvoidOptions", "Subject", "load_subject",
           "markdown", "oracle_subject", "run_avoid", "run_task", "run_touch_any", "run_touch_ee", "task_files"]
