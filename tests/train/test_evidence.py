"""The evidence grids and the bound's rules (selfmodel.train.evidence), on a body made by hand."""

import math

import numpy as np
import torch

from selfmodel.train.evidence import Evidence, EvidenceConfig, build_evidence, gap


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
