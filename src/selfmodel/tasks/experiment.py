"""The three tasks on N seeded problems, scored in ground truth, with the paper's baselines.

Used by ``selfmodel task ...`` and by ``benchmarks/bench_plan.py``. Every ``run_*`` function
returns a JSON-able dict: ``rows`` (one per task), ``summary`` (per method: mean, std of the
true error in metres, mean seconds, statuses) and the settings; :func:`markdown` renders it
in the paper's layout with the paper's numbers beside ours.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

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
}


class Subject:
    """A self-model under test with what the tasks need: its EE predictor(s), a label, and the
    true robot the tasks are drawn on and scored against (default: the model's own robot)."""

    def __init__(self, model: SelfModel, label: str, ee: EEPredictor | None, ee_scratch: EEPredictor | None = None,
                 train_ee_m: np.ndarray | None = None, robot: Robot | None = None) -> None:
        self.model, self.label, self.ee, self.ee_scratch, self.train_ee_m = model, label, ee, ee_scratch, train_ee_m
        self.robot = robot if robot is not None else load_robot(model.robot_spec)


def load_subject(run: str | Path, robot_name: str = "wx200") -> Subject:
    """``run`` = 'oracle' (the exact, differentiable oracle of ``robot_name``) or a run folder
    (its LearnedSelfModel, its EE head and scratch baseline when trained, its training EE points);
    the run's record is read once."""
    if str(run) == "oracle":
        robot = load_robot(robot_name)
        model = DifferentiableOracle(robot)
        return Subject(model, f"oracle ({robot_name})", EEPredictor.exact(model), robot=robot)
    folder = RunFolder(run)
    if not folder.exists():
        raise SelfModelError(f"no run at {folder.path} (expected {folder.record}); or pass --run oracle")
    record = folder.read()
    model = LearnedSelfModel.load(folder.path, record=record)
    ee = EEPredictor.from_run(folder.path, model, record=record) if folder.ee_head.exists() else None
    scratch = EEPredictor.from_run(folder.path, scratch=True, record=record) if folder.ee_scratch.exists() else None
    try:
        _, _, _, ee_sets = run_ee_data(folder.path, None, record)
        train_ee = ee_sets["train"]
    except SelfModelError:
        train_ee = None
    return Subject(model, f"{model.preset} ({folder.path})", ee, scratch, train_ee, robot=load_robot(record.robot))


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


def run_touch_any(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
                  progress=None) -> dict:
    robot = subject.robot
    gt = GroundTruth(robot)
    tasks = make_tasks(robot, n, seed, "any")

    def score(q, t):
        return float(abs(gt.sphere_distance(q, t.center_m, t.radius_m)[0]))

    base = _baselines(robot, tasks, gt, seed, score)
    rows = []
    for i, t in enumerate(tasks):
        res = touch(subject.model, t.center_m, t.radius_m, options=options)
        rows.append({"task": t.to_dict(), "error_m": score(res.q_rad, t), "signed_distance_m":
                     float(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]),
                     "valid_pose": bool(robot.is_valid(res.q_rad)), "initial_m": base["initial"][i],
                     "random_m": base["random"][i], **res.to_dict()})
        if progress:
            progress(i + 1, len(tasks))
    summary = {"initial": _stats(base["initial"]), "random": _stats(base["random"]),
               "ours": _stats([r["error_m"] for r in rows]), "seconds": _stats([r["seconds"] for r in rows]),
               "touched": sum(r["status"] == "touched" for r in rows),
               "within_5mm": sum(r["error_m"] <= 0.005 for r in rows)}
    return {"kind": "touch-any", "subject": subject.label, "n": n, "seed": seed, "options": options.__dict__,
            "summary": summary, "rows": rows}


def run_touch_ee(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
                 sweep=PAPER_SWEEP, progress=None) -> dict:
    if subject.ee is None:
        raise SelfModelError("touch-ee needs the run's EE head: train it with `selfmodel ee-head --run RUN`")
    robot = subject.robot
    gt = GroundTruth(robot)
    tasks = make_tasks(robot, n, seed, "ee")

    def score(q, t):
        return float(gt.ee_sphere_distance(q, t.center_m, t.radius_m)[0])

    base = _baselines(robot, tasks, gt, seed, score)
    methods = [(f"{a:g}/{b:g}", subject.ee, a, b) for a, b in sweep]
    if subject.ee_scratch is not None:
        methods.append(("scratch", subject.ee_scratch, 1.0, 0.0))
    rows = []
    for i, t in enumerate(tasks):
        row = {"task": t.to_dict(), "initial_m": base["initial"][i], "random_m": base["random"][i], "methods": {}}
        if subject.train_ee_m is not None:
            row["target_to_train_ee_m"] = float(np.min(np.linalg.norm(subject.train_ee_m - np.asarray(t.center_m), axis=1)))
        for name, ee, a, b in methods:
            res = touch(subject.model, t.center_m, t.radius_m, ee=ee, lambda_ee=a, lambda_sdf=b, options=options)
            row["methods"][name] = {"error_m": score(res.q_rad, t), **res.to_dict()}
        rows.append(row)
        if progress:
            progress(i + 1, len(tasks))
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
    return {"kind": "touch-ee", "subject": subject.label, "n": n, "seed": seed, "options": options.__dict__,
            "sweep": [list(s) for s in sweep], "summary": summary, "generalization_fits": fits, "rows": rows}


def run_avoid(subject: Subject, n: int = 100, seed: int = 0, options: TouchOptions = TouchOptions(),
              rules=("min", "sum"), planner: str = "rrtconnect", margin_m: float = 0.02, tau: float | None = None,
              spacing_m: float = 0.02, interior_m: float | None = 0.05, time_limit_s: float = 2.0, obstacle: Box | None = None, progress=None) -> dict:
    if subject.ee is None:
        raise SelfModelError("avoid needs the run's EE head: train it with `selfmodel ee-head --run RUN`")
    robot = subject.robot
    gt = GroundTruth(robot)
    box = obstacle or paper_obstacle(robot)
    tasks = make_tasks(robot, n, seed, "avoid", obstacle=box)
    pts = box_surface_points(box, spacing_m, interior_m)
    q_home = home_pose(robot.q_lower_rad, robot.q_upper_rad)
    if gt.box_distance(q_home, box)[0] <= 0:
        raise SelfModelError("the obstacle overlaps the robot at the home pose (its start): move or shrink it")
    out = {"kind": "avoid", "subject": subject.label, "n": n, "seed": seed, "planner": planner,
           "obstacle": box.to_dict(), "obstacle_points": int(len(pts)), "options": options.__dict__, "rules": {}}
    for rule in rules:
        t0 = time.perf_counter()
        checker = CollisionChecker(subject.model, pts, rule=rule, margin_m=margin_m, tau=tau)
        setup_s = time.perf_counter() - t0
        rows = []
        for i, t in enumerate(tasks):
            res = avoid(subject.model, t.center_m, t.radius_m, checker, ee=subject.ee, q_start=q_home,
                        touch_options=options, planner=planner, time_limit_s=time_limit_s, seed=seed + i)
            row = {"task": t.to_dict(), "status": res.status, "seconds": res.seconds,
                   "goal_seconds": res.goal.seconds, "plan_seconds": None if res.plan is None else res.plan.seconds,
                   "waypoints": None if res.path_rad is None else int(len(res.path_rad)),
                   "path_rad": None if res.path_rad is None else res.path_rad.tolist()}
            if res.path_rad is not None:
                ex = gt.execute(res.path_rad, box)
                row.update(collision_free=ex["collision_free"], min_distance_m=ex["min_distance_m"],
                           states_executed=ex["states_checked"],
                           ee_error_m=float(gt.ee_sphere_distance(res.path_rad[-1], t.center_m, t.radius_m)[0]))
            rows.append(row)
            if progress:
                progress(i + 1, len(tasks))
        proposed = [r for r in rows if r["status"] == "proposed"]
        out["rules"][rule] = {
            "checker": checker.describe(), "setup_seconds": setup_s,
            "proposed": len(proposed), "collision_free": sum(bool(r["collision_free"]) for r in proposed),
            "ee_error": _stats([r["ee_error_m"] for r in proposed]), "seconds": _stats([r["seconds"] for r in rows]),
            "min_distance": _stats([r["min_distance_m"] for r in proposed]),
            "statuses": {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})},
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
        desc = f"min SDF <= {c['margin_m']:.3f} m" if rule == "min" else f"sum SDF <= tau = {c['tau']:.2f}"
        free = R["collision_free"]
        pct = f"{100.0 * free / R['proposed']:.1f}%" if R["proposed"] else "—"
        lines.append(f"| {desc} | {R['proposed']} / {res['n']} | {free} / {R['proposed']} ({pct}) | {_ms(R['ee_error'])} | "
                     f"{_ms(R['min_distance'])} | {R['seconds']['mean']:.2f} | "
                     f"{P['proposed']} / 100, {P['collision_free']} / {P['proposed']} (96.84%), {P['seconds']} s |")
    return (head.replace("true distances", f"planner {res['planner']}, obstacle {res['obstacle']['size_m']} m at "
                         f"{res['obstacle']['center_m']}, {res['obstacle_points']} points; true distances")
            + "\n".join(lines) + "\n")


def set_threads(n: int = 1) -> None:
    torch.set_num_threads(n)


__all__ = ["PAPER", "PAPER_SWEEP", "SPHERE_RADIUS_M", "Subject", "load_subject", "markdown", "run_avoid",
           "run_touch_any", "run_touch_ee"]
