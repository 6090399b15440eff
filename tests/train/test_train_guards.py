"""Training refuses to learn from NaN: a non-finite loss stops the run with one clear error
before the update, and the last good checkpoint stays the resume point."""

from __future__ import annotations

import math

import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.train import loop, preset_config, train
from selfmodel.train.checkpoint import CHECKPOINT, load_tensors, load_tensors_with_metadata, read_run


def _cfg(**kw):
    return preset_config("fast", **{**dict(steps=6, poses_per_step=2, points_per_pose=256, val_every_s=1e9,
                                           checkpoint_every_s=0.0, threads=1), **kw})


def test_a_non_finite_loss_stops_training_and_keeps_the_last_checkpoint(box_arm_dataset, tmp_path, monkeypatch):
    real, calls = loop._fast_loss, []

    def diverges_at_step_4(*args, **kwargs):
        loss = real(*args, **kwargs)
        calls.append(1)
        return loss * math.nan if len(calls) == 4 else loss

    monkeypatch.setattr(loop, "_fast_loss", diverges_at_step_4)
    run = tmp_path / "run"
    with pytest.raises(SelfModelError, match="the loss became nan"):
        train(box_arm_dataset, run, _cfg(), progress=False)
    _, meta = load_tensors_with_metadata(run / CHECKPOINT)
    assert int(meta["step"]) == 3  # checkpointed after every good step, not after the bad one
    weights = load_tensors(run / "weights.safetensors")
    assert all(torch.isfinite(v).all() for v in weights.values() if v.is_floating_point())
    assert read_run(run)["status"]["step"] == 3 and not read_run(run)["status"]["done"]
    monkeypatch.setattr(loop, "_fast_loss", real)
    train(box_arm_dataset, run, _cfg(), resume=True, progress=False)
    assert read_run(run)["status"]["done"] and read_run(run)["status"]["step"] == 6


def test_a_non_finite_loss_before_any_checkpoint_leaves_no_folder(box_arm_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(loop, "_fast_loss", lambda *a, **k: torch.tensor(math.inf, requires_grad=True))
    with pytest.raises(SelfModelError, match="the loss became inf"):
        train(box_arm_dataset, tmp_path / "new" / "run", _cfg(), progress=False)
    assert not (tmp_path / "new").exists()


def test_overwrite_keeps_the_old_run_when_the_new_one_fails_to_start(box_arm_dataset, tmp_path, monkeypatch):
    run = train(box_arm_dataset, tmp_path / "run", _cfg(), progress=False)
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}

    def fails(*args, **kwargs):
        raise SelfModelError("preparation failed")

    monkeypatch.setattr(loop, "_FastData", fails)
    with pytest.raises(SelfModelError, match="preparation failed"):
        train(box_arm_dataset, run, _cfg(steps=3), overwrite=True, progress=False)
    after = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    assert after == before  # nothing of the old run was removed or changed
