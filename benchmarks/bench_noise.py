"""Noise: the fast model on clean and on realistically noisy depth, side by side (issue "Ready
for a real arm").

Datasets of the built-in wx200 from the same seed: clean; with the D435-like sensor model
(`collect --noise`: depth noise growing with distance, a calibration error per camera, grazing
dropout); and noisy with the joints read 30 ms before each depth frame while the arm moves.
The fast preset trains on each for the same budget, two at a time on one core each; its
belief is scored against the TRUE mesh (never the noisy cloud). Beside it: the same training
with its targets made in the cameras' nominal frame (the registration applied to the query
points only: the previous version), the nearest-neighbour baseline, and the exact oracle meshed the same way (the
floor of Chamfer-L1 at 256^3). The learned camera corrections are scored against the
simulated calibration errors (mean over the cameras removed: a common error of all cameras
cannot be told from the robot standing elsewhere).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

VARIANTS = {
    # name: (dataset key, training overrides: preset_config's, a dict for a nested setting)
    "clean": ("clean", {}),
    "noisy": ("noisy", {}),
    "noisy, nominal-frame targets": ("noisy", {"fast": {"registered_targets": False}}),
    "noisy + 30 ms joint lag": ("lag", {}),
}
LAG_S = 0.03


def _train(data: str, out: str, minutes: float, over: dict) -> None:
    from selfmodel.train import preset_config, train

    cfg = preset_config("fast", minutes=minutes, threads=1, **over)
    train(data, out, cfg, overwrite=Path(out).exists(), progress=False)


def _finished(run: Path, minutes: float) -> bool:
    """A run of this stage that already trained for the budget (a re-run of the stage goes on
    from it instead of training again)."""
    f = run / "run.json"
    if not f.exists():
        return False
    from selfmodel.train import train_config_from_dict

    rec = json.loads(f.read_text())
    tc = train_config_from_dict(rec.get("train_config", {}))
    return bool(rec.get("status", {}).get("done")) and tc.minutes == minutes and tc.steps is None


def _noise_cell(V: dict):
    """The run's estimated depth noise and the free-space margin of its targets (run.json's
    ``depth_noise``; runs before 2026-12-21 recorded no margin: a fixed 15 mm)."""

    def cell(n: str) -> str:
        dn = V[n].get("depth_noise") or {}
        if "estimated_m" not in dn:
            return "—"
        m = dn.get("free_margin_m")
        return f"{dn['estimated_m'] * 1e3:.1f} / " + (f"{m * 1e3:.1f}" if m is not None else "15 (fixed)")

    return cell


def _datasets(work: Path, poses: int) -> dict[str, Path]:
    from selfmodel.data.collect_job import collect_dataset, rig_for
    from selfmodel.robots import load_robot

    robot = load_robot("wx200")
    out = {}
    for key, noise, lag in (("clean", False, None), ("noisy", True, None), ("lag", True, LAG_S)):
        d = work / f"noise-wx200-{poses}-{key}"
        collect_dataset(d, robot, poses, rig=rig_for(robot, None, noise, None, lag), workers=2, seed=0,
                        resume=(d / "dataset.json").exists(), progress=True)
        out[key] = d
    robot.close()
    return out


def _camera_report(run: Path, data: Path) -> dict | None:
    """Learned camera corrections against the simulated calibration errors (ground truth)."""
    from selfmodel.collect.rig import RigConfig
    from selfmodel.collect.simulator import Simulator
    from selfmodel.data import Dataset
    from selfmodel.train.calibration import calibration_errors, simulated_errors

    rec = json.loads((run / "run.json").read_text())
    if "camera_calibration" not in rec:
        return None
    ds = Dataset(data)
    sim = Simulator(ds.robot, RigConfig.from_dict(ds.manifest["rig"]), ds.bounds_m, seed=int(ds.manifest["seed"]))
    est = rec["camera_calibration"]
    truth = simulated_errors(sim.T_nominal, sim.T_true, est[0]["pivot_m"])
    return calibration_errors(est, truth)


def run(quick: bool, work: Path) -> dict:
    if quick:  # `make bench-quick` stays within its 10 minutes
        return {"skipped": "not measured by the quick benchmark; `make bench` measures it"}
    return measure(work)


def measure(work: Path, poses: int = 2000, minutes: float = 15.0, n_eval: int = 10) -> dict:
    from _procs import run_side_by_side

    from selfmodel.query.evaluate import EvalConfig, evaluate

    t0 = time.perf_counter()
    data = _datasets(work, poses)
    collect_s = time.perf_counter() - t0
    outs = {name: work / f"noise-{name.replace(' ', '_').replace(',', '').replace('+', 'plus')}" for name in VARIANTS}
    names = list(VARIANTS)
    todo = [n for n in names if not _finished(outs[n], minutes)]
    for k in range(0, len(todo), 2):  # two at a time, one core each
        codes = run_side_by_side([(_train, (str(data[VARIANTS[n][0]]), str(outs[n]), minutes, VARIANTS[n][1]))
                                  for n in todo[k : k + 2]])
        for code in codes:
            if code != 0:
                raise SystemExit(f"training failed (exit {code})")
    res = {"poses": poses, "minutes": minutes, "eval_poses": n_eval, "collect_s": collect_s, "variants": {}}
    for n in names:
        d = data[VARIANTS[n][0]]
        from selfmodel.train.evidence import GAP_KIND_CURRENT
        if (json.loads((outs[n] / "run.json").read_text()).get("bound") or {}).get("gap") != GAP_KIND_CURRENT:
            from selfmodel.train.loop import rebuild_evidence

            rebuild_evidence(outs[n], data=d)  # a run whose bound was made by an earlier version
        ev = evaluate(outs[n], d, EvalConfig(poses=n_eval), progress=True)
        rec = json.loads((outs[n] / "run.json").read_text())
        res["variants"][n] = {"dataset": str(d), "overrides": VARIANTS[n][1], "summary": ev["summary"],
                              "train_status": rec["status"], "bound": rec.get("bound"),
                              "depth_noise": rec.get("depth_noise"), "cameras": _camera_report(outs[n], d)}
    from selfmodel.data import Dataset
    from selfmodel.query.evaluate import oracle_reference

    test = [int(i) for i in json.loads((outs["clean"] / "run.json").read_text())["split"]["test"][:n_eval]]
    res["oracle"] = oracle_reference(Dataset(data["clean"]), test)  # the exact oracle on the same metrics and poses
    return res


def render(r: dict) -> str:
    if "skipped" in r:
        return f"## Noise\n\n{r['skipped']}.\n"
    V = r["variants"]
    names = list(V)

    def cell(n, k, scale=1e3, fmt="{:.1f}"):
        s = V[n]["summary"].get(k)
        return "—" if s is None else fmt.format(s["mean"] * scale)

    def pct(n, k):
        return cell(n, k, 100, "{:.1f}%")

    O = r.get("oracle") or {}

    def ref(k, scale=1e3, fmt="{:.2f}"):
        return "—" if k not in O else fmt.format(O[k] * scale)

    rows = [
        ("Chamfer-L1 to the true mesh, every link face, 256^3 (mm)", lambda n: cell(n, "chamfer_true", fmt="{:.2f}"),
         f"exact oracle meshed the same way: {ref('chamfer_true')} (faces inside the body count)"),
        ("Chamfer-L1 to the true body's outer surface, 256^3 (mm)", lambda n: cell(n, "chamfer_outer", fmt="{:.2f}"),
         f"<= 3 mm on noisy data (target); exact oracle meshed the same way: {ref('chamfer_outer')}"),
        ("Belief surface to the true mesh (mm, mean)", lambda n: cell(n, "accuracy_true", fmt="{:.2f}"),
         f"ghost surfaces raise it; oracle {ref('accuracy_true')}"),
        ("Occupancy IoU", lambda n: cell(n, "iou", 1, "{:.3f}"), ">= 0.9 (target); oracle 1"),
        ("Mean |belief SDF| on the true outer surface (mm)", lambda n: cell(n, "surface_abs_sdf", fmt="{:.2f}"),
         f"oracle {ref('surface_abs_sdf')}"),
        ("p95 of it (mm)", lambda n: cell(n, "surface_abs_sdf_p95", fmt="{:.1f}"),
         f"<= 3 mm on wx200 (target, clean); oracle {ref('surface_abs_sdf_p95', fmt='{:.1f}')}"),
        ("True outer surface > 5 mm from the belief", lambda n: pct(n, "surface_far_share"),
         f"<= 2% on wx200 (target, clean); oracle {ref('surface_far_share', 100, '{:.1f}%')}"),
        ("The same without the faces in slots narrower than ~7 mm (no camera looks in; share of the surface in slots)",
         lambda n: f"{pct(n, 'open_far_share')} ({pct(n, 'slot_share')})",
         f"oracle {ref('open_far_share', 100, '{:.1f}%')}"),
        ("p95 of |belief SDF| on the open surface (mm)", lambda n: cell(n, "open_abs_sdf_p95", fmt="{:.1f}"), "—"),
        ("True outer surface unseen by the pose (> 1 cm from its cloud)", lambda n: pct(n, "unseen_share"), "—"),
        ("|belief SDF| there / on the seen surface (mm)",
         lambda n: f"{cell(n, 'unseen_abs_sdf')} / {cell(n, 'seen_abs_sdf')}",
         f"oracle {ref('unseen_abs_sdf')} / {ref('seen_abs_sdf')}"),
        ("SDF error vs oracle within 1 cm / 1-5 cm (mm)",
         lambda n: f"{cell(n, 'sdf_mae_near')} / {cell(n, 'sdf_mae_mid')}", "oracle 0"),
        ("Error bound coverage (seen / unseen surface)",
         lambda n: f"{pct(n, 'bound_coverage')} ({pct(n, 'bound_coverage_seen')} / {pct(n, 'bound_coverage_unseen')})",
         ">= 95% (target)"),
        ("Error bound coverage outside / inside the true body; true distance >= predicted - bound, outside",
         lambda n: f"{pct(n, 'bound_coverage_outside')} / {pct(n, 'bound_coverage_inside')}; {pct(n, 'bound_safe_outside')}",
         "outside: what a planner asks about"),
        ("Mean bound (seen / unseen, mm)",
         lambda n: f"{cell(n, 'bound_mean')} ({cell(n, 'bound_mean_seen')} / {cell(n, 'bound_mean_unseen')})", "—"),
        ("Nearest-neighbour baseline, to the true mesh (mm)", lambda n: cell(n, "nn_chamfer_true", fmt="{:.1f}"), "paper's baseline"),
        ("Depth noise the fits estimate / free-space margin it sets (mm)", _noise_cell(V), "the margin: 3x the noise, >= 6 mm"),
        ("Training steps in the budget", lambda n: f"{V[n]['train_status']['step']:,}", "—"),
        ("Preparation before the budget (s)", lambda n: f"{V[n]['train_status'].get('prep_seconds', 0):.0f}", "—"),
    ]
    lines = [
        "## Noise\n",
        f"wx200, {r['poses']:,} poses per dataset (same seed), the fast preset trained {r['minutes']:g} min per dataset, "
        f"two at a time on one core each, scored on {r['eval_poses']} test poses against the TRUE mesh. "
        "'noisy' is `collect --noise` (D435-like depth noise 0.002 z^2, a 0.3 deg / 2 mm calibration error per camera, "
        f"grazing dropout 65-85 deg); the lag variant also reads the joints {LAG_S * 1e3:.0f} ms before each frame while "
        "the arm moves at up to 0.5 rad/s per joint. Every variant registers the cameras to each other before training; "
        "'nominal-frame targets': the same training with its targets made in the cameras' nominal frame and the "
        "registration applied only to the query points (the previous version; `--fast.no-registered-targets`). The true surface is the outer surface of the true body: "
        f"{ref('inner_face_share', 100, '{:.0f}%')} of the link meshes' area lies inside the body (faces under the turret, "
        "link ends inside the next link), which no camera sees and the exact oracle itself is centimetres from; the "
        "surface figures, the seen/unseen split and the SDF-error and bound points use the outer surface above the "
        "floor alone (the SDF-error and bound points also came from the base's underside, which rests on the floor, "
        "before 2026-12-20; `selfmodel.query.evaluate`, module docstring). The bound measures its gap at the query "
        "point and at the believed nearest surface point, and grows with the depth inside beyond 1 cm; since "
        "2026-12-20 it is calibrated per distance band and never below the gap (`selfmodel.train.evidence`). A face "
        "in a slot (another face within about 7 mm in front of it, `selfmodel.query.evaluate.slot_surface`) is one no "
        "camera looks into in any pose. Since 2026-12-21 a sample counts as seen through by a camera when it lies "
        "in front of the observed depth by 3x the depth noise the training measures (at least 6 mm), in 320-px "
        "z-buffers; before, by a fixed 15 mm in 160-px ones (`selfmodel.train.samples.free_margin`).\n",
        "| Figure | " + " | ".join(names) + " | Target / reference |",
        "|---|" + "---|" * len(names) + "---|",
    ]
    for title, f, ref in rows:
        esc = title.replace("|", "\\|")  # a bar inside a cell would split it
        lines.append(f"| {esc} | " + " | ".join(f(n) for n in names) + f" | {ref} |")
    lines.append("")
    for n in names:
        cams = V[n].get("cameras")
        if not cams:
            continue
        c = cams["cameras"]
        lines += [
            f"Camera self-calibration ({n}): each camera's simulated calibration error (its common part over the "
            "cameras removed: it cannot be told from the robot standing elsewhere) against what is left of it after "
            f"the learned correction: the displacement of the camera's points at the scene's centre, and at most "
            f"within {cams['radius_m']} m of it, and the rotation.",
            "",
            "| camera | " + " | ".join(str(i) for i in range(len(c))) + " |",
            "|---|" + "---|" * len(c),
            "| displacement at the centre (mm): simulated / left | " + " | ".join(f"{x['true_shift_mm']:.1f} / {x['shift_left_mm']:.1f}" for x in c) + " |",
            f"| within {cams['radius_m']} m, at most (mm): simulated / left | " + " | ".join(f"{x['true_shift_max_mm']:.1f} / {x['shift_left_max_mm']:.1f}" for x in c) + " |",
            "| rotation (deg): simulated / left | " + " | ".join(f"{x['true_rotation_deg']:.2f} / {x['rotation_left_deg']:.2f}" for x in c) + " |",
            "",
        ]
    return "\n".join(lines)
