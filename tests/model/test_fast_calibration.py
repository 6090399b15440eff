"""The fast model's per-joint gain and offset: fixed when learning from scratch, loadable from
weights saved before they existed, and able to express a stuck motor."""

from __future__ import annotations

import numpy as np
import torch

from selfmodel.query.learned import LearnedSelfModel
from selfmodel.train.checkpoint import load_tensors


def test_gains_stay_fixed_in_training_from_scratch(box_arm_run):
    state = load_tensors(box_arm_run / "weights.safetensors")
    assert torch.equal(state["chain.angle_gain"], torch.ones(1))
    assert torch.equal(state["chain.angle_offset"], torch.zeros(1))


def test_weights_without_gains_load_as_a_healthy_robot(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    state = {k: v for k, v in m.net.state_dict().items() if "angle_" not in k}
    m.net.load_state_dict(state)  # the pre-hook fills gain 1, offset 0
    assert float(m.net.chain.angle_gain) == 1.0 and float(m.net.chain.angle_offset) == 0.0


def test_gain_zero_makes_the_body_ignore_the_command(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    p = np.random.default_rng(0).uniform(-0.4, 0.4, (200, 3)) + [0, 0, 0.4]
    with torch.no_grad():
        m.net.chain.angle_gain.zero_()
        m.net.chain.angle_offset.fill_(0.7)
    stuck_a, stuck_b = m.sdf(p, np.array([-1.0])), m.sdf(p, np.array([1.2]))
    np.testing.assert_allclose(stuck_a, stuck_b, atol=1e-6)
    with torch.no_grad():
        m.net.chain.angle_gain.fill_(1.0)
        m.net.chain.angle_offset.zero_()
    np.testing.assert_allclose(m.sdf(p, np.array([0.7])), stuck_a, atol=1e-5)


def test_every_network_names_its_calibration_parameters():
    """The training asks the model, whatever its kind, which parameters correct the joint
    readings: the chain's gain and offset, none for the pose MLP or the paper's network."""
    from selfmodel.model.registry import build_model, model_config_for
    from selfmodel.normalizer import Normalizer

    norm = Normalizer((-0.5,) * 3, (0.5,) * 3, (-1.0, -2.0), (1.0, 2.0))
    chain = build_model("fast", norm)
    got = chain.calibration_parameters()
    assert [id(p) for p in got] == [id(chain.chain.angle_gain), id(chain.chain.angle_offset)]
    mlp = build_model("fast", norm, {**model_config_for("fast"), "kinematics": "mlp"})
    assert mlp.calibration_parameters() == []
    assert build_model("paper", norm).calibration_parameters() == []
