"""Learn: the fast model against the paper replica on the same data and budget (issue "Learn")."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np


def _query_rate(model, n: int = 200_000, repeats: int = 3) -> float:
    import torch

    lo, hi = model.bounds_m
    p = torch.as_tensor(np.random.default_rng(0).uniform(lo, hi, (1, n, 3)), dtype=torch.float32)
    q = torch.zeros(1, model.dof)
    with torch.no_grad():
        model.sdf(p, q)
        t = time.perf_counter()
        for _ in range(repeats):
            model.sdf(p, q)
    return n * repeats / (time.perf_counter() - t)


def _curve(run: Path) -> list[dict]:
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines() if l.strip()]
    return [{"minutes": r["seconds"] / 60, "val_surface_abs_mm": r["val_surface_abs_m"] * 1e3} for r in rows]


def run(quick: bool, work: Path) -> dict:
    from selfmodel.query.evaluate import EvalConfig, evaluate
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.train import preset_config, train

    data = work / ("wx200-1k" if quick else "wx200-10k")
    if not (data / "dataset.json").exists():
        raise SystemExit(f"bench_learn needs the dataset of bench_collect at {data}: run the collect stage first")
    minutes = 2.0 if quick else 15.0
    n_eval = 5 if quick else 10
    res: dict = {"dataset": str(data), "minutes": minutes, "eval_poses": n_eval, "presets": {}}
    for preset in ("fast", "paper"):
        out = work / f"learn-{preset}"
        t = time.perf_counter()
        train(data, out, preset_config(preset, minutes=minutes), overwrite=out.exists(), progress=True)
        wall = time.perf_counter() - t
        ev = evaluate(out, data, EvalConfig(poses=n_eval), progress=True)
        model = LearnedSelfModel.load(out)
        n_params = sum(p.numel() for p in model.net.parameters())
        res["presets"][preset] = {
            "summary": ev["summary"],
            "train_status": json.loads((out / "run.json").read_text())["status"],
            "train_wall_s": wall,
            "params": n_params,
            "weights_bytes": (out / "weights.safetensors").stat().st_size,
            "queries_per_s": _query_rate(model),
            "curve": _curve(out),
        }
    return res


def render(r: dict) -> str:
    P = r["presets"]
    f, p = P["fast"]["summary"], P["paper"]["summary"]

    def mm(s, k):
        return f"{s[k]['mean'] * 1e3:.1f} +- {s[k]['std'] * 1e3:.1f}"

    ratio = p["chamfer_true"]["mean"] / f["chamfer_true"]["mean"]
    lines = [
        f"## Learn (wx200, {Path(r['dataset']).name}, {r['minutes']:g} min of training each, {r['eval_poses']} test poses)\n",
        "| Figure | fast | paper replica | Paper / target |",
        "|---|---|---|---|",
        f"| Chamfer-L1 to the true mesh (mm) | {mm(f, 'chamfer_true')} | {mm(p, 'chamfer_true')} | fast <= 3 mm; paper/fast >= 5 (measured ratio {ratio:.2f}) |",
        f"| Chamfer-L1 to the observed cloud (mm) | {mm(f, 'chamfer_obs')} | {mm(p, 'chamfer_obs')} | paper: about 1% of the workspace (real robot) |",
        f"| Nearest-neighbour baseline, to the true mesh (mm) | {mm(f, 'nn_chamfer_true')} | (same poses) | — |",
        f"| Random baseline, to the true mesh (mm) | {mm(f, 'random_chamfer_true')} | (same poses) | — |",
        f"| SDF error vs oracle, within 1 cm (mm) | {mm(f, 'sdf_mae_near')} | {mm(p, 'sdf_mae_near')} | — |",
        f"| SDF error vs oracle, 1-5 cm (mm) | {mm(f, 'sdf_mae_mid')} | {mm(p, 'sdf_mae_mid')} | — |",
        f"| Occupancy IoU | {f['iou']['mean']:.3f} | {p['iou']['mean']:.3f} | — |",
        f"| Belief mesh time per pose (s, 256^3-equivalent) | {f['mesh_seconds']['mean']:.2f} | {p['mesh_seconds']['mean']:.2f} | <= 1 s (target); paper: 2.4 s for the test set on a GPU |",
        f"| SDF queries per second | {P['fast']['queries_per_s'] / 1e6:.2f} M | {P['paper']['queries_per_s'] / 1e6:.3f} M | >= 1 M for fast (target) |",
        f"| Parameters / weights file | {P['fast']['params']:,} / {P['fast']['weights_bytes'] / 1e6:.2f} MB | {P['paper']['params']:,} / {P['paper']['weights_bytes'] / 1e6:.2f} MB | paper: 1.1 MB; <= 1.1 MB (target) |",
        f"| Training steps in the budget | {P['fast']['train_status']['step']:,} | {P['paper']['train_status']['step']:,} | paper: 2,000 epochs, about a day on a GPU |",
        "",
        "Learning curve (mean |SDF| at observed validation points, mm):",
        "",
        "| minutes | " + " | ".join(f"{c['minutes']:.1f}" for c in P["fast"]["curve"]) + " |",
        "|---|" + "---|" * len(P["fast"]["curve"]),
        "| fast | " + " | ".join(f"{c['val_surface_abs_mm']:.2f}" for c in P["fast"]["curve"]) + " |",
        "",
        "| minutes | " + " | ".join(f"{c['minutes']:.1f}" for c in P["paper"]["curve"]) + " |",
        "|---|" + "---|" * len(P["paper"]["curve"]),
        "| paper | " + " | ".join(f"{c['val_surface_abs_mm']:.2f}" for c in P["paper"]["curve"]) + " |",
        "",
    ]
    return "\n".join(lines)
