"""Registration of the cameras from the robot's own clouds, before training."""

from dataclasses import replace

import numpy as np
import torch
import pytest

from conftest import small_rig
from selfmodel.collect.rig import RigConfig
from selfmodel.collect.simulator import Simulator
from selfmodel.data import Dataset
from selfmodel.errors import SelfModelError
from selfmodel.train.calibration import calibration_errors, simulated_errors
from selfmodel.train.registration import RegistrationConfig, register_clouds, register_dataset

#: the test rig is 320 x 240 (points ~6 mm apart at the robot): smaller planes than the default
CFG = RegistrationConfig(normal_k=12, min_matches=50)


@pytest.fixture(scope="module")
def noisy(tmp_path_factory, wx200):
    """50 wx200 poses with the D435-like noise and a larger calibration error than the default
    (0.5 deg, 3 mm per axis); and the simulated errors about the pivot training uses."""
    from selfmodel.data.collect_job import collect_dataset

    rig = small_rig(320, 240, 4096)
    rig = replace(rig, noise=replace(rig.noise, enabled=True, extrinsic_rot_deg=0.5, extrinsic_trans_m=0.003))
    ds = collect_dataset(tmp_path_factory.mktemp("noisy") / "data", wx200, 50, rig=rig, seed=3, shard_size=25,
                         progress=False)
    sim = Simulator(wx200, RigConfig.from_dict(ds.manifest["rig"]), ds.bounds_m, seed=int(ds.manifest["seed"]))
    lo, hi = ds.bounds_m
    pivot = (lo + hi) / 2
    return ds, sim, pivot, simulated_errors(sim.T_nominal, sim.T_true, pivot)


def test_recovers_the_simulated_camera_errors(noisy):
    ds, _, pivot, truth = noisy
    reg = register_dataset(ds, ds.split["train"], pivot, CFG)
    assert reg.poses == len(ds.split["train"]) and reg.seconds > 0
    err = calibration_errors(reg.to_record(), truth)
    rows = err["cameras"]
    assert all(r["true_shift_mm"] > 2.0 for r in rows)  # an error worth removing
    # every camera: at least 80% of its displacement removed, at the scene centre and anywhere
    # within 0.3 m of it (measured: 91-97%); over the rig at least 85%
    assert all(r["shift_left_mm"] < 0.2 * r["true_shift_mm"] for r in rows), rows
    assert all(r["shift_left_max_mm"] < 0.2 * r["true_shift_max_mm"] for r in rows), rows
    assert sum(r["shift_left_max_mm"] for r in rows) < 0.15 * sum(r["true_shift_max_mm"] for r in rows)
    assert np.allclose(reg.rotation_rad.mean(0), 0, atol=1e-12) and np.allclose(reg.translation_m.mean(0), 0, atol=1e-12)
    # the cameras agree better once corrected (residuals are mostly depth noise then)
    assert reg.residual_after_m < 0.6 * reg.residual_before_m
    rec = reg.summary()
    assert [c["pivot_m"] for c in rec["cameras"]] == [pivot.tolist()] * 5
    assert rec["cameras"] == reg.to_record() and min(rec["matches"]) >= CFG.min_matches


def test_clouds_without_calibration_error_give_no_correction(noisy):
    """The same clouds (depth noise and all) with each camera's simulated error undone exactly."""
    ds, sim, pivot, truth = noisy
    idx = ds.split["train"]
    P, C = ds.gather("points_m", idx), ds.gather("camera", idx).astype(int)
    for c, (Tn, Tt) in enumerate(zip(sim.T_nominal, sim.T_true)):
        M = Tt @ np.linalg.inv(Tn)  # where a point placed with the nominal pose truly lies
        m = C == c
        P[m] = P[m] @ M[:3, :3].T + M[:3, 3]
    eyes = np.array([c.position_m for c in RigConfig.from_dict(ds.manifest["rig"]).cameras])
    reg = register_clouds(P, C, eyes, pivot, CFG)
    zero = [{**t, "rotation_rad": [0.0] * 3, "translation_m": [0.0] * 3} for t in truth]
    err = calibration_errors(reg.to_record(), zero)["cameras"]
    noisy_rig = calibration_errors(zero, truth)["cameras"]
    # ~0: under 1 mm within 0.3 m of the centre (measured 0.3-0.6 mm on this coarse rig, the
    # floor the first test also reaches), under a tenth of the calibration error of the rig
    for r, t in zip(err, noisy_rig):
        assert r["shift_left_max_mm"] < min(1.0, 0.1 * t["true_shift_max_mm"]) and r["rotation_left_deg"] < 0.15, r


def test_bad_input_is_refused_with_a_reason(noisy, tmp_path):
    from selfmodel.data.arrays import ingest_arrays

    ds, _, pivot, _ = noisy
    idx = ds.split["train"][:20]
    P, C = ds.gather("points_m", idx), ds.gather("camera", idx).astype(int)
    eyes = np.array([c.position_m for c in RigConfig.from_dict(ds.manifest["rig"]).cameras])
    # a dataset that does not record which camera saw each point (clouds from the user's own code)
    plain = ingest_arrays(P[:3], ds.joints_rad[idx[:3]], ds.robot, out=tmp_path / "plain", progress=False)
    assert not plain.has_camera_ids
    with pytest.raises(SelfModelError, match="which camera saw each point"):
        register_dataset(Dataset(plain.path), [0, 1, 2], pivot, CFG)
    with pytest.raises(SelfModelError, match="at least two cameras"):
        register_clouds(P, np.zeros_like(C), eyes[:1], pivot, CFG)
    # camera 1's cloud far from every other camera's: nothing to register it with
    far = P.copy()
    far[C == 1] += np.array([0.0, 0.0, 0.3])
    with pytest.raises(SelfModelError, match="camera 1 shares too little surface"):
        register_clouds(far, C, eyes, pivot, CFG)
    with pytest.raises(SelfModelError, match="beyond the small errors"):
        register_clouds(P, C, eyes, pivot, replace(CFG, max_translation_m=1e-4))
    with pytest.raises(SelfModelError, match="rig has 5 cameras"):
        register_clouds(P, np.where(C == 0, 7, C), eyes, pivot, CFG)
    with pytest.raises(SelfModelError, match="must be"):
        register_clouds(P[:, :, :2], C, eyes, pivot, CFG)
    bad = P.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(SelfModelError, match="finite"):
        register_clouds(bad, C, eyes, pivot, CFG)


def test_training_starts_from_the_registration_and_a_resume_keeps_it(noisy, tmp_path, monkeypatch):
    import selfmodel.train.loop as loop
    from selfmodel.train import preset_config, train
    from selfmodel.train.chain_init import ChainInitConfig
    from selfmodel.train.checkpoint import read_run
    from selfmodel.train.evidence import EvidenceConfig

    ds, _, _, truth = noisy
    calls = []
    real = loop.start_calibration
    monkeypatch.setattr(loop, "start_calibration", lambda *a, **k: calls.append(1) or real(*a, **k))
    tiny_chain = ChainInitConfig(discovery_points=1000, search_poses=30, points_per_pose=512, screen_points=5000, search=((0.2, 5), (0.02, 3)),
                                 tilt_search=((0.45, 5), (0.05, 3)), refine_rounds=1)
    cfg = preset_config("fast", steps=3, poses_per_step=2, points_per_pose=256, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1, fast={"max_poses": 10, "chain_init": tiny_chain,
                        "registration": CFG, "evidence": {"enabled": False}})
    assert cfg.fast.evidence == replace(EvidenceConfig(), enabled=False)
    run = train(ds.path, tmp_path / "run", cfg, progress=False)
    rec = read_run(run)
    reg, learned = rec["camera_registration"], rec["camera_calibration"]
    assert len(calls) == 1 and reg["seconds"] > 0 and reg["poses"] == len(ds.split["train"])
    # a successful registration holds the cameras: the corrections are it, in the same units
    for r, l in zip(reg["cameras"], learned):
        assert r["pivot_m"] == pytest.approx(l["pivot_m"], abs=1e-6)  # the same pivot (float32 there)
        assert np.abs(np.subtract(r["translation_m"], l["translation_m"])).max() < 1e-6
        assert np.abs(np.subtract(r["rotation_rad"], l["rotation_rad"])).max() < 1e-6
    assert all(e["shift_left_max_mm"] < 0.2 * e["true_shift_max_mm"] for e in calibration_errors(learned, truth)["cameras"])
    assert rec["targets"] == {"frame": "registered cameras"}  # the targets were made in its frame
    # a resume loads the corrections from the checkpoint and does not register again
    train(ds.path, run, replace(cfg, steps=5), resume=True, progress=False)
    again = read_run(run)
    assert len(calls) == 1 and again["camera_registration"] == reg and again["status"]["step"] == 5
    # a rig that cannot be registered: training goes on from zero and the record says why
    run2 = train(ds.path, tmp_path / "run2", replace(cfg, fast=replace(cfg.fast, registration=replace(CFG, min_matches=10**9))), progress=False)
    rec2 = read_run(run2)
    assert "too little surface" in rec2["camera_registration"]["skipped"]
    assert "targets" not in rec2  # nominal frame, the corrections learned at the query points
    nominal = read_run(train(ds.path, tmp_path / "nominal", replace(cfg, fast=replace(cfg.fast, registered_targets=False)),
                             progress=False))
    assert "targets" not in nominal and nominal["camera_calibration"] == learned  # the same registration, applied at the queries
    e0 = calibration_errors(rec2["camera_calibration"], truth)["cameras"]
    assert all(r["shift_left_mm"] > 0.8 * r["true_shift_mm"] for r in e0)  # not corrected
    # registration off: no record of it
    run3 = train(ds.path, tmp_path / "run3", replace(cfg, fast=replace(cfg.fast, registration=replace(CFG, enabled=False))), progress=False)
    assert "camera_registration" not in read_run(run3)
    # asked to refine them with the body, three Adam steps (each at most lr x camera_lr_scale = 1e-4
    # network units, 0.045 mm here) move them, a little
    refine = replace(cfg, fast=replace(cfg.fast, refine_registered_cameras=True))
    moved = read_run(train(ds.path, tmp_path / "refined", refine, progress=False))
    assert "targets" not in moved
    d = max(np.abs(np.subtract(r["translation_m"], l["translation_m"])).max()
            for r, l in zip(moved["camera_registration"]["cameras"], moved["camera_calibration"]))
    assert 1e-7 < d < 0.25e-3


def test_targets_in_the_registered_frame_are_nearer_the_true_distance(noisy):
    """The targets made from the clouds moved by the registration (each camera by its own
    correction) against those made in the nominal frame and corrected only at the query point
    (what training did before): near the surface, where the cameras' disagreement matters,
    the registered targets are nearer the exact SDF; the samples carry no camera (nothing
    corrects them again)."""
    from selfmodel.query.oracle import OracleSelfModel
    from selfmodel.train.calibration import CameraCalibration
    from selfmodel.train.loop import _corrections, _FastData
    from selfmodel.train.registration import start_calibration
    from selfmodel.train.samples import KIND_TARGET, SampleConfig

    from scipy.spatial.transform import Rotation

    ds, sim, pivot, _ = noisy
    norm = ds.normalizer
    # the rig's common error (no registration can see it: the robot standing elsewhere) is
    # taken out of the comparison, applied to both sets of points before the exact SDF
    M = [Tt @ np.linalg.inv(Tn) for Tn, Tt in zip(sim.T_nominal, sim.T_true)]
    w_common = np.mean([Rotation.from_matrix(m[:3, :3]).as_rotvec() for m in M], axis=0)
    t_common = np.mean([m[:3, :3] @ pivot + m[:3, 3] - pivot for m in M], axis=0)

    def common(p_m):
        return p_m + np.cross(w_common, p_m - pivot) + t_common

    calib = CameraCalibration(len(sim.T_nominal), norm.points_to_net(pivot))
    reg = start_calibration(calib, ds, ds.split["train"], norm, CFG)
    assert "skipped" not in reg
    corr = _corrections(calib.to_record(norm.distance_to_world(1.0), pivot))
    idx = np.asarray(ds.split["train"][:6])
    cfg = SampleConfig(surface=256, near=2048, uniform=256, free_space=False)
    nominal = _FastData(ds, idx, norm, cfg, 0, False)
    registered = _FastData(ds, idx, norm, cfg, 0, False, corr)
    assert registered.corrected and np.all(registered.cam == -1) and (nominal.cam >= 0).any()
    with torch.no_grad():
        x_nom = calib(torch.from_numpy(nominal.x), torch.from_numpy(nominal.cam)).numpy()
    oracle = OracleSelfModel(ds.robot)
    errs = {}
    for name, d, x in (("nominal", nominal, x_nom), ("registered", registered, registered.x)):
        e = []
        for k, i in enumerate(idx):
            sel = (d.kind[k] == KIND_TARGET) & (np.abs(norm.distance_to_world(d.t[k])) < 0.01)
            sel[: cfg.surface] = False
            true = np.asarray(oracle.sdf(common(norm.points_to_world(x[k][sel])), ds.joints_rad[i]))
            e.append(np.abs(true - norm.distance_to_world(d.t[k][sel])))
        errs[name] = float(np.median(np.concatenate(e)))
    assert errs["registered"] < 0.85 * errs["nominal"], errs



def test_the_free_space_test_looks_from_the_corrected_cameras(noisy):
    """A cloud moved by the cameras' corrections is seen through from the cameras moved the
    same way: with the exact simulated errors as corrections, those are the true cameras (to
    first order), and the samples that the free-space test then calls seen through lie outside
    the true body."""
    from scipy.spatial.transform import Rotation

    from selfmodel.query.oracle import OracleSelfModel
    from selfmodel.train.samples import SampleConfig, corrected_camera_poses, free_margin, pose_samples

    ds, sim, pivot, _ = noisy
    cams = RigConfig.from_dict(ds.manifest["rig"]).cameras
    M = [Tt @ np.linalg.inv(Tn) for Tn, Tt in zip(sim.T_nominal, sim.T_true)]
    w = np.array([Rotation.from_matrix(m[:3, :3]).as_rotvec() for m in M])
    t = np.array([m[:3, :3] @ pivot + m[:3, 3] - pivot for m in M])
    T_nom = np.array([c.T_world_camera() for c in cams])
    T_corr = corrected_camera_poses(T_nom, (w, t, pivot))
    err = np.abs(T_corr - np.array(sim.T_true))
    assert err.max() < 2e-4 and np.abs(T_nom - np.array(sim.T_true)).max() > 20 * err.max()
    with pytest.raises(ValueError, match="5 cameras but 2 corrections"):
        corrected_camera_poses(T_nom, (w[:2], t[:2], pivot))
    oracle = OracleSelfModel(ds.robot)
    lo, hi = ds.bounds_m
    idx = ds.split["train"][:4]
    cfg = SampleConfig(surface=0, near=4096, uniform=1024, denoise=False)
    for i, C in zip(idx, ds.gather("camera", idx)):
        pose = ds[int(i)]
        x, tg, kind, _ = pose_samples(pose.points_m, pose.normals, lo, hi, cfg, np.random.default_rng(int(i)), cams,
                                      C.astype(int), (w, t, pivot))
        true = np.asarray(oracle.sdf(x, pose.joints_rad))
        free = tg > free_margin(cfg, None)  # made positive by the free-space test or far outside anyway
        assert (true[free] > -0.003).mean() > 0.995
