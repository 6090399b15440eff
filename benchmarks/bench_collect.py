"""Collect: speed, size, accuracy and coverage of the simulated depth rig (issue "Collect")."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _surface_stats(robot, sim, n_poses: int, seed: int = 0) -> dict:
    import trimesh
    from scipy.spatial import cKDTree

    from selfmodel.collect.fusion import angle_deg

    dists, angs, cover = [], [], []
    rng = np.random.default_rng(seed)
    for i in range(n_poses):
        obs = sim.sample_and_observe(10_000 + i)
        mesh = robot.posed_mesh(obs.q_rad)
        _, d, tri = trimesh.proximity.closest_point(mesh, obs.points_m)
        dists.append(d)
        angs.append(angle_deg(obs.normals, mesh.face_normals[tri]))
        surf, _ = trimesh.sample.sample_surface(mesh, 50_000, seed=int(rng.integers(1 << 31)))
        dd, _ = cKDTree(obs.points_m).query(surf)
        cover.append(float(np.mean(dd < 0.002)))
    d, a = np.concatenate(dists), np.concatenate(angs)
    return {
        "poses": n_poses,
        "median_mm": float(np.median(d) * 1e3),
        "p99_mm": float(np.percentile(d, 99) * 1e3),
        "normal_median_deg": float(np.median(a)),
        "normals_outward_share": float(np.mean(a < 90)),
        "coverage_2mm": float(np.mean(cover)),
    }


def _rate(robot, rig, out: Path, n: int, workers: int) -> float:
    from selfmodel.data.collect_job import collect_dataset

    t = time.perf_counter()
    collect_dataset(out, robot, n, rig=rig, workers=workers, overwrite=out.exists(), progress=False, shard_size=25)
    return n / (time.perf_counter() - t)


def _ray_rate(robot, rig, out: Path, n: int, workers: int, same_as: Path) -> dict:
    """Poses per second on a local Ray instance with ``workers`` CPUs (its start-up counted and
    reported apart), and whether its files equal those of the local workers for the same seed."""
    import hashlib

    from selfmodel.data.collect_job import collect_dataset
    from selfmodel.data.collect_ray import RayBackend

    t0 = time.perf_counter()
    with RayBackend("local", workers) as backend:
        start_s = time.perf_counter() - t0
        t = time.perf_counter()
        collect_dataset(out, robot, n, rig=rig, workers=workers, backend=backend, overwrite=out.exists(),
                        progress=False, shard_size=25)
        secs = time.perf_counter() - t

    def digests(root: Path) -> dict:  # every shard's arrays (write_shard writes .npy files)
        return {str(f.relative_to(root)): hashlib.sha256(f.read_bytes()).hexdigest() for f in sorted(root.rglob("*.npy"))}

    a, b = digests(out), digests(same_as)
    return {"poses_per_s": n / secs, "poses_per_s_with_start": n / (secs + start_s), "start_s": start_s,
            "files": len(a), "same_files_as_local": bool(a) and a == b}


def run(quick: bool, work: Path) -> dict:
    from selfmodel.collect import RigConfig, Simulator
    from selfmodel.data import Dataset
    from selfmodel.data.collect_job import collect_dataset, rig_for
    from selfmodel.robots import load_robot

    res: dict = {}
    wx = load_robot("wx200")
    rig = rig_for(wx)
    n_rate = 100 if quick else 400
    res["rate"] = {
        "poses": n_rate,
        "workers_1_poses_per_s": _rate(wx, rig, work / "collect-rate-1", n_rate, 1),
        "workers_2_poses_per_s": _rate(wx, rig, work / "collect-rate-2", n_rate, 2),
    }
    res["rate"]["ray_2"] = _ray_rate(wx, rig, work / "collect-rate-ray-2", n_rate, 2, work / "collect-rate-2")
    n_acc = 8 if quick else 30
    res["accuracy"] = {}
    for noise in (False, True):
        r = rig_for(wx, noise=noise)
        res["accuracy"]["wx200_noise" if noise else "wx200"] = _surface_stats(wx, Simulator(wx, r, wx.scene_bounds(), 0), n_acc)
    kuka = load_robot("kuka_iiwa")
    res["accuracy"]["kuka_iiwa"] = _surface_stats(kuka, Simulator(kuka, rig_for(kuka), kuka.scene_bounds(), 0), max(4, n_acc // 3))
    n_big = 1000 if quick else 10_000
    out = work / ("wx200-1k" if quick else "wx200-10k")
    t = time.perf_counter()
    ds = collect_dataset(out, wx, n_big, rig=rig, workers=2, overwrite=out.exists(), progress=True)
    secs = time.perf_counter() - t
    s = ds.summary()
    res["big"] = {"poses": n_big, "workers": 2, "seconds": secs, "bytes_on_disk": s["bytes_on_disk"],
                  "bytes_per_pose": s["bytes_per_pose"], "points_per_pose": s["points_per_pose"], "path": str(out)}
    assert len(Dataset(out)) == n_big
    return res


def render(r: dict) -> str:
    rate, acc, big = r["rate"], r["accuracy"], r["big"]
    per_pose_1 = 1.0 / rate["workers_1_poses_per_s"]
    gb = big["bytes_on_disk"] / 1e9
    n = big["poses"]
    lines = [
        "## Collect (wx200, the paper's five-camera rig, 640 x 480, PyBullet TinyRenderer)\n",
        "| Figure | selfmodel | Paper / target |",
        "|---|---|---|",
        f"| Poses per second, 1 worker ({rate['poses']} poses) | {rate['workers_1_poses_per_s']:.1f} ({per_pose_1 * 1e3:.0f} ms per pose) | < 1 s per pose |",
        f"| Poses per second, 2 workers | {rate['workers_2_poses_per_s']:.1f} | — |",
    ]
    if "ray_2" in rate:
        ray = rate["ray_2"]
        same = ("the same files as the 2 local workers" if ray["same_files_as_local"]
                else "**files differ from the 2 local workers'**")
        lines.append(
            f"| Poses per second, Ray, local instance with 2 CPUs ({same}, {ray['files']} files) | "
            f"{ray['poses_per_s']:.1f} ({ray['poses_per_s_with_start']:.1f} with Ray's start, {ray['start_s']:.1f} s) | — |"
        )
    lines += [
        f"| {n:,} wx200 poses, 2 workers | {big['seconds'] / 60:.1f} min | <= 15 min (target) |",
        f"| Size of {n:,} poses ({big['points_per_pose']} points each) | {gb:.2f} GB ({big['bytes_per_pose'] / 1e3:.0f} kB per pose) | <= 2 GB for 10,000 (target) |",
    ]
    for key, label in (("wx200", "wx200, noise off"), ("wx200_noise", "wx200, sensor noise on"), ("kuka_iiwa", "kuka_iiwa, noise off")):
        a = acc[key]
        target = "median < 1 mm, p99 < 3 mm (target)" if "noise" not in key else "— (D435-like noise)"
        lines.append(
            f"| Point-to-true-surface error, {label} ({a['poses']} poses) | median {a['median_mm']:.3f} mm, p99 {a['p99_mm']:.2f} mm | {target} |"
        )
    for key, label in (("wx200", "wx200, noise off"), ("wx200_noise", "wx200, noise on"), ("kuka_iiwa", "kuka_iiwa")):
        a = acc[key]
        lines.append(
            f"| Coverage (share of the true surface within 2 mm of an observed point), {label} | {a['coverage_2mm'] * 100:.1f}% | — |"
        )
    for key, label in (("wx200", "wx200, noise off"), ("wx200_noise", "wx200, noise on")):
        a = acc[key]
        lines.append(
            f"| Normals: median angle to the true face normal, {label} | {a['normal_median_deg']:.2f} deg ({a['normals_outward_share'] * 100:.1f}% outward) | — |"
        )
    lines.append("")
    lines.append(
        "Coverage counts the whole true surface, including faces no camera can see (the underside of the base, "
        "faces hidden by other links); the paper fused its views into a TSDF at 5 mm. Errors are measured against "
        "the exact posed visual mesh with trimesh (an independent path); the residual p99 without noise comes from "
        "TinyRenderer's coarse tessellation of cylinders.\n"
    )
    return "\n".join(lines)
