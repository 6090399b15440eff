"""``report.html``: the paper's story told by a run's own numbers.

:func:`write_report` takes a run folder (one with ``run.json``) or a folder of runs (the demo's
``runs/demo``: ``data/``, ``run-fast/``, ...), makes every figure the JSON there allows
(:mod:`selfmodel.viz.figures`), renders the belief beside the true robot and an
interpolation strip (:mod:`selfmodel.viz.render`), and writes ``ROOT/report.html`` with the
figures, the evaluation and task tables beside the paper's numbers, and a list of what is
missing and why. Every image and link in the page is a relative path to a file that exists.
"""

from __future__ import annotations

import html
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_bytes
from ..data import Dataset
from ..errors import SelfModelError
from ..query.learned import LearnedSelfModel
from ..query.open import open_run
from ..robots.damage import damage_of_manifest, damaged_robot
from ..run import RunFolder
from . import render as R
from .figures import (DAMAGE_FOLDERS, DAMAGE_PATTERNS, PAPER_TASKS, TASK_FOLDERS, TASK_PATTERNS, FigureResult,
                      _paper_value, _read_json, find_json, make_figures, task_bars)

#: The paper's headline numbers (see ../shared/reference/figures.md).
PAPER = {
    "accuracy": "about 1% of the workspace (physical robot)",
    "mesh_seconds": "2.4 s for the whole test set, one GPU",
    "ee_head": "0.5 cm (pretrained) vs 1.3 cm (scratch)",
    "avoid": "95 of 100 proposed; 92 of 95 collision-free (96.84%); 7.43 s per plan",
    "damage": "50 new observations, 100 epochs, 8.13 min (GPU)",
}


def _runs_under(root: Path) -> list[Path]:
    if RunFolder(root).exists():
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir() and RunFolder(p).exists())


def _rel(path: Path, root: Path) -> str:
    return Path(path).resolve().relative_to(root.resolve()).as_posix()


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _mm(s: dict, key: str) -> str:
    v = s.get(key)
    if not isinstance(v, dict) or not isinstance(v.get("mean"), (int, float)):
        return "n/a"
    return f"{1e3 * v['mean']:.2f} &plusmn; {1e3 * v.get('std', 0.0):.2f}"


def _eval_table(ev: dict) -> str:
    s = ev.get("summary", {})
    rows = [
        ("Self-model: Chamfer-L1 to the true mesh (mm)", _mm(s, "chamfer_true"), PAPER["accuracy"]),
        ("Self-model: Chamfer-L1 to the observed cloud (mm)", _mm(s, "chamfer_obs"), "the paper's metric (Fig. 5A)"),
        ("Nearest neighbour: to the true mesh (mm)", _mm(s, "nn_chamfer_true"), "worse than the self-model"),
        ("Random training pose: to the true mesh (mm)", _mm(s, "random_chamfer_true"), "worst"),
        ("SDF error within 1 cm of the surface (mm)", _mm(s, "sdf_mae_near"), "&mdash;"),
        ("Occupancy IoU", f"{s['iou']['mean']:.3f}" if isinstance(s.get("iou"), dict) else "n/a", "&mdash;"),
        ("Belief mesh time per pose (s, this CPU)",
         f"{s['mesh_seconds']['mean']:.2f}" if isinstance(s.get("mesh_seconds"), dict) else "n/a", PAPER["mesh_seconds"]),
    ]
    body = "".join(f"<tr><td>{a}</td><td>{b}</td><td>{c}</td></tr>" for a, b, c in rows)
    n = len(ev.get("poses", []))
    cap = f"{n} {_esc(ev.get('split', 'test'))} poses, preset {_esc(ev.get('preset', '?'))}"
    return (f"<table><caption>{cap}</caption><tr><th>Metric</th><th>Ours (mean &plusmn; std)</th>"
            f"<th>Paper</th></tr>{body}</table>")


def _task_table(path: Path) -> str:
    try:
        bars = task_bars(_read_json(path))
    except SelfModelError as e:
        return f"<p class='missing'>{_esc(e)}</p>"
    if not bars:
        return f"<p class='missing'>{_esc(path.name)}: no mean/std to tabulate</p>"
    rows = []
    for label, m, sd in bars[:24]:
        p = _paper_value(path.stem, label)
        ptxt = f"{p[0]:.4f} &plusmn; {p[1]:.4f}" if p else "&mdash;"
        rows.append(f"<tr><td>{_esc(label)}</td><td>{m:.4f} &plusmn; {sd:.4f}</td><td>{ptxt}</td></tr>")
    extra = ""
    if "avoid" in path.stem.lower():
        extra = f"<p>Paper: {PAPER['avoid']}.</p>"
    return (f"<table><caption>{_esc(path.stem)} (metres)</caption><tr><th>Method</th><th>Ours</th><th>Paper</th></tr>"
            f"{''.join(rows)}</table>{extra}")


def _renders(run: Path, out: Path, size=(320, 240), resolution: int = 96) -> tuple[list[tuple[str, Path]], list[str]]:
    """Belief vs true at the first evaluated test pose and an interpolation strip."""
    made, missing = [], []
    try:
        model, robot, ds = open_run(run)
    except SelfModelError as e:
        return [], [f"renders of {run.name}: {e}"]
    try:
        qs = None
        if ds is not None:
            test = [i for i in model.record.split["test"] if i < len(ds)]
            if test:
                qs = ds.joints_rad[np.asarray(test[:2])]
        if qs is None or len(qs) < 2:
            rng = np.random.default_rng(0)
            qs = rng.uniform(robot.q_lower_rad, robot.q_upper_rad, (2, robot.dof)) * 0.5
        with R.Renderer() as rr:
            try:
                img = R.render_belief_vs_true(model, robot, qs[0], ("front", "iso"), size, resolution, renderer=rr)
                made.append(("Belief (orange) beside the true robot (blue) at a test pose (Fig. 5B)",
                             R.save_png(out / "belief_vs_true.png", img)))
            except SelfModelError as e:
                missing.append(f"belief vs true render of {run.name}: {e}")
            try:
                img = R.render_interpolation(model, robot, qs[0], qs[1], 5, "iso", (200, 150), min(resolution, 80),
                                             renderer=rr)
                made.append(("Interpolation between two test poses: belief (top), true (bottom) (Fig. 6)",
                             R.save_png(out / "interpolation.png", img)))
            except SelfModelError as e:
                missing.append(f"interpolation render of {run.name}: {e}")
            avoid = _first_avoid_answer(run)
            if avoid is not None:
                try:
                    task, path, box = avoid
                    img = R.render_task(robot, path[-1], target=(task["center_m"], task["radius_m"]),
                                        obstacle=(box["center_m"], box["size_m"]), trajectory=path, model=model,
                                        views=("iso",), size=size, resolution=min(resolution, 80), renderer=rr)
                    made.append(("Reaching the target around the obstacle: answer (true body, belief) and the "
                                 "planned trajectory (Fig. 7A)", R.save_png(out / "task_avoid.png", img)))
                except SelfModelError as e:
                    missing.append(f"task render of {run.name}: {e}")
    finally:
        robot.close()
    return made, missing


def adapted_runs(run: Path) -> list[Path]:
    """Runs adapted from ``run`` to a changed robot: ``RUN-damage/*/adapt.json`` (the demo's)."""
    sib = RunFolder(run).damage
    return sorted(p.parent for p in sib.glob(f"*/{RunFolder.ADAPT}")) if sib.is_dir() else []


def _damage_renders(run: Path, out: Path, size=(320, 240), resolution: int = 96) -> tuple[list[tuple[str, Path]], list[str]]:
    """Fig. 8B for each run adapted from ``run``: the original belief, the updated belief and the
    changed robot's true body at a held-out commanded pose."""
    made, missing = [], []
    adapted = adapted_runs(run)
    if not adapted:
        return made, missing
    try:
        original = LearnedSelfModel.load(run)
    except SelfModelError as e:
        return made, [f"damage renders of {run.name}: {e}"]
    for k, ad in enumerate(adapted):
        body = None
        try:
            rec = json.loads(RunFolder(ad).adapt.read_text())
            ds = Dataset(rec.get("eval_data") or rec["data"])
            if ds.manifest.get("source", "sim") != "sim":
                missing.append(f"damage render of {ad.name}: {ds.path} is a recording (no true body to draw)")
                continue
            idx = [int(i) for i in rec.get("eval_poses", [])] or [0]
            q = ds.joints_rad[idx[0]]
            body = damaged_robot(ds.robot, damage_of_manifest(ds.manifest))
            img = R.render_damage(original, LearnedSelfModel.load(ad), body.posed_mesh(q), q,
                                  ("front", "iso"), size, resolution)
            made.append((f"Damage ({body.damage.describe()}): original belief, belief after recovery on "
                         f"{rec.get('observations', '?')} new observations, true body (Fig. 8B)",
                         R.save_png(out / f"damage_belief_{k}.png", img)))
        except (OSError, ValueError, KeyError, TypeError, IndexError, SelfModelError) as e:
            missing.append(f"damage render of {ad}: {e}")
        finally:
            if body is not None:
                body.close()
    return made, missing


def _first_avoid_answer(run: Path):
    """(task, dense joint path (T, dof), obstacle box) of the first proposed plan in
    RUN/tasks/avoid-*.json, or None."""
    for f in sorted(RunFolder(run).tasks.glob("avoid-*.json")):
        try:
            res = json.loads(f.read_text())
            for rule in res.get("rules", {}).values():
                for row in rule.get("rows", []):
                    if row.get("status") == "proposed" and row.get("path_rad"):
                        way = np.asarray(row["path_rad"], dtype=np.float64)
                        dense = np.concatenate([np.linspace(a, b, 8, endpoint=False) for a, b in zip(way[:-1], way[1:])]
                                               + [way[-1:]]) if len(way) > 1 else way
                        return row["task"], dense, res["obstacle"]
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return None


_CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
caption{text-align:left;font-weight:600;padding:4px 0}figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
.missing{color:#a33}.note{color:#666;font-size:90%}"""


def write_report(run_root, renders: bool = True, resolution: int = 96) -> Path:
    """Write ``RUN_ROOT/report.html`` (figures in ``RUN_ROOT/figures/``) and return its path.

    ``run_root``: a run folder or a folder holding run folders (the demo's). ``renders``:
    also draw the belief-vs-true and interpolation PNGs (a few seconds per run)."""
    root = Path(run_root)
    if not root.exists():
        raise SelfModelError(f"run folder not found: {root}")
    if not root.is_dir():
        raise SelfModelError(f"run path is not a folder: {root}")
    runs = _runs_under(root)
    t0 = time.perf_counter()
    fig_root = RunFolder(root).figures
    sections, missing, figures_named = [], [], []

    def fig_html(caption: str, path: Path) -> str:
        figures_named.append(path)
        rel = _rel(path, root)
        return f"<figure><a href='{_esc(rel)}'><img src='{_esc(rel)}' alt='{_esc(caption)}'></a><figcaption>{_esc(caption)}</figcaption></figure>"

    if not runs:
        raise SelfModelError(f"no run folder (one with run.json) in {root}: train a model first")
    for run in runs:
        out = fig_root if run == root else fig_root / run.name
        parts = [f"<h2>Run <code>{_esc(run.name)}</code></h2>"]
        try:
            rec = RunFolder(run).read()
            st = rec.status
            parts.append(f"<p>Preset <b>{_esc(rec.preset)}</b>, {st.step} steps, "
                         f"{st.seconds / 60:.1f} min of training"
                         f"{'' if st.done else ' (not finished)'}.</p>")
        except SelfModelError:
            pass
        ev_path = RunFolder(run).eval_json
        if ev_path.exists():
            try:
                parts.append(_eval_table(json.loads(ev_path.read_text())))
            except (OSError, json.JSONDecodeError) as e:
                missing.append(f"{ev_path}: unreadable ({e})")
        results: list[FigureResult] = make_figures(run, out)
        captions = {"chamfer": "Chamfer-L1 of the self-model vs the baselines (Fig. 5A)",
                    "learning_curves": "Learning curves", "tasks": "Task results beside the paper's (Fig. 7B)",
                    "ee_generalization": "EE error vs distance to the training set (Fig. 7C)",
                    "damage": "Damage: error gap, inferred vs commanded angles, recovery (Fig. 8)"}
        for r in results:
            if r.paths:
                for p in r.paths:
                    parts.append(fig_html(f"{captions[r.name]}: {p.stem}", p))
            else:
                missing.append(f"{r.name} ({run.name}): {r.reason}")
        for f in find_json(run, TASK_FOLDERS, TASK_PATTERNS):
            parts.append(_task_table(f))
        if renders:
            made, miss = _renders(run, out, resolution=resolution)
            made2, miss2 = _damage_renders(run, out, resolution=resolution)
            parts += [fig_html(c, p) for c, p in made + made2]
            missing += miss + miss2
        sections.append("\n".join(parts))
    # task and damage results kept beside the runs (the demo folder)
    if runs and runs != [root]:
        done = {r for r in ("tasks", "ee_generalization", "damage") if any(
            (fig_root / run.name).glob({"tasks": "task_*.png", "ee_generalization": "ee_*.png",
                                        "damage": "damage_*.png"}[r]) for run in runs)}
        todo = tuple(n for n in ("tasks", "ee_generalization", "damage") if n not in done)
        extra = [r for r in make_figures(root, fig_root, todo) if r.paths] if todo else []
        if extra:
            parts = ["<h2>Tasks and damage</h2>"]
            for r in extra:
                parts += [fig_html(f"{r.name}: {p.stem}", p) for p in r.paths]
            for f in find_json(root, TASK_FOLDERS, TASK_PATTERNS):
                parts.append(_task_table(f))
            sections.append("\n".join(parts))
    damage_files = [f for run in runs for f in find_json(run, DAMAGE_FOLDERS, DAMAGE_PATTERNS)]
    paper_rows = "".join(
        f"<tr><td>{_esc(k)}</td><td>{_esc(', '.join(f'{m}: {v[0]:.4f} ± {v[1]:.4f} m' for m, v in d.items()))}</td></tr>"
        for k, d in PAPER_TASKS.items())
    paper_rows += "".join(f"<tr><td>{_esc(k)}</td><td>{_esc(v)}</td></tr>" for k, v in PAPER.items())
    missing_html = ("<ul>" + "".join(f"<li class='missing'>{_esc(m)}</li>" for m in missing) + "</ul>") if missing else "<p>Nothing.</p>"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>selfmodel report: {_esc(root.name)}</title><style>{_CSS}</style></head>
<body>
<h1>Full-body visual self-model: report for <code>{_esc(root.name)}</code></h1>
<p>A robot learned <i>sdf(x, q)</i>, the signed distance from any point to its whole body at joint angles <i>q</i>, from
nothing but joint angles and fused depth clouds (after Chen et al., <i>Science Robotics</i> 2022). Below: how well its belief
matches the true body, against the paper's baselines; what it can do with that belief; and how it copes with damage, where those
stages have run. Orange is the belief, blue the true robot.</p>
{''.join(f'<section>{s}</section>' for s in sections)}
<h2>The paper's numbers</h2>
<table><tr><th>What</th><th>Paper</th></tr>{paper_rows}</table>
<h2>Not in this report</h2>
{missing_html}
<p class="note">Damage files found: {len(damage_files)}. Written by <code>selfmodel report</code> in {time.perf_counter() - t0:.1f} s.</p>
</body></html>
"""
    path = RunFolder(root).report
    atomic_write_bytes(path, page.encode())
    for p in figures_named:  # the promise of the module docstring
        if not Path(p).exists():
            raise SelfModelError(f"the report names {p}, which was not written")
    return path


__all__ = ["write_report", "PAPER"]
