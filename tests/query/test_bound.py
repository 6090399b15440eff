"""The calibrated error bound: sdf(x, q, return_bound=True)."""

import numpy as np
import pytest
import torch

from selfmodel.data import Dataset
from selfmodel.errors import SelfModelError
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.query.oracle import OracleSelfModel


@pytest.fixture(scope="module")
def model(box_arm_run):
    return LearnedSelfModel.load(box_arm_run)


def test_bound_comes_with_the_same_distances_batched_or_not(model):
    assert model.has_bound
    rng = np.random.default_rng(0)
    lo, hi = model.bounds_m
    p = rng.uniform(lo, hi, (3, 200, 3))
    q = rng.uniform(*model.joint_limits_rad, (3, 1))
    d, b = model.sdf(p, q, return_bound=True)
    assert d.shape == b.shape == (3, 200)
    assert np.allclose(d, model.sdf(p, q), atol=1e-6)
    assert np.all(b >= 0) and np.all(np.isfinite(b))
    singles = np.stack([model.sdf(p[i], q[i], return_bound=True)[1] for i in range(3)])
    assert np.allclose(singles, b, atol=1e-6)
    dt, bt = model.sdf(torch.as_tensor(p), torch.as_tensor(q), return_bound=True)
    assert isinstance(bt, torch.Tensor) and np.allclose(bt.numpy(), b, atol=1e-6)


def test_bound_covers_the_true_error_on_held_out_poses(model, box_arm_dataset):
    ds = Dataset(box_arm_dataset)
    oracle = OracleSelfModel(ds.robot)
    rng = np.random.default_rng(1)
    covered = []
    for i in model.record.split["test"]:
        pose = ds[int(i)]
        # points within 5 cm of the true surface
        s = pose.points_m[rng.integers(0, len(pose.points_m), 2000)]
        p = s + pose.normals[rng.integers(0, len(pose.normals), 2000)] * rng.uniform(-0.05, 0.05, (2000, 1))
        d, b = model.sdf(p, pose.joints_rad, return_bound=True)
        err = np.abs(d - np.asarray(oracle.sdf(p, pose.joints_rad)))
        covered.append(err <= b)
    assert np.concatenate(covered).mean() > 0.85


def test_bound_is_wider_where_no_camera_looked(model):
    # the base box's underside rests on the hidden floor; its top face is in full view
    q = np.array([0.3])
    xy = np.random.default_rng(2).uniform(-0.08, 0.08, (300, 2))
    under = np.c_[xy, np.full(300, 0.002)]
    top = np.c_[xy * 0.5, np.full(300, 0.1)]
    _, b_under = model.sdf(under, q, return_bound=True)
    _, b_top = model.sdf(top, q, return_bound=True)
    assert np.median(b_under) > 1.5 * np.median(b_top)


def test_models_without_a_bound_say_so(box_arm_dataset, tmp_path, model):
    from selfmodel.tasks.planning import CollisionChecker
    from selfmodel.train import preset_config, train

    run = train(box_arm_dataset, tmp_path / "paper", preset_config("paper", steps=2, points_per_pose=64, threads=1,
                                                                   val_every_s=1e9, checkpoint_every_s=1e9), progress=False)
    paper = LearnedSelfModel.load(run)
    assert not paper.has_bound
    with pytest.raises(SelfModelError, match="no error bound"):
        paper.sdf(np.zeros((2, 3)), [0.0], return_bound=True)
    with pytest.raises(SelfModelError, match="bound"):
        CollisionChecker(paper, np.zeros((4, 3)) + 0.3, margin_m="bound")
    oracle = OracleSelfModel(Dataset(box_arm_dataset).robot)
    d, b = oracle.sdf(np.zeros((5, 3)) + 0.2, [0.0], return_bound=True)
    assert np.all(b == 0)
    # the checker with the bound is never less careful than its floor alone
    pts = np.random.default_rng(3).uniform(-0.3, 0.3, (50, 3)) + [0, 0, 0.3]
    qs = np.linspace(-1.4, 1.4, 15)[:, None]
    with_bound = CollisionChecker(model, pts, margin_m="bound", bound_floor_m=0.01).in_collision(qs)
    floor_only = CollisionChecker(model, pts, margin_m=0.01).in_collision(qs)
    assert np.all(with_bound >= floor_only)


def test_avoid_with_the_bound_margin_runs_through_the_task_layer(box_arm_run, tmp_path):
    import shutil

    from selfmodel.tasks.ee_head import EEHeadConfig, train_ee_head
    from selfmodel.tasks.experiment import AvoidOptions, load_subject, run_avoid
    from selfmodel.tasks.touch import TouchOptions

    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run)
    train_ee_head(run, False, EEHeadConfig(steps=60))
    subject = load_subject(run)
    kw = dict(options=TouchOptions(starts=8, iterations=40), rules=("min",), time_limit_s=1.0)
    with pytest.raises(SelfModelError):  # a bound the checker does not know
        AvoidOptions(margin_m="bnd")
    # the few-second model is unsure near its base: its bound keeps the body off the cube by more
    # than it can clear at the start, which the planner says rather than guessing
    try:
        out = run_avoid(subject, 2, 0, margin_m="bound", bound_floor_m=0.01, **kw)
    except SelfModelError as e:
        assert "error bound" in str(e)
    else:
        c = out["rules"]["min"]["checker"]
        assert c["margin_m"] == "bound" and c["bound_floor_m"] == 0.01
        assert sum(out["rules"]["min"]["statuses"].values()) == 2
    fixed = run_avoid(subject, 2, 0, margin_m=0.01, **kw)
    assert fixed["rules"]["min"]["checker"]["margin_m"] == 0.01


def test_calibration_accuracy_widens_the_bound_in_quadrature(box_arm_run, tmp_path):
    import shutil

    from selfmodel.train.evidence import EvidenceConfig, normal_quantile, systematic_sigma
    from selfmodel.train.loop import rebuild_evidence

    rig = {"cameras": [{"position_m": [1.0, 0.0, 0.42]}, {"position_m": [0.0, 0.0, 1.42]}],
           "noise": {"enabled": True, "extrinsic_rot_deg": 0.3, "extrinsic_trans_m": 0.002}}
    pivot = np.array([0.0, 0.0, 0.42])
    expect = np.sqrt(2 / 3 * (np.radians(0.3) * 1.0) ** 2 + 0.002**2)
    assert np.isclose(systematic_sigma(EvidenceConfig(), rig, pivot), expect)
    assert systematic_sigma(EvidenceConfig(), {**rig, "noise": {"enabled": False}}, pivot) == 0.0  # clean data
    assert systematic_sigma(EvidenceConfig(calibration_rot_deg=0.0, calibration_trans_m=0.001), rig, pivot) == 0.001
    # a finished run's bound made again with the same settings is the same; with a stated
    # calibration accuracy it grows by it in quadrature
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run)
    p = np.random.default_rng(4).uniform(-0.2, 0.2, (500, 3)) + [0, 0, 0.2]
    _, b0 = LearnedSelfModel.load(run).sdf(p, [0.2], return_bound=True)
    rebuild_evidence(run)
    d1, b1 = LearnedSelfModel.load(run).sdf(p, [0.2], return_bound=True)
    assert np.allclose(b0, b1, atol=1e-6)
    from selfmodel.train.samples import SampleConfig

    # within the band the bound was calibrated in (5 cm here), and not deeper inside than the
    # band of exact inside targets (deeper, the bound adds the depth beyond it)
    near = (np.abs(d1) < 0.045) & (d1 > -SampleConfig().unseen_band_m)
    assert near.sum() > 20
    info = rebuild_evidence(run, EvidenceConfig(calibration_rot_deg=0.0, calibration_trans_m=0.003))
    _, b2 = LearnedSelfModel.load(run).sdf(p, [0.2], return_bound=True)
    z = normal_quantile(0.95)
    assert np.isclose(info["systematic_sigma_m"], 0.003)
    assert np.allclose(b2[near], np.sqrt(b1[near] ** 2 + (z * 0.003) ** 2), rtol=1e-4, atol=1e-6)
    # beyond the band, the bound grows with the excess: sdf - bound stays near the band's width
    far = np.abs(d1) > 0.06
    assert far.any() and np.all(d1[far] - b1[far] > 0.0)
