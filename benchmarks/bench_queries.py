"""Queries: SDF queries per second of the learned models beside the exact oracle's, measured
interleaved, one torch thread, on an idle machine and with the other core busy.

A single timing of one model's queries on this VM varies by up to 1.5x between runs minutes
apart (the same weights gave 4.8 and 7.4 M queries/s). Here every model is timed in the same
rounds, one call each per round, in turn, and the figure is the median over the rounds; the
ratio to the oracle, timed in the same rounds, holds on a noisy machine where the absolute
rates do not. Two workloads: one pose with 200k uniform points in the scene bounds (meshing,
the viewer), and 64 poses with 4,096 points each (planning checks many poses at once).

Last, wx200 touch-any and avoid tasks through the networks and through the baked grids.

The models are the runs the other stages trained (``learn`` for wx200, ``morphologies`` for
the other robots); a robot without a finished run in the work folder is reported missing.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import time
from pathlib import Path

import numpy as np

ROBOTS = {"wx200": ("learn-fast", "learn-paper"),
          "kuka_iiwa": ("morph-kuka_iiwa-2000-fast", None),
          "xarm6": ("morph-xarm6-2000-fast", None),
          "panda_hand": ("morph-panda_hand-2000-fast", None),
          "a1": ("morph-a1-2000-fast", None)}
"""Per robot: the fast run and the paper run (None: not timed) in the work folder."""
POSES = 64
"""Poses of the many-poses workload."""
TARGET = 10e6
"""Queries per second on one core for every built-in robot (issue 13)."""
MESH_RESOLUTION = 256
"""Marching-cubes samples along the longest side of the bounds, as the other stages mesh."""
MESH_TARGET_S = 0.3
"""Seconds a belief mesh at 256^3 (issue 13)."""


def _spin(stop) -> None:
    """Keep one core busy until ``stop`` is set."""
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def _workloads(model, quick: bool) -> dict:
    import torch

    lo, hi = model.bounds_m
    rng = np.random.default_rng(0)
    lo_q, hi_q = model.joint_limits_rad
    one = (torch.as_tensor(rng.uniform(lo, hi, (1, 50_000 if quick else 200_000, 3)), dtype=torch.float32),
           torch.zeros(1, model.dof))
    many = (torch.as_tensor(rng.uniform(lo, hi, (POSES, 1024 if quick else 4096, 3)), dtype=torch.float32),
            torch.as_tensor(rng.uniform(lo_q, hi_q, (POSES, model.dof)), dtype=torch.float32))
    return {"one_pose": one, "many_poses": many}


def _rates(models: dict, rounds: int, quick: bool) -> dict:
    """Per model and workload: the median rate over ``rounds`` interleaved calls (and the range)."""
    import torch

    loads = {name: _workloads(m, quick) for name, m in models.items()}
    times: dict = {name: {w: [] for w in loads[name]} for name in models}
    with torch.no_grad():
        for name, m in models.items():  # warm up
            for p, q in loads[name].values():
                m.sdf(p, q)
        for _ in range(rounds):
            for name, m in models.items():
                for w, (p, q) in loads[name].items():
                    t = time.perf_counter()
                    m.sdf(p, q)
                    times[name][w].append(time.perf_counter() - t)
    out: dict = {}
    for name in models:
        out[name] = {}
        for w, (p, _) in loads[name].items():
            n = p.shape[0] * p.shape[1]
            r = n / np.asarray(times[name][w])
            out[name][w] = {"median": float(np.median(r)), "min": float(r.min()), "max": float(r.max()), "points": int(n)}
    return out


def _baked_deviation(net, baked, run: Path, quick: bool) -> dict:
    """|baked - network| SDF (metres) at points near the body: held-out test poses' cloud
    points moved by N(0, 1 cm) (mean, p99, max)."""
    import torch

    from selfmodel.data.format import Dataset

    rec = json.loads((run / "run.json").read_text())
    ds = Dataset(rec["dataset"]["absolute_path"])
    idx = np.asarray(rec["split"]["test"][: 3 if quick else 10])
    rng = np.random.default_rng(5)
    pts = ds.gather("points_m", idx, dtype=np.float32)[:, :4096]
    pts = torch.as_tensor(pts + rng.normal(0.0, 0.01, pts.shape), dtype=torch.float32)
    q = torch.as_tensor(ds.joints_rad[idx], dtype=torch.float32)
    with torch.no_grad():
        d = (baked.sdf(pts, q) - net.sdf(pts, q)).abs().double().numpy().ravel()
    return {"dev_mean_m": float(d.mean()), "dev_p99_m": float(np.quantile(d, 0.99)), "dev_max_m": float(d.max()),
            "dev_points": int(d.size)}


def _mesh_times(models: dict, rounds: int, resolution: int) -> dict:
    """Per model: the median seconds (and range) of the belief mesh at the home pose, the
    models in turn in each round."""
    from selfmodel.query.meshing import model_mesh

    times: dict = {name: [] for name in models}
    for name, m in models.items():  # warm up
        model_mesh(m, np.zeros(m.dof), resolution=resolution)
    for _ in range(rounds):
        for name, m in models.items():
            t = time.perf_counter()
            model_mesh(m, np.zeros(m.dof), resolution=resolution)
            times[name].append(time.perf_counter() - t)
    return {name: {"median_s": float(np.median(v)), "min_s": float(np.min(v)), "max_s": float(np.max(v))}
            for name, v in times.items()}


def _robot(name: str, work: Path, rounds: int, quick: bool) -> dict:
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.query.oracle import OracleSelfModel
    from selfmodel.robots import load_robot

    fast_dir, paper_dir = ROBOTS[name]
    runs = {"fast": work / fast_dir}
    if paper_dir is not None:
        runs["paper"] = work / paper_dir
    models, missing = {}, []
    for preset, d in runs.items():
        try:
            done = json.loads((d / "run.json").read_text()).get("status", {}).get("done")
        except (OSError, ValueError):
            done = False
        if done:
            models[preset] = LearnedSelfModel.load(d)
        else:
            missing.append(str(d.name))
    if "fast" not in models:
        return {"missing": missing}
    t = time.perf_counter()
    models["baked"] = LearnedSelfModel.load(runs["fast"]).bake(cache=False)  # timed: not read from a cache
    bake = {"seconds": time.perf_counter() - t, "resolution": LearnedSelfModel.BAKE_RESOLUTION,
            "grid_bytes": int(models["baked"].net.shapes.baked_grid.numel() * models["baked"].net.shapes.baked_grid.element_size()),
            **_baked_deviation(models["fast"], models["baked"], runs["fast"], quick)}
    robot = load_robot(name)
    try:
        models["oracle"] = OracleSelfModel(robot)
        idle = _rates(models, rounds, quick)
        meshes = _mesh_times({k: models[k] for k in ("fast", "baked", "oracle")}, 3 if quick else 5,
                             64 if quick else MESH_RESOLUTION)
        ctx = mp.get_context("spawn")
        stop = ctx.Event()
        spinner = ctx.Process(target=_spin, args=(stop,), daemon=True)
        spinner.start()
        try:
            time.sleep(1.0)
            busy = _rates(models, rounds, quick)
        finally:
            stop.set()
            spinner.join(10)
    finally:
        robot.close()
    return {"idle": idle, "busy": busy, "missing": missing, "bake": bake, "mesh": meshes,
            "runs": {p: str(d.name) for p, d in runs.items() if p in models}}


TASKS = 40
"""Seeded wx200 tasks of each kind run through the network and through the baked grids."""


def _tasks(work: Path, quick: bool) -> dict:
    """touch-any and avoid (RRTConnect, the min rule, 2 cm margin) on the same seeded wx200
    tasks through the fast run's networks and through its baked grids, one after the other."""
    from selfmodel.tasks.experiment import load_subject, oracle_subject, run_avoid, run_touch_any

    run = Path(work) / ROBOTS["wx200"][0]
    if not (run / "run.json").exists():
        return {"missing": str(run.name)}
    n = 8 if quick else TASKS
    out: dict = {"n": n}
    for name in ("fast", "baked", "oracle"):
        subject = oracle_subject("wx200") if name == "oracle" else load_subject(run, bake=name == "baked")
        t = run_touch_any(subject, n, 0, progress=False)["summary"]
        a = run_avoid(subject, n, 0, planner="rrtconnect", rules=("min",), progress=False)["rules"]["min"]
        out[name] = {"touch_any": {"error_mean_m": t["ours"]["mean"], "seconds_mean": t["seconds"]["mean"],
                                   "seconds_median": t["seconds"]["median"], "within_5mm": t["within_5mm"]},
                     "avoid": {"proposed": a["proposed"], "collision_free": a["collision_free"],
                               "seconds_mean": a["seconds"]["mean"], "seconds_median": a["seconds"]["median"],
                               "seconds_p95": float(np.quantile([row["seconds"] for row in a["rows"]], 0.95))}}
    return out


def run(quick: bool, work: Path) -> dict:
    from bench_learn import one_thread

    one_thread()
    rounds = 5 if quick else 15
    return {"rounds": rounds, "mesh_resolution": 64 if quick else MESH_RESOLUTION,
            "robots": {name: _robot(name, Path(work), rounds, quick) for name in ROBOTS},
            "tasks": _tasks(Path(work), quick)}


def render(r: dict) -> str:
    timed = [rr["idle"]["fast"] for rr in r["robots"].values() if "idle" in rr]
    n1 = timed[0]["one_pose"]["points"] if timed else 0
    n2 = timed[0]["many_poses"]["points"] // POSES if timed else 0
    lines = [
        "## Queries (SDF queries per second, one core; every model timed in the same rounds, median of "
        f"{r['rounds']})\n",
        f"One pose: {n1:,} uniform points in the scene bounds. Many poses: {POSES} random poses with {n2:,} points each. "
        "Busy: the same rounds while another process keeps the other core busy. The oracle is the exact SDF "
        "of the true geometry (primitives and mesh grids); the ratio to it, timed in the same rounds, is the "
        "figure that holds on a noisy machine.\n",
        "| Robot | Workload | fast (M/s, median; range) | fast, baked | oracle | fast / oracle | baked / oracle | "
        "fast, other core busy | baked, other core busy | paper replica | Target |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    missing, bakes = [], []
    for name, rr in r["robots"].items():
        if "idle" not in rr:
            missing.append(f"{name} ({', '.join(rr['missing'])})")
            continue
        for w, label in (("one_pose", "one pose"), ("many_poses", "many poses")):
            idle, busy = rr["idle"], rr["busy"]
            f, k, o = idle["fast"][w], idle["baked"][w], idle["oracle"][w]
            paper = idle.get("paper", {}).get(w)
            paper_s = f"{paper['median'] / 1e6:.3f}" if paper else "—"
            lines.append(
                f"| {name} | {label} | {f['median'] / 1e6:.2f} ({f['min'] / 1e6:.2f}-{f['max'] / 1e6:.2f}) | "
                f"{k['median'] / 1e6:.2f} | {o['median'] / 1e6:.2f} | {f['median'] / o['median']:.1f} | "
                f"{k['median'] / o['median']:.1f} | {busy['fast'][w]['median'] / 1e6:.2f} | "
                f"{busy['baked'][w]['median'] / 1e6:.2f} | {paper_s} | >= {TARGET / 1e6:g} M |")
        b, me = rr["bake"], rr["mesh"]
        bakes.append(f"| {name} | {b['resolution']}^3 | {b['seconds']:.1f} s | {b['grid_bytes'] / 1e6:.0f} MB | "
                     f"{b['dev_mean_m'] * 1e3:.3f} / {b['dev_p99_m'] * 1e3:.3f} / {b['dev_max_m'] * 1e3:.2f} mm | "
                     f"{me['fast']['median_s']:.2f} s | {me['baked']['median_s']:.2f} s | {me['oracle']['median_s']:.2f} s | "
                     f"<= {MESH_TARGET_S:g} s |")
    if bakes:
        lines += ["", "Baked: every part's network tabulated on a grid in its own frame (`LearnedSelfModel.bake()`), "
                  "queries read by trilinear interpolation. Its departure from the networks is measured at held-out "
                  "poses' cloud points moved by N(0, 1 cm):\n",
                  f"| Robot | Grid | Bake time | Grids | abs(baked - network) near the body: mean / p99 / max | "
                  f"Mesh at {r.get('mesh_resolution', MESH_RESOLUTION)}^3 (home pose), fast | Mesh, baked | Mesh, oracle | Target |",
                  "|---|---|---|---|---|---|---|---|---|", *bakes]
    tk = r.get("tasks", {})
    if "fast" in tk:
        lines += ["", f"wx200 tasks through the networks, the baked grids and the exact oracle: the same {tk['n']} seeded tasks of "
                  "each kind, one model after the other (touch-any: the joint-space descent; avoid: RRTConnect, the "
                  "min rule, 2 cm margin; collision-free in the true geometry):\n",
                  "| Model | touch-any error (mean) | within 5 mm | touch-any s a task (mean / median) | avoid proposed | "
                  "avoid collision-free | avoid s a plan (mean / median / p95) |",
                  "|---|---|---|---|---|---|---|"]
        for name in ("fast", "baked", "oracle"):
            t, a = tk[name]["touch_any"], tk[name]["avoid"]
            lines.append(f"| {name} | {t['error_mean_m'] * 1e3:.2f} mm | {t['within_5mm']}/{tk['n']} | "
                         f"{t['seconds_mean'] * 1e3:.0f} / {t['seconds_median'] * 1e3:.0f} ms | {a['proposed']}/{tk['n']} | "
                         f"{a['collision_free']}/{a['proposed']} | {a['seconds_mean']:.3f} / {a['seconds_median']:.3f} / "
                         f"{a['seconds_p95']:.3f} s |")
        lines.append("\nTargets (issue 13): touch-any <= 30 ms a task at today's accuracy; avoid median <= 0.15 s, p95 <= 0.5 s, "
                     "100% collision-free.")
    if missing:
        lines.append(f"\nNot timed (no finished run in the work folder): {'; '.join(missing)}.")
    return "\n".join(lines) + "\n"
