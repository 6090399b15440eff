"""Every self-model answers the whole SelfModel interface: joint limits, its robot and its
kinematic features, with no attribute probing by the callers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.model.paper import PaperSDFNet
from selfmodel.normalizer import Normalizer
from selfmodel.query.commanded import CommandedSelfModel, damaged_oracle
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.query.oracle import DifferentiableOracle, OracleSelfModel
from selfmodel.robots.damage import damaged_robot


def _check_limits_and_features(model, lower, upper, q):
    lo, hi = model.joint_limits_rad
    assert lo.dtype == np.float64 and lo.shape == (model.dof,) and hi.shape == (model.dof,)
    np.testing.assert_array_equal(lo, lower)
    np.testing.assert_array_equal(hi, upper)
    one = model.kinematic_features(q[0])
    batch = model.kinematic_features(q)
    assert one.ndim == 1 and batch.shape == (len(q), len(one))
    np.testing.assert_allclose(batch[0], one, atol=1e-6)
    t = model.kinematic_features(torch.as_tensor(q, dtype=torch.float32))
    assert isinstance(t, torch.Tensor) and t.dtype == torch.float32 and t.shape == batch.shape


def test_the_oracles(wx200):
    q = wx200.sample_valid(3, np.random.default_rng(0), wx200.scene_bounds())
    for model in (OracleSelfModel(wx200), DifferentiableOracle(wx200)):
        _check_limits_and_features(model, wx200.q_lower_rad, wx200.q_upper_rad, q)
        assert model.robot_spec == wx200.spec
        # the oracle's features are its link frames, flattened
        T = wx200.link_transforms(q[0])
        np.testing.assert_allclose(model.kinematic_features(q[0]), T[:, :3, :].reshape(-1), atol=1e-6)


def test_the_commanded_model_forwards_to_the_actual_pose(wx200):
    d = damaged_robot(wx200, "stuck:elbow:90")
    model = damaged_oracle(d)
    assert isinstance(model, CommandedSelfModel) and model.robot_spec.name == "wx200"
    q = np.array([[0.3, -0.2, 0.4, 0.1], [0.0, 0.5, -1.0, 0.3]])
    _check_limits_and_features(model, wx200.q_lower_rad, wx200.q_upper_rad, q)
    actual = d.actual_joints(q)
    assert np.allclose(actual[:, 2], math.pi / 2)
    np.testing.assert_allclose(model.kinematic_features(q), OracleSelfModel(wx200).kinematic_features(actual), atol=1e-9)


def test_the_fast_preset(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    q = np.array([[-1.0], [0.2], [1.4]])
    _check_limits_and_features(m, [-1.5], [1.5], q)
    assert m.robot_spec.name == "box_arm"
    assert m.kinematic_features(q).shape[1] % 12 == 0  # 12 numbers a part


def test_the_paper_preset():
    norm = Normalizer((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84), (-1.0, -2.0), (1.0, 2.0))
    torch.manual_seed(0)
    net = PaperSDFNet(2)
    m = LearnedSelfModel(net, norm, ("a", "b"), "paper")
    q = np.array([[0.1, -0.5], [0.9, 1.9]])
    _check_limits_and_features(m, [-1.0, -2.0], [1.0, 2.0], q)
    # its features are the kinematic branch K(q) at the joints in network units
    with torch.no_grad():
        k = net.kinematic(torch.as_tensor(norm.joints_to_net(q), dtype=torch.float32))
    np.testing.assert_allclose(m.kinematic_features(q), k.numpy(), atol=1e-5)  # float32, w0 = 30
    assert m.kinematic_features(q).shape == (2, 128)
    with pytest.raises(SelfModelError, match="which robot"):
        m.robot_spec  # not loaded from a run folder: it names no robot
