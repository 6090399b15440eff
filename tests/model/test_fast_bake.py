"""Baked part shapes: the part networks tabulated on grids in their own frames answer queries
as the networks do, to the interpolation error, with gradients; unbaking gives the networks back."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.query.learned import LearnedSelfModel


def _near_body_points(data, rng, poses: int, n: int):
    """Points within a centimetre or so of the body (observed cloud points, moved at random),
    and their poses' joints."""
    from selfmodel.data.format import Dataset

    ds = Dataset(data)
    idx = np.arange(poses)
    pts = ds.gather("points_m", idx, dtype=np.float64)
    pts = np.stack([c[rng.permutation(len(c))[:n]] for c in pts])
    return pts + rng.normal(0.0, 0.01, pts.shape), np.asarray(ds.joints_rad[idx], np.float64)


def test_baked_values_follow_the_networks_and_converge(box_arm_run, box_arm_dataset):
    m = LearnedSelfModel.load(box_arm_run)
    rng = np.random.default_rng(0)
    p, q = _near_body_points(box_arm_dataset, rng, 3, 1500)
    P, Q = torch.as_tensor(p, dtype=torch.float32), torch.as_tensor(q, dtype=torch.float32)
    with torch.no_grad():
        ref = m.sdf(P, Q)
        shapes = m.net.shapes
        x = torch.as_tensor(m.normalizer.points_to_net(p.reshape(-1, 3)), dtype=torch.float32)
        residual = shapes._mlp(1, x).abs().max()  # what the networks add to the balls: far from nothing
        errs = {}
        for n in (24, 96):
            m.bake(n, cache=False)
            assert m.baked
            errs[n] = float((m.sdf(P, Q) - ref).abs().mean())
        m.unbake()
        assert not m.baked
        assert torch.equal(m.sdf(P, Q), ref)  # the networks again, exactly
    assert m.normalizer.distance_to_world(float(residual)) > 20 * errs[96]
    assert errs[96] < 0.5e-3  # metres
    assert errs[96] < errs[24] / 4  # trilinear: the error falls with the square of the spacing


def test_baked_gradients_batches_and_weights(box_arm_run, box_arm_dataset):
    """Gradients in the points and the joints as the networks give them (to the interpolation);
    a batch equals its poses one at a time (the dense path of few points and the selected
    path of many alike); the weights file does not change."""
    m = LearnedSelfModel.load(box_arm_run)
    keys = set(m.net.state_dict())
    rng = np.random.default_rng(1)
    p, q = _near_body_points(box_arm_dataset, rng, 2, 400)

    def grads(model):
        P = torch.as_tensor(p, dtype=torch.float32).requires_grad_(True)
        Q = torch.as_tensor(q, dtype=torch.float32).requires_grad_(True)
        return torch.autograd.grad(model.sdf(P, Q).sum(), [P, Q])

    gp_net, gq_net = grads(m)
    m.bake(96, cache=False)
    gp, gq = grads(m)
    cos = torch.nn.functional.cosine_similarity(gp.reshape(-1, 3), gp_net.reshape(-1, 3), dim=-1)
    assert torch.isfinite(gp).all() and torch.isfinite(gq).all()
    assert float(cos.median()) > 0.99
    assert torch.allclose(gq, gq_net, rtol=0.05, atol=0.05 * float(gq_net.abs().max()))
    for n in (5, 3000):  # below and above the dense threshold
        P = torch.as_tensor(p[:, :n] if n < p.shape[1] else np.repeat(p, 8, axis=1), dtype=torch.float32)
        Q = torch.as_tensor(q, dtype=torch.float32)
        with torch.no_grad():
            batch = m.sdf(P, Q)
            singles = torch.cat([m.sdf(P[i : i + 1], Q[i : i + 1]) for i in range(len(P))])
        assert torch.allclose(batch, singles, atol=1e-6)
    assert set(m.net.state_dict()) == keys  # the grids are not weights


def test_a_baked_bound_holds_the_departure_from_the_networks(box_arm_run, box_arm_dataset):
    """The bound was calibrated on the networks: baked, it grows by the largest departure of
    the grids that the bake found (at random points where the residuals act), and that
    departure covers the one at points near the body."""
    m = LearnedSelfModel.load(box_arm_run)
    assert m.has_bound
    p, q = _near_body_points(box_arm_dataset, np.random.default_rng(2), 2, 800)
    d_net, b_net = m.sdf(p, q, return_bound=True)
    m.bake(32, cache=False)  # coarse: a departure well above rounding
    d, b = m.sdf(p, q, return_bound=True)
    worst = m.normalizer.distance_to_world(float(m.net.shapes.baked_error.max()))
    assert worst > 1e-5
    assert np.abs(d - d_net).max() <= worst * 1.01
    # the bound at the baked distance plus the departure: most points stay in their distance
    # band and keep their gap, and their bound grows by exactly the departure
    assert abs(np.median(b - b_net) - worst) < 0.02 * worst


def test_bake_refuses_what_it_cannot_do(box_arm_run, box_arm_dataset, tmp_path):
    m = LearnedSelfModel.load(box_arm_run)
    for bad in (4, 1000, 2.5, True, "128"):
        with pytest.raises(SelfModelError, match="resolution"):
            m.bake(bad, cache=False)
    assert not m.baked
    from selfmodel.train import preset_config, train

    cfg = preset_config("paper", steps=2, poses_per_step=2, points_per_pose=64, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    paper = LearnedSelfModel.load(train(box_arm_dataset, tmp_path / "paper", cfg, progress=False))
    with pytest.raises(SelfModelError, match="no part networks"):
        paper.bake(cache=False)


def test_a_bake_is_kept_in_the_run_folder_until_the_parts_change(box_arm_run, tmp_path):
    """The first bake writes the grids to the run folder; a later load reads them (the same
    grids, no networks evaluated); parts that changed (a fine-tuned bias), another resolution
    or a damaged file make the grids again."""
    import shutil

    from selfmodel.run import RunFolder

    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run)
    cache = RunFolder(run).baked
    first = LearnedSelfModel.load(run).bake(24)
    assert cache.exists()
    grid = first.net.shapes.baked_grid.clone()
    from selfmodel.train.checkpoint import load_tensors

    saved = load_tensors(cache)  # 16-bit steps: half the bytes of the float32 grids
    assert saved["grid_steps"].dtype == torch.int16 and cache.stat().st_size < 0.55 * grid.numel() * 4
    again = LearnedSelfModel.load(run)
    calls = []
    again.net.shapes.bake = lambda *a, **k: calls.append(a)  # a cache hit evaluates no network
    again.bake(24)
    assert not calls and torch.equal(again.net.shapes.baked_grid, grid)
    changed = LearnedSelfModel.load(run)
    with torch.no_grad():
        changed.net.shapes.biases[-1][1].add_(0.01)
    changed.bake(24)
    assert not torch.equal(changed.net.shapes.baked_grid, grid)
    other = LearnedSelfModel.load(run).bake(16)
    assert other.net.shapes.baked_grid.shape[-1] == 16
    cache.write_bytes(b"not a safetensors file")
    rebuilt = LearnedSelfModel.load(run).bake(24)
    assert (rebuilt.net.shapes.baked_grid.int() - grid.int()).abs().max() <= 1  # made again (threads may round apart)
    assert cache in RunFolder(run).owned()[0]  # train --overwrite removes it with the weights


def test_the_grid_lookup_is_grid_samples_trilinear_interpolation():
    """The baked lookup (gathers on 16-bit steps) against torch's grid_sample on the same
    values as float32 (align_corners, border padding): values and point gradients, inside the
    cubes and beyond their faces, for one cube and for several stored one after another."""
    from selfmodel.model.fast import _quantize, _trilinear

    g = torch.Generator().manual_seed(0)
    K, n = 3, 9
    steps, low, step = _quantize(torch.randn(K, 1, n, n, n, generator=g))
    values = (steps.float() + 32767.0) * step.reshape(-1, 1, 1, 1, 1) + low.reshape(-1, 1, 1, 1, 1)
    u = (torch.rand(K, 500, 3, generator=g) * 2.6 - 1.3).requires_grad_(True)
    ref = torch.nn.functional.grid_sample(values, u[:, None, None], align_corners=True, padding_mode="border").reshape(K, 500)
    flat = steps.reshape(-1)
    offset = (torch.arange(K) * n**3).repeat_interleave(500)
    got = (_trilinear(flat, n, u.reshape(-1, 3), offset).reshape(K, 500) + 32767.0) * step[:, None] + low[:, None]
    assert torch.allclose(got, ref, atol=1e-5)
    w = torch.randn(K, 500, generator=g)
    g_ref, = torch.autograd.grad((ref * w).sum(), u)
    g_got, = torch.autograd.grad((got * w).sum(), u)
    assert torch.allclose(g_got, g_ref, atol=1e-3 * float(g_ref.abs().max()))
    outside = (u.detach().abs() > 1.0).any(-1)
    assert outside.any() and (~outside).any()
    one = (_trilinear(flat, n, u[1].detach(), n**3) + 32767.0) * step[1] + low[1]
    assert torch.allclose(one, ref[1].detach(), atol=1e-5)


def test_the_grid_lookup_indexes_cubes_beyond_float32_integers():
    """Cubes of more than 2^24 nodes (the bake allows 512 a side): node indices stay exact."""
    from selfmodel.model.fast import _trilinear

    n = 258
    flat = (torch.arange(n**3) % 30011).to(torch.int16)
    i = torch.tensor([[n - 1, n - 1, n - 1], [n - 2, n - 3, n - 1], [0, 1, n - 1], [5, n - 1, 7]])
    u = i.double() * (2.0 / (n - 1)) - 1.0
    got = _trilinear(flat, n, u.float(), 0)
    want = flat[i[:, 0] + n * (i[:, 1] + n * i[:, 2])].float()
    assert torch.allclose(got, want, atol=1.0)
