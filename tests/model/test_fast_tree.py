"""The fast model's kinematic tree, set to a robot's true tree, moves its parts as PyBullet moves
the links (revolute and prismatic joints, branches, any joint order)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.model.fast import ChainKinematics
from selfmodel.query.oracle import urdf_structure
from selfmodel.robots import load_robot


def _tree_from_truth(robot, order=None):
    s = urdf_structure(robot)
    k = ChainKinematics(robot.dof, net_per_metre=1.0)  # poses in metres
    with torch.no_grad():
        k.axis_raw.copy_(torch.tensor([j.axis for j in s.joints]))
        k.point.copy_(torch.tensor([j.point_m for j in s.joints]))
    k.set_tree([j.parent for j in s.joints], [j.kind == "prismatic" for j in s.joints])
    return s, k


@pytest.mark.parametrize("name", ["panda_hand", "a1"])
def test_tree_poses_match_pybullet(name):
    robot = load_robot(name)
    try:
        s, kin = _tree_from_truth(robot)
        rng = np.random.default_rng(3)
        q = rng.uniform(robot.q_lower_rad, robot.q_upper_rad, (6, robot.dof))
        with torch.no_grad():
            R, t = kin(torch.tensor(q, dtype=torch.float32))
        T0 = robot.link_transforms(np.zeros(robot.dof))
        import pybullet as pb

        index = {pb.getJointInfo(robot.body_id, i, physicsClientId=robot.client_id)[1].decode(): i
                 for i in range(pb.getNumJoints(robot.body_id, physicsClientId=robot.client_id))}
        for b in range(len(q)):
            T = robot.link_transforms(q[b])
            for j, name_j in enumerate(robot.joint_names):
                link = index[name_j] + 1  # the child link of the joint
                M = T[link] @ np.linalg.inv(T0[link])  # the link's motion from home, world frame
                np.testing.assert_allclose(R[b, j + 1].double().numpy(), M[:3, :3], atol=2e-5)
                np.testing.assert_allclose(t[b, j + 1].double().numpy(), M[:3, 3], atol=2e-5)
        # the order of the joint vector is the model's business only: a permuted vector, with the
        # tree permuted alike, gives the same part poses
        perm = rng.permutation(robot.dof)
        inv = np.argsort(perm)
        kp = ChainKinematics(robot.dof, net_per_metre=1.0)
        with torch.no_grad():
            kp.axis_raw.copy_(kin.axis_raw[perm])
            kp.point.copy_(kin.point[perm])
        par = [int(inv[s.joints[p].parent]) if s.joints[p].parent >= 0 else -1 for p in perm]
        kp.set_tree(par, [s.joints[p].kind == "prismatic" for p in perm])
        with torch.no_grad():
            Rp, tp = kp(torch.tensor(q[:, perm], dtype=torch.float32))
        np.testing.assert_allclose(Rp[:, 1:][:, inv].numpy(), R[:, 1:].numpy(), atol=1e-5)
        np.testing.assert_allclose(tp[:, 1:][:, inv].numpy(), t[:, 1:].numpy(), atol=1e-5)
    finally:
        robot.close()


def test_a_parent_list_that_is_no_tree_is_refused():
    k = ChainKinematics(3)
    with pytest.raises(ValueError, match="do not form a tree"):
        k.set_tree([1, 2, 0], [False] * 3)


def test_axis_angle_matrices_match_scipy_and_have_finite_gradients():
    """Rodrigues' matrices against scipy's rotation vectors, on batched shapes, with gradients
    in the axis and the angle."""
    from scipy.spatial.transform import Rotation

    from selfmodel.model.fast import axis_angle_matrix

    g = torch.Generator().manual_seed(0)
    axis = torch.nn.functional.normalize(torch.randn(4, 3, 3, generator=g, dtype=torch.float64), dim=-1)
    angle = (torch.rand(4, 3, generator=g, dtype=torch.float64) * 2 - 1) * 3.0
    axis.requires_grad_(True)
    angle.requires_grad_(True)
    R = axis_angle_matrix(axis, angle)
    want = Rotation.from_rotvec((axis * angle[..., None]).detach().reshape(-1, 3).numpy()).as_matrix().reshape(4, 3, 3, 3)
    assert R.shape == (4, 3, 3, 3) and np.allclose(R.detach().numpy(), want, atol=1e-12)
    ga, gq = torch.autograd.grad(R[..., 0, 1].sum() + R[..., 2, 2].sum(), (axis, angle))
    assert torch.isfinite(ga).all() and torch.isfinite(gq).all() and gq.abs().sum() > 0
