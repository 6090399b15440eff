"""Training targets from what the cameras saw through, and the cameras' self-calibration."""

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from selfmodel.collect.rig import RigConfig
from selfmodel.data import Dataset
from selfmodel.query.oracle import OracleSelfModel
from selfmodel.train.calibration import CameraCalibration, calibration_errors, simulated_errors
from selfmodel.train.samples import KIND_BOUND, KIND_TARGET, SampleConfig, pose_samples


def _samples(ds, i, **kw):
    p = ds[i]
    lo, hi = ds.bounds_m
    cams = RigConfig.from_dict(ds.manifest["rig"]).cameras
    return p, pose_samples(p.points_m, p.normals, lo, hi, SampleConfig(**kw), np.random.default_rng(i), cams,
                           ds.gather("camera", [i])[0] if ds.has_camera_ids else None)


def test_samples_seen_through_are_outside_and_unknown_ones_keep_a_true_bound(box_arm_dataset):
    ds = Dataset(box_arm_dataset)
    oracle = OracleSelfModel(ds.robot)
    wrong_sign, wrong_sign_plain, bound_ok, n_bound = 0, 0, [], 0
    for i in range(6):
        pose, (x, t, kind, cam) = _samples(ds, i)
        _, (x0, t0, kind0, _) = _samples(ds, i, free_space=False)
        assert np.array_equal(x, x0)  # the same points; only their labels differ
        assert set(np.unique(kind0)) == {KIND_TARGET}
        d = np.asarray(oracle.sdf(x, pose.joints_rad))
        tgt = (kind == KIND_TARGET) & (np.abs(d) > 0.005)
        wrong_sign += int(np.sum((np.sign(t) != np.sign(d)) & tgt))
        wrong_sign_plain += int(np.sum((np.sign(t0) != np.sign(d)) & (np.abs(d) > 0.005)))
        b = kind == KIND_BOUND
        n_bound += int(b.sum())
        bound_ok.append(np.abs(d[b]) <= np.abs(t[b]) + 0.003)
        # the camera of every sample drawn from the cloud is the one that saw its point
        if ds.has_camera_ids:
            S = SampleConfig().surface
            assert np.all(cam[:S] >= 0) and np.all(cam[-SampleConfig().uniform:] == -1)
    assert n_bound > 0  # some samples lie where no camera saw
    assert np.concatenate(bound_ok).mean() > 0.99  # the upper bound holds there
    assert wrong_sign < 0.5 * max(wrong_sign_plain, 1)  # visibility fixes most wrong signs


def _look(pos, target):
    from selfmodel.collect.rig import look_at

    return look_at(np.asarray(pos, float), np.asarray(target, float), np.array([0.0, 0.0, 1.0]))


def test_camera_corrections_undo_a_known_calibration_error():
    from selfmodel.collect.rig import perturb_pose

    rng = np.random.default_rng(0)
    pivot = np.array([0.0, 0.0, 0.4])
    T_nom = [_look(p, (0, 0, 0.4)) for p in ((1, 1, 0.4), (-1, 1, 0.4), (-1, -1, 0.4), (1, -1, 0.4), (0, 0.01, 1.5))]
    T_true = [perturb_pose(T, rng, 0.5, 0.003) for T in T_nom]
    truth = simulated_errors(T_nom, T_true, pivot)
    w = np.array([t["rotation_rad"] for t in truth])
    tau = np.array([t["translation_m"] for t in truth])
    assert np.allclose(w.mean(0), 0) and np.allclose(tau.mean(0), 0)  # what a rig can learn: no common motion
    # points placed by the nominal poses; the truth with its common motion removed
    p_true = np.broadcast_to(rng.uniform(-0.3, 0.3, (200, 3)) + pivot, (5, 200, 3))  # the same points seen by every camera
    placed = np.stack([(p - Tt[:3, 3]) @ Tt[:3, :3] @ Tn[:3, :3].T + Tn[:3, 3]
                       for p, Tn, Tt in zip(p_true, T_nom, T_true)])
    calib = CameraCalibration(5, pivot)
    with torch.no_grad():
        calib.rot.copy_(torch.as_tensor(w))
        calib.trans.copy_(torch.as_tensor(tau))
        cam = torch.arange(5)[:, None].expand(5, 200)
        x = calib(torch.as_tensor(placed, dtype=torch.float32), cam).numpy()
    # the corrected points agree with each other up to the common motion (mean over cameras)
    def relative(a):
        return a - a.mean(0, keepdims=True)
    before = np.linalg.norm(relative(placed - p_true), axis=-1).mean()
    after = np.linalg.norm(relative(x - p_true), axis=-1).mean()
    assert before > 0.005 and after < 0.05 * before
    # points with no camera stay where they are; a common shift of all cameras is not learned
    with torch.no_grad():
        calib.trans.add_(0.01)
        calib.rot.add_(0.001)
        assert torch.allclose(calib(torch.zeros(1, 2, 3), torch.tensor([[-1, -1]])), torch.zeros(1, 2, 3))
        assert np.allclose(calib(torch.as_tensor(placed, dtype=torch.float32), cam).numpy(), x, atol=1e-6)
    err = calibration_errors(calib.to_record(1.0, pivot), truth)
    assert all(r["rotation_left_deg"] < 1e-4 and r["shift_left_mm"] < 1e-3 for r in err["cameras"])
    assert all(r["true_shift_mm"] > 0.1 for r in err["cameras"])


def test_a_margin_tied_to_the_noise_sees_through_more_free_space_and_none_of_the_body(box_arm_dataset):
    """The free-space margin of a clean cloud (its noise estimate small: the smallest margin)
    labels more of the samples 1-3 cm outside the true body as seen through than the fixed 15 mm
    did, and at most two more samples inside the body as outside (checked against the exact
    oracle)."""
    from selfmodel.train.samples import FALLBACK_FREE_MARGIN_M, free_margin

    ds = Dataset(box_arm_dataset)
    oracle = OracleSelfModel(ds.robot)
    tied = free_margin(SampleConfig(), 0.0005)
    assert tied == SampleConfig().free_margin_min_m < FALLBACK_FREE_MARGIN_M
    unknown, wrong = {}, {}
    for m in (FALLBACK_FREE_MARGIN_M, tied):
        u, w = [], 0
        for i in range(6):
            pose, (x, t, kind, _) = _samples(ds, i, free_margin_m=m)
            d = np.asarray(oracle.sdf(x, pose.joints_rad))
            band = (d > 0.01) & (d < 0.03)
            u.append(kind[band] == KIND_BOUND)
            w += int(np.sum((kind == KIND_TARGET) & (t > 0) & (d < -0.002)))
        unknown[m], wrong[m] = np.concatenate(u).mean(), w
    assert unknown[tied] < 0.8 * unknown[FALLBACK_FREE_MARGIN_M], unknown
    assert wrong[tied] <= wrong[FALLBACK_FREE_MARGIN_M] + 2, wrong


def test_the_free_margin_follows_the_noise_estimate_or_the_setting():
    from selfmodel.errors import SelfModelError
    from selfmodel.train.samples import FALLBACK_FREE_MARGIN_M, free_margin

    cfg = SampleConfig()
    assert free_margin(cfg, None) == FALLBACK_FREE_MARGIN_M  # no estimate: the cautious margin
    assert free_margin(cfg, 0.0043) == pytest.approx(cfg.free_margin_noise * 0.0043)  # noisy depth
    assert free_margin(cfg, 0.0001) == cfg.free_margin_min_m
    assert free_margin(SampleConfig(free_margin_m=0.02), 0.0043) == 0.02  # a set margin wins
    for bad in ({"free_margin_m": -0.01}, {"free_margin_noise": float("nan")}, {"zbuffer_width": 0},
                {"free_margin_min_m": True}):
        with pytest.raises(SelfModelError, match="sample setting"):
            SampleConfig(**bad)
