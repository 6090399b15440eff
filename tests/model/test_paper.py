"""The paper replica network and loss: size, SIREN init, the split fusion layer, each loss term."""

from __future__ import annotations

import math
from dataclasses import FrozenInstanceError

import pytest
import torch
from torch import nn

from selfmodel.errors import SelfModelError
from selfmodel.model import PaperConfig, PaperSDFNet, SineLayer, paper_sdf_loss, siren_weight_bound


def _naive_concat_forward(model: PaperSDFNet, x_bn3: torch.Tensor, q_bd: torch.Tensor) -> torch.Tensor:
    """The published forward: concatenate C(x) and K(q) per point, then the fusion layers."""
    c_bnc = model.coord(x_bn3)
    k_bnk = model.kin(q_bd).unsqueeze(1).expand(-1, x_bn3.shape[1], -1)
    h = torch.cat([c_bnc, k_bnk], dim=-1)
    for layer in model.fusion:
        h = layer(h)
    return model.head(h).squeeze(-1)


class SphereSDF(nn.Module):
    """Stand-in model with PaperSDFNet's call signature: the exact SDF ``|x| - r`` (q ignored)."""

    def __init__(self, radius: float) -> None:
        super().__init__()
        self.radius = radius

    def forward(self, x_net: torch.Tensor, q_net: torch.Tensor) -> torch.Tensor:
        return x_net.norm(dim=-1) - self.radius


def _sphere_points(b: int, n: int, radius: float, gen: torch.Generator, dtype=torch.float64):
    """Points on a sphere ``(B, N, 3)`` and their outward unit normals."""
    d = torch.randn(b, n, 3, generator=gen, dtype=dtype)
    n_bn3 = d / d.norm(dim=-1, keepdim=True)
    return n_bn3 * radius, n_bn3


def _detached(loss: tuple[torch.Tensor, dict[str, torch.Tensor]]) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    total, terms = loss
    return total.detach(), {name: term.detach() for name, term in terms.items()}


def test_parameter_count_dof4():
    model = PaperSDFNet(4)
    assert sum(p.numel() for p in model.parameters()) == 248_321


def test_config_is_frozen_and_validated():
    cfg = PaperConfig()
    assert (cfg.w0, cfg.lr, cfg.poses_per_step, cfg.on_points, cfg.off_points, cfg.epochs) == (
        30.0, 5e-5, 32, 4800, 4800, 2000
    )
    assert (cfg.weight_on_surface, cfg.weight_off_surface, cfg.off_surface_alpha) == (3e3, 1e2, 100.0)
    assert (cfg.weight_normal, cfg.weight_eikonal) == (1e2, 5e1)
    with pytest.raises(FrozenInstanceError):
        cfg.w0 = 1.0  # type: ignore[misc]
    with pytest.raises(SelfModelError):
        PaperConfig(fusion_layers=0)
    with pytest.raises(SelfModelError):
        PaperConfig(lr=0.0)
    with pytest.raises(SelfModelError):
        PaperSDFNet(0)


def test_first_layer_init_statistics():
    torch.manual_seed(0)
    layer = SineLayer(64, 1024, first=True)
    w = layer.linear.weight.detach()
    assert float(w.abs().max()) <= 1 / 64
    expected_var = 1 / (3 * 64**2)
    assert float(w.var()) == pytest.approx(expected_var, rel=0.05)


def test_hidden_layer_init_statistics():
    torch.manual_seed(0)
    layer = SineLayer(256, 1024, w0=30.0)
    bound = math.sqrt(6 / 256) / 30
    w = layer.linear.weight.detach()
    assert float(w.abs().max()) <= bound
    assert float(w.abs().max()) > 0.99 * bound
    assert float(w.var()) == pytest.approx(bound**2 / 3, rel=0.05)


def test_model_layers_use_the_right_init():
    torch.manual_seed(0)
    model = PaperSDFNet(4)
    first_layers = [model.coord, model.kin[0]]
    for layer in first_layers:
        assert layer.first
        assert float(layer.linear.weight.detach().abs().max()) <= 1 / layer.in_features
    hidden = [*model.kin[1:], *model.fusion]
    for layer in hidden:
        assert not layer.first
        assert float(layer.linear.weight.detach().abs().max()) <= siren_weight_bound(layer.in_features, 30.0, False)
    assert float(model.head.weight.detach().abs().max()) <= math.sqrt(6 / 256) / 30


def test_activations_stay_arcsine_distributed():
    """Sitzmann et al.: with this init every layer's output is ~ arcsine on [-1, 1], std 1/sqrt(2)."""
    torch.manual_seed(0)
    layers = [SineLayer(3, 256, first=True), *(SineLayer(256, 256) for _ in range(4))]
    h = torch.rand(4096, 3) * 2 - 1
    arcsine_tail = 1 - 2 / math.pi * math.asin(0.9)
    with torch.no_grad():
        for layer in layers:
            h = layer(h)
            assert abs(float(h.mean())) < 0.15
            assert 0.6 < float(h.std()) < 0.8
            assert abs(float((h.abs() > 0.9).float().mean()) - arcsine_tail) < 0.06


def test_split_fusion_layer_equals_concatenation():
    torch.manual_seed(0)
    model = PaperSDFNet(4)
    x = torch.rand(3, 500, 3) * 2 - 1
    q = torch.rand(3, 4) * 2 - 1
    with torch.no_grad():
        split = model(x, q)
        naive = _naive_concat_forward(model, x, q)
        from_features = model.forward_with_features(x, model.kinematic(q))
    assert split.shape == (3, 500)
    torch.testing.assert_close(split, naive, atol=1e-5, rtol=0)
    torch.testing.assert_close(from_features, split, atol=0, rtol=0)


def test_kinematic_net_runs_once_per_pose():
    model = PaperSDFNet(4)
    seen: list[tuple[int, ...]] = []
    model.kin[0].register_forward_hook(lambda mod, args, out: seen.append(tuple(args[0].shape)))
    model(torch.zeros(2, 1000, 3), torch.zeros(2, 4))
    assert seen == [(2, 4)]
    assert model.kinematic(torch.zeros(5, 4)).shape == (5, 128)


def test_bad_shapes_raise():
    model = PaperSDFNet(4)
    with pytest.raises(SelfModelError):
        model(torch.zeros(2, 10, 3), torch.zeros(2, 3))
    with pytest.raises(SelfModelError):
        model(torch.zeros(10, 3), torch.zeros(1, 4))
    with pytest.raises(SelfModelError):
        model(torch.zeros(2, 10, 3), torch.zeros(3, 4))
    with pytest.raises(SelfModelError):
        paper_sdf_loss(model, torch.zeros(2, 10, 3), torch.zeros(2, 9, 3), torch.zeros(2, 4), torch.zeros(2, 10, 3))


def test_gradients_flow_to_points_and_joints():
    torch.manual_seed(0)
    model = PaperSDFNet(4)
    x = (torch.rand(2, 64, 3) * 2 - 1).requires_grad_(True)
    q = (torch.rand(2, 4) * 2 - 1).requires_grad_(True)
    gx, gq = torch.autograd.grad(model(x, q).sum(), (x, q))
    assert torch.isfinite(gx).all() and torch.isfinite(gq).all()
    assert float(gx.abs().sum()) > 0 and float(gq.abs().sum()) > 0
    assert (gq.abs().sum(dim=1) > 0).all()


def test_loss_terms_on_an_analytic_sphere():
    gen = torch.Generator().manual_seed(0)
    radius = 0.5
    sphere = SphereSDF(radius)
    x_on, n_true = _sphere_points(2, 400, radius, gen)
    x_off = torch.rand(2, 400, 3, generator=gen, dtype=torch.float64) * 2 - 1
    q = torch.zeros(2, 4, dtype=torch.float64)

    total, terms = _detached(paper_sdf_loss(sphere, x_on, n_true, q, x_off))
    assert set(terms) == {"on_surface", "off_surface", "normal", "eikonal"}
    assert float(terms["on_surface"]) < 1e-9
    assert float(terms["normal"]) < 1e-9
    assert float(terms["eikonal"]) < 1e-9
    f_off = x_off.norm(dim=-1) - radius
    by_hand = float(torch.exp(-100 * f_off.abs()).mean() * 1e2)
    assert float(terms["off_surface"]) == pytest.approx(by_hand, rel=1e-12)
    assert float(total) == pytest.approx(sum(float(t) for t in terms.values()), rel=1e-12)

    _, flipped = _detached(paper_sdf_loss(sphere, x_on, -n_true, q, x_off))
    assert float(flipped["normal"]) == pytest.approx(2 * 1e2, rel=1e-9)

    cfg = PaperConfig(weight_on_surface=1.0)
    off_by = 0.01
    _, shifted = _detached(paper_sdf_loss(SphereSDF(radius - off_by), x_on, n_true, q, x_off, cfg=cfg))
    assert float(shifted["on_surface"]) == pytest.approx(off_by, rel=1e-9)


def test_loss_under_no_grad_is_detached():
    torch.manual_seed(0)
    model = PaperSDFNet(4)
    x_on = torch.rand(1, 32, 3) * 2 - 1
    with torch.no_grad():
        total, terms = paper_sdf_loss(model, x_on, x_on, torch.zeros(1, 4), torch.rand(1, 32, 3))
    assert not total.requires_grad and torch.isfinite(total)
    assert all(not t.requires_grad for t in terms.values())


def test_adam_steps_lower_the_loss_on_sphere_data():
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    model = PaperSDFNet(4)
    x_on, n_on = _sphere_points(2, 128, 0.5, gen, dtype=torch.float32)
    x_off = torch.rand(2, 128, 3, generator=gen) * 2 - 1
    q = torch.rand(2, 4, generator=gen) * 2 - 1
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    losses = []
    for _ in range(10):
        total, _ = paper_sdf_loss(model, x_on, n_on, q, x_off)
        opt.zero_grad()
        total.backward()
        opt.step()
        losses.append(float(total.detach()))
    assert all(math.isfinite(v) for v in losses)
    assert sum(losses[-3:]) / 3 < 0.7 * losses[0]
