"""A part added during training (a finger found on a hand) gets the region it sweeps from the
parent that had claimed it (:meth:`FastSDFNet.hand_over`)."""

from __future__ import annotations

import numpy as np
import torch

from selfmodel.model.fast import FastConfig, FastSDFNet
from selfmodel.normalizer import Normalizer


def _hand_and_finger(base_m: float = 0.12, finger_m: float = 0.01):
    """A base (part 0, a 12 cm ball) that holds the region where a small finger slides (part 1, a
    1 cm ball on a prismatic joint along x over 4 cm, 6-10 cm from the base's centre): inside
    the base, the finger is never the lower part. ``base_m`` / ``finger_m``: other radii."""
    norm = Normalizer((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), (0.0,), (0.04,))
    net = FastSDFNet(norm, FastConfig(residual_reach=0.1), seed=0)
    sh, ch = net.shapes, net.chain
    with torch.no_grad():
        ch.set_tree([-1], [True])
        ch.axis_raw.copy_(torch.tensor([[1.0, 0.0, 0.0]]))
        sh.bound_center.copy_(torch.tensor([[[0.0, 0.0, 0.0]], [[0.06, 0.0, 0.0]]]) * norm.distance_to_net(1.0))
        sh.bound_log_radius.copy_(torch.log(torch.tensor([[base_m], [finger_m]]) * norm.distance_to_net(1.0)))
    return norm, net


def _finger_lower_share(net, norm, n=2000, seed=2):
    """Share of points inside the finger's ball, at joint values over its range, where the finger
    is the lower of the two parts."""
    g = torch.Generator().manual_seed(seed)
    sh = net.shapes
    u = torch.randn(n, 3, generator=g)
    u = u / u.norm(dim=-1, keepdim=True) * torch.rand(n, 1, generator=g) ** (1 / 3)
    x_c = sh.bound_center[1, 0] + 0.75 * sh.radius()[1, 0] * u
    q = torch.rand(n, 1, generator=g) * 0.04
    R, t = net.chain(q)
    x_w = torch.einsum("nij,nj->ni", R[:, 1], x_c) + t[:, 1]
    with torch.no_grad():
        return float((sh.single(1, x_c) < sh.single(0, x_w)).float().mean())


def test_the_parent_gives_up_what_the_new_part_sweeps_and_keeps_the_rest():
    norm, net = _hand_and_finger()
    assert _finger_lower_share(net, norm) < 0.05  # the premise: the finger never wins
    sh = net.shapes
    others = [w[1].detach().clone() for w in (*sh.weights, *sh.biases)]
    m = norm.distance_to_net(1.0)
    g = torch.Generator().manual_seed(5)
    u = torch.randn(4000, 3, generator=g)
    on = u / u.norm(dim=-1, keepdim=True) * 0.12 * m  # the base's surface
    dx = on[:, 0].clamp(0.06 * m, 0.10 * m) - on[:, 0]
    away = on[torch.sqrt(dx**2 + on[:, 1] ** 2 + on[:, 2] ** 2) > 0.03 * m]  # 2 cm beyond the swept ball
    with torch.no_grad():
        before = sh.single(0, away)
    rep = net.hand_over([0], norm)
    assert rep[0]["parent_part"] == 0 and rep[0]["new_part_lower"] > 0.95
    assert _finger_lower_share(net, norm) > 0.95
    # the finger's own network is not touched; the base's values away from the sweep barely move
    for w0, w in zip(others, (*sh.weights, *sh.biases)):
        assert torch.equal(w0, w[1])
    with torch.no_grad():
        after = sh.single(0, away)
    change = norm.distance_to_world((after - before).abs())
    # the carved points weigh as much as all the others, so the rest moves by about a millimetre
    # (the data fits the parent again; measured 0.98 mm median, 4.7 mm p95 here)
    assert float(change.median()) < 0.0015 and float(change.quantile(0.95)) < 0.006, (change.median(), change.quantile(0.95))
    assert 0 <= rep[0]["kept_mean_m"] <= rep[0]["kept_p99_m"] < 0.1


def test_the_carve_reaches_the_middle_of_the_sweep():
    """The points the carve moves are a few percent of the fit's samples; they weigh as much as
    all the others, so the parent's values along the path of the new part's centre rise well
    above zero (under a plain mean of |error| an L1 fit left such a minority where it was: on the
    panda, under 2 mm of the 32 asked)."""
    norm, net = _hand_and_finger(base_m=0.08, finger_m=0.03)  # the finger's path crosses the base's surface
    sh, ch = net.shapes, net.chain
    q = torch.linspace(0.0, 0.04, 9)[:, None]
    with torch.no_grad():
        R, t = ch(q)
        path = torch.einsum("nij,j->ni", R[:, 1], sh.bound_center[1, 0]) + t[:, 1]
        r = float(sh.radius()[1, 0])
        assert float(sh.single(0, path).min()) < -0.5 * r  # the premise: partly deep inside the base
    net.hand_over([0], norm)
    with torch.no_grad():
        on_path = sh.single(0, path)
    # a plain mean of |error| left the path at -0.64 r here (and the finger lower at 85% of its points)
    assert float(on_path.min()) > 0.5 * r, (on_path / r)
    assert _finger_lower_share(net, norm) > 0.95


def test_a_part_found_later_starts_as_the_largest_ball_it_may_be():
    """A found part's ball starts at its cap (1.75 RMS radii, at least 2 cm more), which
    encloses its points, not at their RMS radius (a finger's ends lie beyond it)."""
    from selfmodel.train.chain_init import FoundJoints

    norm = Normalizer((-0.5, -0.5, -0.5), (0.5, 0.5, 0.5), (-1.0, 0.0), (1.0, 0.04))
    net = FastSDFNet(norm, FastConfig(residual_reach=0.1), seed=0)
    net.chain.set_tree([-1, 0], [False, True], [True, False])
    found = FoundJoints((1,), np.array([0]), np.array([True]), np.array([[1.0, 0.0, 0.0]]), np.array([[0.1, 0.0, 0.0]]),
                        np.array([[0.1, 0.0, 0.0]]), np.array([0.015]))
    net.add_found_joints(found, norm)
    sh = net.shapes
    cap = norm.distance_to_net(max(1.75 * 0.015, 0.015 + 0.02))
    assert abs(float(sh.max_radius[2, 0]) - cap) < 1e-6
    assert abs(float(sh.radius()[2, 0]) - cap) < 1e-6
    assert bool(net.chain.observed[1]) and bool(net.chain.prismatic[1])
