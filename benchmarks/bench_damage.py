"""Damage: detect, identify and recover with the self-model (issue "Resilience").

Trials in simulation on the wx200 with the paper's rig. A trial is one damage and
``OBS`` observations of the damaged robot at random commanded poses (drawn as for the intact
robot), each with the intact robot observed at the same commands (the paired reference):

- broken motor on each of the four joints, stuck at an angle drawn uniformly within its
  limits (5 deg margin; redrawn when no commanded pose keeps the arm above the floor and out of
  self-collision, as for the shoulder far back);
- a stick on the end effector: length 10-20 cm, radius 8-15 mm, direction +x of the
  end-effector link tilted by up to 30 deg;
- intact (false alarms).

The threshold is calibrated once per model on 20 intact observations (another seed). Every
trial is diagnosed by the exact oracle of the intact robot (the upper bound: a perfect
self-model) and by the learned ``fast`` model of the learn benchmark (skipped when its run is
missing). Recovery: the fast model adapted on 50 observations of the paper's damages (elbow
stuck at 90 deg; a 15 cm stick) for 100 epochs, Chamfer-L1 to the damaged robot's true shape
on 5 held-out poses, against the intact model's Chamfer-L1 to the intact robot there.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

OBS = 3
TARGETS = {"detected": 1.0, "right_joint": 0.95, "angle_deg": 3.0, "topology": 0.95, "false_alarms": 0, "ratio": 1.5,
           "train_s": 120.0}


def _learned_run(work: Path, quick: bool) -> Path:
    return work / "learn-fast"  # what bench_learn writes (quick and full alike)


def _cases(robot, n: int, rng: np.random.Generator):
    from selfmodel.robots.damage import Damage

    from selfmodel.robots.damage import damaged_robot
    from selfmodel.errors import SelfModelError

    def feasible(d) -> bool:  # some angles put the arm into the floor whatever the other joints do
        try:
            damaged_robot(robot, d).sample_commanded(np.random.default_rng(0), max_tries=200)
            return True
        except SelfModelError:
            return False

    cases = {}
    for j, name in enumerate(robot.joint_names):
        lo, hi = np.degrees(robot.q_lower_rad[j]) + 5, np.degrees(robot.q_upper_rad[j]) - 5
        out = []
        while len(out) < n:
            d = Damage.stuck(name, round(float(rng.uniform(lo, hi)), 2))
            if feasible(d):
                out.append(d)
        cases[f"stuck {name}"] = out
    sticks = []
    for _ in range(n):
        tilt, az = math.radians(rng.uniform(0, 30)), rng.uniform(0, 2 * math.pi)
        d = (math.cos(tilt), math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az))
        sticks.append(Damage.stick(round(float(rng.uniform(0.10, 0.20)), 3), round(float(rng.uniform(0.008, 0.015)), 4),
                                   tuple(round(x, 4) for x in d)))
    cases["stick"] = sticks
    cases["intact"] = [Damage() for _ in range(n)]
    return cases


def _observe_trials(robot, rig, cases: dict, seed0: int):
    """Observations of every trial (commanded joints, damaged clouds, intact clouds)."""
    from selfmodel.collect import Simulator
    from selfmodel.collect.damage import DamagedSimulator
    from selfmodel.robots.damage import damaged_robot
    from selfmodel.damage.detect import Observations

    bounds = robot.scene_bounds()
    out = {}
    for c, (case, damages) in enumerate(cases.items()):
        rows = []
        for t, dmg in enumerate(damages):
            seed = seed0 + 1000 * c + t
            dr = damaged_robot(robot, dmg)
            sim = DamagedSimulator(dr, rig, bounds, seed)
            intact_sim = Simulator(robot, rig, bounds, seed)
            obs = [sim.sample_and_observe(i) for i in range(OBS)]
            ref = [intact_sim.observe(o.q_rad, np.random.default_rng([seed, i])) for i, o in enumerate(obs)]
            Q = np.stack([o.q_rad for o in obs])
            rows.append({
                "damage": dmg,
                "obs": Observations(Q, np.stack([o.points_m for o in obs])),
                "ref": Observations(Q, np.stack([o.points_m for o in ref])),
            })
            dr.close()
        out[case] = rows
    return out


def _diagnose_trials(model, trials: dict, cal, robot) -> dict:
    from selfmodel.damage.detect import DetectConfig, detect, prediction_errors
    from selfmodel.damage.identify import IdentifyConfig, identify

    res = {}
    for case, rows in trials.items():
        out = []
        for r in rows:
            t0 = time.perf_counter()
            paired = prediction_errors(model, r["ref"], DetectConfig())
            det = detect(model, r["obs"], cal, DetectConfig(), paired)
            dg = identify(model, r["obs"], det, cal, IdentifyConfig())
            dmg = r["damage"]
            row = {"damage": dmg.to_dict(), "detected": det.damaged, "kind": dg.kind, "summary": dg.summary,
                   "error_mm": det.median_error_m * 1e3, "gap_mm": det.gap_m * 1e3, "seconds": time.perf_counter() - t0}
            if dmg.kind == "stuck":
                row["right_joint"] = dg.kind == "stuck" and dg.joint == dmg.joint
                row["angle_err_deg"] = (abs((dg.angle_deg - dmg.angle_deg + 180) % 360 - 180)
                                        if dg.angle_deg is not None and row["right_joint"] else None)
            if dg.localization is not None:
                row["region"] = dg.localization.region
            out.append(row)
        res[case] = {"trials": out, **_summary(case, out)}
    return res


def _summary(case: str, rows: list[dict]) -> dict:
    n = len(rows)
    s = {"n": n, "detected": sum(r["detected"] for r in rows) / n,
         "median_gap_mm": float(np.median([r["gap_mm"] for r in rows])),
         "seconds_per_trial": float(np.mean([r["seconds"] for r in rows]))}
    if case.startswith("stuck"):
        s["right_joint"] = sum(bool(r["right_joint"]) for r in rows) / n
        errs = [r["angle_err_deg"] for r in rows if r["angle_err_deg"] is not None]
        s["angle_within_3deg"] = sum(e <= 3.0 for e in errs) / n
        s["angle_err_median_deg"] = float(np.median(errs)) if errs else float("nan")
        s["angle_err_max_deg"] = float(np.max(errs)) if errs else float("nan")
    elif case == "stick":
        s["topology"] = sum(r["kind"] == "topology" for r in rows) / n
        s["near_end_effector"] = sum(r.get("region") == "near the end effector" for r in rows) / n
    else:
        s["false_alarms"] = sum(r["detected"] for r in rows)
    return s


def _calibration(model, robot, rig, seed: int):
    from selfmodel.collect import Simulator
    from selfmodel.damage.detect import Observations, calibrate

    sim = Simulator(robot, rig, robot.scene_bounds(), seed)
    obs = [sim.sample_and_observe(i) for i in range(20)]
    ref = Observations(np.stack([o.q_rad for o in obs]), np.stack([o.points_m for o in obs]))
    return calibrate(model, ref)


def _recovery(run: Path, work: Path, quick: bool) -> list[dict]:
    from selfmodel.damage.experiment import collect_case
    from selfmodel.damage.recover import AdaptConfig, adapt, poses_for_train_count
    from selfmodel.data import Dataset
    from selfmodel.run import RunFolder

    intact = Dataset(RunFolder(run).read().dataset_folder())
    out = []
    cases = ["stuck:elbow:90"] if quick else ["stuck:elbow:90", "stick:0.15:0.01"]
    for case in cases:
        slug = case.replace(":", "_")
        n = poses_for_train_count(50, 1000)
        new = collect_case(intact, case, work / f"damage-{slug}-adapt", n, 1000)
        ev = collect_case(intact, case, work / f"damage-{slug}-eval", 5, 2000)
        cfg = AdaptConfig(epochs=100, report_every=10, eval_poses=3 if quick else 5, resolution=128)
        r = adapt(run, new.path, work / f"damage-{slug}-run", cfg, eval_data=ev.path, overwrite=True, progress=False,
                  log=lambda s: print(f"[damage] {case}: {s}", flush=True))
        out.append({"case": case, **{k: r[k] for k in ("observations", "epochs", "steps_per_epoch", "before_m", "after_m",
                                                       "intact_m", "train_seconds", "wall_seconds", "curve")}})
    return out


def run(quick: bool, work: Path) -> dict:
    import torch

    from selfmodel.data.collect_job import rig_for
    from selfmodel.query import OracleSelfModel
    from selfmodel.robots import load_robot

    torch.set_num_threads(1)
    robot = load_robot("wx200")
    rig = rig_for(robot)
    n = 4 if quick else 20
    cases = _cases(robot, n, np.random.default_rng(0))
    t = time.perf_counter()
    trials = _observe_trials(robot, rig, cases, seed0=50_000)
    res: dict = {"trials_per_case": n, "observations_per_trial": OBS, "collect_seconds": time.perf_counter() - t,
                 "models": {}, "recovery": None}
    models = {"oracle": OracleSelfModel(robot)}
    run_dir = _learned_run(work, quick)
    if (run_dir / "weights.safetensors").exists():
        from selfmodel.query.learned import LearnedSelfModel

        models["fast"] = LearnedSelfModel.load(run_dir)
    else:
        res["skipped"] = f"no learned run at {run_dir} (run the learn stage first)"
    for name, model in models.items():
        print(f"[damage] diagnosing {sum(len(v) for v in trials.values())} trials with the {name} model", flush=True)
        t = time.perf_counter()
        cal = _calibration(model, robot, rig, seed=90_000)
        res["models"][name] = {"calibration": cal.to_dict(), "cases": _diagnose_trials(model, trials, cal, robot),
                               "seconds": time.perf_counter() - t}
    if "fast" in models:
        res["recovery"] = _recovery(run_dir, work, quick)
    return res


def _pct(x) -> str:
    return "—" if x is None else f"{100 * x:.0f}%"


def render(r: dict) -> str:
    lines = [f"## Damage (wx200, {r['trials_per_case']} trials per case, {r['observations_per_trial']} observations a trial)\n",
             "Targets: a broken motor detected 100%, the right joint >= 95%, its angle within 3 deg; a stick detected 100%, "
             "classified as a topology change >= 95%; intact: 0 false alarms. The paper shows these on real examples "
             "(the second-last joint inferred near 90 deg; a stick seen as a topology change). `oracle` is the exact SDF of the "
             "intact robot (a perfect self-model: the upper bound); `fast` the learn benchmark's run.\n"]
    if r.get("skipped"):
        lines.append(f"Learned model: skipped ({r['skipped']}).\n")
    lines += ["| Case | Model | Detected | Right joint / topology change | Angle error, median (max) | Median error gap | "
              "Time a trial |", "|---|---|---|---|---|---|---|"]
    models = list(r["models"])
    for case in r["models"][models[0]]["cases"]:
        for m in models:
            s = r["models"][m]["cases"][case]
            if case.startswith("stuck"):
                ident = _pct(s["right_joint"])
                ang = (f"{s['angle_err_median_deg']:.2f} deg ({s['angle_err_max_deg']:.2f}); {_pct(s['angle_within_3deg'])} within 3 deg"
                       if math.isfinite(s["angle_err_median_deg"]) else "— (no joint found)")
                det = _pct(s["detected"])
            elif case == "stick":
                ident = f"{_pct(s['topology'])} (near the end effector: {_pct(s['near_end_effector'])})"
                ang, det = "—", _pct(s["detected"])
            else:
                ident, ang, det = "—", "—", f"{s['false_alarms']} false alarms"
            lines.append(f"| {case} | {m} | {det} | {ident} | {ang} | {s['median_gap_mm']:.2f} mm | {s['seconds_per_trial']:.1f} s |")
    lines.append("")
    for m in models:
        c = r["models"][m]["calibration"]
        lines.append(f"- {m}: {c['rule']}.")
    lines.append("")
    if r.get("recovery"):
        lines += ["Recovery of the fast model (50 new observations, 100 epochs, Chamfer-L1 to the damaged robot's true shape on "
                  "held-out poses):", "",
                  "| Case | before (mm) | after (mm) | intact model on the intact robot (mm) | after / intact | "
                  "training (s, CPU) | Target / paper |",
                  "|---|---|---|---|---|---|---|"]
        for c in r["recovery"]:
            ratio = c["after_m"] / c["intact_m"] if c.get("intact_m") else float("nan")
            lines.append(f"| {c['case']} | {c['before_m'] * 1e3:.2f} | {c['after_m'] * 1e3:.2f} | {c['intact_m'] * 1e3:.2f} | "
                         f"{ratio:.2f} | {c['train_seconds']:.0f} | <= 1.5x in <= 120 s; paper: 100 epochs, 8.13 min on a GPU |")
        lines.append("")
        for c in r["recovery"]:
            lines.append(f"Curve, {c['case']} (epoch: Chamfer-L1 mm / prediction error mm): "
                         + ", ".join(f"{p['epoch']}: {p['chamfer_mean_m'] * 1e3:.2f} / {p.get('prediction_error_m', float('nan')) * 1e3:.2f}"
                                     for p in c["curve"]))
        lines.append("")
    return "\n".join(lines)
