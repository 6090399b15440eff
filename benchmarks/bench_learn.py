"""Learn: the fast model against the paper replica on the same data and budget (issue "Learn")."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def one_thread() -> None:
    """Score on one torch thread: the mesh and query times are figures of one core, and a second
    thread beside another busy process makes them 5-25 times slower (measured on the same xarm6
    weights and host: mesh 4.2 s and 0.15 M queries/s with two threads and the other core busy,
    against 0.47 s and 2.8 M on one thread)."""
    import torch

    torch.set_num_threads(1)


def _query_rate(model, n: int = 200_000, repeats: int = 5) -> float:
    """SDF queries per second at one pose, ``n`` uniform points: the median of ``repeats`` timed
    calls (a single timing on a shared VM varies by up to 1.5x; the Queries stage times every
    model in the same rounds, beside the oracle)."""
    import torch

    lo, hi = model.bounds_m
    p = torch.as_tensor(np.random.default_rng(0).uniform(lo, hi, (1, n, 3)), dtype=torch.float32)
    q = torch.zeros(1, model.dof)
    times = []
    with torch.no_grad():
        model.sdf(p, q)
        for _ in range(repeats):
            t = time.perf_counter()
            model.sdf(p, q)
            times.append(time.perf_counter() - t)
    return n / float(np.median(times))


def _train_one(data: str, out: str, preset: str, minutes: float, snapshot_s: float) -> None:
    from selfmodel.train import preset_config, train

    cfg = preset_config(preset, minutes=minutes, threads=1, snapshot_every_s=snapshot_s)
    train(data, out, cfg, overwrite=Path(out).exists(), progress=False)


def _snapshot_curve(run: Path, data: Path, poses: int) -> list[dict]:
    """Chamfer-L1 to the true mesh of every weight snapshot, on the first test poses."""
    import trimesh

    from selfmodel.data import Dataset
    from selfmodel.query.evaluate import chamfer_l1
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.query.meshing import model_mesh
    from selfmodel.train.checkpoint import load_tensors
    from selfmodel.errors import SelfModelError

    ds = Dataset(data)
    model = LearnedSelfModel.load(run)
    test = [int(i) for i in model.record.split["test"][:poses]]
    rows = []
    for snap in sorted((run / "snapshots").glob("weights-*s.safetensors")):
        model.net.load_state_dict(load_tensors(snap))
        vals = []
        for i in test:
            q = ds[i].joints_rad
            true = np.asarray(trimesh.sample.sample_surface(ds.robot.posed_mesh(q), 30_000, seed=1)[0])
            try:
                mesh = model_mesh(model, q, 128)
                pred = np.asarray(trimesh.sample.sample_surface(mesh, 30_000, seed=2)[0])
                vals.append(chamfer_l1(pred, true)[0])
            except SelfModelError:  # no surface yet
                vals.append(float("nan"))
        rows.append({"minutes": int(snap.stem.split("-")[1][:-1]) / 60, "chamfer_true_mm": float(np.nanmean(vals)) * 1e3})
    return rows


def true_chain(robot) -> tuple[np.ndarray, np.ndarray]:
    """The URDF's joint axes (dof, 3) and a point on each (dof, 3), world frame at q = 0, from
    PyBullet (ground truth for scoring the learned chain only)."""
    import pybullet as pb

    robot.set_joints(np.zeros(robot.dof))
    axes, points = {}, {}
    for i in range(pb.getNumJoints(robot.body_id, physicsClientId=robot.client_id)):
        info = pb.getJointInfo(robot.body_id, i, physicsClientId=robot.client_id)
        name = info[1].decode()
        if name in robot.joint_names:
            ls = pb.getLinkState(robot.body_id, i, computeForwardKinematics=True, physicsClientId=robot.client_id)
            R = np.array(pb.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
            axes[name], points[name] = R @ np.asarray(info[13]), np.asarray(ls[4])
    return np.array([axes[n] for n in robot.joint_names]), np.array([points[n] for n in robot.joint_names])


def chain_errors(axes, points_m, true_axes, true_points_m) -> dict:
    """Per joint: angle (deg) between the axis lines and distance (mm) from the true joint
    origin to the estimated line."""
    a = np.asarray(axes, float)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    cos = np.abs(np.sum(a * true_axes, 1)).clip(0, 1)
    v = true_points_m - np.asarray(points_m, float)
    dist = np.linalg.norm(v - a * np.sum(v * a, 1, keepdims=True), axis=1)
    return {"axis_deg": np.degrees(np.arccos(cos)).round(2).tolist(), "line_mm": (dist * 1e3).round(1).tolist()}


def chain_report(run_dir: Path) -> dict | None:
    """The fast run's chain, estimated before training and learned, against the URDF's."""
    import torch

    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.robots import load_robot, spec_from_record

    rec = json.loads((run_dir / "run.json").read_text())
    est = rec.get("chain_init") or None
    model = LearnedSelfModel.load(run_dir)
    chain = getattr(model.net, "chain", None)
    if not est or "axes" not in est or chain is None:
        return None
    robot = load_robot(spec_from_record(rec["robot"]))
    try:
        ta, tp = true_chain(robot)
    finally:
        robot.close()
    with torch.no_grad():
        la = chain.axis.detach().cpu().numpy().astype(np.float64)
        lp = model.normalizer.points_to_world(chain.point.detach().cpu().numpy().astype(np.float64))
    return {"estimate": chain_errors(est["axes"], est["points_m"], ta, tp), "learned": chain_errors(la, lp, ta, tp)}


def unseen_split(run_dir: Path, data: Path, samples: int = 50_000, resolution: int = 256) -> dict:
    """On the first test pose: the share of the true surface farther than 1 cm from that pose's
    observed cloud, and the mean distance (m) from those samples, and from the others, to the
    belief mesh (where a belief error comes from: surfaces the cameras saw, or not)."""
    import trimesh
    from scipy.spatial import cKDTree

    from selfmodel.data import Dataset
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.query.meshing import model_mesh

    ds = Dataset(data)
    model = LearnedSelfModel.load(run_dir)
    i = int(model.record.split["test"][0])
    obs = ds[i]
    true = np.asarray(trimesh.sample.sample_surface(ds.robot.posed_mesh(obs.joints_rad), samples, seed=1)[0])
    pred = np.asarray(trimesh.sample.sample_surface(model_mesh(model, obs.joints_rad, resolution), samples, seed=2)[0])
    to_belief = cKDTree(pred).query(true)[0]
    unseen = cKDTree(obs.points_m).query(true)[0] > 0.01
    return {"pose": i, "unseen_fraction": float(unseen.mean()), "unseen_to_belief_m": float(to_belief[unseen].mean()),
            "seen_to_belief_m": float(to_belief[~unseen].mean())}


def _robot(work: Path, data: Path, minutes: float, n_eval: int, snapshot_s: float, tag: str) -> dict:
    """Train fast and paper side by side (two processes, one thread each), then evaluate."""
    from _procs import run_side_by_side

    from selfmodel.query.evaluate import EvalConfig, evaluate
    from selfmodel.query.learned import LearnedSelfModel

    outs = {p: work / f"learn-{tag}{p}" for p in ("fast", "paper")}
    t = time.perf_counter()
    codes = run_side_by_side([(_train_one, (str(data), str(outs[p]), p, minutes, snapshot_s)) for p in outs])
    for code in codes:
        if code != 0:
            raise SystemExit(f"training failed (exit {code})")
    wall = time.perf_counter() - t
    res = {"dataset": str(data), "minutes": minutes, "eval_poses": n_eval, "train_wall_s": wall, "presets": {}}
    one_thread()
    for preset, out in outs.items():
        ev = evaluate(out, data, EvalConfig(poses=n_eval), progress=True)
        model = LearnedSelfModel.load(out)
        res["presets"][preset] = {
            "summary": ev["summary"],
            "train_status": json.loads((out / "run.json").read_text())["status"],
            "chain_init_s": json.loads((out / "run.json").read_text()).get("chain_init", {}).get("seconds"),
            "params": sum(p.numel() for p in model.net.parameters()),
            "weights_bytes": (out / "weights.safetensors").stat().st_size,
            "queries_per_s": _query_rate(model),
            "curve": _snapshot_curve(out, data, 3),
        }
        if preset == "fast":
            res["presets"][preset]["chain_vs_urdf"] = chain_report(out)
            res["presets"][preset]["unseen_split"] = unseen_split(out, data)
    return res


def run(quick: bool, work: Path) -> dict:
    data = work / ("wx200-1k" if quick else "wx200-10k")
    if not (data / "dataset.json").exists():
        raise SystemExit(f"bench_learn needs the dataset of bench_collect at {data}: run the collect stage first")
    minutes = 2.0 if quick else 15.0
    return _robot(work, data, minutes, 5 if quick else 10, 30.0 if quick else 180.0, "")


KUKA_MINUTES = 15.0
"""Training budget on kuka_iiwa: the wx200's 15 min, so that the two robots compare like for like."""


def run_kuka(quick: bool, work: Path) -> dict:
    """The same on kuka_iiwa (7 DoF), on a dataset collected here."""
    from selfmodel.data.collect_job import collect_dataset, rig_for
    from selfmodel.robots import load_robot

    kuka = load_robot("kuka_iiwa")
    kdata = work / ("kuka-300" if quick else "kuka-2k")
    t = time.perf_counter()
    collect_dataset(kdata, kuka, 300 if quick else 2000, rig=rig_for(kuka), workers=2,
                    resume=(kdata / "dataset.json").exists(), progress=True)
    kuka.close()
    res = _robot(work, kdata, 2.0 if quick else KUKA_MINUTES, 3, 30.0 if quick else 120.0, "kuka-")
    res["collect_s"] = time.perf_counter() - t
    return res


def _render_robot(name: str, r: dict) -> list[str]:
    P = r["presets"]
    f, p = P["fast"]["summary"], P["paper"]["summary"]

    def mm(s, k):
        return f"{s[k]['mean'] * 1e3:.1f} +- {s[k]['std'] * 1e3:.1f}"

    ratio = p["chamfer_true"]["mean"] / f["chamfer_true"]["mean"]
    fs, ps = P["fast"]["train_status"], P["paper"]["train_status"]
    # surface figures measured on every link face (the earlier definition) or on the true body's outer surface
    surf = ("true outer surface" if "chamfer_outer" in f
            else "true surface (every link face, faces inside the body included: an earlier definition)")
    lines = [
        f"### {name} ({Path(r['dataset']).name}, {r['minutes']:g} min of training each, side by side on one core each, "
        f"{r['eval_poses']} test poses)\n",
        "| Figure | fast | paper replica | Paper / target |",
        "|---|---|---|---|",
        f"| Chamfer-L1 to the true mesh (mm) | {mm(f, 'chamfer_true')} | {mm(p, 'chamfer_true')} | fast <= 3 mm; paper/fast >= 5 (measured ratio {ratio:.1f}) |",
        f"| Chamfer-L1 to the observed cloud (mm) | {mm(f, 'chamfer_obs')} | {mm(p, 'chamfer_obs')} | paper: about 1% of the workspace (real robot) |",
        f"| Nearest-neighbour baseline, to the true mesh (mm) | {mm(f, 'nn_chamfer_true')} | (same poses) | paper's baseline |",
        f"| Random baseline, to the true mesh (mm) | {mm(f, 'random_chamfer_true')} | (same poses) | paper's baseline |",
        f"| SDF error vs oracle, within 1 cm (mm) | {mm(f, 'sdf_mae_near')} | {mm(p, 'sdf_mae_near')} | oracle: 0 |",
        f"| SDF error vs oracle, 1-5 cm (mm) | {mm(f, 'sdf_mae_mid')} | {mm(p, 'sdf_mae_mid')} | oracle: 0 |",
        f"| Occupancy IoU | {f['iou']['mean']:.3f} | {p['iou']['mean']:.3f} | oracle: 1 |",
        *([f"| Mean / p95 of |belief SDF| on the {surf} above the floor (mm, no meshing) | "
           f"{f['surface_abs_sdf']['mean'] * 1e3:.2f} / {f['surface_abs_sdf_p95']['mean'] * 1e3:.1f} | "
           f"{p['surface_abs_sdf']['mean'] * 1e3:.2f} / {p['surface_abs_sdf_p95']['mean'] * 1e3:.1f} | oracle: 0 |",
           f"| {surf[0].upper() + surf[1:]} > 5 mm from the belief | {f['surface_far_share']['mean'] * 100:.1f}% | "
           f"{p['surface_far_share']['mean'] * 100:.1f}% | <= 2% wx200, <= 5% kuka (target) |",
           f"| Unseen by the pose (> 1 cm from its cloud): share; |belief SDF| unseen / seen (mm) | "
           f"{f['unseen_share']['mean'] * 100:.0f}%; {f['unseen_abs_sdf']['mean'] * 1e3:.1f} / {f['seen_abs_sdf']['mean'] * 1e3:.1f} | "
           f"{p['unseen_abs_sdf']['mean'] * 1e3:.1f} / {p['seen_abs_sdf']['mean'] * 1e3:.1f} | kuka unseen <= 6 mm (target) |"]
          if "surface_abs_sdf" in f else []),
        *([f"| Error bound coverage, all (seen / unseen); mean bound (mm) | {f['bound_coverage']['mean'] * 100:.1f}% "
           f"({f['bound_coverage_seen']['mean'] * 100:.1f}% / {f['bound_coverage_unseen']['mean'] * 100:.1f}%); "
           f"{f['bound_mean']['mean'] * 1e3:.1f} | no bound | >= 95% (target) |"] if "bound_coverage" in f else []),
        f"| Belief mesh time per pose (s, 256^3-equivalent) | {f['mesh_seconds']['mean']:.2f} | {p['mesh_seconds']['mean']:.2f} | <= 1 s (target) |",
        f"| SDF queries per second (one pose, 200k uniform points) | {P['fast']['queries_per_s'] / 1e6:.2f} M | {P['paper']['queries_per_s'] / 1e6:.3f} M | >= 1 M for fast (target) |",
        f"| Parameters / weights file | {P['fast']['params']:,} / {P['fast']['weights_bytes'] / 1e6:.2f} MB | {P['paper']['params']:,} / {P['paper']['weights_bytes'] / 1e6:.2f} MB | paper: 1.1 MB; <= 1.1 MB (target) |",
        f"| Training steps in the budget | {fs['step']:,} | {ps['step']:,} | paper: 2,000 epochs, about a day on a GPU |",
        f"| Preparation before the budget (s) | {fs.get('prep_seconds', 0):.0f} (targets + chain estimate {P['fast'].get('chain_init_s') or 0:.0f}) | {ps.get('prep_seconds', 0):.0f} | — |",
        "",
    ]
    cv = P["fast"].get("chain_vs_urdf")
    if cv:
        lines += [
            "The fast model's kinematic chain against the URDF's (scored with the URDF; the model never sees it): "
            "per joint, the angle between the axes (deg) and the distance from the true joint origin to the axis line (mm).",
            "",
            "| joint | " + " | ".join(str(j + 1) for j in range(len(cv["estimate"]["axis_deg"]))) + " |",
            "|---|" + "---|" * len(cv["estimate"]["axis_deg"]),
            "| estimate before training, deg / mm | " + " | ".join(f"{a:.1f} / {d:.0f}" for a, d in zip(cv["estimate"]["axis_deg"], cv["estimate"]["line_mm"])) + " |",
            "| learned, deg / mm | " + " | ".join(f"{a:.2f} / {d:.1f}" for a, d in zip(cv["learned"]["axis_deg"], cv["learned"]["line_mm"])) + " |",
            "",
        ]
    us = P["fast"].get("unseen_split")
    if us:
        lines += [f"Where the fast model's error lies (test pose {us['pose']}, 256^3 belief): "
                  f"{us['unseen_fraction'] * 100:.0f}% of the true surface is > 1 cm from that pose's observed cloud; "
                  f"those samples are {us['unseen_to_belief_m'] * 1e3:.1f} mm from the belief on average, "
                  f"the observed ones {us['seen_to_belief_m'] * 1e3:.1f} mm.", ""]
    lines += [
        "Learning curve: Chamfer-L1 to the true mesh (mm) of weight snapshots, first 3 test poses, 128^3 meshes:",
        "",
        "| minutes | " + " | ".join(f"{c['minutes']:.1f}" for c in P["fast"]["curve"]) + " |",
        "|---|" + "---|" * len(P["fast"]["curve"]),
        "| fast | " + " | ".join(f"{c['chamfer_true_mm']:.1f}" for c in P["fast"]["curve"]) + " |",
        "| paper | " + " | ".join(f"{c['chamfer_true_mm']:.1f}" for c in P["paper"]["curve"]) + " |",
        "",
    ]
    if r.get("notes"):
        lines += ["Notes: " + "; ".join(r["notes"]) + ".", ""]
    return lines


def render(r: dict) -> str:
    lines = ["## Learn\n",
             "Both presets train on the same data for the same wall-clock budget, at the same time, one CPU core each.",
             "The fast model's budget excludes computing its training targets and its kinematic-chain estimate "
             "(reported beside it).\n"]
    lines += _render_robot("wx200 (4 DoF)", r)
    return "\n".join(lines)


def render_kuka(r: dict) -> str:
    lines = _render_robot("kuka_iiwa (7 DoF): how it scales with DoF", r)
    if r.get("conditions"):
        lines.insert(1, f"_Conditions: {r['conditions']}_\n")
    return "\n".join(lines)
