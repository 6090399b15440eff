"""Figures from the stages' JSON, and what happens when the JSON is missing."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from selfmodel.viz import figures as F


def _stat(m, s=0.001):
    return {"mean": m, "std": s, "median": m}


def write_fake_run(d, tasks=True, damage=True):
    d.mkdir(parents=True, exist_ok=True)
    summary = {k: _stat(v) for k, v in dict(chamfer_true=0.004, chamfer_obs=0.005, nn_chamfer_true=0.02,
                                            nn_chamfer_obs=0.021, random_chamfer_true=0.08, random_chamfer_obs=0.081,
                                            sdf_mae_near=0.002, sdf_mae_mid=0.003, iou=0.8, mesh_seconds=1.5).items()}
    (d / "eval.json").write_text(json.dumps({"run": str(d), "split": "test", "poses": [1, 2, 3], "preset": "fast",
                                              "summary": summary, "per_pose": []}))
    rows = [{"step": s, "seconds": s / 10, "loss": 1.0 / (1 + s), "val_near_err_m": 0.01 / (1 + s / 100)}
            for s in range(0, 500, 100)]
    (d / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in rows) + '\n{"step": 6')  # a cut last line
    (d / "run.json").write_text(json.dumps({"format": "selfmodel-run", "preset": "fast",
                                             "status": {"step": 400, "seconds": 60.0, "done": True}}))
    if tasks:
        (d / "tasks").mkdir(exist_ok=True)
        (d / "tasks" / "touch-any.json").write_text(json.dumps({"summary": {
            "initial": _stat(0.1), "random": _stat(0.14), "fast": _stat(0.004), "seconds_per_task": _stat(0.5)}}))
        x = np.linspace(0.0, 0.05, 12)
        (d / "tasks" / "touch-ee.json").write_text(json.dumps({
            "summary": {"scratch": _stat(0.25), "ours": _stat(0.02)},
            "per_task": [{"train_distance_m": float(v), "error_pretrained_m": float(0.01 + 0.1 * v),
                          "error_scratch_m": float(0.01 + 0.5 * v)} for v in x]}))
    if damage:
        (d / "damage").mkdir(exist_ok=True)
        (d / "damage" / "experiment.json").write_text(json.dumps({"cases": [{
            "case": "elbow stuck at 90 deg", "intact_error_m": 0.004, "damaged_error_m": 0.03,
            "diagnosis": "joint elbow is stuck at 90.2 deg",
            "commanded_rad": [[0.1, 0.2, 0.3, 0.4]], "inferred_rad": [[0.1, 0.2, 1.57, 0.4]],
            "recovery": [{"epoch": e, "chamfer_m": 0.03 / (1 + e / 10)} for e in range(0, 101, 10)]}]}))
    return d


def test_every_figure_from_fake_stage_json(tmp_path):
    run = write_fake_run(tmp_path / "run")
    res = {r.name: r for r in F.make_figures(run)}
    assert set(res) == set(F.FIGURE_NAMES)
    for r in res.values():
        assert r.paths and not r.reason, r
        for p in r.paths:
            assert p.exists() and p.stat().st_size > 2000 and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name for p in res["tasks"].paths} == {"task_touch-any.png", "task_touch-ee.png"}
    assert {p.name for p in res["damage"].paths} == {"damage_gap.png", "damage_angles.png", "damage_recovery.png"}


def test_readers_by_shape():
    bars = F.task_bars({"summary": {"initial": _stat(0.1), "ours": _stat(0.02), "seconds": _stat(3.0)},
                        "errors_m": [0.01, 0.03]})
    labels = [b[0] for b in bars]
    assert "initial" in labels and "ours" in labels and "errors_m" in labels
    assert not any("second" in l for l in labels), "times are left out"
    assert F._paper_value("touch-any", "initial") == F.PAPER_TASKS["touch-any"]["initial"]
    assert F._paper_value("touch-ee", "fast (0.8/0.2)") == F.PAPER_TASKS["touch-ee"]["ours"]
    s = F.ee_series({"pretrained": {"nearest_train_m": [0, 1, 2], "error_m": [1, 1, 1]}})
    assert len(s) == 1 and s[0][0] == "pretrained / error_m"
    parts = F.damage_parts({"intact_err": 0.01, "damaged_err": 0.02, "epochs": [0, 10], "chamfer_m": [0.02, 0.01]})
    assert parts["gap"] and parts["recovery"]


def test_damage_experiment_json_beside_the_run(tmp_path):
    """`selfmodel damage-experiment` writes RUN-damage/experiment.json next to the run."""
    run = write_fake_run(tmp_path / "run-fast", tasks=False, damage=False)
    d = tmp_path / "run-fast-damage"
    d.mkdir()
    det = {"errors_m": [0.03, 0.035], "reference_m": [0.004, 0.005], "gaps_m": [0.026, 0.03], "paired": [True, True]}
    case = {"case": "stuck:elbow:90", "summary": "joint elbow is stuck at 90.2 deg", "kind": "stuck",
            "diagnosis": {"detection": det, "joint_names": ["waist", "shoulder", "elbow", "wrist_angle"],
                          "commanded_deg": [[1, 2, 3, 4], [5, 6, 7, 8]], "inferred_deg": [[1, 2, 90, 4], [5, 6, 90, 8]]},
            "recovery": {"curve": [{"epoch": e, "train_seconds": e, "chamfer_mean_m": 0.02 / (1 + e)} for e in (0, 10, 20)]}}
    (d / "experiment.json").write_text(json.dumps({"cases": [case]}))
    parts = F.damage_parts(json.loads((d / "experiment.json").read_text()))
    assert np.allclose(parts["gap"][0][1:], (0.0045, 0.0325))
    assert np.allclose(parts["angles"][0][2][[2, 6]], 90.0), "degrees stay degrees"
    assert len(parts["recovery"]) == 1
    paths = F.damage_figure(run)
    assert {p.name for p in paths} == {"damage_gap.png", "damage_angles.png", "damage_recovery.png"}
    from selfmodel.viz.viewer import damage_summary

    assert "stuck at 90.2 deg" in damage_summary(run)


def test_the_tasks_stage_layout(tmp_path):
    """`selfmodel task touch-ee` writes RUN/tasks/touch-ee-nN-sS.json: summary per method, rows."""
    run = write_fake_run(tmp_path / "run", tasks=False, damage=False)
    (run / "tasks").mkdir()
    rows = [{"task": {"index": i}, "initial_m": 0.3, "random_m": 0.35, "target_to_train_ee_m": 0.01 * i,
             "methods": {"0.8/0.2": {"error_m": 0.002 + 0.01 * i * 0.01}, "scratch": {"error_m": 0.01 + 0.05 * i * 0.01}}}
            for i in range(70)]
    summary = {"initial": {**_stat(0.3), "n": 70}, "random": _stat(0.35),
               "0.8/0.2": {**_stat(0.004), "seconds": 0.4, "within_5mm": 60}, "scratch": {**_stat(0.03), "seconds": 0.4}}
    (run / "tasks" / "touch-ee-n70-s0.json").write_text(json.dumps({"kind": "touch-ee", "summary": summary, "rows": rows}))
    bars = F.task_bars(json.loads((run / "tasks" / "touch-ee-n70-s0.json").read_text()))
    assert [b[0] for b in bars] == ["initial", "random", "0.8/0.2", "scratch"]
    assert F._paper_value("touch-ee-n70-s0", "0.8/0.2") == (0.0274, 0.0070)
    series = F.ee_series(json.loads((run / "tasks" / "touch-ee-n70-s0.json").read_text()))
    assert [s[0] for s in series] == ["0.8/0.2", "scratch"] and len(series[0][1]) == 70
    assert F.tasks_figure(run) and F.ee_generalization_figure(run)


def test_missing_inputs_say_what_was_looked_for(tmp_path):
    run = write_fake_run(tmp_path / "bare", tasks=False, damage=False)
    (run / "eval.json").unlink()
    res = {r.name: r for r in F.make_figures(run)}
    assert res["learning_curves"].paths
    assert "eval.json" in res["chamfer"].reason and "selfmodel eval" in res["chamfer"].reason
    assert "tasks/*.json" in res["tasks"].reason
    assert "damage" in res["damage"].reason
    with pytest.raises(F.MissingInput, match="no .*eval.json"):
        F.chamfer_figure(run)
    (run / "eval.json").write_text("{not json")
    with pytest.raises(F.SelfModelError, match="not valid JSON"):
        F.chamfer_figure(run)
    with pytest.raises(F.SelfModelError, match="unknown figure"):
        F.make_figures(run, names=["nope"])


def test_cli_figures(tmp_path):
    cmd = [sys.executable, "-m", "selfmodel.cli", "figures", "--run"]
    r = subprocess.run(cmd + [str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "not found" in r.stderr
    assert "Traceback" not in r.stderr
    run = write_fake_run(tmp_path / "run", tasks=False, damage=False)
    r = subprocess.run(cmd + [str(run), "--only", "chamfer"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert (run / "figures" / "chamfer.png").exists()
