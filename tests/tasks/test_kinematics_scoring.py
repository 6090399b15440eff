"""Exact torch FK, the joint-differentiable oracle, and the ground-truth scorer on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import BOX_ARM_URDF
from selfmodel.robots import RobotSpec, load_robot
from selfmodel.query.oracle import DifferentiableOracle
from selfmodel.robots.kinematics import TorchKinematics
from selfmodel.tasks.problems import Box, box_surface_points, make_tasks, sphere_surface_points
from selfmodel.tasks.scoring import GroundTruth, densify


@pytest.fixture(scope="module")
def box_arm(tmp_path_factory):
    d = tmp_path_factory.mktemp("box_arm_gt")
    urdf = d / "box_arm.urdf"
    urdf.write_text(BOX_ARM_URDF)
    spec = RobotSpec(name="box_arm", urdf_path=str(urdf), active_joints=("turn",), ee_link="arm",
                     ee_offset_m=(0.3, 0.0, 0.05), bounds_m=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84)))
    r = load_robot(spec)
    yield r
    r.close()


def test_torch_fk_matches_pybullet(wx200):
    q = wx200.sample_valid(12, np.random.default_rng(3))
    K = TorchKinematics(wx200)
    T = K.link_transforms(torch.as_tensor(q)).numpy()
    assert np.abs(T - wx200.link_transforms(q)).max() < 1e-5
    assert np.abs(K.ee_position(torch.as_tensor(q)).numpy() - wx200.ee_position(q)).max() < 1e-6


def test_differentiable_oracle_joint_gradient(wx200):
    o = DifferentiableOracle(wx200)
    rng = np.random.default_rng(1)
    q = torch.tensor(wx200.sample_valid(4, rng), requires_grad=True)
    p = torch.as_tensor(rng.uniform(-0.3, 0.3, (4, 30, 3)) + [0, 0, 0.3])
    o.sdf(p, q).sum().backward()
    eps = 1e-6
    for j in range(4):
        dq = torch.zeros(4, 4, dtype=torch.float64)
        dq[:, j] = eps
        fd = (o.sdf(p, q.detach() + dq) - o.sdf(p, q.detach() - dq)).sum(1) / (2 * eps)
        assert torch.allclose(q.grad[:, j], fd, atol=1e-5)


def test_sphere_and_ee_distances_known(box_arm):
    gt = GroundTruth(box_arm)
    c = (0.4, 0.0, 0.17)  # 0.1 m beyond the arm's end face at q = 0, level with the arm
    # q = 0: arm end face at x = 0.3 -> 0.1 - r; q = pi/2: the base box is nearest (dx 0.3, dz 0.07)
    want = np.array([0.08, np.hypot(0.3, 0.07) - 0.02])
    q = np.array([[0.0], [np.pi / 2]])
    assert np.allclose(gt.sphere_distance(q, c, 0.02), want, atol=1e-9)
    assert np.allclose(gt.sphere_distance_pybullet(q, c, 0.02), want, atol=2e-3)
    # EE point (0.3, 0, 0.17) at q = 0: 0.1 from the centre
    assert gt.ee_sphere_distance([0.0], c, 0.02)[0] == pytest.approx(0.08, abs=1e-9)
    # penetration is negative
    assert gt.sphere_distance([0.0], (0.29, 0.0, 0.17), 0.02)[0] < 0


def test_box_distance_and_execution(box_arm):
    gt = GroundTruth(box_arm)
    far = Box(center_m=(0.5, 0.0, 0.17), size_m=(0.1, 0.1, 0.1))
    assert gt.box_distance([0.0], far)[0] == pytest.approx(0.15, abs=2e-3)
    wall = Box(center_m=(0.2, 0.2, 0.17), size_m=(0.05, 0.05, 0.05))
    # nearest: the base box's top corner region (dx = dy = 0.075, dz = 0.045); the arm is 0.135 away
    assert gt.box_distance([0.0], wall)[0] == pytest.approx(np.sqrt(2 * 0.075**2 + 0.045**2), abs=2e-3)
    hit = gt.execute(np.array([[0.0], [1.5]]), wall)  # sweeps through it at about pi/4
    assert not hit["collision_free"] and hit["min_distance_m"] < 0
    free = gt.execute(np.array([[0.0], [-1.0]]), wall)
    assert free["collision_free"] and free["min_distance_m"] > 0.1
    assert free["states_checked"] == 501  # every 2 mrad


def test_densify_and_points():
    d = densify(np.array([[0.0, 0.0], [0.1, -0.05], [0.1, 0.0]]), 0.01)
    assert np.allclose(d[0], 0) and np.allclose(d[-1], [0.1, 0.0])
    assert np.abs(np.diff(d, axis=0)).max() <= 0.01 + 1e-12
    s = sphere_surface_points((0, 0, 1), 0.02, 50)
    assert np.allclose(np.linalg.norm(s - [0, 0, 1], axis=1), 0.02)
    b = box_surface_points(Box((0, 0, 0.5), (0.2, 0.2, 0.2)), 0.05)
    assert len(b) == 5**3 - 3**3 and np.allclose(np.abs(b - [0, 0, 0.5]).max(axis=1), 0.1)
    bi = box_surface_points(Box((0, 0, 0.5), (0.2, 0.2, 0.2)), 0.05, interior_m=0.1)
    assert len(bi) == len(b) + 1 and np.allclose(bi[-1], [0, 0, 0.5])  # the one interior node


def test_tasks_seeded_and_valid(wx200):
    gt = GroundTruth(wx200)
    a = make_tasks(wx200, 4, seed=5, kind="any")
    assert a == make_tasks(wx200, 4, seed=5, kind="any")
    assert a != make_tasks(wx200, 4, seed=6, kind="any")
    for t in a:  # apart from the robot at home, touched by its certificate
        assert gt.sphere_distance(np.zeros(4), t.center_m, t.radius_m)[0] > 0
        assert abs(gt.sphere_distance(t.q_src_rad, t.center_m, t.radius_m)[0]) < 1e-3
    for t in make_tasks(wx200, 3, seed=5, kind="ee"):
        assert gt.ee_sphere_distance(t.q_src_rad, t.center_m, t.radius_m)[0] < 1e-6
