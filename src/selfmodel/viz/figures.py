"""The paper's figures, made with matplotlib (Agg, no display) from the JSON the stages write.

One function per figure; each reads its inputs from a run folder (the file names of
:class:`selfmodel.run.RunFolder`, the keys their producers write), writes ``PNG`` files
atomically (default ``RUN/figures/``) and returns their paths, or raises :class:`MissingInput`
(a :class:`~selfmodel.errors.SelfModelError`) with one line that says what was looked for. A
file that is there but is not what its producer writes is a :class:`SelfModelError` naming the
file and the missing key. :func:`make_figures` makes every figure it can and gives the reason
for the others. Distances are drawn in millimetres; the paper's numbers
(:data:`selfmodel.tasks.experiment.PAPER`) are drawn beside ours.

Inputs:

* ``chamfer`` (Fig. 5A): ``RUN/eval.json`` (:func:`selfmodel.query.evaluate.evaluate`):
  ``summary.{chamfer_true, chamfer_obs, nn_chamfer_*, random_chamfer_*}.{mean, std}``.
* ``learning_curves``: ``RUN/metrics.jsonl`` (:mod:`selfmodel.train.loop`): ``step``,
  ``loss`` and the validation errors ``val_*_m``.
* ``tasks`` (Fig. 7B): ``RUN/tasks/*.json`` of ``selfmodel task``
  (:mod:`selfmodel.tasks.experiment`), told apart by their ``kind``: touch-any and touch-ee
  ``summary.<method>.{mean, std}``; avoid ``rules.<rule>.{proposed, collision_free}`` of ``n``.
* ``ee_generalization`` (Fig. 7C): the touch-ee results' ``rows[].target_to_train_ee_m`` and
  ``rows[].methods.<method>.error_m``, with the ``generalization_fits``.
* ``damage`` (Fig. 8): ``RUN-damage/experiment.json`` (``selfmodel damage-experiment``:
  ``cases[].{damage, diagnosis, recovery}``), ``RUN-damage/diagnosis.json`` (the demo's
  ``{diagnosis, recorded_damage}``) and ``RUN-damage/*/adapt.json`` (the demo's recovery:
  ``{damage, curve, intact_m}``): the error gap with the detection threshold, inferred against
  commanded angles (one colour per joint) and the recovery curve with the intact reference.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..robots.damage import Damage
from ..run import RunFolder
from ..tasks.experiment import PAPER, TASK_KINDS

FIGURE_NAMES = ("chamfer", "learning_curves", "tasks", "ee_generalization", "damage")

OURS_COLOR = "#e8892f"
PAPER_COLOR = "#bbbbbb"
INTACT_COLOR = "#6f8fbf"
DAMAGED_COLOR = "#d62728"


class MissingInput(SelfModelError):
    """A figure's input is absent or holds nothing it can draw."""


@dataclass
class FigureResult:
    name: str
    paths: list[Path]
    """The PNG files written (empty when skipped)."""
    reason: str = ""
    """Why nothing was written (empty on success)."""
    input_missing: bool = False
    """Nothing was written because an input is absent (:class:`MissingInput`), not malformed."""


# ----------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SelfModelError(f"cannot create {path.parent}: {e.strerror or e}") from None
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


def read_json(path: Path) -> Any:
    """A stage's JSON file (an unreadable or invalid file is one SelfModelError line)."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise SelfModelError(f"{path} is not valid JSON: {e.msg} at line {e.lineno}") from None
    except OSError as e:
        raise SelfModelError(f"cannot read {path}: {e.strerror or e}") from None


def field_of(obj: Any, path: Path, *keys: str | int) -> Any:
    """``obj[k0][k1]...``; a missing key is a SelfModelError naming the file and the key."""
    cur = obj
    for i, k in enumerate(keys):
        try:
            cur = cur[k]
        except (KeyError, IndexError, TypeError):
            where = ".".join(str(x) for x in keys[: i + 1])
            raise SelfModelError(f"{path} has no {where}: it is not what its stage writes") from None
    return cur


def _num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _mm(x) -> float:
    return 1e3 * float(x) if _num(x) else float("nan")


def _style(ax) -> None:
    ax.spines[["top", "right"]].set_visible(False)


def _out(run_dir: Path, out_dir) -> Path:
    return Path(out_dir) if out_dir is not None else RunFolder(run_dir).figures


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
    ev = read_json(p)
    methods = [("self-model", ""), ("nearest neighbour", "nn_"), ("random training pose", "random_")]
    targets = [("true mesh", "chamfer_true"), ("observed cloud", "chamfer_obs")]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    width = 0.38
    for j, (tname, key) in enumerate(targets):
        means = [_mm(field_of(ev, p, "summary", pre + key, "mean")) for _, pre in methods]
        stds = [_mm(field_of(ev, p, "summary", pre + key, "std")) for _, pre in methods]
        x = np.arange(len(methods)) + (j - 0.5) * width
        bars = ax.bar(x, means, width, yerr=stds, capsize=3, label=f"to the {tname}",
                      color=(OURS_COLOR if j == 0 else INTACT_COLOR))
        for b, m in zip(bars, means):
            if np.isfinite(m):
                ax.annotate(f"{m:.1f}", (b.get_x() + b.get_width() / 2, m), ha="center", va="bottom", fontsize=8,
                            xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(np.arange(len(methods)), [m for m, _ in methods])
    ax.set_ylabel("Chamfer-L1 (mm)")
    n = len(field_of(ev, p, "poses"))
    ax.set_title(f"Belief vs baselines on {n} {ev.get('split', 'test')} poses ({ev.get('preset', '?')} preset)")
    ax.legend(frameon=False)
    _style(ax)
    return [_save(fig, _out(run_dir, out_dir) / "chamfer.png")]


# ----------------------------------------------------------------------------------------
# learning curves
# ----------------------------------------------------------------------------------------
#: Readable names of the validation metrics :func:`selfmodel.train.loop.validate` writes.
METRIC_LABELS = {
    "val_surface_abs_m": "|SDF| at the observed surface",
    "val_near_err_m": "SDF error within 1 cm of the surface",
}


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
    """Training loss and the validation errors (mm) against the step, from ``RUN/metrics.jsonl``."""
    run_dir = _check_run(run_dir)
    rows = read_metrics(run_dir)
    keys = [k for k in METRIC_LABELS if any(_num(r.get(k)) for r in rows)]
    keys += sorted({k for r in rows for k, v in r.items()
                    if k.startswith("val_") and k.endswith("_m") and _num(v) and k not in METRIC_LABELS})
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    step = np.array([r["step"] for r in rows], float)
    loss = np.array([r["loss"] if _num(r.get("loss")) else np.nan for r in rows], float)
    ax = axes[0]
    ax.plot(step, loss, "o-", ms=3, color="#444")
    if np.isfinite(loss).any() and np.nanmin(loss) > 0:
        ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("training loss (moving average)")
    ax.set_title("loss")
    ax = axes[1]
    for k in keys:
        y = np.array([_mm(r.get(k)) for r in rows], float)
        ax.plot(step, y, "o-", ms=3, label=METRIC_LABELS.get(k, k[4:-2].replace("_", " ")))
    ax.set_xlabel("step")
    ax.set_ylabel("error on validation poses (mm)")
    ax.set_title("validation")
    if keys:
        ax.legend(frameon=False, fontsize=8)
    else:
        ax.text(0.5, 0.5, "no validation metrics", ha="center", va="center", transform=ax.transAxes)
    for a in axes:
        _style(a)
    fig.suptitle(f"Learning curves of {run_dir.name}")
    return [_save(fig, _out(run_dir, out_dir) / "learning_curves.png")]


# ----------------------------------------------------------------------------------------
# Fig. 7B: task bars
# ----------------------------------------------------------------------------------------
def task_results(run_dir) -> list[tuple[Path, dict]]:
    """The results of ``selfmodel task`` in ``RUN/tasks/``: (file, record) pairs, by kind in
    the paper's order (touch-any, touch-ee, avoid), then by file name. JSON files there with
    another ``kind`` (or none) are not task results and are left out."""
    folder = RunFolder(_check_run(run_dir)).tasks
    found = []
    for f in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        rec = read_json(f)
        if isinstance(rec, dict) and rec.get("kind") in TASK_KINDS:
            found.append((f, rec))
    return sorted(found, key=lambda fr: (TASK_KINDS.index(fr[1]["kind"]), fr[0].name))


def _paper_ee_key(name: str) -> str:
    """The paper's key (``0.8/0.2``) of a touch-ee method named by the sweep (``0.8/0.2``,
    ``1/0``), or the name itself (``scratch``)."""
    try:
        a, b = (float(x) for x in name.split("/"))
    except ValueError:
        return name
    return f"{a:.1f}/{b:.1f}"


def touch_bars(rec: dict, path: Path) -> list[tuple[str, float, float, tuple[float, float] | None]]:
    """(label, mean, std, paper (mean, std) or None) in metres of a touch-any or touch-ee
    result: the initial pose, a random trial, then the self-model (touch-ee: the scratch
    network and each lambda_EE/lambda_SDF of the sweep)."""
    kind = field_of(rec, path, "kind")
    S = field_of(rec, path, "summary")
    P = PAPER["any" if kind == "touch-any" else "ee"]

    def bar(label, key, pkey):
        st = field_of(S, path, key)
        return (label, field_of(st, path, "mean"), field_of(st, path, "std"), P.get(pkey))

    out = [bar("initial pose", "initial", "initial"), bar("random trial", "random", "random")]
    if kind == "touch-any":
        out.append(bar("self-model", "ours", "ours"))
        return out
    if "scratch" in S:
        out.append(bar("scratch EE network", "scratch", "scratch"))
    for a, b in field_of(rec, path, "sweep"):
        key = f"{a:g}/{b:g}"
        out.append(bar(f"self-model, λEE/λSDF {a:g}/{b:g}", key, _paper_ee_key(key)))
    return out


def _touch_figure(path: Path, rec: dict, out: Path) -> Path:
    bars = touch_bars(rec, path)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.0, 0.75 * len(bars) + 2.5), 3.9))
    x = np.arange(len(bars))
    ax.bar(x - 0.2, [_mm(b[1]) for b in bars], 0.4, yerr=[_mm(b[2]) for b in bars], capsize=3, color=OURS_COLOR,
           label="ours")
    if any(b[3] is not None for b in bars):
        ax.bar(x + 0.2, [_mm(b[3][0]) if b[3] else np.nan for b in bars], 0.4,
               yerr=[_mm(b[3][1]) if b[3] else 0.0 for b in bars], capsize=3, color=PAPER_COLOR, hatch="//",
               label="paper (Chen et al. 2022)")
    ax.set_xticks(x, [b[0] for b in bars], rotation=25, ha="right", fontsize=8)
    what = "any part of the body" if rec["kind"] == "touch-any" else "the end effector"
    ax.set_ylabel("distance to the sphere (mm)")
    ax.set_title(f"Touch a sphere with {what}: {rec.get('n', '?')} tasks, true distances")
    ax.legend(frameon=False)
    _style(ax)
    return _save(fig, out / f"task_{path.stem}.png")


def avoid_rows(rec: dict, path: Path) -> list[tuple[str, int, int, int]]:
    """(rule in words, proposed, collision-free when executed, tasks) per collision rule of an
    avoid result."""
    n = int(field_of(rec, path, "n"))
    out = []
    for rule, R in field_of(rec, path, "rules").items():
        c = field_of(R, path, "checker")
        if rule == "min":
            margin = c.get("margin_m")
            words = "min SDF > margin" + (f" ({_mm(margin):.0f} mm)" if _num(margin) else "")
            if c.get("use_bound") or c.get("margin") == "bound":
                words = "min SDF > error bound"
        else:
            words = "sum of SDF > τ (the paper's)"
        out.append((words, int(field_of(R, path, "proposed")), int(field_of(R, path, "collision_free")), n))
    return out


def _avoid_figure(path: Path, rec: dict, out: Path) -> Path:
    rows = avoid_rows(rec, path)
    P = PAPER["avoid"]
    labels = [r[0] for r in rows] + ["paper (Chen et al. 2022)"]
    proposed = [100.0 * r[1] / r[3] for r in rows] + [float(P["proposed"])]
    free = [100.0 * r[2] / r[1] if r[1] else np.nan for r in rows] + [100.0 * P["collision_free"] / P["proposed"]]
    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(labels) + 2.0), 3.9))
    x = np.arange(len(labels))
    ax.bar(x - 0.2, proposed, 0.4, color=OURS_COLOR, label="trajectories proposed (% of tasks)")
    ax.bar(x + 0.2, free, 0.4, color=INTACT_COLOR, label="collision-free when executed (% of proposed)")
    ax.bar(x[-1:] - 0.2, proposed[-1:], 0.4, color="none", hatch="//", edgecolor="#666")
    ax.bar(x[-1:] + 0.2, free[-1:], 0.4, color="none", hatch="//", edgecolor="#666")
    counts = [(r[1], r[3], r[2], r[1]) for r in rows] + [(P["proposed"], 100, P["collision_free"], P["proposed"])]
    for k, (a, n, b, m) in enumerate(counts):
        ax.annotate(f"{a}/{n}", (x[k] - 0.2, proposed[k]), ha="center", va="bottom", fontsize=7, xytext=(0, 2),
                    textcoords="offset points")
        ax.annotate(f"{b}/{m}", (x[k] + 0.2, free[k] if np.isfinite(free[k]) else 0.0), ha="center", va="bottom",
                    fontsize=7, xytext=(0, 2), textcoords="offset points")
    ax.set_xticks(x, labels, rotation=15, ha="right", fontsize=8)
    ax.set_ylim(0, 135)
    ax.set_yticks(range(0, 101, 20))
    ax.set_ylabel("%")
    ax.set_title(f"Touch with the end effector around the obstacle: {rec['n']} tasks")
    ax.legend(frameon=False, fontsize=8, loc="upper left", ncols=2)
    _style(ax)
    return _save(fig, out / f"task_{path.stem}.png")


def tasks_figure(run_dir, out_dir=None) -> list[Path]:
    """One chart per task result (Fig. 7B), the paper's numbers beside ours."""
    run_dir = _check_run(run_dir)
    results = task_results(run_dir)
    if not results:
        raise MissingInput(f"no task results in {RunFolder(run_dir).tasks} (run `selfmodel task touch-any|touch-ee|avoid "
                           f"--run {run_dir}` first)")
    out = _out(run_dir, out_dir)
    return [(_avoid_figure if rec["kind"] == "avoid" else _touch_figure)(f, rec, out) for f, rec in results]


# ----------------------------------------------------------------------------------------
# Fig. 7C: EE error vs distance to the training set
# ----------------------------------------------------------------------------------------
#: The touch-ee methods of Fig. 7C and their labels.
EE_SERIES = {"0.8/0.2": "self-model EE head (λEE/λSDF 0.8/0.2)", "scratch": "scratch EE network"}


def ee_series(rec: dict, path: Path) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(label, distance of the target to the nearest training EE point (T,), error (T,)),
    metres, of the touch-ee methods of :data:`EE_SERIES` that a touch-ee result holds (none
    when the run had no training EE points to measure against)."""
    rows = field_of(rec, path, "rows")
    if not rows or "target_to_train_ee_m" not in rows[0]:
        return []
    x = np.array([field_of(r, path, "target_to_train_ee_m") for r in rows], float)
    out = []
    for name, label in EE_SERIES.items():
        if name in rows[0]["methods"]:
            y = np.array([field_of(r, path, "methods", name, "error_m") for r in rows], float)
            out.append((label, x, y))
    return out


def ee_generalization_figure(run_dir, out_dir=None) -> list[Path]:
    """EE error vs distance to the nearest training EE position, with linear fits (Fig. 7C)."""
    run_dir = _check_run(run_dir)
    touch_ee = [(f, rec) for f, rec in task_results(run_dir) if rec["kind"] == "touch-ee"]
    if not touch_ee:
        raise MissingInput(f"no touch-ee result in {RunFolder(run_dir).tasks} (run `selfmodel task touch-ee "
                           f"--run {run_dir}`; it needs the EE head of `selfmodel ee-head`)")
    f, rec = touch_ee[-1]
    series = ee_series(rec, f)
    if not series:
        raise MissingInput(f"{f} holds no distances of the targets to the training EE points (the run's dataset "
                           "was not found when the task ran)")
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    colors = [OURS_COLOR, INTACT_COLOR]
    for k, (lab, x, y) in enumerate(series):
        c = colors[k % len(colors)]
        ax.scatter(x * 1e3, y * 1e3, s=12, color=c, alpha=0.75, label=lab)
        if len(x) >= 2 and np.ptp(x) > 0:
            a, b = np.polyfit(x * 1e3, y * 1e3, 1)
            xx = np.linspace(x.min() * 1e3, x.max() * 1e3, 2)
            ax.plot(xx, a * xx + b, color=c, lw=1.5)
    ax.set_xlabel("distance of the target to the nearest training EE position (mm)")
    ax.set_ylabel("EE distance to the sphere (mm)")
    ax.set_title(f"Generalization of the end-effector answer ({len(series[0][1])} tasks, linear fits)")
    ax.legend(frameon=False, fontsize=8)
    _style(ax)
    return [_save(fig, _out(run_dir, out_dir) / "ee_generalization.png")]


# ----------------------------------------------------------------------------------------
# Fig. 8: damage
# ----------------------------------------------------------------------------------------
@dataclass
class DamageCase:
    """One damage case as the damage stage recorded it (metres, degrees)."""

    label: str
    """The damage in words (:meth:`selfmodel.robots.damage.Damage.describe`)."""
    source: Path
    """The file it was read from."""
    errors_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(B,) prediction error of each observation after the damage."""
    reference_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(B,) the intact robot's error at the same commands (or the intact median)."""
    threshold_m: float | None = None
    """The detection threshold."""
    joint_names: tuple[str, ...] = ()
    joint_units: tuple[str, ...] = ()
    """'deg' per joint, 'mm' for a prismatic one (how the two arrays below give it)."""
    commanded_deg: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    inferred_deg: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    """(B, dof) (empty when identification did not run)."""
    epochs: np.ndarray = field(default_factory=lambda: np.zeros(0))
    chamfer_m: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """The recovery curve: mean Chamfer-L1 to the changed robot after each epoch count."""
    intact_m: float | None = None
    """The intact model's Chamfer-L1 on the intact robot (the recovery's reference)."""


def _damage_label(d: dict | None, path: Path) -> str:
    try:
        return Damage.from_dict(d).describe()
    except SelfModelError as e:
        raise SelfModelError(f"{path}: {e}") from None


def _diagnosed(case: DamageCase, diag: dict, path: Path) -> None:
    det = field_of(diag, path, "detection")
    case.errors_m = np.asarray(field_of(det, path, "errors_m"), float)
    case.reference_m = np.asarray(field_of(det, path, "reference_m"), float)
    case.threshold_m = float(field_of(det, path, "threshold_m"))
    case.joint_names = tuple(field_of(diag, path, "joint_names"))
    case.joint_units = tuple(diag.get("joint_units") or ("deg",) * len(case.joint_names))
    case.commanded_deg = np.asarray(field_of(diag, path, "commanded_deg"), float).reshape(-1, len(case.joint_names))
    inferred = field_of(diag, path, "inferred_deg")
    case.inferred_deg = np.asarray(inferred, float).reshape(-1, len(case.joint_names)) if inferred else np.zeros((0, 0))


def _recovered(case: DamageCase, rec: dict, path: Path) -> None:
    curve = field_of(rec, path, "curve")
    case.epochs = np.array([field_of(c, path, "epoch") for c in curve], float)
    case.chamfer_m = np.array([field_of(c, path, "chamfer_mean_m") for c in curve], float)
    intact = rec.get("intact_m")
    case.intact_m = float(intact) if _num(intact) else None


def damage_cases(run_dir) -> list[DamageCase]:
    """The damage cases recorded beside a run (module docstring): those of
    ``RUN-damage/experiment.json``, then the demo's diagnosis ``RUN-damage/diagnosis.json``
    joined with the recovery of the same damage in ``RUN-damage/*/adapt.json``."""
    run = RunFolder(_check_run(run_dir))
    cases: list[DamageCase] = []
    p = run.damage_experiment
    if p.exists():
        rec = read_json(p)
        for row in field_of(rec, p, "cases"):
            c = DamageCase(_damage_label(field_of(row, p, "damage"), p), p)
            _diagnosed(c, field_of(row, p, "diagnosis"), p)
            if row.get("recovery"):
                _recovered(c, row["recovery"], p)
            cases.append(c)
    demo: list[tuple[dict | None, DamageCase]] = []
    p = run.damage_diagnosis
    if p.exists():
        rec = read_json(p)
        dmg = field_of(rec, p, "recorded_damage")
        label = _damage_label(dmg, p)
        if label == "intact":  # a recording (or data that records no damage): name the observations
            label = f"the observations in {Path(str(field_of(rec, p, 'observations'))).name}"
        c = DamageCase(label, p)
        _diagnosed(c, field_of(rec, p, "diagnosis"), p)
        demo.append((dmg, c))
    for ad in run.adapted_runs():
        p = RunFolder(ad).adapt
        rec = read_json(p)
        dmg = field_of(rec, p, "damage")
        c = next((c for d, c in demo if d == dmg and not len(c.epochs)), None)
        if c is None:
            c = DamageCase(_damage_label(dmg, p), p)
            demo.append((dmg, c))
        _recovered(c, rec, p)
    return cases + [c for _, c in demo]


def _gap_figure(cases: list[DamageCase], out: Path) -> Path:
    plt = _plt()
    fig, axes = plt.subplots(1, len(cases), figsize=(max(4.6, 3.4 * len(cases)), 3.8), sharey=True, squeeze=False)
    for ax, c in zip(axes[0], cases):
        x = np.arange(len(c.errors_m))
        ax.bar(x - 0.2, c.reference_m * 1e3, 0.4, color=INTACT_COLOR, label="intact robot, same commands")
        ax.bar(x + 0.2, c.errors_m * 1e3, 0.4, color=DAMAGED_COLOR, label="after the damage")
        if c.threshold_m is not None:
            ax.axhline(c.threshold_m * 1e3, color="#222", ls="--", lw=1.2,
                       label=f"detection threshold ({c.threshold_m * 1e3:.1f} mm)")
        ax.set_xticks(x, [str(i + 1) for i in x])
        ax.set_xlabel("observation")
        ax.set_title(c.label, fontsize=9)
        ax.legend(frameon=False, fontsize=7)
        _style(ax)
    axes[0][0].set_ylabel("prediction error (mm)")
    fig.suptitle("Damage detection: the prediction error at the commanded joints")
    return _save(fig, out / "damage_gap.png")


def _angles_figure(cases: list[DamageCase], out: Path) -> Path:
    from matplotlib.lines import Line2D

    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    joints = list(dict.fromkeys(j for c in cases for j in c.joint_names))
    cmap = plt.get_cmap("tab10")
    markers = "osD^v<>"
    allv = []
    for k, c in enumerate(cases):
        for j, name in enumerate(c.joint_names):
            cd, nd = c.commanded_deg[:, j], c.inferred_deg[:, j]
            allv += [cd, nd]
            ax.scatter(cd, nd, s=22, alpha=0.8, color=cmap(joints.index(name) % 10), marker=markers[k % len(markers)])
    v = np.concatenate(allv)
    lo, hi = float(v.min()) - 5, float(v.max()) + 5
    ax.plot([lo, hi], [lo, hi], color="#999", lw=1, ls="--")
    handles = [Line2D([], [], ls="", marker="o", color=cmap(i % 10), label=n) for i, n in enumerate(joints)]
    if len(cases) > 1:
        handles += [Line2D([], [], ls="", marker=markers[k % len(markers)], color="#444", label=c.label)
                    for k, c in enumerate(cases)]
    handles.append(Line2D([], [], color="#999", ls="--", label="inferred = commanded"))
    ax.legend(handles=handles, frameon=False, fontsize=7)
    slides = any(u == "mm" for c in cases for u in c.joint_units)
    ax.set_xlabel("commanded angle (deg" + ("; a prismatic joint's position, mm)" if slides else ")"))
    ax.set_ylabel("inferred angle (deg" + ("; position, mm)" if slides else ")"))
    ax.set_title("Identification: inferred vs commanded joint angles" + (f"\n{cases[0].label}" if len(cases) == 1 else ""),
                 fontsize=10)
    _style(ax)
    return _save(fig, out / "damage_angles.png")


def _recovery_figure(cases: list[DamageCase], out: Path) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    cmap = plt.get_cmap("tab10")
    for k, c in enumerate(cases):
        col = cmap(k % 10)
        ax.plot(c.epochs, c.chamfer_m * 1e3, "o-", ms=3, color=col, label=f"{c.label}: belief vs the changed robot")
        if c.intact_m is not None:
            ax.axhline(c.intact_m * 1e3, color=col, ls="--", lw=1.1,
                       label=f"intact model on the intact robot ({c.intact_m * 1e3:.1f} mm)")
    ax.set_xlabel("epochs of training on the new observations")
    ax.set_ylabel("Chamfer-L1 (mm)")
    ax.set_ylim(bottom=0)
    ax.set_title("Recovery: learning the changed body")
    ax.legend(frameon=False, fontsize=7)
    _style(ax)
    return _save(fig, out / "damage_recovery.png")


def damage_figure(run_dir, out_dir=None) -> list[Path]:
    """The damage error gap with the detection threshold, inferred vs commanded angles and
    the recovery curves with the intact reference (Fig. 8)."""
    run_dir = _check_run(run_dir)
    cases = damage_cases(run_dir)
    run = RunFolder(run_dir)
    if not cases:
        raise MissingInput(f"no damage results beside {run_dir} (looked for {run.damage_experiment}, "
                           f"{run.damage_diagnosis} and {run.damage}/*/{RunFolder.ADAPT}; run `selfmodel "
                           f"damage-experiment --run {run_dir}` first)")
    out = _out(run_dir, out_dir)
    paths = []
    gap = [c for c in cases if len(c.errors_m)]
    if gap:
        paths.append(_gap_figure(gap, out))
    angles = [c for c in cases if c.inferred_deg.size]
    if angles:
        paths.append(_angles_figure(angles, out))
    rec = [c for c in cases if len(c.epochs)]
    if rec:
        paths.append(_recovery_figure(rec, out))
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
    """Every figure (or ``names``) that the run's files allow; the others with the reason
    (an input that is missing, or one that is not what its stage writes)."""
    run_dir = _check_run(run_dir)
    names = tuple(names) if names else FIGURE_NAMES
    for n in names:
        if n not in FIGURE_FUNCTIONS:
            raise SelfModelError(f"unknown figure {n!r}; use one of {', '.join(FIGURE_NAMES)}")
    results = []
    for n in names:
        try:
            results.append(FigureResult(n, FIGURE_FUNCTIONS[n](run_dir, out_dir)))
        except SelfModelError as e:
            results.append(FigureResult(n, [], str(e), isinstance(e, MissingInput)))
    return results


__all__ = ["DamageCase", "EE_SERIES", "FIGURE_NAMES", "FigureResult", "METRIC_LABELS", "MissingInput", "TASK_KINDS",
           "avoid_rows", "chamfer_figure", "damage_cases", "damage_figure", "ee_generalization_figure", "ee_series",
           "field_of", "learning_curves_figure", "make_figures", "read_json", "read_metrics", "task_results",
           "tasks_figure", "touch_bars"]
