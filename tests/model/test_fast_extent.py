"""Every part of the fast model has a bounded extent: no ball grows to hold half the robot."""

import numpy as np
import torch

from selfmodel.query.learned import LearnedSelfModel


def test_part_balls_are_capped_near_their_estimate(box_arm_run):
    m = LearnedSelfModel.load(box_arm_run)
    shapes = m.net.shapes
    cap = shapes.max_radius.squeeze(1)
    assert torch.isfinite(cap).all()  # set from the chain estimate at the start
    assert torch.all(shapes.radius().squeeze(1) <= cap + 1e-7)
    # the cap is a part's size, not the scene's: well under the scene's half-extent (1 net unit)
    assert float(cap.max()) < 0.6
    # far from every ball (beyond ball + twice the residual reach) a part's SDF is its ball's:
    # no network is evaluated there, so no ghost surface can appear
    rng = np.random.default_rng(0)
    lo, hi = m.bounds_m
    p = rng.uniform(lo, hi, (20000, 3))
    x = torch.as_tensor(m.normalizer.points_to_net(p), dtype=torch.float32)[None]
    q = torch.zeros(1, m.dof)
    R, t = m.net.kinematic(q)
    d_parts = m.net.part_sdf(x, R, t)[0]  # (K, N)
    x_part = torch.einsum("kji,knj->kni", R[0], x[0][None] - t[0][:, None])
    ball = (x_part - shapes.bound_center).norm(dim=-1) - shapes.radius()
    far = ball > 2 * m.net.cfg.residual_reach
    assert far.any()
    assert torch.allclose(d_parts[far], ball[far])


def test_weights_saved_before_the_cap_load_uncapped(box_arm_run):
    from selfmodel.model.registry import build_model
    from selfmodel.train.checkpoint import load_tensors

    m = LearnedSelfModel.load(box_arm_run)
    state = load_tensors(box_arm_run / "weights.safetensors")
    state.pop("shapes.max_radius")
    net = build_model(m.preset, m.normalizer, m.record.model_config)
    net.load_state_dict(state)
    assert torch.isinf(net.shapes.max_radius).all()
