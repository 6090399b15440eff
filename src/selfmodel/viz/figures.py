"""The paper's figures, made with matplotlib (Agg, no display) from the JSON the stages write.

One function per figure; each reads its inputs from a run folder, writes ``PNG`` files
atomically (default ``RUN/figures/``) and returns their paths, or raises
:class:`MissingInput` (a :class:`~selfmodel.errors.SelfModelError`) with one line that says
what was looked for. :func:`make_figures` makes every figure it can and reports the others.

Inputs:

* ``chamfer`` (Fig. 5A): ``RUN/eval.json`` (see :mod:`selfmodel.query.evaluate`): Chamfer-L1
  of the self-model, the nearest-neighbour and the random baseline, to the true mesh and to
  the observed cloud (mean +- std over the evaluated poses).
* ``learning_curves``: ``RUN/metrics.jsonl``: the training loss and every validation metric
  against the step.
* ``tasks`` (Fig. 7B): every ``*.json`` under ``RUN/tasks/`` (or ``RUN/task*.json``,
  ``RUN/*touch*.json``, ``RUN/*avoid*.json``). The planning stage's schema is read by shape,
  not by name: each object with numeric ``mean`` and ``std`` becomes a bar labelled by its key
  path (keys that name times are left out), and each list of numbers under a key that names
  an error or a distance becomes a bar of its mean +- std. The paper's numbers are drawn
  beside ours where a label says ``initial``, ``random``, ``scratch`` or ``ours``/``model``.
* ``ee_generalization`` (Fig. 7C): in the same files, per-task records (a list of objects,
  or an object of equal-length lists) holding a distance to the training set (a key with
  ``train`` and ``dist``, or ``nearest``) and one or more errors: a scatter of error against
  that distance per series (e.g. pretrained and scratch) with least-squares lines.
* ``damage`` (Fig. 8): every ``*.json`` under ``RUN/damage/``, ``RUN/damage*/`` or
  ``RUN/*damage*.json`` / ``RUN/*diagnos*.json``: the error gap (numbers under keys naming
  ``intact`` and ``damaged``), inferred against commanded joint angles (keys naming
  ``inferred`` and ``commanded``) and recovery curves (records or lists with an ``epoch`` key
  and an error).
"""

from __future__ import annotations

import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..run import RunFolder

FIGURE_NAMES = ("chamfer", "learning_curves", "tasks", "ee_generalization", "damage")

#: The paper's task results (metres, mean +- std over 100 tasks), for the bars beside ours.
PAPER_TASKS = {
    "touch-any": {"initial": (0.1045, 0.0082), "random": (0.1413, 0.0108), "ours": (0.0207, 0.0076)},
    "touch-ee": {"initial": (0.3624, 0.0163), "random": (0.3731, 0.0191), "scratch": (0.2551, 0.0223),
                 "1.0/0.0": (0.0647, 0.0164), "0.9/0.1": (0.0284, 0.0098), "0.8/0.2": (0.0274, 0.0070),
                 "0.5/0.5": (0.0304, 0.0087), "0.2/0.8": (0.0410, 0.0110), "ours": (0.0274, 0.0070)},
}


class MissingInput(SelfModelError):
    """A figure's input JSON is absent or holds nothing it can draw."""


@dataclass
class FigureResult:
    name: str
    paths: list[Path]
    """The PNG files written (empty when skipped)."""
    reason: str = ""
    """Why nothing was written (empty on success)."""


# ----------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _check_run(run_dir) -> Path:
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise SelfModelError(f"run folder not found: {run_dir}")
    if not run_dir.is_dir():
        raise SelfModelError(f"run path is not a folder: {run_dir}")
    return run_dir


def _read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise SelfModelError(f"{path} is not valid JSON: {e.msg} at line {e.lineno}") from None
    except OSError as e:
        raise SelfModelError(f"cannot read {path}: {e.strerror or e}") from None


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _nums(x) -> bool:
    return isinstance(x, list) and len(x) > 0 and all(_num(v) for v in x)


def _walk(obj: Any, path: tuple[str, ...] = ()) -> Iterable[tuple[tuple[str, ...], Any]]:
    """Every (key path, value) in a JSON tree, parents before children."""
    yield path, obj
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk(v, path + (str(k),))
    elif isinstance(obj, list) and obj and all(isinstance(v, dict) for v in obj) and len(obj) <= 64:
        for i, v in enumerate(obj):
            label = next((str(v[k]) for k in ("name", "method", "case", "label", "model") if k in v and isinstance(v[k], str)), str(i))
            yield from _walk(v, path + (label,))


def find_json(run_dir: Path, folders: Iterable[str], patterns: Iterable[str]) -> list[Path]:
    """JSON files in ``RUN/<folder>/**`` (folders may be globs) and ``RUN/<pattern>``."""
    run_dir = Path(run_dir)
    found: list[Path] = []
    for f in folders:
        for d in sorted(run_dir.glob(f)):
            if d.is_dir():
                found.extend(sorted(d.rglob("*.json")))
    for p in patterns:
        found.extend(sorted(run_dir.glob(p)))
    out, seen = [], set()
    for p in found:
        if p.is_file() and p.name not in (RunFolder.RECORD, RunFolder.EVAL_JSON, "dataset.json", "split.json") and p not in seen:
            seen.add(p)
            out.append(p)
    return out


TASK_FOLDERS = ("tasks", "task")
TASK_PATTERNS = ("task*.json", "*touch*.json", "*avoid*.json", "*ee_head*.json", "*ee-head*.json")
DAMAGE_FOLDERS = ("damage", "damage*", "*-damage", "diagnos*")
DAMAGE_PATTERNS = ("*damage*.json", "*diagnos*.json", "*adapt*.json", "*recover*.json")


def damage_files(run_dir: Path) -> list[Path]:
    """Damage JSON of a run: inside it, ``experiment.json`` etc. of the sibling ``RUN-damage``
    folder that ``selfmodel damage-experiment`` writes by default, and the ``adapt.json`` of runs
    adapted into its subfolders (the demo's)."""
    run_dir = Path(run_dir)
    files = find_json(run_dir, DAMAGE_FOLDERS, DAMAGE_PATTERNS)
    sib = RunFolder(run_dir).damage
    if sib.is_dir():
        files += [p for p in sorted(sib.glob("*.json")) + sorted(sib.glob(f"*/{RunFolder.ADAPT}")) if p not in files]
    return files


# ----------------------------------------------------------------------------------------
# Fig. 5A: Chamfer-L1 of the self-model and the baselines
# ----------------------------------------------------------------------------------------
def chamfer_figure(run_dir, out_dir=None) -> list[Path]:
    """Bars of Chamfer-L1 (mm) of the model vs nearest neighbour vs random, to the true mesh
    and to the observed cloud, from ``RUN/eval.json``."""
    run_dir = _check_run(run_dir)
    p = RunFolder(run_dir).eval_json
    if not p.exists():
        raise MissingInput(f"no {p} (run `selfmodel eval --run {run_dir}` first)")
    ev = _read_json(p)
    s = ev.get("summary") if isinstance(ev, dict) else None
    if not isinstance(s, dict):
        raise MissingInput(f"{p} has no 'summary'")
    methods = [("self-model", ""), ("nearest neighbour", "nn_"), ("random", "random_")]
    targets = [("true mesh", "chamfer_true"), ("observed cloud", "chamfer_obs")]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    width = 0.38
    any_bar = False
    for j, (tname, key) in enumerate(targets):
        means, stds = [], []
        for _, pre in methods:
            v = s.get(pre + key, {})
            means.append(1e3 * v.get("mean", np.nan) if isinstance(v, dict) else np.nan)
            stds.append(1e3 * v.get("std", 0.0) if isinstance(v, dict) else 0.0)
        if np.all(np.isnan(means)):
            continue
        any_bar = True
        x = np.arange(len(methods)) + (j - 0.5) * width
        bars = ax.bar(x, means, width, yerr=stds, capsize=3, label=f"to the {tname}",
                      color=("#e8892f" if j == 0 else "#6f8fbf"))
        for b, m in zip(bars, means):
            if np.isfinite(m):
                ax.annotate(f"{m:.1f}", (b.get_x() + b.get_width() / 2, m), ha="center", va="bottom", fontsize=8,
                            xytext=(0, 2), textcoords="offset points")
    if not any_bar:
        raise MissingInput(f"{p} holds no Chamfer metrics (chamfer_true, nn_chamfer_true, ...)")
    ax.set_xticks(np.arange(len(methods)), [m for m, _ in methods])
    ax.set_ylabel("Chamfer-L1 (mm)")
    n = len(ev.get("poses", []))
    ax.set_title(f"Belief vs baselines on {n} {ev.get('split', 'test')} poses ({ev.get('preset', '?')})")
    ax.legend(frameon=False)
    ax.spines[["top", "right"]].set_visible(False)
    return [_save(fig, Path(out_dir or RunFolder(run_dir).figures) / "chamfer.png")]


# ----------------------------------------------------------------------------------------
# learning curves
# ----------------------------------------------------------------------------------------
def read_metrics(run_dir) -> list[dict]:
    run_dir = _check_run(run_dir)
    p = RunFolder(run_dir).metrics
    if not p.exists():
        raise MissingInput(f"no {p} (a run folder written by `selfmodel train` has one)")
    rows = []
    for line in p.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line cut by a kill: skip it
        if isinstance(r, dict) and _num(r.get("step")):
            rows.append(r)
    if not rows:
        raise MissingInput(f"{p} holds no metrics rows")
    return rows


def learning_curves_figure(run_dir, out_dir=None) -> list[Path]:
    """Training loss and the validation metrics (mm) against the step, from ``RUN/metrics.jsonl``."""
    run_dir = _check_run(run_dir)
    rows = read_metrics(run_dir)
    keys = sorted({k for r in rows for k, v in r.items() if _num(v) and k not in ("step", "seconds", "loss")})
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    step = np.array([r["step"] for r in rows], float)
    loss = np.array([r.get("loss", np.nan) if _num(r.get("loss")) else np.nan for r in rows], float)
    ax = axes[0]
    ax.plot(step, loss, "o-", ms=3, color="#444")
    if np.isfinite(loss).any() and np.nanmin(loss) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (EMA)")
    ax.set_title("loss")
    ax = axes[1]
    for k in keys:
        y = np.array([r.get(k, np.nan) if _num(r.get(k)) else np.nan for r in rows], float)
        scale, unit = (1e3, " (mm)") if k.endswith("_m") else (1.0, "")
        ax.plot(step, y * scale, "o-", ms=3, label=k + unit)
    ax.set_xlabel("step")
    ax.set_title("validation")
    if keys:
        ax.legend(frameon=False, fontsize=8)
    else:
        ax.text(0.5, 0.5, "no validation metrics", ha="center", va="center", transform=ax.transAxes)
    for a in axes:
        a.spines[["top", "right"]].set_visible(False)
    fig.suptitle(f"Learning curves of {run_dir.name}")
    return [_save(fig, Path(out_dir or RunFolder(run_dir).figures) / "learning_curves.png")]


# ----------------------------------------------------------------------------------------
# Fig. 7B: task bars
# ----------------------------------------------------------------------------------------
_TIME_RE = re.compile(r"time|second|_s$|per_s|duration|iter", re.I)
_ERR_RE = re.compile(r"err|dist|chamfer", re.I)


def task_bars(obj: Any) -> list[tuple[str, float, float]]:
    """(label, mean, std) of every ``{"mean", "std"}`` object and every error/distance list
    in a tasks JSON tree (times left out)."""
    out = []
    for path, v in _walk(obj):
        if not path:
            continue
        label = " / ".join(p for p in path if p not in ("summary", "results", "stats", "metrics"))
        if _TIME_RE.search(label):
            continue
        if isinstance(v, dict) and _num(v.get("mean")) and _num(v.get("std", 0.0)):
            out.append((label, float(v["mean"]), float(v.get("std", 0.0))))
        elif _nums(v) and _ERR_RE.search(path[-1]) and len(v) >= 2 and not re.search(r"train|nearest", path[-1], re.I):
            a = np.asarray(v, float)
            out.append((label, float(a.mean()), float(a.std())))
    return out


def _paper_value(task: str, label: str) -> tuple[float, float] | None:
    key = "touch-ee" if re.search(r"ee|end", task, re.I) and not re.search(r"any", task, re.I) else (
        "touch-any" if re.search(r"any", task, re.I) else None)
    if key is None:
        return None
    last = label.lower()
    for name, val in PAPER_TASKS[key].items():
        if name == "ours" and re.search(r"\bours\b|model|self|learned|oracle|fast|paper", last) and not re.search(
                r"initial|random|scratch", last):
            return val
        if name != "ours" and name in last:
            return val
    return None


def tasks_figure(run_dir, out_dir=None) -> list[Path]:
    """One bar chart per tasks JSON file (Fig. 7B), the paper's numbers beside ours."""
    run_dir = _check_run(run_dir)
    files = find_json(run_dir, TASK_FOLDERS, TASK_PATTERNS)
    if not files:
        raise MissingInput(f"no task results in {run_dir} (looked for tasks/*.json, task*.json, *touch*.json, "
                           f"*avoid*.json; run `selfmodel task ...` first)")
    plt = _plt()
    paths = []
    for f in files:
        try:
            bars = task_bars(_read_json(f))
        except SelfModelError:
            continue
        bars = [b for b in bars if np.isfinite(b[1])][:24]
        if not bars:
            continue
        task = f.stem
        fig, ax = plt.subplots(figsize=(max(5.0, 0.55 * len(bars) + 2.5), 3.8))
        x = np.arange(len(bars))
        means = np.array([b[1] for b in bars]) * 100
        stds = np.array([b[2] for b in bars]) * 100
        ax.bar(x - 0.2, means, 0.4, yerr=stds, capsize=3, color="#e8892f", label="ours")
        paper = [_paper_value(task, b[0]) for b in bars]
        if any(p is not None for p in paper):
            pm = np.array([p[0] * 100 if p else np.nan for p in paper])
            ps = np.array([p[1] * 100 if p else 0.0 for p in paper])
            ax.bar(x + 0.2, pm, 0.4, yerr=ps, capsize=3, color="#bbbbbb", hatch="//", label="paper")
        ax.set_xticks(x, [b[0] for b in bars], rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("distance (cm)")
        ax.set_title(f"task: {task}")
        ax.legend(frameon=False)
        ax.spines[["top", "right"]].set_visible(False)
        paths.append(_save(fig, Path(out_dir or RunFolder(run_dir).figures) / f"task_{_slug(task)}.png"))
    if not paths:
        raise MissingInput(f"the task files in {run_dir} ({', '.join(p.name for p in files)}) hold no mean/std "
                           "or error lists to draw")
    return paths


def _slug(s: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", s).strip("-") or "x"


# ----------------------------------------------------------------------------------------
# Fig. 7C: EE error vs distance to the training set
# ----------------------------------------------------------------------------------------
_X_RE = re.compile(r"(train.*dist|dist.*train|to_train|nearest|novelty)", re.I)


def ee_series(obj: Any) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, distance to training set, error) series found in a JSON tree."""
    out = []
    for path, v in _walk(obj):
        prefix = " / ".join(path)
        if isinstance(v, dict):
            xk = next((k for k, val in v.items() if _X_RE.search(k) and _nums(val)), None)
            if xk is not None:
                x = np.asarray(v[xk], float)
                for k, val in v.items():
                    if k != xk and _nums(val) and len(val) == len(x) and _ERR_RE.search(k):
                        out.append(((prefix + " / " if prefix else "") + k, x, np.asarray(val, float)))
        if isinstance(v, list) and len(v) >= 2 and all(isinstance(r, dict) for r in v):
            xk = next((k for k in v[0] if _X_RE.search(k)), None)
            if xk is None:
                continue
            if isinstance(v[0].get("methods"), dict):  # selfmodel.tasks: row["methods"][name]["error_m"]
                for name in v[0]["methods"]:
                    pairs = [(r.get(xk), r["methods"].get(name, {}).get("error_m")) for r in v
                             if isinstance(r.get("methods"), dict)]
                    pairs = [(a, b) for a, b in pairs if _num(a) and _num(b)]
                    if len(pairs) >= 2:
                        a = np.asarray(pairs, float)
                        out.append((name, a[:, 0], a[:, 1]))
            ykeys = [k for k in v[0] if k != xk and _ERR_RE.search(k) and not _X_RE.search(k)]
            for yk in ykeys:
                pairs = [(r.get(xk), r.get(yk)) for r in v if _num(r.get(xk)) and _num(r.get(yk))]
                if len(pairs) >= 2:
                    a = np.asarray(pairs, float)
                    out.append(((prefix + " / " if prefix else "") + yk, a[:, 0], a[:, 1]))
    return out


def ee_generalization_figure(run_dir, out_dir=None) -> list[Path]:
    """EE error vs distance to the nearest training EE position, with linear fits (Fig. 7C)."""
    run_dir = _check_run(run_dir)
    files = find_json(run_dir, TASK_FOLDERS, TASK_PATTERNS)
    series = []
    for f in files:
        try:
            series += [(f"{f.stem}: {lab}", x, y) for lab, x, y in ee_series(_read_json(f))]
        except SelfModelError:
            continue
    if not series:
        raise MissingInput(f"no per-task EE errors with distances to the training set in {run_dir} "
                           "(the touch-ee task records them)")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colors = ["#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#8c564b", "#ff7f0e"]
    for k, (lab, x, y) in enumerate(series[:6]):
        c = colors[k % len(colors)]
        ax.scatter(x * 100, y * 100, s=10, color=c, alpha=0.7, label=lab)
        if len(x) >= 2 and np.ptp(x) > 0:
            a, b = np.polyfit(x * 100, y * 100, 1)
            xx = np.linspace(x.min() * 100, x.max() * 100, 2)
            ax.plot(xx, a * xx + b, color=c, lw=1.5)
    ax.set_xlabel("distance of the target to the nearest training EE position (cm)")
    ax.set_ylabel("EE error (cm)")
    ax.set_title("Generalization of the end-effector answer")
    ax.legend(frameon=False, fontsize=7)
    ax.spines[["top", "right"]].set_visible(False)
    return [_save(fig, Path(out_dir or RunFolder(run_dir).figures) / "ee_generalization.png")]


# ----------------------------------------------------------------------------------------
# Fig. 8: damage
# ----------------------------------------------------------------------------------------
def damage_parts(obj: Any) -> dict[str, list]:
    """The drawable parts of a damage JSON tree: ``gap`` [(label, intact, damaged)] (metres),
    ``angles`` [(label, commanded (N,), inferred (N,), shape)] (degrees), ``recovery``
    [(label, epochs, errors)]. Reads ``selfmodel damage-experiment``'s ``experiment.json``
    (detection ``errors_m``/``reference_m``, ``commanded_deg``/``inferred_deg``, recovery
    ``curve``) and other layouts by key names (module docstring)."""
    gap, angles, rec = [], [], []
    for path, v in _walk(obj):
        label = " / ".join(path) or "result"
        if not isinstance(v, dict):
            continue
        ik = next((k for k in v if re.search(r"intact", k, re.I) and _num(v[k])), None)
        dk = next((k for k in v if re.search(r"damag|current|broken", k, re.I) and _num(v[k])), None)
        if ik and dk:
            gap.append((label, float(v[ik]), float(v[dk])))
        elif _nums(v.get("errors_m")) and _nums(v.get("reference_m")):  # selfmodel.damage's detection record
            gap.append((label.replace(" / diagnosis / detection", ""), float(np.mean(v["reference_m"])),
                        float(np.mean(v["errors_m"]))))
        ck = next((k for k in v if re.search(r"command", k, re.I) and isinstance(v[k], list)), None)
        nk = next((k for k in v if re.search(r"infer", k, re.I) and isinstance(v[k], list)), None)
        if ck and nk:
            try:
                c, n = np.asarray(v[ck], float), np.asarray(v[nk], float)
                if c.shape == n.shape and c.size:
                    if not (ck.endswith("deg") or nk.endswith("deg")):
                        c, n = np.degrees(c), np.degrees(n)
                    angles.append((label, c.reshape(-1), n.reshape(-1), c.shape))
            except (TypeError, ValueError):
                pass
        ek = next((k for k in v if re.search(r"^epochs?$", k, re.I) and _nums(v[k])), None)
        if ek:
            for k, val in v.items():
                if k != ek and _nums(val) and len(val) == len(v[ek]):
                    rec.append((f"{label} / {k}", np.asarray(v[ek], float), np.asarray(val, float)))
        for k, val in v.items():
            if isinstance(val, list) and len(val) >= 2 and all(isinstance(r, dict) and _num(r.get("epoch")) for r in val):
                ykeys = [y for y in val[0] if y != "epoch" and _num(val[0][y]) and _ERR_RE.search(y)]
                for yk in ykeys:
                    pts = np.asarray([(r["epoch"], r[yk]) for r in val if _num(r.get(yk))], float)
                    rec.append((f"{label} / {k} / {yk}".strip(" /"), pts[:, 0], pts[:, 1]))
    return {"gap": gap, "angles": angles, "recovery": rec}


def damage_figure(run_dir, out_dir=None) -> list[Path]:
    """The damage error gap, inferred vs commanded angles and recovery curves (Fig. 8)."""
    run_dir = _check_run(run_dir)
    files = damage_files(run_dir)
    if not files:
        raise MissingInput(f"no damage results in {run_dir} (looked for damage/*.json, *damage*.json, {run_dir.name}-damage/, "
                           f"*diagnos*.json; run `selfmodel damage-experiment --run {run_dir}` first)")
    gap, angles, rec = [], [], []
    for f in files:
        try:
            d = damage_parts(_read_json(f))
        except SelfModelError:
            continue
        gap += [(f"{f.stem}: {a}" if len(files) > 1 else a, b, c) for a, b, c in d["gap"]]
        angles += [(f"{f.stem}: {a}" if len(files) > 1 else a, *rest) for a, *rest in d["angles"]]
        rec += [(f"{f.stem}: {a}" if len(files) > 1 else a, b, c) for a, b, c in d["recovery"]]
    plt = _plt()
    out = Path(out_dir or RunFolder(run_dir).figures)
    paths = []
    if gap:
        gap = gap[:12]
        fig, ax = plt.subplots(figsize=(max(5.0, 0.8 * len(gap) + 2.5), 3.6))
        x = np.arange(len(gap))
        ax.bar(x - 0.2, [g[1] * 1e3 for g in gap], 0.4, color="#6f8fbf", label="intact")
        ax.bar(x + 0.2, [g[2] * 1e3 for g in gap], 0.4, color="#d62728", label="damaged")
        ax.set_xticks(x, [g[0] for g in gap], rotation=30, ha="right", fontsize=8)
        ax.set_ylabel("prediction error (mm)")
        ax.set_title("Damage detection: the error gap")
        ax.legend(frameon=False)
        ax.spines[["top", "right"]].set_visible(False)
        paths.append(_save(fig, out / "damage_gap.png"))
    if angles:
        fig, ax = plt.subplots(figsize=(4.6, 4.4))
        allv = []
        for k, (lab, c, n, shape) in enumerate(angles[:6]):
            cd, nd = c, n  # degrees already
            allv += [cd, nd]
            ax.scatter(cd, nd, s=12, alpha=0.7, label=lab)
        lim = np.concatenate(allv)
        lo, hi = float(lim.min()) - 5, float(lim.max()) + 5
        ax.plot([lo, hi], [lo, hi], color="#999", lw=1, ls="--")
        ax.set_xlabel("commanded angle (deg)")
        ax.set_ylabel("inferred angle (deg)")
        ax.set_title("Identification: inferred vs commanded")
        ax.legend(frameon=False, fontsize=7)
        ax.spines[["top", "right"]].set_visible(False)
        paths.append(_save(fig, out / "damage_angles.png"))
    if rec:
        fig, ax = plt.subplots(figsize=(5.6, 3.6))
        for lab, e, y in rec[:8]:
            ax.plot(e, y * 1e3, "o-", ms=3, label=lab)
        ax.set_xlabel("epoch")
        ax.set_ylabel("error (mm)")
        ax.set_title("Recovery")
        ax.legend(frameon=False, fontsize=7)
        ax.spines[["top", "right"]].set_visible(False)
        paths.append(_save(fig, out / "damage_recovery.png"))
    if not paths:
        raise MissingInput(f"the damage files in {run_dir} ({', '.join(p.name for p in files)}) hold no error gap, "
                           "angles or recovery curve to draw")
    return paths


# ----------------------------------------------------------------------------------------
FIGURE_FUNCTIONS: dict[str, Callable[..., list[Path]]] = {
    "chamfer": chamfer_figure,
    "learning_curves": learning_curves_figure,
    "tasks": tasks_figure,
    "ee_generalization": ee_generalization_figure,
    "damage": damage_figure,
}


def make_figures(run_dir, out_dir=None, names: Iterable[str] | None = None) -> list[FigureResult]:
    """Every figure (or ``names``) that the run's JSON allows; the others with the reason."""
    run_dir = _check_run(run_dir)
    names = tuple(names) if names else FIGURE_NAMES
    for n in names:
        if n not in FIGURE_FUNCTIONS:
            raise SelfModelError(f"unknown figure {n!r}; use one of {', '.join(FIGURE_NAMES)}")
    results = []
    for n in names:
        try:
            results.append(FigureResult(n, FIGURE_FUNCTIONS[n](run_dir, out_dir)))
        except MissingInput as e:
            results.append(FigureResult(n, [], str(e)))
    return results


__all__ = ["FIGURE_NAMES", "PAPER_TASKS", "MissingInput", "FigureResult", "make_figures", "chamfer_figure",
           "learning_curves_figure", "tasks_figure", "ee_generalization_figure", "damage_figure", "find_json",
           "task_bars", "ee_series", "damage_parts", "damage_files", "read_metrics"]
