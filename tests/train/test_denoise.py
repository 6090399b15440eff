"""Denoising the clouds along the cameras' rays before the training targets are made."""

import numpy as np
import pytest

from selfmodel.collect.rig import CameraConfig
from selfmodel.train.samples import KIND_TARGET, SampleConfig, denoise_along_rays, pose_samples

R = 0.02  # a sphere of 2 cm radius at the origin, seen by two cameras 1.4 m away


def _cameras():
    return (CameraConfig(position_m=(1.4, 0.0, 0.0), target_m=(0.0, 0.0, 0.0)),
            CameraConfig(position_m=(0.0, 1.4, 0.3), target_m=(0.0, 0.0, 0.0)))


def _sphere_cloud(sigma_m, rng, n=2500):
    """Points of the sphere seen by each camera (the half facing it, without grazing views), each
    moved along its camera's ray by Gaussian depth noise; and the camera of each point."""
    pts, cam = [], []
    for c, cfg in enumerate(_cameras()):
        o = np.asarray(cfg.position_m, float)
        d = rng.normal(size=(4 * n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        view = -o / np.linalg.norm(o)
        d = d[d @ -view > 0.35][:n]  # facing the camera, not grazing
        p = R * d
        ray = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
        pts.append(p + ray * rng.normal(0.0, sigma_m, len(p))[:, None])
        cam.append(np.full(len(p), c))
    return np.concatenate(pts), np.concatenate(cam)


def _T(cams):
    return np.array([c.T_world_camera() for c in cams])


def test_denoising_pulls_noisy_points_onto_the_surface_and_leaves_a_clean_cloud():
    rng = np.random.default_rng(0)
    cams = _cameras()
    noisy, cam = _sphere_cloud(0.004, rng)
    out, n, sigma = denoise_along_rays(noisy, cam, _T(cams), k=64)
    err0 = np.linalg.norm(noisy, axis=1) - R
    err1 = np.linalg.norm(out, axis=1) - R
    assert np.abs(err1).mean() < 0.4 * np.abs(err0).mean()
    assert np.all((sigma > 0.002) & (sigma < 0.006))  # the noise level, from the fits alone
    cos = np.sum(n * out, axis=1) / np.linalg.norm(out, axis=1)
    assert (cos > 0).mean() > 0.99 and np.median(cos) > 0.95  # outward, within ~18 deg (k = 64 points of 4 mm noise)
    clean, cam = _sphere_cloud(0.0, rng)
    out, n, sigma = denoise_along_rays(clean, cam, _T(cams), k=64)
    assert np.abs(np.linalg.norm(out, axis=1) - R).max() < 2e-4 and np.all(sigma < 2e-4)
    assert np.all(np.sum(n * out, axis=1) / R > 0.99)


def test_denoised_targets_are_nearer_the_truth_on_a_noisy_sphere():
    """The targets of a noisy cloud (4 mm depth noise on a 2 cm sphere, as a D435 at 1.4 m sees
    an arm's link) against the exact SDF: the cloud itself lies outside the sphere on average
    (noise along oblique rays moves points outward on a convex surface) and the targets near the
    surface often have the wrong sign; denoised (and with the median of 8 planes), both shrink."""
    from selfmodel.collect.fusion import cloud_normals

    cams = _cameras()
    lo, hi = np.full(3, -0.1), np.full(3, 0.1)
    res = {}
    for denoise in (False, True):
        rng = np.random.default_rng(1)
        noisy, cam = _sphere_cloud(0.004, rng)
        # the normals a noisy dataset stores: PCA of the fused cloud's 32 nearest points, towards the camera
        normals = cloud_normals(noisy, np.array([c.position_m for c in cams], float)[cam], 32)
        cfg = SampleConfig(denoise=denoise, fit_normals=denoise, target_k=8 if denoise else 1, free_space=False,
                           uniform=0)
        x, t, kind, _ = pose_samples(noisy, normals, lo, hi, cfg, np.random.default_rng(2), cams, cam)
        assert np.all(kind == KIND_TARGET)
        d = np.linalg.norm(x, axis=1) - R
        surf, band = np.arange(len(x)) < cfg.surface, (np.abs(d) > 0.002) & (np.abs(d) < 0.005)
        band[: cfg.surface] = False
        res[denoise] = (d[surf].mean(), np.mean(np.sign(t[band]) != np.sign(d[band])), np.abs(t - d)[~surf].mean())
    (bias0, wrong0, err0), (bias1, wrong1, err1) = res[False], res[True]
    assert bias0 > 1e-4 and abs(bias1) < 0.3 * bias0  # the cloud's outward bias
    assert wrong0 > 0.2 and wrong1 < 0.25 * wrong0  # wrong signs 2-5 mm from the surface
    assert err1 < 0.5 * err0


def test_a_depth_edge_does_not_drag_points_across_it():
    """A plate 3 cm in front of a wall, both seen by one camera: points keep their own surface."""
    rng = np.random.default_rng(3)
    cams = _cameras()[:1]
    y, z = rng.uniform(-0.05, 0.05, (2, 6000))
    x = np.where(y > 0, 0.03, 0.0)
    p = np.stack([x, y, z], 1)
    o = np.asarray(cams[0].position_m, float)
    ray = (p - o) / np.linalg.norm(p - o, axis=1, keepdims=True)
    noisy = p + ray * rng.normal(0.0, 0.002, len(p))[:, None]
    out, _, _ = denoise_along_rays(noisy, np.zeros(len(p), int), _T(cams), k=64)
    far = np.abs(y) > 0.01
    assert np.abs(out[far, 0] - x[far]).max() < 0.004
    edge = ~far
    assert np.median(np.abs(out[edge, 0] - x[edge])) < np.median(np.abs(noisy[edge, 0] - x[edge]))


def test_corrected_cloud_moves_each_camera_as_the_learned_calibration_does():
    import torch

    from selfmodel.train.calibration import CameraCalibration
    from selfmodel.train.samples import corrected_cloud

    rng = np.random.default_rng(4)
    p, cam = rng.uniform(-0.3, 0.3, (500, 3)), rng.integers(0, 3, 500)
    n = rng.normal(size=(500, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w, t, s = rng.normal(0, 0.005, (3, 3)), rng.normal(0, 0.003, (3, 3)), np.array([0.0, 0.0, 0.4])
    w, t = w - w.mean(0), t - t.mean(0)  # what CameraCalibration holds (zero mean)
    out, n_out = corrected_cloud(p, n, cam, (w, t, s))
    calib = CameraCalibration(3, s).double()
    with torch.no_grad():
        calib.rot.copy_(torch.as_tensor(w))
        calib.trans.copy_(torch.as_tensor(t))
        ref = calib(torch.as_tensor(p[None], dtype=torch.float64), torch.as_tensor(cam[None])).numpy()[0]
    assert np.abs(out - ref).max() < 1e-9
    assert np.allclose(np.linalg.norm(n_out, axis=1), 1) and np.all(np.sum(n_out * n, axis=1) > 0.999)


def test_bad_sample_settings_fail_cleanly():
    import pytest

    from selfmodel.errors import SelfModelError

    for kw in ({"denoise_k": 3}, {"denoise_clip": 0.0}, {"target_k": 0}):
        with pytest.raises(SelfModelError, match="sample settings"):
            SampleConfig(**kw)


def test_median_of_several_planes_is_not_pulled_towards_the_query():
    """Above a noisy plane, the nearest point is the one displaced most upwards: its plane alone
    puts the surface too near; the median of several nearest planes does not."""
    from selfmodel.train.samples import signed_distance_to_cloud

    rng = np.random.default_rng(5)
    xy = rng.uniform(-0.05, 0.05, (2500, 2))  # 2 mm apart, as a dataset's voxels keep them
    cloud = np.c_[xy, rng.normal(0.0, 0.001, len(xy))]
    normals = np.tile([0.0, 0.0, 1.0], (len(xy), 1))
    q = np.c_[rng.uniform(-0.03, 0.03, (2000, 2)), np.full(2000, 0.003)]
    for sign in (1.0, -1.0):
        x = q * [1.0, 1.0, sign]
        one = signed_distance_to_cloud(x, cloud, normals, 0.004) - x[:, 2]
        many = signed_distance_to_cloud(x, cloud, normals, 0.004, k=8) - x[:, 2]
        assert -sign * one.mean() > 8e-4  # too near the query
        assert abs(many.mean()) < 0.5 * abs(one.mean())


def test_training_skips_the_fits_on_a_clean_cloud_and_records_why(box_arm_dataset, tmp_path):
    """A clean simulated cloud: the estimated depth noise is below the threshold, so the
    targets are made from the stored cloud (and run.json says so); a threshold of 0 fits anyway."""
    from dataclasses import replace

    from selfmodel.train import preset_config, train
    from selfmodel.train.checkpoint import read_run

    cfg = preset_config("fast", steps=2, threads=1, val_every_s=1e9, checkpoint_every_s=1e9,
                        fast={"max_poses": 8, "samples": {"surface": 64, "near": 64, "uniform": 64}})
    rec = read_run(train(box_arm_dataset, tmp_path / "clean", cfg, progress=False))
    noise = rec["depth_noise"]
    assert noise["estimated_m"] < 0.003 and noise["denoised"] is False
    s = cfg.fast.samples  # the free-space margin tied to that estimate
    assert noise["free_margin_m"] == pytest.approx(max(s.free_margin_min_m, s.free_margin_noise * noise["estimated_m"]), abs=1e-6)
    always = replace(cfg, fast=replace(cfg.fast, samples=replace(cfg.fast.samples, denoise_min_noise_m=0.0)))
    rec = read_run(train(box_arm_dataset, tmp_path / "always", always, progress=False))
    assert rec["depth_noise"]["denoised"] is True


def test_validation_and_calibration_targets_use_the_training_noise_estimate(box_arm_dataset, tmp_path, monkeypatch):
    """The depth noise decides how targets are made (fits or not, the free-space margin): the
    validation and bound-calibration poses, too few for an estimate of their own, take the
    training data's; a given estimate is honoured over the poses' own."""
    from selfmodel.data import Dataset
    from selfmodel.normalizer import Normalizer
    from selfmodel.run import RunFolder
    from selfmodel.train import loop, preset_config, train
    from selfmodel.train.samples import free_margin

    made = []
    init = loop._FastData.__init__

    def spy(self, *a, **kw):
        init(self, *a, **kw)
        made.append((self.noise_m, self.free_margin_m, self.denoised))

    monkeypatch.setattr(loop._FastData, "__init__", spy)
    cfg = preset_config("fast", steps=2, threads=1, val_every_s=1e9, checkpoint_every_s=1e9,
                        fast={"max_poses": 8, "samples": {"surface": 64, "near": 64, "uniform": 64}})
    train(box_arm_dataset, tmp_path / "run", cfg, progress=False)
    assert len(made) == 3  # training, validation, bound calibration
    assert made[0][0] is not None and all(m == made[0] for m in made), made

    ds = Dataset(box_arm_dataset)
    norm = Normalizer.from_dict(RunFolder(tmp_path / "run").read_dict()["normalizer"])
    idx = np.asarray(ds.split["train"][:3])
    s = cfg.fast.samples
    own = loop._FastData(ds, idx, norm, s, 0, False)
    assert own.noise_m < s.denoise_min_noise_m and not own.denoised  # a clean cloud
    told = loop._FastData(ds, idx, norm, s, 0, False, noise_m=0.005)
    assert told.noise_m == 0.005 and told.denoised and told.free_margin_m == pytest.approx(free_margin(s, 0.005))
    assert not np.array_equal(told.t, own.t)
