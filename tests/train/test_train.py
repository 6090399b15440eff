import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.train import preset_config, train
from selfmodel.train.checkpoint import load_tensors, read_run


def _cfg(**kw):
    base = dict(steps=60, poses_per_step=4, points_per_pose=512, val_every_s=1e9, checkpoint_every_s=1e9, threads=1)
    base.update(kw)
    return preset_config(kw.pop("preset", "fast"), **{k: v for k, v in base.items() if k != "preset"})


def test_fast_training_lowers_the_loss_and_gets_the_sign_right(box_arm_dataset, tmp_path):
    run = train(box_arm_dataset, tmp_path / "run", _cfg(steps=250), progress=False)
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    rec = read_run(run)
    assert rec["status"]["done"] and rec["status"]["step"] == 250
    assert rows[-1]["val_surface_abs_m"] < 0.02
    m = LearnedSelfModel.load(run)
    q = np.array([0.7])
    # inside the base box, inside the arm box (rotated with the joint), and well outside
    c, s = np.cos(0.7), np.sin(0.7)
    inside = np.array([[0.0, 0.0, 0.05], [0.2 * c, 0.2 * s, 0.19]])  # 5 cm and 2 cm deep
    outside = np.array([[0.0, 0.0, 0.6], [-0.35, 0.35, 0.3], [0.3, -0.3, 0.05]])
    d_in, d_out = m.sdf(inside, q), m.sdf(outside, q)
    assert np.all(d_in < 0), d_in
    assert np.all(d_out > 0.02), d_out


def test_paper_preset_trains(box_arm_dataset, tmp_path):
    run = train(box_arm_dataset, tmp_path / "paper", _cfg(preset="paper", steps=3, points_per_pose=128), progress=False)
    m = LearnedSelfModel.load(run)
    assert sum(p.numel() for p in m.net.parameters()) == 248_321 - 3 * 128  # dof 1 instead of 4
    assert np.isfinite(m.sdf(np.zeros((4, 3)), [0.1])).all()


def test_same_seed_same_weights(box_arm_dataset, tmp_path):
    a = train(box_arm_dataset, tmp_path / "a", _cfg(steps=15, seed=3), progress=False)
    b = train(box_arm_dataset, tmp_path / "b", _cfg(steps=15, seed=3), progress=False)
    wa, wb = load_tensors(a / "weights.safetensors"), load_tensors(b / "weights.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_save_load_round_trip_is_bit_exact(box_arm_dataset, tmp_path):
    from selfmodel.model.registry import build_model

    run = train(box_arm_dataset, tmp_path / "r", _cfg(steps=5), progress=False)
    m = LearnedSelfModel.load(run)
    rec = read_run(run)
    net = build_model("fast", m.normalizer, rec["model_config"])
    net.load_state_dict(load_tensors(run / "weights.safetensors"))
    x = torch.rand(1, 100, 3) * 2 - 1
    qn = torch.zeros(1, 1)
    with torch.no_grad():
        assert torch.equal(net(x, qn), m.net(x, qn))


def test_resume_after_a_kill_equals_an_uninterrupted_run(box_arm_dataset, tmp_path):
    out = tmp_path / "killed"
    code = (
        "import sys; from selfmodel.train import preset_config, train; "
        "cfg = preset_config('fast', steps=400, poses_per_step=4, points_per_pose=512, val_every_s=1e9, "
        "checkpoint_every_s=0.0, threads=1); "
        f"train({str(box_arm_dataset)!r}, {str(out)!r}, cfg, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 120
    while time.time() < deadline:
        if (out / "run.json").exists() and read_run(out)["status"]["step"] >= 5:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    st = read_run(out)["status"]
    assert 5 <= st["step"] < 400 and not st["done"]
    cfg = preset_config("fast", steps=400, poses_per_step=4, points_per_pose=512, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    train(box_arm_dataset, out, cfg, resume=True, progress=False)
    ref = train(box_arm_dataset, tmp_path / "ref", cfg, progress=False)
    wa, wb = load_tensors(out / "weights.safetensors"), load_tensors(ref / "weights.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_refuses_existing_run_and_bad_numbers(box_arm_dataset, tmp_path):
    from selfmodel.cli import main

    run = train(box_arm_dataset, tmp_path / "r", _cfg(steps=2), progress=False)
    with pytest.raises(SelfModelError, match="already exists"):
        train(box_arm_dataset, run, _cfg(steps=2), progress=False)
    # --overwrite replaces the run with what was derived from its weights; other files stay
    (run / "ee_head.safetensors").write_bytes(b"stale")
    (run / "tasks").mkdir()
    (run / "tasks" / "avoid-seed0-n10.json").write_text("{}")
    (run / "notes.txt").write_text("mine")
    train(box_arm_dataset, run, _cfg(steps=2), overwrite=True, progress=False)
    assert not (run / "ee_head.safetensors").exists() and not (run / "tasks").exists()
    assert (run / "notes.txt").read_text() == "mine" and (run / "weights.safetensors").exists()
    assert main(["train", "--data", str(box_arm_dataset), "--out", str(tmp_path / "x"), "--minutes", "-1"]) == 2
    assert main(["train", "--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "y")]) == 2
    assert main(["train", "--data", str(box_arm_dataset), "--out", str(tmp_path / "z"), "--fast.rediscover-at", "1.5"]) == 2
    assert not (tmp_path / "z").exists()


def test_a_joint_the_estimate_missed_is_found_again_during_training(box_arm_dataset, tmp_path, monkeypatch):
    """The chain estimate reports the arm's joint unobserved (as it does for the panda's fingers
    in its coarse frames): part of the way through the budget, training looks for it again in
    the model's frames, finds the turn about z and gives the arm a part; run.json records it.
    With the search switched off (the control) the joint stays unobserved."""
    from dataclasses import replace

    from selfmodel.train import chain_init

    real = chain_init.estimate_chain_from_dataset

    def missed(*a, **k):
        est = real(*a, **k)
        return replace(est, observed=np.array([False]), axes=np.array([[1.0, 0.0, 0.0]]), axis_strength_m=np.zeros(1),
                       part_radii_m=np.array([est.part_radii_m[0], 0.0]))

    monkeypatch.setattr(chain_init, "estimate_chain_from_dataset", missed)
    cfg = _cfg(steps=40)
    run = train(box_arm_dataset, tmp_path / "run", cfg, progress=False)
    rec = read_run(run)["rediscovery"]
    assert rec["names"] == ["turn"] and rec["prismatic"] == [False] and rec["parents"] == [-1], rec
    assert rec["at_fraction"] >= cfg.fast.rediscover_at
    assert rec["hand_over"]["turn"]["parent_part"] == 0, rec  # the base gave up the region the arm sweeps
    assert rec["restarted_moments"] > 0, rec  # the found part's optimizer rows start afresh
    st = LearnedSelfModel.load(run).structure()
    assert st.joints[0].observed
    assert abs(st.joints[0].axis[2]) > np.cos(np.radians(3.0)), st.joints[0].axis
    off = train(box_arm_dataset, tmp_path / "off", replace(cfg, fast=replace(cfg.fast, rediscover_at=0.0)), progress=False)
    assert "rediscovery" not in read_run(off)
    assert not LearnedSelfModel.load(off).structure().joints[0].observed
