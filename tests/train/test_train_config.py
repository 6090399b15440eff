"""TrainConfig's layout: the fast preset's settings nested under ``fast``, presets overridden
through preset_config, and run.json records of either layout (flat before the nesting) read
by one function."""

import json
import shutil
from dataclasses import asdict, replace

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.train import PRESETS, FastTrainConfig, TrainConfig, preset_config, train_config_from_dict
from selfmodel.train.chain_init import ChainInitConfig
from selfmodel.train.evidence import EvidenceConfig
from selfmodel.train.registration import RegistrationConfig
from selfmodel.train.samples import SampleConfig


def _flat(d: dict) -> dict:
    """A run.json train_config as versions before the nesting wrote it."""
    d = dict(d)
    d.update(d.pop("fast"))
    return d


def _stored(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))  # as train() writes it: tuples become lists


# a setting changed at every level, tuples (of tuples) included
CHANGED = replace(
    PRESETS["fast"], minutes=2.5, seed=7, lr=1e-3,
    fast=FastTrainConfig(truncation_m=0.04, bf16=False, calibrate_joints=True, max_poses=123, calibrate_cameras=False,
                         samples=replace(SampleConfig(), surface=64, near_sigma_m=(0.001, 0.02), free_space=False),
                         chain_init=replace(ChainInitConfig(), structure="chain", search=((0.3, 7), (0.05, 3))),
                         registration=replace(RegistrationConfig(), enabled=False, poses=20),
                         evidence=replace(EvidenceConfig(), calibration_rot_deg=0.3, poses=50)))


@pytest.mark.parametrize("cfg", [PRESETS["fast"], PRESETS["paper"], CHANGED], ids=["fast", "paper", "changed"])
def test_an_old_flat_train_config_reads_as_the_nested_one(cfg):
    nested = _stored(cfg)
    assert "samples" not in nested and nested["fast"]["samples"]["near_sigma_m"] == list(cfg.fast.samples.near_sigma_m)
    assert train_config_from_dict(nested) == cfg
    assert train_config_from_dict(_flat(nested)) == cfg


def test_a_stored_train_config_lacking_or_adding_settings_still_reads():
    old = _flat(_stored(CHANGED))
    del old["max_poses"], old["evidence"]["poses"], old["lr"]  # written before these settings existed
    old["retired_setting"] = 1  # and settings this version no longer has
    old["samples"]["retired_too"] = 2
    got = train_config_from_dict(old)
    assert got.fast.max_poses == PRESETS["fast"].fast.max_poses and got.lr == PRESETS["fast"].lr
    assert got.fast.evidence.poses == EvidenceConfig().poses and got.fast.evidence.calibration_rot_deg == 0.3
    assert got == replace(CHANGED, lr=PRESETS["fast"].lr, fast=replace(
        CHANGED.fast, max_poses=PRESETS["fast"].fast.max_poses, evidence=replace(CHANGED.fast.evidence, poses=1000)))
    with pytest.raises(SelfModelError, match="train_config"):
        train_config_from_dict([1, 2])


def test_preset_config_overrides_nested_settings_by_dict_or_dataclass():
    cfg = preset_config("fast", minutes=3, threads=1, steps=None,
                        fast={"max_poses": 10, "samples": {"surface": 64}, "evidence": {"enabled": False},
                              "chain_init": replace(ChainInitConfig(), structure="chain")})
    base = PRESETS["fast"]
    assert cfg == replace(base, minutes=3, threads=1, fast=replace(
        base.fast, max_poses=10, samples=replace(base.fast.samples, surface=64),
        evidence=replace(base.fast.evidence, enabled=False), chain_init=replace(base.fast.chain_init, structure="chain")))
    assert preset_config("paper", minutes=2) == replace(PRESETS["paper"], minutes=2)
    # the flat names of before the nesting, and names nowhere, are one clear error
    with pytest.raises(SelfModelError, match=r"max_poses \(the fast preset's settings are under fast="):
        preset_config("fast", max_poses=10)
    with pytest.raises(SelfModelError, match=r"fast\.samples\.nothing"):
        preset_config("fast", fast={"samples": {"nothing": 1}})


def test_adapt_reads_the_original_runs_settings_from_either_layout():
    from selfmodel.damage.recover import _train_config_of

    rec = {"preset": "fast", "train_config": _stored(CHANGED)}
    got = _train_config_of(rec)
    assert got == _train_config_of({**rec, "train_config": _flat(rec["train_config"])})
    # the run's batch shape, lr, samples and switches; this call's budget and seed; this
    # version's chain estimate, registration and evidence settings
    base = PRESETS["fast"]
    assert got.lr == 1e-3 and got.fast.samples == CHANGED.fast.samples and got.fast.max_poses == 123
    assert not got.fast.calibrate_cameras and got.fast.truncation_m == 0.04 and not got.fast.bf16
    assert (got.minutes, got.seed) == (base.minutes, base.seed)
    assert (got.fast.chain_init, got.fast.registration, got.fast.evidence) == (
        base.fast.chain_init, base.fast.registration, base.fast.evidence)


def test_rebuild_evidence_reads_a_run_written_flat(box_arm_run, tmp_path):
    """A run trained before the nesting (its run.json train_config flat) gets the same bound
    again, and its stored evidence settings stay where that layout keeps them."""
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.train.loop import rebuild_evidence

    run = tmp_path / "old"
    shutil.copytree(box_arm_run, run)
    rec = json.loads((run / "run.json").read_text())
    rec["train_config"] = _flat(rec["train_config"])
    (run / "run.json").write_text(json.dumps(rec))
    p = np.random.default_rng(4).uniform(-0.2, 0.2, (300, 3)) + [0, 0, 0.2]
    _, b0 = LearnedSelfModel.load(run).sdf(p, [0.2], return_bound=True)
    rebuild_evidence(run, replace(EvidenceConfig(), coverage=0.95))
    _, b1 = LearnedSelfModel.load(run).sdf(p, [0.2], return_bound=True)
    assert np.allclose(b0, b1, atol=1e-6)
    tc = json.loads((run / "run.json").read_text())["train_config"]
    assert "fast" not in tc and tc["evidence"] == json.loads(json.dumps(asdict(EvidenceConfig())))  # tuples as JSON lists
