"""Figures from what the stages really write (eval, metrics, tasks, EE head, damage), read by
name; and what happens when an input is missing or is not what its stage writes."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.run import RunFolder
from selfmodel.tasks.experiment import PAPER, oracle_subject, run_task
from selfmodel.tasks.touch import TouchOptions
from selfmodel.viz import figures as F
from viz_fixtures import bare_copy, staged_run  # noqa: F401 (a fixture)

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture()
def drawn(monkeypatch):
    """The matplotlib figures the figure functions save, by file name (to read their axes)."""
    figs = {}
    save = F._save

    def keep(fig, path):
        figs[path.name] = fig
        return save(fig, path)

    monkeypatch.setattr(F, "_save", keep)
    return figs


def _texts(fig) -> list[str]:
    """Every legend entry, axis label and title of a figure."""
    out = [fig._suptitle.get_text()] if fig._suptitle is not None else []
    for ax in fig.axes:
        out += [ax.get_xlabel(), ax.get_ylabel(), ax.get_title()]
        if ax.get_legend() is not None:
            out += [t.get_text() for t in ax.get_legend().get_texts()]
        out += [t.get_text() for t in ax.get_xticklabels()]
    return [t for t in out if t]


def test_every_figure_from_the_stages_outputs(staged_run, tmp_path, drawn):
    out = tmp_path / "figs"
    res = {r.name: r for r in F.make_figures(staged_run, out)}
    assert set(res) == set(F.FIGURE_NAMES)
    for r in res.values():
        assert r.paths and not r.reason, r
        for p in r.paths:
            assert p.parent == out and p.read_bytes()[:8] == PNG and p.stat().st_size > 2000
    assert {p.name for p in res["tasks"].paths} == {"task_touch-any-n2-s0.png", "task_touch-ee-n2-s0.png",
                                                    "task_avoid-n2-s0.png"}
    assert {p.name for p in res["damage"].paths} == {"damage_gap.png", "damage_angles.png", "damage_recovery.png"}
    for name, fig in drawn.items():
        texts = _texts(fig)
        keys = [t for t in texts if ".json" in t or " / " in t or re.search(r"\b[a-z0-9]+(_[a-z0-9]+)+\b", t)]
        assert not keys, (name, keys)  # readable legends and labels: no JSON paths or keys
        units = [ax.get_ylabel() for ax in fig.axes if ax.get_ylabel()]
        if name != "task_avoid-n2-s0.png" and name != "damage_angles.png":
            assert all("(mm)" in u or "loss" in u for u in units), (name, units)  # millimetres throughout


def test_task_bars_read_the_tasks_stage_by_name(staged_run, drawn, tmp_path):
    results = {rec["kind"]: (f, rec) for f, rec in F.task_results(staged_run)}
    assert list(results) == ["touch-any", "touch-ee", "avoid"]
    f, rec = results["touch-any"]
    bars = F.touch_bars(rec, f)
    assert [b[0] for b in bars] == ["initial pose", "random trial", "self-model"]
    assert bars[2][1] == rec["summary"]["ours"]["mean"] and bars[0][3] == PAPER["any"]["initial"]
    f, rec = results["touch-ee"]
    labels = [b[0] for b in F.touch_bars(rec, f)]
    assert labels[2] == "scratch EE network" and "self-model, λEE/λSDF 0.8/0.2" in labels
    paper = {b[0]: b[3] for b in F.touch_bars(rec, f)}
    assert paper["self-model, λEE/λSDF 1/0"] == PAPER["ee"]["1.0/0.0"]  # the sweep's keys meet the paper's
    f, rec = results["avoid"]
    rows = F.avoid_rows(rec, f)
    assert [r[0] for r in rows] == ["min SDF > margin (20 mm)"]
    assert all(r[3] == 2 and 0 <= r[2] <= r[1] <= 2 for r in rows)
    F.tasks_figure(staged_run, tmp_path)
    fig = drawn["task_touch-any-n2-s0.png"]
    heights = [p.get_height() for p in fig.axes[0].patches]
    assert np.isclose(heights[2], 1e3 * rec_mean(results["touch-any"][1])), "our bars are in mm"
    assert np.isclose(heights[3], 1e3 * PAPER["any"]["initial"][0]), "the paper's beside them"


def rec_mean(rec: dict) -> float:
    return rec["summary"]["ours"]["mean"]


def test_ee_generalization_from_the_touch_ee_rows(staged_run, drawn, tmp_path):
    (f, rec), = [fr for fr in F.task_results(staged_run) if fr[1]["kind"] == "touch-ee"]
    series = F.ee_series(rec, f)
    assert [s[0] for s in series] == list(F.EE_SERIES.values())
    x = [r["target_to_train_ee_m"] for r in rec["rows"]]
    assert np.allclose(series[0][1], x) and np.allclose(series[1][2], [r["methods"]["scratch"]["error_m"] for r in rec["rows"]])
    F.ee_generalization_figure(staged_run, tmp_path)
    ax = drawn["ee_generalization.png"].axes[0]
    assert np.allclose(np.sort(ax.collections[0].get_offsets()[:, 0]), np.sort(np.asarray(x) * 1e3))


def test_damage_figures_draw_the_threshold_the_joints_and_the_intact_reference(staged_run, drawn, tmp_path):
    exp = json.loads(RunFolder(staged_run).damage_experiment.read_text())
    case, = F.damage_cases(staged_run)
    assert case.label == "joint turn stuck at 45.0 deg"
    det = exp["cases"][0]["diagnosis"]["detection"]
    assert case.threshold_m == det["threshold_m"] and np.allclose(case.errors_m, det["errors_m"])
    assert case.intact_m == exp["cases"][0]["recovery"]["intact_m"] and len(case.epochs) == 3
    F.damage_figure(staged_run, tmp_path)
    gap = drawn["damage_gap.png"].axes[0]
    assert any(np.allclose(line.get_ydata(), 1e3 * case.threshold_m) for line in gap.get_lines())
    assert any(t.startswith("detection threshold") for t in _texts(drawn["damage_gap.png"]))
    rec = drawn["damage_recovery.png"].axes[0]
    assert any(np.allclose(line.get_ydata(), 1e3 * case.intact_m) for line in rec.get_lines())
    assert any(t.startswith("intact model on the intact robot") for t in _texts(drawn["damage_recovery.png"]))
    angles = drawn["damage_angles.png"]
    assert "turn" in _texts(angles) and "inferred = commanded" in _texts(angles)  # one colour per joint, named


def test_figures_of_the_oracle_touch_any(tmp_path, drawn):
    """`selfmodel.tasks.experiment.run_task` on the exact oracle, 2 tasks: its result draws."""
    import torch

    torch.set_num_threads(1)
    res, files = run_task(oracle_subject("wx200"), "touch-any", RunFolder(tmp_path).tasks, n=2,
                          options=TouchOptions(starts=16, iterations=80))
    paths = F.tasks_figure(tmp_path)
    assert [p.name for p in paths] == [f"task_{files[0].stem}.png"] and paths[0].read_bytes()[:8] == PNG
    heights = [p.get_height() for p in drawn[paths[0].name].axes[0].patches]
    assert np.isclose(heights[2], 1e3 * res["summary"]["ours"]["mean"]) and heights[2] < 5.0  # mm; the oracle touches


def test_missing_and_malformed_inputs_say_what_and_where(box_arm_run, tmp_path):
    run = bare_copy(box_arm_run, tmp_path / "bare")
    res = {r.name: r for r in F.make_figures(run)}
    assert res["learning_curves"].paths  # train wrote metrics.jsonl
    for name in ("chamfer", "tasks", "ee_generalization", "damage"):
        assert not res[name].paths and res[name].input_missing, res[name]
    assert "eval.json" in res["chamfer"].reason and "selfmodel eval" in res["chamfer"].reason
    assert "selfmodel task" in res["tasks"].reason and "damage-experiment" in res["damage"].reason
    with pytest.raises(F.MissingInput, match="no .*eval.json"):
        F.chamfer_figure(run)
    (run / "eval.json").write_text("{not json")
    with pytest.raises(SelfModelError, match="not valid JSON"):
        F.chamfer_figure(run)
    (run / "eval.json").write_text(json.dumps({"summary": {"chamfer_true": {"mean": 0.01, "std": 0.001}}}))
    with pytest.raises(SelfModelError, match=r"eval.json has no summary.nn_chamfer_true: it is not what its stage"):
        F.chamfer_figure(run)
    RunFolder(run).tasks.mkdir()
    (RunFolder(run).tasks / "touch-any-n1-s0.json").write_text(json.dumps({"kind": "touch-any", "n": 1}))
    (RunFolder(run).tasks / "notes.json").write_text(json.dumps({"what": "a user's file, not a task result"}))
    r = {x.name: x for x in F.make_figures(run, names=["tasks"])}["tasks"]
    assert not r.input_missing and "touch-any-n1-s0.json has no summary" in r.reason
    with pytest.raises(SelfModelError, match="unknown figure"):
        F.make_figures(run, names=["nope"])


def test_cli_figures(staged_run, tmp_path):
    cmd = [sys.executable, "-m", "selfmodel.cli", "figures", "--run"]
    r = subprocess.run(cmd + [str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "not found" in r.stderr
    assert "Traceback" not in r.stderr
    r = subprocess.run(cmd + [str(staged_run), "--out", str(tmp_path / "f"), "--only", "chamfer", "damage"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "f").iterdir()) == ["chamfer.png", "damage_angles.png", "damage_gap.png",
                                                                   "damage_recovery.png"]
