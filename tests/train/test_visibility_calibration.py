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
    rng = np.random.default_rng(0)
    T_nom = [_look(p, (0, 0, 0.4)) for p in ((1, 1, 0.4), (-1, 1, 0.4), (-1, -1, 0.4), (1, -1, 0.4))]
    w = rng.normal(0, np.radians(0.5), (4, 3))
    w -= w.mean(0)
    tau = rng.normal(0, 0.003, (4, 3))
    tau -= tau.mean(0)
    T_true = []
    for T, wc, tc in zip(T_nom, w, tau):
        M = np.eye(4)
        M[:3, :3] = Rotation.from_rotvec(wc).as_matrix()
        c = T[:3, 3]
        M[:3, 3] = c + tc - M[:3, :3] @ c  # rotate about the camera's centre, then shift it
        T_true.append(M @ T)
    est = simulated_errors(T_nom, T_true)
    for e, wc, tc in zip(est, w, tau):
        assert np.allclose(e["rotation_rad"], wc, atol=1e-9) and np.allclose(e["translation_m"], tc, atol=1e-9)
    # points placed by the nominal poses, moved back by the learned form of the correction
    p_true = rng.uniform(-0.3, 0.3, (4, 200, 3)) + [0, 0, 0.4]
    placed = np.stack([(p - Tt[:3, 3]) @ Tt[:3, :3] @ Tn[:3, :3].T + Tn[:3, 3]
                       for p, Tn, Tt in zip(p_true, T_nom, T_true)])
    calib = CameraCalibration(np.array([T[:3, 3] for T in T_nom]))
    with torch.no_grad():
        calib.rot.copy_(torch.as_tensor(w))
        calib.trans.copy_(torch.as_tensor(tau))
    cam = torch.arange(4)[:, None].expand(4, 200)
    with torch.no_grad():
        x = calib(torch.as_tensor(placed, dtype=torch.float32), cam).numpy()
    before = np.linalg.norm(placed - p_true, axis=-1).mean()
    after = np.linalg.norm(x - p_true, axis=-1).mean()
    assert before > 0.005 and after < 0.05 * before
    # points with no camera stay where they are; a common shift of all cameras is not learned
    with torch.no_grad():
        calib.trans.add_(0.01)
        assert torch.allclose(calib(torch.zeros(1, 2, 3), torch.tensor([[-1, -1]])), torch.zeros(1, 2, 3))
        assert np.allclose(calib(torch.as_tensor(placed, dtype=torch.float32), cam).numpy(), x, atol=1e-6)
    rec = calib.to_record(1.0)
    err = calibration_errors(rec, est)
    assert all(r["rotation_error_deg"] < 1e-4 and r["translation_error_mm"] < 1e-3 for r in err["cameras"])
