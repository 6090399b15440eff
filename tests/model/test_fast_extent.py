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


def test_dense_and_selected_paths_agree_in_values_and_gradients(box_arm_run, monkeypatch):
    """Few points go through every part's network at once (weight 0 where a residual does not
    act); many through per-part selections: the same SDF and the same gradients either way."""
    m = LearnedSelfModel.load(box_arm_run)
    shapes = m.net.shapes
    rng = np.random.default_rng(1)
    lo, hi = m.bounds_m
    p = torch.as_tensor(m.normalizer.points_to_net(rng.uniform(lo, hi, (300, 3))), dtype=torch.float32)
    x_part = p[None].repeat(shapes.parts, 1, 1).requires_grad_(True)
    outs = []
    for rows in (0, 10 ** 9):  # selections only, dense only
        monkeypatch.setattr(type(shapes), "DENSE_ROWS", rows)
        d = shapes(x_part)
        (g,) = torch.autograd.grad(d.sum(), x_part)
        outs.append((d.detach(), g))
    (d0, g0), (d1, g1) = outs
    near = (x_part.detach() - shapes.bound_center).norm(dim=-1) - shapes.radius() < 2 * m.net.cfg.residual_reach
    assert near.any() and (~near).any()  # both kinds of point are in the test
    assert torch.allclose(d0, d1, atol=1e-5) and torch.allclose(g0, g1, atol=1e-4)
