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
    R, t = m.net.kinematic(torch.zeros(2, m.dof))
    x_world = p[None].repeat(2, 1, 1).requires_grad_(True)
    for baked in (False, True):  # the networks, then the grids
        if baked:
            m.bake(24, cache=False)
        outs = []
        for rows in (0, 10 ** 9):  # selections only, dense only
            monkeypatch.setattr(type(shapes), "DENSE_ROWS", rows)
            d = shapes(x_part)
            u = shapes.union_posed(x_world, R, t)
            g, gw = torch.autograd.grad(d.sum() + u.sum(), (x_part, x_world))
            outs.append((d.detach(), g, u.detach(), gw))
        (d0, g0, u0, gw0), (d1, g1, u1, gw1) = outs
        near = (x_part.detach() - shapes.bound_center).norm(dim=-1) - shapes.radius() < 2 * m.net.cfg.residual_reach
        assert near.any() and (~near).any()  # both kinds of point are in the test
        assert torch.allclose(d0, d1, atol=1e-5) and torch.allclose(g0, g1, atol=1e-4)
        assert torch.allclose(u0, u1, atol=1e-5) and torch.allclose(gw0, gw1, atol=1e-4)


def test_posed_parts_equal_the_part_frame_sdf(box_arm_run):
    """The world-frame path (balls measured in the world, only near points posed) gives every
    part's SDF as the part-frame path does at the points brought into each part's frame, for
    one pose and for several (values and gradients)."""
    m = LearnedSelfModel.load(box_arm_run)
    net = m.net
    rng = np.random.default_rng(2)
    lo, hi = m.bounds_m
    for B, N in ((1, 6000), (3, 2000)):  # above the dense threshold: the selections run
        x = torch.as_tensor(m.normalizer.points_to_net(rng.uniform(lo, hi, (B, N, 3))), dtype=torch.float32)
        x.requires_grad_(True)
        R, t = net.kinematic(torch.as_tensor(rng.uniform(-1, 1, (B, m.dof)), dtype=torch.float32))
        new = net.shapes.posed(x, R, t)
        x_part = torch.einsum("bkji,bknj->bkni", R, x.unsqueeze(1) - t.unsqueeze(2))
        old = net.shapes(x_part.permute(1, 0, 2, 3).reshape(net.parts, B * N, 3)).reshape(net.parts, B, N).permute(1, 0, 2)
        near = old < 2 * net.cfg.residual_reach
        assert near.any() and (~near).any()
        assert torch.allclose(new, old, atol=1e-5)
        (g_new,) = torch.autograd.grad(new.amin(1).sum(), x)
        (g_old,) = torch.autograd.grad(old.amin(1).sum(), x)
        assert torch.allclose(g_new, g_old, atol=1e-4)


def test_the_union_of_posed_parts_is_their_minimum(box_arm_run):
    """The query path (the minimum over the parts without making every part at every point)
    gives ``posed(...).amin(1)``: values with and without gradients (the no-gradient path
    works in place), gradients, one pose and several; and the net's forward is that union."""
    m = LearnedSelfModel.load(box_arm_run)
    net = m.net
    rng = np.random.default_rng(3)
    lo, hi = m.bounds_m
    for B, N in ((1, 6000), (3, 2000), (2, 10)):  # selections; selections over poses; dense
        x = torch.as_tensor(m.normalizer.points_to_net(rng.uniform(lo, hi, (B, N, 3))), dtype=torch.float32)
        q = torch.as_tensor(rng.uniform(-1, 1, (B, m.dof)), dtype=torch.float32)
        R, t = net.kinematic(q)
        ref = net.shapes.posed(x, R, t).amin(1)
        with torch.no_grad():
            assert torch.allclose(net.shapes.union_posed(x, R, t), ref, atol=1e-6)
            assert torch.allclose(net(x, q), ref, atol=1e-6)
        xg = x.clone().requires_grad_(True)
        u = net.shapes.union_posed(xg, R, t)
        (g_u,) = torch.autograd.grad(u.sum(), xg)
        xg2 = x.clone().requires_grad_(True)
        (g_p,) = torch.autograd.grad(net.shapes.posed(xg2, R, t).amin(1).sum(), xg2)
        assert torch.allclose(u.detach(), ref, atol=1e-6) and torch.allclose(g_u, g_p, atol=1e-5)


def test_points_at_a_ball_centre_give_finite_gradients(box_arm_run):
    """The balls' distances come from |x|^2 + |c|^2 - 2 x.c, which rounding makes 0 or negative
    within about 1e-3 of a centre: a training step there (bf16 autocast, as in training) must
    still give finite gradients to every parameter (an infinite root's gradient made NaN)."""
    m = LearnedSelfModel.load(box_arm_run)
    net = m.net
    for p in net.parameters():
        p.requires_grad_(True)
    q = torch.zeros(2, m.dof)
    R, t = net.kinematic(q)
    c = (t + torch.einsum("bkij,kj->bki", R, net.shapes.bound_center[:, 0])).detach()  # (B, K, 3)
    g = torch.Generator().manual_seed(0)
    scale = torch.cat([torch.zeros(1), torch.logspace(-7, -3, 1999)])  # from the centre itself out
    x = (c[:, :, None, :] + torch.randn(2, net.parts, 2000, 3, generator=g) * scale[None, None, :, None]).reshape(2, -1, 3)
    assert x.shape[1] * net.parts > net.shapes.DENSE_ROWS  # the selections run, as in training
    with torch.autocast("cpu", dtype=torch.bfloat16):
        d = net(x, q).float()
    d.abs().mean().backward()
    assert torch.isfinite(d).all()
    for name, p in net.named_parameters():
        assert p.grad is None or torch.isfinite(p.grad).all(), name
