"""Observed clouds against the true geometry, measured by an independent path (trimesh's
exact point-to-triangle distance to the posed visual mesh)."""

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from selfmodel.collect import RigConfig, Simulator
from selfmodel.collect.fusion import angle_deg
from selfmodel.robots import load_robot


def _surface_error(robot, obs):
    mesh = robot.posed_mesh(obs.q_rad)
    closest, dist, tri = trimesh.proximity.closest_point(mesh, obs.points_m)
    face_n = mesh.face_normals[tri]
    return dist, angle_deg(obs.normals, face_n)


@pytest.mark.parametrize("name", ["wx200", "kuka_iiwa"])
def test_observed_points_lie_on_the_true_surface(name):
    robot = load_robot(name)
    lo, hi = robot.scene_bounds()
    rig = RigConfig() if robot.spec.bounds_m is not None else RigConfig().fitted_to(lo, hi)
    rig = replace(rig, fusion=replace(rig.fusion, points_per_pose=4096))
    sim = Simulator(robot, rig, (lo, hi), seed=0)
    errs, angs = [], []
    for i in range(3):
        obs = sim.sample_and_observe(i)
        d, a = _surface_error(robot, obs)
        errs.append(d)
        angs.append(a)
    d, a = np.concatenate(errs), np.concatenate(angs)
    assert np.median(d) < 1e-3, np.median(d)
    assert np.percentile(d, 99) < 3e-3, np.percentile(d, 99)
    # normals point out of the body: they agree with the outward face normal
    assert np.median(a) < 10.0
    assert np.mean(a < 90.0) > 0.95
    robot.close()


def test_same_seed_same_observation(wx200):
    from tests_helpers import tiny_sim

    a = tiny_sim(wx200, seed=4).sample_and_observe(7)
    b = tiny_sim(wx200, seed=4).sample_and_observe(7)
    c = tiny_sim(wx200, seed=5).sample_and_observe(7)
    np.testing.assert_array_equal(a.points_m, b.points_m)
    np.testing.assert_array_equal(a.q_rad, b.q_rad)
    assert not np.array_equal(a.q_rad, c.q_rad)


def test_noise_is_seeded_and_realistic(wx200):
    from tests_helpers import tiny_sim

    clean = tiny_sim(wx200, seed=1).sample_and_observe(0)
    noisy1 = tiny_sim(wx200, seed=1, noise=True).sample_and_observe(0)
    noisy2 = tiny_sim(wx200, seed=1, noise=True).sample_and_observe(0)
    np.testing.assert_array_equal(noisy1.points_m, noisy2.points_m)
    np.testing.assert_array_equal(clean.q_rad, noisy1.q_rad)
    d_clean, _ = _surface_error(wx200, clean)
    d_noisy, a_noisy = _surface_error(wx200, noisy1)
    # depth noise of a D435 at ~1.4 m is a few millimetres
    assert 1.0e-3 < np.median(d_noisy) < 8e-3
    assert np.median(d_noisy) > 3 * np.median(d_clean)
    # normals (estimated from the noisy cloud) still face outwards
    assert np.mean(a_noisy < 90.0) > 0.85
