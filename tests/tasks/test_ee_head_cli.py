"""The EE head on a tiny trained run, and the planning subcommands."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from selfmodel.cli import main
from selfmodel.errors import SelfModelError
from selfmodel.tasks.ee_head import HEAD_FILE, REPORT_FILE, SCRATCH_FILE, EEHeadConfig, EEPredictor, train_ee_head


def test_ee_head_and_scratch_train_save_and_predict(box_arm_run):
    from selfmodel.data import Dataset
    from selfmodel.train.checkpoint import read_run

    rec = read_run(box_arm_run)
    ds = Dataset(box_arm_run / rec["dataset"]["path"])  # stored relative to the run folder
    tr, te = np.asarray(rec["split"]["train"]), np.asarray(rec["split"]["test"])
    trivial = np.linalg.norm(ds.gather("ee_m", te) - ds.gather("ee_m", tr).mean(0), axis=1).mean()
    for scratch in (False, True):
        rep = train_ee_head(box_arm_run, scratch, EEHeadConfig(steps=400, lr_scratch=1e-3))
        assert (box_arm_run / (SCRATCH_FILE if scratch else HEAD_FILE)).exists()
        assert rep["errors"]["test"]["mean_m"] < trivial  # better than guessing the mean EE point
        ee = EEPredictor.from_run(box_arm_run, scratch=scratch)
        q = torch.tensor(ds.joints_rad[te], dtype=torch.float32, requires_grad=True)
        p = ee(q)
        assert p.shape == (len(te), 3)
        p.sum().backward()
        assert q.grad is not None and torch.isfinite(q.grad).all()
        err = np.linalg.norm(p.detach().numpy() - ds.gather("ee_m", te), axis=1).mean()
        assert err == pytest.approx(rep["errors"]["test"]["mean_m"], rel=1e-3, abs=1e-5)
    report = json.loads((box_arm_run / REPORT_FILE).read_text())
    assert set(report) == {"head", "scratch"}


def test_ee_head_missing_is_a_clear_error(tmp_path):
    with pytest.raises(SelfModelError, match="ee-head"):
        EEPredictor.from_run(tmp_path)


def test_cli_task_touch_any_on_oracle(tmp_path, capsys):
    out = tmp_path / "res"
    rc = main(["task", "touch-any", "--oracle", "--n", "2", "--out", str(out), "--starts", "32"])
    assert rc == 0
    assert "touch-any: 100%" in capsys.readouterr().err  # the progress bar (off with --quiet)
    res = json.loads((out / "touch-any-n2-s0.json").read_text())
    assert res["summary"]["ours"]["mean"] < 0.003 and len(res["rows"]) == 2
    assert "Visual self-model" in (out / "touch-any-n2-s0.md").read_text()
    # refuses to overwrite; bad input is one line
    assert main(["task", "touch-any", "--oracle", "--n", "2", "--out", str(out), "--quiet"]) != 0
    assert main(["task", "avoid", "--run", str(tmp_path / "nope")]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("selfmodel: error: ") and "Traceback" not in "".join(err)


def test_cli_task_on_a_baked_run(box_arm_run, tmp_path, capsys):
    """A fast run answers from its part grids by default, keeps them in the run folder, and says
    so in the result; --no-bake answers from the networks and writes no grids."""
    import shutil

    from selfmodel.run import RunFolder

    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run)
    RunFolder(run).baked.unlink(missing_ok=True)
    out = tmp_path / "res"
    args = ["--n", "2", "--starts", "16", "--quiet"]
    assert main(["task", "touch-any", "--run", str(run), "--no-bake", "--out", str(tmp_path / "nets"), *args]) == 0
    res = json.loads((tmp_path / "nets" / "touch-any-n2-s0.json").read_text())
    assert res["subject"].startswith("fast (") and not RunFolder(run).baked.exists()
    assert main(["task", "touch-any", "--run", str(run), "--out", str(out), *args]) == 0
    res = json.loads((out / "touch-any-n2-s0.json").read_text())
    assert res["subject"].startswith("fast, baked (") and len(res["rows"]) == 2
    assert RunFolder(run).baked.exists()


def test_cli_ee_head(box_arm_run, capsys):
    assert main(["ee-head", "--run", str(box_arm_run), "--steps", "50"]) == 0
    cap = capsys.readouterr()
    assert "test EE error" in cap.out and "EE head: 100%" in cap.err
    assert main(["ee-head", "--run", str(box_arm_run), "--steps", "50", "--quiet"]) == 0
    assert capsys.readouterr().err == ""
