"""The evidence grids and the bound's rules (selfmodel.train.evidence), on a body made by hand."""

import math

import numpy as np
import pytest
import torch

from selfmodel.train.evidence import Evidence, EvidenceConfig, build_evidence, calibrate, gap, usable_samples


class _Ball(torch.nn.Module):
    """One static part: a ball of radius r at c (network units), the interface gap() reads."""

    parts = 1

    def __init__(self, c, r):
        super().__init__()
        self.c, self.r = torch.tensor(c, dtype=torch.float32), float(r)

    def kinematic(self, q):
        B = q.shape[0]
        return torch.eye(3).expand(B, 1, 3, 3), torch.zeros(B, 1, 3)

    def part_sdf(self, x, R, t):
        x_part = torch.einsum("bkji,bnj->bkni", R, x) - torch.einsum("bkji,bkj->bki", R, t)[:, :, None]
        return (x_part - self.c).norm(dim=-1) - self.r

    def combine(self, d_parts):
        return d_parts.min(dim=1).values


def _disk_evidence(net, cfg):
    """Observed points on the disk z = 0, radius 0.2: the top face of a flat body."""
    rng = np.random.default_rng(0)
    r, a = 0.2 * np.sqrt(rng.uniform(size=4000)), rng.uniform(0, 2 * np.pi, 4000)
    pts = np.c_[r * np.cos(a), r * np.sin(a), np.zeros(4000)].reshape(4, 1000, 3)
    grids, lows = build_evidence(net, pts, np.zeros((4, 1)), cfg)
    return grids, lows


def test_the_gap_is_measured_at_the_believed_surface_too():
    """The belief bulges 5 cm above an observed face (a crevice the model filled): from a point
    just under that face the nearest evidence is 1 cm away, nearer than the believed surface
    (6 cm), so the gap at the point alone is 0; at the believed surface point it is the bulge."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)  # top at z = 0.05
    cfg = EvidenceConfig(voxel=0.005, margin=0.1, min_poses=1)
    grids, lows = _disk_evidence(net, cfg)
    x = torch.tensor([[[0.0, 0.0, -0.01], [math.sqrt(0.0275), 0.0, 0.0]]])  # the second: where belief and disk meet
    q = torch.zeros(1, 1)
    # calibrated on gaps up to 1 mm (an observed body); beyond, the bound grows with the gap
    old = Evidence(grids, lows, cfg.voxel, torch.tensor([0.0, 0.001]), torch.tensor([0.002]), surface_gap=False)
    new = Evidence(grids, lows, cfg.voxel, torch.tensor([0.0, 0.001]), torch.tensor([0.002]), surface_gap=True)
    d, g_old = gap(net, old, x, q)
    _, g_new = gap(net, new, x, q)
    assert np.isclose(float(d[0, 0]), -0.06, atol=1e-6)
    assert float(g_old[0, 0]) < 0.005  # the old gap calls the filled crevice observed
    assert 0.04 < float(g_new[0, 0]) < 0.06  # the believed surface (z = 0.05) is 5 cm from the evidence
    # the true error there (true SDF -0.01, predicted -0.06) lies within the new bound only
    err = 0.05
    assert float(old.bound(g_old, d)[0, 0]) < err <= float(new.bound(g_new, d)[0, 0])
    # where the believed surface was observed (it meets the disk), the gap is about 0
    assert abs(float(d[0, 1])) < 1e-4 and float(g_new[0, 1]) < 0.005


def test_deep_inside_the_bound_grows_with_the_depth_beyond_the_inside_band():
    grids = [torch.zeros(2, 2, 2)]
    ev = Evidence(grids, torch.zeros(1, 3), 0.02, torch.tensor([0.0, 0.1]), torch.tensor([0.01]), band=0.5,
                  inside_band=0.05)
    g = torch.zeros(5)
    sdf = torch.tensor([0.03, -0.03, -0.05, -0.2, 0.7])
    b = ev.bound(g, sdf)
    assert torch.allclose(b, torch.tensor([0.01, 0.01, 0.01, 0.01 + 0.15, 0.01 + 0.2]))
    # with a calibration term: the depth rule adds to the bound in quadrature
    ev.systematic = 0.02
    b = ev.bound(g, sdf)
    base = math.sqrt(0.01**2 + 0.02**2)
    assert torch.allclose(b, torch.tensor([base, base, base, base + 0.15, base + 0.2]))


def test_evidence_files_written_before_the_new_rules_keep_their_bound():
    grids = [torch.zeros(2, 2, 2)]
    ev = Evidence(grids, torch.zeros(1, 3), 0.02, torch.tensor([0.0, 0.1]), torch.tensor([0.01]), band=0.5,
                  inside_band=0.05, surface_gap=True)
    state = ev.state()
    back = Evidence.from_state(state)
    assert back.surface_gap and math.isclose(back.inside_band, 0.05, rel_tol=1e-6)
    old = Evidence.from_state({k: v for k, v in state.items() if k not in ("inside_band", "surface_gap")})
    assert not old.surface_gap and math.isinf(old.inside_band)
    assert math.isclose(float(old.bound(torch.zeros(1), torch.tensor([-0.3]))), 0.01, rel_tol=1e-6)
    # before the distance bands and the gap floor: one band, and a gap within the table keeps its value
    older = Evidence.from_state({k: v for k, v in state.items() if k not in ("dist_edges", "gap_floor")})
    assert not older.gap_floor and older.bound_values.shape == (1, 1)
    assert math.isclose(float(older.bound(torch.tensor([0.05]), torch.tensor([0.02]))), 0.01, rel_tol=1e-6)


def test_the_bound_is_never_below_the_gap():
    grids = [torch.zeros(2, 2, 2)]
    kw = dict(band=0.5, gap_floor=True)
    ev = Evidence(grids, torch.zeros(1, 3), 0.02, torch.tensor([0.0, 0.1]), torch.tensor([0.01]), **kw)
    b = ev.bound(torch.tensor([0.0, 0.005, 0.05, 0.2]), torch.tensor([0.02, 0.02, 0.02, 0.02]))
    # the table's value, or the gap where larger (also beyond the calibrated gaps, where without
    # the floor the bound would be the last value plus the excess, 0.11)
    assert torch.allclose(b, torch.tensor([0.01, 0.01, 0.05, 0.2]))
    back = Evidence.from_state(ev.state())
    ev.gap_floor = False
    assert torch.allclose(ev.bound(torch.tensor([0.05, 0.2]), torch.tensor([0.02, 0.02])), torch.tensor([0.01, 0.11]))
    assert back.gap_floor and torch.allclose(back.bound(torch.tensor([0.05]), torch.tensor([0.02])), torch.tensor([0.05]))


def test_the_bound_is_calibrated_per_distance_band():
    """Validation residuals that grow with the distance from the surface (as a learned SDF's
    do) while most samples lie on it: calibrated on the gap alone, the bound covers the pooled
    residuals but not those far out; per distance band it covers every band."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)
    cfg = EvidenceConfig(voxel=0.01, margin=0.2, min_poses=1, band=0.1, bins=4)
    rng = np.random.default_rng(3)

    def cap(*shape):  # unit normals of the ball's top cap
        u = rng.normal(size=(*shape, 3)) * [0.15, 0.15, 0.0] + [0, 0, 1.0]
        return u / np.linalg.norm(u, axis=-1, keepdims=True)

    # the cap observed: the evidence
    grids, lows = build_evidence(net, np.array([0.0, 0.0, -0.25]) + 0.3 * cap(4, 2000), np.zeros((4, 1)), cfg)
    P, S = 20, 3000
    # 70% of the samples on the cap (|d| ~ 0), the rest up to 8 cm out along the normal
    n = cap(P, S) * [0.3, 0.3, 1.0]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    off = np.where(rng.uniform(size=(P, S)) < 0.7, 0.0, rng.uniform(0.0, 0.08, (P, S)))
    x = np.array([0.0, 0.0, -0.25]) + n * (0.3 + off)[..., None]
    # the model's distance (off) is off the target by up to 20% of it, and by 0.2 mm on the surface
    t = off * (1 + rng.uniform(-0.2, 0.2, (P, S))) + rng.uniform(-2e-4, 2e-4, (P, S))
    q, usable = np.zeros((P, 1)), np.ones((P, S), bool)
    x_t, t_t = x.astype(np.float32), t.astype(np.float32)
    cover = {}
    for name, bands in (("pooled", ()), ("banded", (0.2, 0.5))):
        # as sampled (the even weights alone would also cover the far samples: the test below)
        c = EvidenceConfig(**{**cfg.__dict__, "distance_bands": bands, "signed_bands": False, "even_distance": False})
        ev, info = calibrate(net, grids, lows, c, x_t, t_t, q, usable)
        xs, qs = torch.as_tensor(x_t[0][None]), torch.zeros(1, 1)
        d, g = gap(net, ev, xs, qs)
        b = ev.bound(g, d)[0].numpy()
        err = np.abs(d[0].numpy() - t_t[0])
        outer = off[0] > 0.05
        cover[name] = (float(np.mean(err <= b)), float(np.mean((err <= b)[outer])))
        assert ev.bound_values.shape[0] == len(bands) + 1 and info["distance_edges"] == [pytest.approx(f * 0.1) for f in bands]
    assert cover["pooled"][0] > 0.9 and cover["pooled"][1] < 0.8  # the far samples are under-covered
    assert cover["banded"][0] > 0.9 and cover["banded"][1] > 0.9


def test_the_gap_is_computed_within_the_band_only_and_is_the_same_there():
    """Beyond the band the bound does not read the gap: gap() leaves it 0 there (and skips the
    evidence and the normal); within the band it is the gap computed for every point."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)
    cfg = EvidenceConfig(voxel=0.005, margin=0.1, min_poses=1)
    grids, lows = _disk_evidence(net, cfg)
    kw = dict(surface_gap=True)
    everywhere = Evidence(grids, lows, cfg.voxel, torch.tensor([0.0, 0.001]), torch.tensor([0.002]), **kw)
    banded = Evidence(grids, lows, cfg.voxel, torch.tensor([0.0, 0.001]), torch.tensor([0.002]), band=0.05, **kw)
    x = torch.as_tensor(np.random.default_rng(5).uniform(-0.3, 0.3, (2, 400, 3)), dtype=torch.float32)
    q = torch.zeros(2, 1)
    d0, g0 = gap(net, everywhere, x, q)
    d1, g1 = gap(net, banded, x, q)
    near = d0.abs() <= 0.05
    assert near.sum() > 20 and (~near).sum() > 20
    assert torch.equal(d0, d1)
    assert torch.allclose(g1[near], g0[near], atol=1e-6) and torch.all(g1[~near] == 0)
    assert torch.allclose(banded.bound(g1, d1), banded.bound(g0, d0), atol=1e-6)


def _cap_evidence(net, cfg, rng, poses=4):
    """Observed points on the top cap of the ball (centre (0, 0, -0.25), radius 0.3)."""
    u = rng.normal(size=(poses, 2000, 3)) * [0.15, 0.15, 0.0] + [0, 0, 1.0]
    return build_evidence(net, 0.3 * u / np.linalg.norm(u, axis=-1, keepdims=True) + [0, 0, -0.25], np.zeros((poses, 1)), cfg)


def test_inside_and_outside_are_calibrated_apart():
    """A belief accurate outside but too shallow inside (as where training only bounded the
    depth): bands of |d| pool both sides, so the inside is under-covered and the outside bound
    is too wide; bands of the signed distance cover each side with its own value."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)
    cfg = EvidenceConfig(voxel=0.01, margin=0.2, min_poses=1, band=0.1, bins=2, distance_bands=(0.5,), min_cell=10)
    rng = np.random.default_rng(4)
    grids, lows = _cap_evidence(net, cfg, rng)
    P, S = 10, 2000
    n = rng.normal(size=(P, S, 3)) * [0.1, 0.1, 0.0] + [0, 0, 1.0]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    d = rng.uniform(-0.02, 0.04, (P, S))  # the model's distance (a third inside): the ball's, by construction
    x = (np.array([0.0, 0.0, -0.25]) + n * (0.3 + d)[..., None]).astype(np.float32)
    # the truth: 1 mm off outside; inside, up to 60% deeper than the belief
    t = np.where(d > 0, d + rng.uniform(-1e-3, 1e-3, (P, S)), d * (1 + rng.uniform(0, 0.6, (P, S)))).astype(np.float32)
    q, usable = np.zeros((P, 1)), np.ones((P, S), bool)
    res = {}
    for signed in (False, True):
        ev, info = calibrate(net, grids, lows, EvidenceConfig(**{**cfg.__dict__, "signed_bands": signed}), x, t, q, usable)
        assert info["signed_bands"] is signed and ev.bound_values.shape[0] == (4 if signed else 2)
        dd, g = gap(net, ev, torch.as_tensor(x[0][None]), torch.zeros(1, 1))
        b, err, ins = ev.bound(g, dd)[0].numpy(), np.abs(dd[0].numpy() - t[0]), d[0] < 0
        res[signed] = (np.mean((err <= b)[ins]), np.mean((err <= b)[~ins]), float(np.mean(b[~ins])))
        back = Evidence.from_state(ev.state())  # the sidedness is kept in the file
        assert torch.allclose(back.bound(g, dd), ev.bound(g, dd))
    assert res[True][0] > 0.9 and res[True][1] > 0.9
    assert res[False][0] < 0.9 or res[False][1] < 0.9
    assert res[True][2] < 0.5 * res[False][2]  # outside, the bound is the outside's own


def test_unknown_samples_bound_the_depth_inside_and_the_distance_outside():
    t = np.array([0.01, -0.01, 0.03, -0.03, -0.2])
    unknown = np.array([False, False, True, True, True])
    cfg = EvidenceConfig(band=0.1)
    # exact targets within the band, and the unknown ones within it, each one-sided (its target
    # bounds the depth inside, the distance outside); never one beyond the band
    usable, one = usable_samples(t, unknown, cfg)
    assert usable.tolist() == [True, True, True, True, False] and one.tolist() == [False, False, True, True, False]
    usable, one = usable_samples(t, unknown, EvidenceConfig(band=0.1, one_sided_outside=False))
    assert usable.tolist() == [True, True, False, True, False] and one.tolist() == [False, False, False, True, False]
    usable, one = usable_samples(t, unknown, EvidenceConfig(band=0.1, one_sided=False, one_sided_outside=False))
    assert usable.tolist() == [True, True, False, False, False] and not one.any()


def test_a_depth_bound_counts_only_where_the_belief_is_inside():
    """An unknown sample's sign is its normal's guess: where the belief says outside, its
    residual to a target 'inside' would widen the outside bound for nothing; where the belief
    is inside, the residual to the depth bound is calibrated on."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)
    cfg = EvidenceConfig(voxel=0.01, margin=0.2, min_poses=1, band=0.1, bins=1, distance_bands=(0.3,), min_cell=10)
    grids, lows = _cap_evidence(net, cfg, np.random.default_rng(6))
    P, S = 4, 1000
    d = np.where(np.arange(S) % 2 == 0, 0.02, -0.02) * np.ones((P, 1))  # half outside, half inside the belief
    x = (np.array([0.0, 0.0, -0.25]) + np.array([0, 0, 1.0]) * (0.3 + d)[..., None]).astype(np.float32)
    t = np.where(d > 0, d, 2 * d).astype(np.float32)  # outside exact; inside, the truth twice as deep
    t_unknown = np.full((P, S), -0.05, np.float32)  # unknown samples 'inside' at 5 cm, everywhere
    x2, t2 = np.concatenate([x, x], 1), np.concatenate([t, t_unknown], 1)
    depth = np.concatenate([np.zeros((P, S), bool), np.ones((P, S), bool)], 1)
    ev, _ = calibrate(net, grids, lows, cfg, x2, t2, np.zeros((P, 1)), np.ones((P, 2 * S), bool), depth_bounds=depth)
    b = ev.bound(torch.zeros(2), torch.tensor([0.02, -0.02])).numpy()
    assert b[0] < 1e-3  # outside: only the exact samples (the unknown ones there are dropped)
    assert b[1] >= 0.03 - 1e-6  # inside: the depth bound's residual, 5 cm - 2 cm


def test_outside_the_bound_is_calibrated_for_points_spread_evenly_over_the_distance():
    """A belief whose distance falls short of the truth by a share of it (as a learned SDF's
    does away from its surface), calibrated on samples most of which lie on or just off the
    observed surface: as sampled, the bound covers the calibration samples but not points spread
    evenly within the band, as a planner's queries about the body are; weighted evenly over the
    distance, it covers those."""
    net = _Ball((0.0, 0.0, -0.25), 0.3)
    cfg = EvidenceConfig(voxel=0.01, margin=0.2, min_poses=1, band=0.1, bins=1, distance_bands=(), min_cell=10)
    rng = np.random.default_rng(8)
    grids, lows = _cap_evidence(net, cfg, rng)

    def samples(P, S, even):
        n = rng.normal(size=(P, S, 3)) * [0.1, 0.1, 0.0] + [0, 0, 1.0]
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        u = rng.uniform(size=(P, S))
        d = (rng.uniform(0, 0.08, (P, S)) if even else
             np.where(u < 0.7, 0.0, np.where(u < 0.9, rng.uniform(0, 0.01, (P, S)), rng.uniform(0, 0.08, (P, S)))))
        x = (np.array([0.0, 0.0, -0.25]) + n * (0.3 + d)[..., None]).astype(np.float32)
        return x, (d * rng.uniform(1.0, 1.4, (P, S))).astype(np.float32)  # the truth: up to 40% farther

    x, t = samples(10, 2000, even=False)
    xe, te = samples(1, 4000, even=True)
    cover = {}
    for even in (False, True):
        ev, _ = calibrate(net, grids, lows, EvidenceConfig(**{**cfg.__dict__, "even_distance": even}), x, t,
                          np.zeros((10, 1)), np.ones((10, 2000), bool))
        for name, (xs, ts) in (("calibration", (x[0], t[0])), ("even", (xe[0], te[0]))):
            d, g = gap(net, ev, torch.as_tensor(xs[None]), torch.zeros(1, 1))
            cover[even, name] = float(np.mean(np.abs(d[0].numpy() - ts) <= ev.bound(g, d)[0].numpy()))
    assert cover[False, "calibration"] > 0.93 and cover[False, "even"] < 0.85
    assert cover[True, "even"] > 0.93


def test_the_weighted_quantile_is_the_quantile_of_the_population_the_weights_make():
    """Residuals 0..999, the first half each weighted 9 times the second's: the weighted 95%
    quantile is that of the population with each residual repeated by its weight."""
    from selfmodel.train.evidence import _quantile, even_distance_weights

    r = np.arange(1000.0)
    w = np.where(r < 500, 9.0, 1.0)
    population = np.repeat(r, w.astype(int))
    # (a little above it: the finite-sample correction, on the weights' effective number, 610)
    assert np.quantile(population, 0.95) <= _quantile(r, w, 0.95) <= np.quantile(population, 0.955)
    assert _quantile(r, None, 0.95) == 950.0  # unweighted: the finite-sample rank, ceil(1001 * 0.95) - 1
    # even weights: each of the distance ranges weighs the same in all
    t = np.r_[np.zeros(900), np.linspace(0.0005, 0.0995, 100)]  # none on an edge between ranges
    we = even_distance_weights(t, 0.1, bins=10)
    per_range = np.bincount(np.minimum((t / 0.01).astype(int), 9), weights=we, minlength=10)
    assert np.allclose(per_range, per_range[0]) and np.isclose(we.mean(), 1.0)
