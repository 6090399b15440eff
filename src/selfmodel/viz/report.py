"""``report.html``: the paper's story told by a run's own numbers.

:func:`write_report` takes a run folder (one with ``run.json``) or a folder of runs (the demo's
``runs/demo``: ``data/``, ``run-fast/``, ...), makes every figure the JSON there allows
(:mod:`selfmodel.viz.figures`), renders the belief beside the true robot and an
interpolation strip (:mod:`selfmodel.viz.render`), and writes ``ROOT/report.html`` with the
figures, the evaluation, EE-head and task tables beside the paper's numbers (in mm), and a list
of what is missing and why: every stage of :data:`selfmodel.run.STAGES` that was refused
(with the reason its caller noted in ``skipped.json``), skipped or not run (with the command
that runs it), and every figure or render that could not be made. Every image and link in the
page is a relative path to a file that exists. The stages' files are read by their producers'
names (:mod:`selfmodel.viz.figures`).
"""

from __future__ import annotations

import html
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from .._io import atomic_write_bytes
from ..damage.recover import read_adapt
from ..data import Dataset
from ..errors import SelfModelError
from ..query.learned import LearnedSelfModel
from ..query.open import open_run
from ..robots.damage import damage_of_manifest, damaged_robot
from ..run import STAGES, RunFolder
from ..tasks.experiment import PAPER
from . import render as R
from .figures import FigureResult, avoid_rows, field_of, make_figures, read_json, task_results, touch_bars

#: Belief surface whose error bound is above this is drawn apart in the renders (never observed).
UNOBSERVED_BOUND_M = 0.01


def _runs_under(root: Path) -> list[Path]:
    if RunFolder(root).exists():
        return [root]
    return sorted(p for p in root.iterdir() if p.is_dir() and RunFolder(p).exists())


def _rel(path: Path, root: Path) -> str:
    return Path(path).resolve().relative_to(root.resolve()).as_posix()


def _esc(x: Any) -> str:
    return html.escape(str(x))


def _pm(mean, std) -> str:
    """mean +- std of metres, in mm."""
    if not isinstance(mean, (int, float)) or not np.isfinite(mean):
        return "n/a"
    return f"{1e3 * mean:.2f} &plusmn; {1e3 * (std or 0.0):.2f}"


def _table(caption: str, head: tuple[str, ...], rows: list[tuple]) -> str:
    th = "".join(f"<th>{h}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><caption>{caption}</caption><tr>{th}</tr>{body}</table>"


def _eval_table(ev: dict, path: Path) -> str:
    """The evaluation (``eval.json``, :func:`selfmodel.query.evaluate.evaluate`) beside the paper."""
    s = field_of(ev, path, "summary")
    P = PAPER["eval"]

    def mm(key: str) -> str:
        return _pm(field_of(s, path, key, "mean"), field_of(s, path, key, "std"))

    rows = [
        ("Self-model: Chamfer-L1 to the true mesh (mm)", mm("chamfer_true"), P["accuracy"]),
        ("Self-model: Chamfer-L1 to the observed cloud (mm)", mm("chamfer_obs"), "the paper's metric (Fig. 5A)"),
        ("Nearest neighbour: to the true mesh (mm)", mm("nn_chamfer_true"), "worse than the self-model"),
        ("Random training pose: to the true mesh (mm)", mm("random_chamfer_true"), "worst"),
        ("SDF error within 1 cm of the surface (mm)", mm("sdf_mae_near"), "&mdash;"),
        ("Occupancy IoU", f"{field_of(s, path, 'iou', 'mean'):.3f}", "&mdash;"),
        ("Belief mesh time per pose (s, this CPU)", f"{field_of(s, path, 'mesh_seconds', 'mean'):.2f}",
         f"{P['mesh_seconds']} s for the whole test set, one GPU"),
    ]
    n = len(field_of(ev, path, "poses"))
    cap = f"Evaluation on {n} {_esc(ev.get('split', 'test'))} poses, preset {_esc(ev.get('preset', '?'))}"
    return _table(cap, ("Metric", "Ours (mean &plusmn; std)", "Paper"), rows)


def _ee_head_table(path: Path) -> str:
    """The EE head and the scratch network (``ee_head.json``, :func:`selfmodel.tasks.ee_head.train_ee_head`)."""
    rec = read_json(path)
    P = PAPER["ee_head"]
    rows = []
    for which, label, paper in (("head", "EE head on the frozen kinematic features", P["head_m"]),
                                ("scratch", "the same network from scratch", P["scratch_m"])):
        if which in rec:
            e = field_of(rec, path, which, "errors", "test")
            rows.append((label, _pm(field_of(e, path, "mean_m"), field_of(e, path, "std_m")),
                         str(field_of(e, path, "poses")), f"{1e3 * paper:.0f}"))
    return _table("End-effector prediction error on the test poses (mm)",
                  ("Network", "Ours (mean &plusmn; std)", "Poses", "Paper"), rows)


def _task_table(path: Path, rec: dict) -> str:
    """A task result (``selfmodel task``) beside the paper, in mm, read by its keys."""
    n = field_of(rec, path, "n")
    if rec["kind"] == "avoid":
        P = PAPER["avoid"]
        rows = []
        for (words, proposed, free, tasks), R in zip(avoid_rows(rec, path), field_of(rec, path, "rules").values()):
            rows.append((_esc(words), f"{proposed} / {tasks}", f"{free} / {proposed}",
                         _pm(field_of(R, path, "ee_error", "mean"), field_of(R, path, "ee_error", "std")),
                         f"{field_of(R, path, 'seconds', 'mean'):.2f}"))
        rows.append(("paper (Chen et al. 2022)", f"{P['proposed']} / 100", f"{P['collision_free']} / {P['proposed']}",
                     "&mdash;", f"{P['seconds']} (GPU)"))
        return _table(f"Touch with the end effector around the obstacle: {n} tasks ({_esc(path.name)})",
                      ("Collision rule", "Proposed", "Collision-free when executed", "Final EE distance (mm)",
                       "Seconds per plan"), rows)
    rows = [(_esc(label), _pm(m, sd), _pm(*paper) if paper else "&mdash;") for label, m, sd, paper in touch_bars(rec, path)]
    what = "any part of the body" if rec["kind"] == "touch-any" else "the end effector"
    return _table(f"Touch a sphere with {what}: {n} tasks, true distance to the sphere in mm ({_esc(path.name)})",
                  ("Method", "Ours (mean &plusmn; std)", "Paper"), rows)


def _stage_ran(run: RunFolder, results: list[tuple[Path, dict]]) -> dict[str, bool]:
    """Whether each of :data:`selfmodel.run.STAGES` left its output in or beside the run."""
    kinds = {rec["kind"] for _, rec in results}
    recovered = bool(run.adapted_runs())
    if not recovered and run.damage_experiment.exists():
        try:
            recovered = any(c.get("recovery") for c in read_json(run.damage_experiment).get("cases", []))
        except SelfModelError:
            pass
    return {"eval": run.eval_json.exists(), "ee-head": run.ee_head.exists(), "ee-scratch": run.ee_scratch.exists(),
            "touch-any": "touch-any" in kinds, "touch-ee": "touch-ee" in kinds, "avoid": "avoid" in kinds,
            "diagnosis": run.damage_experiment.exists() or run.damage_diagnosis.exists(), "recovery": recovered}


#: How to run each stage, for the list of what did not run.
STAGE_COMMANDS = {
    "eval": "selfmodel eval --run {run}",
    "ee-head": "selfmodel ee-head --run {run}",
    "ee-scratch": "selfmodel ee-head --run {run} --scratch",
    "touch-any": "selfmodel task touch-any --run {run}",
    "touch-ee": "selfmodel task touch-ee --run {run}",
    "avoid": "selfmodel task avoid --run {run}",
    "diagnosis": "selfmodel damage-experiment --run {run}",
    "recovery": "selfmodel damage-experiment --run {run}",
}


def stages_not_run(run: Path, results: list[tuple[Path, dict]] | None = None) -> list[tuple[str, str]]:
    """(stage, line) for each stage of :data:`selfmodel.run.STAGES` that was refused, skipped
    or not run on ``run``, the line with the reason: the one the stage's caller noted
    (``skipped.json``), else how to run it. A stage noted as refused whose older output is
    still there says so."""
    folder = RunFolder(run)
    if results is None:
        results = task_results(run)
    ran = _stage_ran(folder, results)
    out = []
    try:
        noted = folder.read_skipped()
    except SelfModelError as e:
        out.append(("", str(e)))
        noted = {}
    for stage in STAGES:
        why = noted.get(stage)
        if why is not None and ran[stage]:
            out.append((stage, f"{stage} ({run.name}): refused on its last run: {why} (what is shown is from an "
                               "earlier run)"))
        elif why is not None:
            out.append((stage, f"{stage} ({run.name}): refused: {why}"))
        elif not ran[stage]:
            out.append((stage, f"{stage} ({run.name}): not run (`{STAGE_COMMANDS[stage].format(run=run)}`)"))
    return out


#: The stages whose output each figure draws.
FIGURE_STAGES = {"chamfer": ("eval",), "learning_curves": (), "tasks": ("touch-any", "touch-ee", "avoid"),
                 "ee_generalization": ("touch-ee",), "damage": ("diagnosis", "recovery")}


def _renders(run: Path, out: Path, size=(320, 240), resolution: int = 96,
             device: str = "cpu", data: Path | None = None) -> tuple[list[tuple[str, Path]], list[str]]:
    """Belief vs true at the first evaluated test pose and an interpolation strip (``data``: the
    run's dataset moved elsewhere)."""
    made, missing = [], []
    try:
        model, robot, ds = open_run(run, device=device, data=data)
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
        mark = UNOBSERVED_BOUND_M if model.has_bound else None
        unseen = (f"; violet: belief surface whose error bound exceeds {UNOBSERVED_BOUND_M * 1e3:.0f} mm, surface "
                  "the cameras rarely or never showed (such as the base's underside on the floor), which the model "
                  "guesses" if mark else "; this model has no error bound, so the surface the cameras never showed "
                  "(such as the base's underside on the floor) is not marked")
        with R.Renderer() as rr:
            try:
                img = R.render_belief_vs_true(model, robot, qs[0], ("front", "iso"), size, resolution, renderer=rr,
                                              mark_unobserved_m=mark)
                made.append(("Belief (orange) beside the true robot (blue) at a test pose (Fig. 5B)" + unseen,
                             R.save_png(out / "belief_vs_true.png", img)))
            except SelfModelError as e:
                missing.append(f"belief vs true render of {run.name}: {e}")
            try:
                img = R.render_interpolation(model, robot, qs[0], qs[1], 5, "iso", (200, 150), min(resolution, 80),
                                             renderer=rr, mark_unobserved_m=mark)
                made.append(("Interpolation between two test poses: belief (top), true (bottom) (Fig. 6)" + unseen,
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


def _damage_renders(run: Path, out: Path, size=(320, 240), resolution: int = 96,
                    device: str = "cpu") -> tuple[list[tuple[str, Path]], list[str]]:
    """Fig. 8B for each run adapted from ``run``: the original belief, the updated belief and the
    changed robot's true body at a held-out commanded pose."""
    made, missing = [], []
    adapted = RunFolder(run).adapted_runs()
    if not adapted:
        return made, missing
    try:
        original = LearnedSelfModel.load(run).to(device)
    except SelfModelError as e:
        return made, [f"damage renders of {run.name}: {e}"]
    for k, ad in enumerate(adapted):
        body = None
        try:
            rec = read_adapt(ad)
            ds = Dataset(rec.get("eval_data") or rec["data"])
            if ds.manifest.get("source", "sim") != "sim":
                missing.append(f"damage render of {ad.name}: {ds.path} is a recording (no true body to draw)")
                continue
            idx = [int(i) for i in rec.get("eval_poses", [])] or [0]
            q = ds.joints_rad[idx[0]]
            body = damaged_robot(ds.robot, damage_of_manifest(ds.manifest))
            img = R.render_damage(original, LearnedSelfModel.load(ad).to(device), body.posed_mesh(q), q,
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
    for f, res in task_results(run):
        if res["kind"] != "avoid":
            continue
        for rule in field_of(res, f, "rules").values():
            for row in field_of(rule, f, "rows"):
                if row["status"] == "proposed" and row["path_rad"]:
                    way = np.asarray(row["path_rad"], dtype=np.float64)
                    dense = np.concatenate([np.linspace(a, b, 8, endpoint=False) for a, b in zip(way[:-1], way[1:])]
                                           + [way[-1:]]) if len(way) > 1 else way
                    return row["task"], dense, field_of(res, f, "obstacle")
    return None


def _paper_table() -> str:
    """The paper's numbers (:data:`selfmodel.tasks.experiment.PAPER`), in mm."""
    P = PAPER

    def pm(t) -> str:
        return _pm(*t)

    ee = ", ".join(f"{k}: {pm(v)}" for k, v in P["ee"].items() if k not in ("initial", "random", "seconds"))
    rows = [
        ("Accuracy of the belief", _esc(P["eval"]["accuracy"])),
        ("Belief meshes", f"{P['eval']['mesh_seconds']} s for the whole test set, one GPU"),
        ("Touch with any part (mm)", f"initial {pm(P['any']['initial'])}, random {pm(P['any']['random'])}, "
                                     f"self-model {pm(P['any']['ours'])}; {P['any']['seconds']} s per task"),
        ("Touch with the end effector (mm)", f"initial {pm(P['ee']['initial'])}, random {pm(P['ee']['random'])}, "
                                             f"{ee} (&lambda;EE/&lambda;SDF); {P['ee']['seconds']} s per task"),
        ("End-effector head (mm)", f"{1e3 * P['ee_head']['head_m']:.0f} (pretrained) vs "
                                   f"{1e3 * P['ee_head']['scratch_m']:.0f} (scratch)"),
        ("Around the obstacle", f"{P['avoid']['proposed']} of 100 proposed; {P['avoid']['collision_free']} of "
                                f"{P['avoid']['proposed']} collision-free "
                                f"({100 * P['avoid']['collision_free'] / P['avoid']['proposed']:.2f}%); "
                                f"{P['avoid']['seconds']} s per plan"),
        ("Recovery from damage", f"{P['damage']['observations']} new observations, {P['damage']['epochs']} epochs, "
                                 f"{P['damage']['minutes']} min (GPU)"),
    ]
    return _table("Chen et al., Science Robotics 2022", ("What", "Paper"), rows)


_CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:left}
caption{text-align:left;font-weight:600;padding:4px 0}figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
.missing{color:#a33}.note{color:#666;font-size:90%}"""


def write_report(run_root, renders: bool = True, resolution: int = 96, *, device: str = "cpu",
                 progress: bool = False, data: str | Path | None = None) -> Path:
    """Write ``RUN_ROOT/report.html`` (figures in ``RUN_ROOT/figures/``) and return its path.

    ``run_root``: a run folder or a folder holding run folders (the demo's). ``renders``:
    also draw the belief-vs-true and interpolation PNGs (a few seconds per run), meshing the
    beliefs on ``device``. ``progress``: a bar over the runs on stderr. ``data``: the dataset of
    the run ``run_root`` at another place (after a move; it must be that dataset)."""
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
    if data is not None:
        if runs != [root]:
            raise SelfModelError(f"--data re-points the dataset of one run; {root} is a folder of runs")
        RunFolder(root).read().dataset_folder(data)  # that dataset, or one line before anything is written
    for run in tqdm(runs, desc="report", unit="run", disable=not progress, file=sys.stderr):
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
        folder = RunFolder(run)
        for path, table in ((folder.eval_json, _eval_table), (folder.ee_report, None)):
            if path.exists():
                try:
                    parts.append(table(read_json(path), path) if table else _ee_head_table(path))
                except SelfModelError as e:
                    missing.append(str(e))
        try:
            tasks = task_results(run)
        except SelfModelError as e:
            tasks = []
            missing.append(str(e))
        not_run = stages_not_run(run, tasks)
        missing += [line for _, line in not_run]
        absent = {stage for stage, _ in not_run}
        results: list[FigureResult] = make_figures(run, out)
        captions = {"chamfer": "Chamfer-L1 of the self-model vs the baselines (Fig. 5A)",
                    "learning_curves": "Learning curves", "tasks": "Task results beside the paper's (Fig. 7B)",
                    "ee_generalization": "EE error vs distance to the training set (Fig. 7C)",
                    "damage": "Damage: error gap, inferred vs commanded angles, recovery (Fig. 8)"}
        for r in results:
            if r.paths:
                for p in r.paths:
                    parts.append(fig_html(f"{captions[r.name]}: {p.stem.replace('_', ' ')}", p))
            elif not (r.input_missing and FIGURE_STAGES[r.name] and set(FIGURE_STAGES[r.name]) <= absent):
                missing.append(f"figure {r.name} ({run.name}): {r.reason}")  # (else its stages say why)
        for f, rec in tasks:
            try:
                parts.append(_task_table(f, rec))
            except SelfModelError as e:
                missing.append(str(e))
        if renders:
            made, miss = _renders(run, out, resolution=resolution, device=device, data=data)
            made2, miss2 = _damage_renders(run, out, resolution=resolution, device=device)
            parts += [fig_html(c, p) for c, p in made + made2]
            missing += miss + miss2
        sections.append("\n".join(parts))
    missing_html = ("<ul>" + "".join(f"<li class='missing'>{_esc(m)}</li>" for m in missing) + "</ul>") if missing \
        else "<p>Nothing: every stage ran and every figure was made.</p>"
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
{_paper_table()}
<h2>Not in this report</h2>
{missing_html}
<p class="note">Written by <code>selfmodel report</code> in {time.perf_counter() - t0:.1f} s.</p>
</body></html>
"""
    path = RunFolder(root).report
    atomic_write_bytes(path, page.encode())
    for p in figures_named:  # the promise of the module docstring
        if not Path(p).exists():
            raise SelfModelError(f"the report names {p}, which was not written")
    return path


__all__ = ["FIGURE_STAGES", "STAGE_COMMANDS", "UNOBSERVED_BOUND_M", "stages_not_run", "write_report"]
