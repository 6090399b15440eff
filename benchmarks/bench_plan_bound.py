"""Plan with the error bound: avoid the paper's cube with ``margin_m="bound"`` (the model's own
calibrated error bound plus a floor for the obstacle's point spacing) against the fixed 2 cm
margin, on the same seeded tasks, executed densely in the true geometry (issue "Ready for a
real arm", item 3). The model is the noise stage's fast run on noisy data, which carries its
evidence and bound; the two margins run side by side, one core each."""

from __future__ import annotations

import time
from pathlib import Path

RUNS = {"noisy data": "noise-noisy"}
MARGINS = {"fixed 2 cm": 0.02, "bound": "bound"}


def _one(run_dir: str, n: int, margin, out_file: str) -> None:
    """One margin on all tasks, in its own process (one core)."""
    import json

    import torch

    from selfmodel.tasks.experiment import load_subject, run_avoid

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    out = run_avoid(load_subject(run_dir), n, 0, rules=("min",), margin_m=margin)
    r = out["rules"]["min"]
    rows = r.pop("rows")
    secs = sorted(x["seconds"] for x in rows)
    r["median_seconds"] = secs[len(secs) // 2]
    r["p95_seconds"] = secs[min(len(secs) - 1, int(0.95 * len(secs)))]
    r["wall_s"] = time.perf_counter() - t0
    Path(out_file).write_text(json.dumps(r))


def run(quick: bool, work: Path) -> dict:
    import json
    from _procs import run_side_by_side

    from selfmodel.run import RunFolder
    from selfmodel.tasks.ee_head import EEHeadConfig, train_ee_head

    n = 20 if quick else 1000
    res: dict = {"n": n, "seed": 0, "runs": {}}
    for label, folder in RUNS.items():
        run_dir = work / folder
        if not RunFolder(run_dir).exists():
            res["runs"][label] = {"skipped": f"no run at {run_dir}: run the noise stage first"}
            continue
        if not RunFolder(run_dir).ee_head.exists():
            train_ee_head(run_dir, False, EEHeadConfig(steps=3000))
        from selfmodel.query.learned import LearnedSelfModel

        baked = LearnedSelfModel.load(run_dir).bake().baked  # once, into the run's cache: both sides read it
        print(f"[bench plan_bound] {label}: {', '.join(MARGINS)} side by side ({n} tasks each)", flush=True)
        files = {name: work / f"plan_bound-{folder}-{i}.json" for i, name in enumerate(MARGINS)}
        codes = run_side_by_side([(_one, (str(run_dir), n, m, str(files[name]))) for name, m in MARGINS.items()])
        for code in codes:
            if code != 0:
                raise SystemExit(f"planning failed (exit {code})")
        res["runs"][label] = {"run": str(run_dir), "baked": baked, **{name: json.loads(f.read_text()) for name, f in files.items()}}
    return res


def render(r: dict) -> str:
    lines = [f"## Plan with the error bound (wx200, avoid the cube, {r['n']:,} seeded tasks, RRTConnect, min rule)\n",
             "Executed densely (2 mrad) in the true geometry; 'collision-free' counts the proposed plans that never "
             "touch the cube. The bound margin is the model's calibrated bound at every obstacle point plus a 15 mm "
             "floor for the obstacle's 2 cm point spacing and the travel between checked states. A baked model "
             "(the tasks' default) answers from its part grids, its bound widened by their largest departure "
             "from the networks.\n",
             "| Model | Margin | Proposed | Collision-free (target: all) | Min clearance in ground truth (mm) | "
             "Time per plan, mean / median / p95 (s) |",
             "|---|---|---|---|---|---|"]
    for label, e in r["runs"].items():
        if "skipped" in e:
            lines.append(f"| {label} | — | {e['skipped']} | | | |")
            continue
        for name in MARGINS:
            x = e[name]
            md = x.get("min_distance") or {}
            lines.append(
                f"| {label}{' (baked)' if e.get('baked') else ''} | {name} | {x['proposed']} / {r['n']} | {x['collision_free']} / {x['proposed']} | "
                f"{(md.get('mean') or 0) * 1e3:.1f} | {x['seconds']['mean']:.2f} / {x['median_seconds']:.2f} / "
                f"{x['p95_seconds']:.2f} |")
    lines.append("")
    return "\n".join(lines)
