"""Where the body was seen, and a calibrated bound on the error of its signed distance.

A learned body is only as good as what the cameras showed of it. After training, the cloud
points of the training poses are brought into the frame of the part that explains each of
them (the part whose signed distance is smallest there) and counted on a coarse voxel grid per
part: the part's *evidence*. Its distance transform tells, for any point of a part's frame,
how far the nearest observed surface of that part is. For a query point ``x`` at joints ``q``
with predicted distance ``d``, explained by part ``k``,

    gap(x, q) = max(0, E_k(x_k) - |d|)

is how much farther the nearest evidence is than the surface the model believes in: about 0
where the model's nearby surface was observed, and large where it was never seen (then the
surface there is the network's guess).

The gap at ``x`` misses a surface the model invented next to observed ones: a crevice
between two links that no camera looked into, filled by the belief. From a point inside the
true body beside it, the nearest evidence (the crevice's rim) is nearer than the believed
surface, so the gap is 0, though the believed surface itself was never seen. So the gap is
also measured at the believed nearest surface point ``x - d n`` (``n`` the SDF's gradient):

    gap(x, q) = max(E(x) - |d|, E(x - d n))

(where the model's nearby surface was observed both are about 0). Runs calibrated before this
(their evidence file says so) keep the first term alone.

The bound is a function of that gap and of the distance ``|d|``, calibrated like a conformal
predictor on the validation poses (never trained on): their targets near the observed surface
give residuals ``|sdf - target|``, binned by distance band (:attr:`EvidenceConfig.distance_bands`)
and by gap; the bound of a cell is the finite-sample 95% quantile of its residuals, made
non-decreasing in the gap. The bands matter because the error grows with the distance from the
surface while most validation samples lie on it: calibrated on the gap alone, the bound covered
97% of the validation residuals but 77% of the true errors 1-2 cm from the clean wx200's body.
The bound is never smaller than the gap itself (the true surface can be anywhere up to the
nearest evidence, and validation poses, seen by the same cameras, hardly sample the large gaps:
2% of their samples have a gap above 5 mm, against 13% of points about the true body); beyond
the largest calibrated gap it grows one for one with the gap. Measured on the clean wx200
(`make bench` Noise, 10 test poses, points within 5 cm of the true outer surface): coverage
88.0% with the gap alone, 97.0% with both (mean bound 2.3 -> 4.4 mm). The gap takes the
nearest evidence of any part (far from the body, that is the observed surface the distance is
to). Beyond the band the bound is calibrated in (5 cm for the wx200), training only asked the
SDF to be at least that far, on the right side: there the bound is the one at gap 0 plus the
excess beyond the band (so ``sdf - bound`` stays at the band's width less that bound). Inside
the body, deeper than the band within which inside targets are exact distances (with the
cameras known, :attr:`~selfmodel.train.samples.SampleConfig.unseen_band_m`: deeper, no camera
saw through and training only asked the SDF to lie between the target and 0), the bound grows
one for one with the depth beyond that band: how deep a point lies under a surface was never
measured there. The validation targets themselves are noisy, which makes the bound
conservative.

Inside and outside are calibrated apart (the bands are of the signed distance), and inside on
the *unknown* samples too (no camera saw through them and they lie deeper than the unseen band:
:func:`usable_samples`). A belief is too shallow where training only bounded the depth, and the
samples with exact targets all lie within the unseen band of the observed surface, so they never
show a point that is deep in truth but believed shallow: on the panda_hand, inside points
believed 5-10 mm deep were 10.8 mm deep on average and the bound covered 65% of them. An
unknown sample's target, the distance to the nearest observed point, lies on the true surface,
so its depth bounds the true depth from above, and its residual bounds the error of a belief
shallower than that (conservatively: the whole way to the observed surface). Only where the
belief is inside too: an unknown target's sign is its normal's guess, and where the belief says
outside (often rightly: space no camera looked into) its residual says nothing about the
belief's error (counted, they made the clean wx200's bound 59 mm at 2-4 cm outside). Apart, so
that these large inside residuals do not widen the bound outside, where a planner reads it.
Measured on the Morphologies runs (5 test poses, points within 5 cm of the true body; the
evidence rebuilt, the same weights), coverage (mean bound) before -> after: wx200 97.1% (4.4 mm)
-> 97.9% (5.1 mm; outside 3.4 mm), kuka_iiwa 93.6% (12.8) -> 96.8% (16.9), xarm6 96.7% (12.0)
-> 97.4% (13.4), panda_hand 90.7% (11.7) -> 95.9% (14.6), a1 92.6% (10.8) -> 95.4% (18.9).
Signed bands alone (exact targets only) cover 88.8% on the panda_hand.

Outside, two more things (``EvidenceConfig.one_sided_outside``, ``even_distance``). The
validation samples are drawn as training's are: a fifth of them are cloud points (target 0)
and most of the rest lie within a few millimetres of the cloud, while a planner asks about points
spread over the band. Within a band the error grows with the distance (a learned SDF falls short
of the truth away from its surface; on the panda_hand the median shortfall at 1 cm was 1.3 mm,
the 90th percentile 3.9 mm), so a band's quantile, dominated by its samples nearest the surface,
fell short for the points farther out. And most outside samples 1-2 cm from the cloud are
*unknown* (98% on the panda_hand with the fixed 15 mm margin of the time: a sample must lie
``free_margin_m`` in front of a camera's depth to count as seen through; the margin now follows the
depth noise, see :func:`~.samples.free_margin`), which left that range almost unsampled. So outside the belief
the residuals are weighted to spread their targets evenly over the distance within the band
(:func:`even_distance_weights`; a weighted conformal quantile), and an unknown sample outside the
observed surface counts where the belief is outside too: its target, the distance to the
nearest observed point, bounds the true distance from above (measured on the panda_hand, it was
within 1 mm of the true distance for 95% of them), and the residual to it bounds the error of a
belief that falls short. Measured by ``make bench`` Morphologies (10 test poses, points within
5 cm of the true body, the evidence rebuilt, the same weights), coverage outside the true body
(mean bound outside) before -> after: kuka_iiwa 94.5% (7.4 mm) -> 97.3% (8.0 mm), xarm6 92.8%
(7.6) -> 97.7% (9.3), panda_hand 92.2% (7.3) -> 96.2% (9.1), a1 92.8% (9.5) -> 96.8% (12.5);
overall 96.7 -> 97.8%, 95.2 -> 97.4%, 95.8 -> 97.5%, 95.5 -> 97.7%; on the wx200 (4 test poses)
97.2% (4.6 mm) -> 98.0% (5.1 mm). The design came from where the old bound missed on 4 test
poses of the panda_hand and the a1, and its choices (every unknown sample outside rather than
those within the free margin, the weights outside only) were compared on those poses, so these
figures are not fully held out; on noisy wx200 data (400 poses, 4 minutes) the bound was 99.8%
either way. Weighting inside too (where the unknown samples' depth bounds are the
rare deep ones) doubled the a1's bound inside, to 52 mm: inside stays as sampled.

Everything is in network units; :class:`selfmodel.query.learned.LearnedSelfModel` converts to
metres.

What validation poses cannot show: they are seen by the same cameras as the training poses, so
an error the cameras' calibration shares with both (the whole rig off by the same motion, and
whatever of each camera's own error the self-calibration did not remove) moves the belief and
the validation targets together. Such a systematic error is bounded only by how well the
cameras were calibrated: with a stated calibration accuracy (per camera, one standard
deviation: a rotation and a translation; from the rig's sensor model when the data are
simulated with noise, or given in :attr:`EvidenceConfig.calibration_rot_deg` /
``calibration_trans_m``) its displacement along a surface normal has a standard deviation
``sigma = sqrt(2/3 (rot L)^2 + trans^2)`` at the lever ``L`` from the cameras to the scene's
centre, and the bound adds it in quadrature: ``sqrt(b^2 + (z sigma)^2)`` with ``z`` the
two-sided normal quantile of the coverage. No credit is taken for the self-calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


@dataclass(frozen=True)
class EvidenceConfig:
    """How the evidence grids and the bound are made."""

    enabled: bool = True
    """Build the evidence and calibrate the bound at the end of training (fast preset)."""
    voxel: float = 0.02
    """Voxel size of the evidence grids, network units (0.02 is 9 mm for the wx200)."""
    margin: float = 0.25
    """The grids extend this far beyond a part's evidence, network units."""
    poses: int = 1000
    """Training poses (at most) whose cloud points make the evidence."""
    min_poses: int = 2
    """A voxel is evidence when points of at least this many poses fall in it."""
    coverage: float = 0.95
    """Target share of points whose true error lies within the bound."""
    bins: int = 10
    """Calibration bins over the gap."""
    calibration_poses: int = 100
    """Validation poses (at most) used for the calibration."""
    band: float = 0.11
    """Calibrate on validation targets within this distance of the observed surface, network
    units (0.11 is 5 cm for the wx200)."""
    calibration_rot_deg: float | None = None
    """The cameras' calibration accuracy, rotation (deg, one standard deviation per axis);
    None: the rig's sensor model when the data were simulated with noise, else 0."""
    calibration_trans_m: float | None = None
    """The cameras' calibration accuracy, translation (m, one standard deviation per axis);
    None: as for the rotation."""
    surface_gap: bool = True
    """Also measure the gap at the believed nearest surface point (see the module docstring);
    False: at the query point only (the bound of earlier versions)."""
    distance_bands: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4)
    """Edges between the distance bands the bound is calibrated in, as fractions of ``band``
    (0.05 of 5 cm is 2.5 mm); (): one band (the bound of earlier versions)."""
    gap_floor: bool = True
    """The bound is at least the gap (module docstring); False: only beyond the largest
    calibrated gap (earlier versions)."""
    min_cell: int = 50
    """A (band, gap bin) cell with fewer validation residuals takes the bin's quantile over all
    bands."""
    signed_bands: bool = True
    """Calibrate the distance bands inside and outside the body apart (a band is a range of the
    signed predicted distance); False: of its absolute value (earlier versions)."""
    one_sided: bool = True
    """Also calibrate on the inside samples that no camera saw through (module docstring): their
    target, the distance to the nearest observed point, bounds the depth from above, so the
    residual to it bounds the error of a belief that is too shallow there; False: exact targets
    only (earlier versions)."""
    even_distance: bool = True
    """Outside the belief, weight the validation residuals so that their targets spread evenly
    over the distance within the band (module docstring), as the points a planner asks about
    around the body do; False: as sampled (most on the observed surface itself; earlier
    versions)."""
    one_sided_outside: bool = True
    """Also calibrate on the outside samples that no camera saw through, where the belief is
    outside too (module docstring): their target, the distance to the nearest observed point,
    bounds the distance from above; False: exact targets only outside (earlier versions)."""


class Evidence(torch.nn.Module):
    """Per part: a distance-to-evidence grid in the part's frame, and the calibrated bound."""

    def __init__(self, grids: list[torch.Tensor], lows: torch.Tensor, voxel: float, gap_edges: torch.Tensor,
                 bound_values: torch.Tensor, systematic: float = 0.0, band: float = math.inf,
                 inside_band: float = math.inf, surface_gap: bool = False, dist_edges: torch.Tensor | None = None,
                 gap_floor: bool = False):
        super().__init__()
        self.systematic = float(systematic)
        self.band = float(band)
        self.inside_band = float(inside_band)
        """Depth (network units) beyond which the bound grows with the depth (inf: never)."""
        self.surface_gap = bool(surface_gap)
        """The gap is also measured at the believed nearest surface point (:func:`gap`)."""
        self.K = len(grids)
        shape = np.max([g.shape for g in grids], axis=0)
        padded = torch.full((self.K, 1, *map(int, shape)), float("inf"))
        for k, g in enumerate(grids):
            padded[k, 0, : g.shape[0], : g.shape[1], : g.shape[2]] = g
        # beyond a part's own grid (padding), the distance is at least to the grid's edge
        self.register_buffer("grids", torch.nan_to_num(padded, posinf=float(voxel * max(shape))))
        self.register_buffer("lows", lows.float())
        self.register_buffer("gap_edges", gap_edges.float())
        # (bands, gap bins); one band when the bound was calibrated on the gap alone
        self.register_buffer("bound_values", bound_values.float().reshape(-1, len(gap_edges) - 1))
        self.register_buffer("dist_edges", (torch.tensor([0.0, math.inf]) if dist_edges is None else dist_edges).float())
        self.gap_floor = bool(gap_floor)
        """The bound is at least the gap (:class:`EvidenceConfig`)."""
        self.voxel = float(voxel)

    # ----- persistence ----------------------------------------------------------------------
    def state(self) -> dict[str, torch.Tensor]:
        return {"grids": self.grids.half(), "lows": self.lows, "gap_edges": self.gap_edges,
                "bound_values": self.bound_values, "voxel": torch.tensor([self.voxel]),
                "systematic": torch.tensor([self.systematic]), "band": torch.tensor([self.band]),
                "inside_band": torch.tensor([self.inside_band]), "surface_gap": torch.tensor([float(self.surface_gap)]),
                "dist_edges": self.dist_edges, "gap_floor": torch.tensor([float(self.gap_floor)])}

    @classmethod
    def from_state(cls, t: dict[str, torch.Tensor]) -> "Evidence":
        ev = cls.__new__(cls)
        torch.nn.Module.__init__(ev)
        ev.K = int(t["grids"].shape[0])
        ev.register_buffer("grids", t["grids"].float())
        ev.register_buffer("lows", t["lows"].float())
        ev.register_buffer("gap_edges", t["gap_edges"].float())
        ev.register_buffer("bound_values", t["bound_values"].float().reshape(-1, len(t["gap_edges"]) - 1))
        # files written before the distance bands and the gap floor: one band, no floor
        ev.register_buffer("dist_edges", t["dist_edges"].float() if "dist_edges" in t else torch.tensor([0.0, math.inf]))
        ev.gap_floor = bool(t["gap_floor"][0] > 0.5) if "gap_floor" in t else False
        ev.voxel = float(t["voxel"][0])
        ev.systematic = float(t["systematic"][0]) if "systematic" in t else 0.0
        ev.band = float(t["band"][0]) if "band" in t else math.inf
        # files written before these existed: no depth rule, the gap at the query point only
        ev.inside_band = float(t["inside_band"][0]) if "inside_band" in t else math.inf
        ev.surface_gap = bool(t["surface_gap"][0] > 0.5) if "surface_gap" in t else False
        return ev

    # ----- queries --------------------------------------------------------------------------
    def distance(self, x_part: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
        """Distance (M,) from part-frame points (M, 3) to the evidence of their part (M,)."""
        D, H, W = self.grids.shape[2:]
        size = torch.tensor([D, H, W], dtype=x_part.dtype, device=x_part.device)
        out = torch.empty(len(x_part), dtype=x_part.dtype, device=x_part.device)
        for k in range(self.K):
            m = part == k
            if not bool(m.any()):
                continue
            g = (x_part[m] - self.lows[k]) / self.voxel  # voxel coordinates, centres at integers
            inside = g.clamp(torch.zeros_like(size), size - 1)
            outside = (g - inside).norm(dim=-1) * self.voxel
            # grid_sample wants (x, y, z) = (W, H, D) in [-1, 1], corners aligned
            n = 2 * inside / (size - 1).clamp_min(1) - 1
            v = torch.nn.functional.grid_sample(self.grids[k : k + 1].to(x_part.dtype), n.flip(-1).view(1, -1, 1, 1, 3),
                                                align_corners=True, mode="bilinear", padding_mode="border")
            out[m] = v.view(-1) + outside
        return out

    def bound(self, gap: torch.Tensor, sdf: torch.Tensor | None = None) -> torch.Tensor:
        """The calibrated bound (network units) for gaps (...) at points of predicted SDF
        ``sdf`` (...; its distance band picks the calibration; without it, the largest band's
        value). Beyond the band it was calibrated in (where training only asked the SDF to be
        at least the band, on the right side), the bound is the one at gap 0 plus how far beyond
        the band the point is; inside deeper than :attr:`inside_band`, the bound plus the depth
        beyond it; never below the gap with :attr:`gap_floor`."""
        e, b = self.gap_edges.to(gap.dtype), self.bound_values.to(gap.dtype)
        far = None
        if sdf is not None and math.isfinite(self.band):
            far = sdf.abs() > self.band
            gap = torch.where(far, torch.zeros_like(gap), gap)
        i = torch.bucketize(gap.contiguous(), e[1:-1])
        if sdf is None:
            b = b.max(dim=0).values
            out, last = b[i], b[-1]
        else:
            # signed bands (inside and outside apart) start at -inf; earlier ones at 0, of |sdf|
            key = sdf if bool(self.dist_edges[0] < 0) else sdf.abs()
            j = torch.bucketize(key.contiguous(), self.dist_edges.to(sdf.dtype)[1:-1], right=True)
            out, last = b[j, i], b[j, -1]
        beyond = gap > e[-1]
        out = torch.where(beyond, last + (gap - e[-1]), out)
        if self.gap_floor:
            out = torch.maximum(out, gap)
        if self.systematic > 0:
            out = torch.sqrt(out * out + self.systematic**2)
        excess = torch.zeros_like(out)
        if far is not None:
            excess = torch.where(far, sdf.abs() - self.band, excess)
        if sdf is not None and math.isfinite(self.inside_band):
            excess = torch.where(sdf < 0, torch.maximum(excess, -sdf - self.inside_band), excess)
        return out + excess


def _part_frame(net, x: torch.Tensor, q: torch.Tensor):
    """Nearest part (B, N), its part-frame points (B, N, 3) and the SDF (B, N) of points."""
    R, t = net.kinematic(q)
    d_parts = net.part_sdf(x, R, t)  # (B, K, N)
    k = d_parts.argmin(dim=1)
    d = net.combine(d_parts)
    Rk = torch.gather(R, 1, k[..., None, None].expand(-1, -1, 3, 3))  # (B, N, 3, 3)
    tk = torch.gather(t, 1, k[..., None].expand(-1, -1, 3))
    x_k = torch.einsum("bnji,bnj->bni", Rk, x - tk)
    return k, x_k, d


GAP_KIND = "nearest evidence of any part; beyond the band, the band's bound plus the excess"
"""How :func:`gap` measures the distance to the evidence (stored with a run's bound), at the query point only."""
GAP_KIND_SURFACE = ("nearest evidence of any part, at the query point and at the believed nearest surface point; "
                    "beyond the band, the band's bound plus the excess; inside, deeper than the inside band, plus the depth beyond it")
"""The same, with the gap also at the believed nearest surface point (``EvidenceConfig.surface_gap``)."""
GAP_KIND_BANDS = GAP_KIND_SURFACE + "; calibrated per distance band; never below the gap"
"""The same, calibrated per distance band and never below the gap (``EvidenceConfig.distance_bands``,
``gap_floor``)."""
GAP_KIND_SIGNED = (GAP_KIND_BANDS + "; bands of the signed distance; unknown inside samples calibrated on as depth bounds"
                   " where the belief is inside too")
"""The same, inside and outside calibrated apart, on the unknown inside samples too
(``EvidenceConfig.signed_bands``, ``one_sided``)."""
GAP_KIND_EVEN = (GAP_KIND_SIGNED + "; unknown outside samples calibrated on as distance bounds where the belief is outside"
                 " too; outside, residuals weighted evenly over the distance")
"""The same, on the unknown outside samples too, and outside with the residuals weighted evenly
over the distance (``EvidenceConfig.one_sided_outside``, ``even_distance``; the default)."""
GAP_KIND_CURRENT = GAP_KIND_EVEN
"""What a run calibrated with the default settings records (a run that says otherwise was
calibrated by an earlier version: :func:`selfmodel.train.loop.rebuild_evidence` makes it again)."""


def _evidence_distance(evidence: Evidence, x: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, N) distance from points x (B, N, 3) to the nearest evidence of any part, each part
    posed by (R, t) (B, K, 3, 3), (B, K, 3)."""
    x_all = torch.einsum("bkji,bnj->bkni", R, x) - torch.einsum("bkji,bkj->bki", R, t)[:, :, None]  # (B, K, N, 3)
    B, K, N, _ = x_all.shape
    e = torch.full(x.shape[:2], float("inf"), dtype=x.dtype, device=x.device)
    for j in range(K):
        pts = x_all[:, j].reshape(-1, 3)
        e = torch.minimum(e, evidence.distance(pts, torch.full((len(pts),), j, dtype=torch.long, device=x.device)).view(B, N))
    return e


@torch.no_grad()
def gap(net, evidence: Evidence, x: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(SDF, gap), both (B, N) network units, of points x (B, N, 3) at joints q (B, dof). The
    distance to the evidence is to the nearest observed point of any part (each in its own
    frame): far from the body, that is the observed surface the distance itself is to. With
    ``evidence.surface_gap``, the gap is also measured at the believed nearest surface point
    ``x - d n`` (module docstring). Beyond the band the bound was calibrated in, the bound does
    not read the gap (:meth:`Evidence.bound`), so it is 0 there and only the points within the
    band pay for the evidence and the normal (a backward pass): a planner's obstacle points are
    mostly far from the body."""
    R, t = net.kinematic(q)
    d = net.combine(net.part_sdf(x, R, t))
    g = torch.zeros_like(d)
    near = d.abs() <= evidence.band if math.isfinite(evidence.band) else torch.ones_like(d, dtype=torch.bool)
    b, i = near.nonzero(as_tuple=True)
    if len(b) == 0:
        return d, g
    # the near points, one per row: (M, 1, 3) with their own states' part poses
    xn, Rn, tn, dn = x[b, i][:, None], R[b], t[b], d[b, i][:, None]
    gn = (_evidence_distance(evidence, xn, Rn, tn) - dn.abs()).clamp_min(0)
    if evidence.surface_gap:
        with torch.enable_grad():
            xg = xn.detach().requires_grad_(True)
            (n,) = torch.autograd.grad(net.combine(net.part_sdf(xg, Rn, tn)).sum(), xg)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        gn = torch.maximum(gn, _evidence_distance(evidence, xn - dn[..., None] * n, Rn, tn))
    g[b, i] = gn[:, 0]
    return d, g


@torch.no_grad()
def build_evidence(net, surface_x: np.ndarray, surface_q: np.ndarray, cfg: EvidenceConfig) -> tuple[list, torch.Tensor]:
    """Distance-to-evidence grids per part from observed points (P, M, 3) at joints (P, dof),
    network units (the points already corrected for the cameras' calibration)."""
    from scipy.ndimage import distance_transform_edt

    K = net.parts
    pts = [[] for _ in range(K)]
    pose_of = [[] for _ in range(K)]
    for s in range(0, len(surface_x), 64):
        x = torch.as_tensor(surface_x[s : s + 64], dtype=torch.float32)
        q = torch.as_tensor(surface_q[s : s + 64], dtype=torch.float32)
        k, x_k, _ = _part_frame(net, x, q)
        for j in range(K):
            m = (k == j).numpy()
            pts[j].append(x_k.numpy()[m])
            pose_of[j].append(np.broadcast_to(np.arange(s, s + len(x))[:, None], m.shape)[m])
    grids, lows = [], []
    for j in range(K):
        P = np.concatenate(pts[j]) if pts[j] else np.zeros((0, 3))
        if len(P) == 0:  # a part nothing shows: no evidence anywhere
            grids.append(torch.full((2, 2, 2), float("inf")))
            lows.append(torch.zeros(3))
            continue
        lo = P.min(0) - cfg.margin
        hi = P.max(0) + cfg.margin
        shape = np.ceil((hi - lo) / cfg.voxel).astype(int) + 1
        idx = np.clip(np.round((P - lo) / cfg.voxel).astype(int), 0, shape - 1)
        flat = np.ravel_multi_index(idx.T, shape)
        pose = np.concatenate(pose_of[j])
        # voxels seen in at least min_poses distinct poses
        pairs = np.unique(flat.astype(np.int64) * (len(surface_x) + 1) + pose)
        counts = np.bincount(pairs // (len(surface_x) + 1), minlength=int(np.prod(shape)))
        occ = (counts >= cfg.min_poses).reshape(shape)
        if not occ.any():
            grids.append(torch.full((2, 2, 2), float("inf")))
            lows.append(torch.zeros(3))
            continue
        dist = distance_transform_edt(~occ) * cfg.voxel
        grids.append(torch.as_tensor(dist, dtype=torch.float32))
        lows.append(torch.as_tensor(lo, dtype=torch.float32))
    return grids, torch.stack(lows)


def systematic_sigma(cfg: EvidenceConfig, rig: dict | None, pivot_m: np.ndarray) -> float:
    """Standard deviation (m) along a normal of the displacement a camera's calibration error
    causes at the scene's centre (module docstring); 0 without a stated accuracy."""
    noise = (rig or {}).get("noise") or {}
    simulated = bool(noise.get("enabled"))
    rot = cfg.calibration_rot_deg if cfg.calibration_rot_deg is not None else (noise.get("extrinsic_rot_deg", 0.0) if simulated else 0.0)
    tr = cfg.calibration_trans_m if cfg.calibration_trans_m is not None else (noise.get("extrinsic_trans_m", 0.0) if simulated else 0.0)
    cams = (rig or {}).get("cameras") or []
    if not cams or (rot == 0 and tr == 0):
        return 0.0
    lever = float(np.mean([np.linalg.norm(np.asarray(c["position_m"], float) - pivot_m) for c in cams]))
    return float(math.sqrt(2.0 / 3.0 * (math.radians(rot) * lever) ** 2 + tr**2))


def normal_quantile(coverage: float) -> float:
    """Two-sided standard normal quantile: P(|Z| <= z) = coverage."""
    from scipy.stats import norm

    return float(norm.ppf(0.5 + coverage / 2.0))


def _quantile(r: np.ndarray, w: np.ndarray | None, coverage: float) -> float:
    """The finite-sample ``coverage`` quantile of residuals ``r`` (weights ``w``: a weighted one,
    its sample size the weights' effective number)."""
    if w is None:
        ri = np.sort(r)
        rank = min(int(math.ceil((len(ri) + 1) * coverage)) - 1, len(ri) - 1)
        return float(ri[rank])
    o = np.argsort(r)
    ri, wi = r[o], w[o]
    n_eff = wi.sum() ** 2 / max(float((wi * wi).sum()), 1e-30)
    level = min(coverage * (n_eff + 1) / n_eff, 1.0)
    c = np.cumsum(wi) / wi.sum()
    return float(ri[min(int(np.searchsorted(c, level - 1e-12)), len(ri) - 1)])


def _bin_quantiles(r: np.ndarray, b: np.ndarray, bins: int, coverage: float, fallback: np.ndarray | None,
                   min_count: int, w: np.ndarray | None = None) -> np.ndarray:
    """Per gap bin (``b`` of each residual ``r``), the finite-sample ``coverage`` quantile of its
    residuals (weighted by ``w`` when given), non-decreasing over the bins; a bin with fewer than
    ``min_count`` residuals takes ``fallback``'s value (or, without one, the previous bin's; the
    first, the overall quantile)."""
    values = np.zeros(bins)
    for i in range(bins):
        m = b == i
        if m.sum() < max(min_count, 1):
            if fallback is not None:
                values[i] = fallback[i]
            else:
                values[i] = values[i - 1] if i else (_quantile(r, w, coverage) if len(r) else 0.0)
            continue
        values[i] = _quantile(r[m], None if w is None else w[m], coverage)
    return np.maximum.accumulate(values)


def even_distance_weights(t: np.ndarray, band: float, bins: int = 20) -> np.ndarray:
    """Weights (N,) that spread calibration samples of target distances ``t`` (>= 0) evenly over
    [0, ``band``] (module docstring): the inverse of the count of samples in each of ``bins``
    equal ranges of it (beyond, the last), normalised to a mean of 1."""
    t = np.asarray(t, np.float64)
    k = np.clip(np.floor(t / band * bins).astype(np.int64), 0, bins - 1)
    counts = np.bincount(k, minlength=bins).astype(np.float64)
    w = 1.0 / counts[k]
    return w * (len(w) / w.sum()) if len(w) else w


def usable_samples(t: np.ndarray, unknown: np.ndarray, cfg: EvidenceConfig) -> tuple[np.ndarray, np.ndarray]:
    """The validation samples the bound is calibrated on, and which of them are one-sided:
    targets ``t`` within ``cfg.band`` of the observed surface, exact ones, and with
    ``cfg.one_sided`` the *unknown* ones (no camera saw through them, farther than the unseen
    band from the cloud) on the inside of the observed surface, whose target bounds the depth
    from above; with ``cfg.one_sided_outside`` also the unknown ones on its outside, whose
    target, the distance to the nearest observed point, bounds the distance from above (module
    docstring; :func:`calibrate` uses a one-sided sample where the belief lies on its side too)."""
    t, unknown = np.asarray(t), np.asarray(unknown, bool)
    near = np.abs(t) < cfg.band
    one = unknown & (t < 0) & near if cfg.one_sided else np.zeros_like(unknown)
    if cfg.one_sided_outside:
        one = one | (unknown & (t > 0) & near)
    return (~unknown & near) | one, one


@torch.no_grad()
def calibrate(net, grids: list, lows: torch.Tensor, cfg: EvidenceConfig, x: np.ndarray, t: np.ndarray,
              q: np.ndarray, usable: np.ndarray, systematic: float = 0.0, inside_band: float = math.inf,
              depth_bounds: np.ndarray | None = None) -> tuple[Evidence, dict]:
    """The bound calibrated on validation samples x (P, S, 3) with targets t (P, S) at joints
    q (P, dof); ``usable`` (P, S) marks the samples whose target is trusted (signed targets
    within ``cfg.band`` of the observed surface). ``inside_band``: the depth (network units)
    to which training's inside targets were exact distances (module docstring). ``depth_bounds``
    (P, S): the usable samples whose target is one-sided, a bound on the depth inside or on the
    distance outside (:func:`usable_samples`); they count where the belief lies on the target's
    side too (elsewhere the target's sign, a normal's guess, says nothing about the belief's
    error). Outside the belief, with ``cfg.even_distance``, the residuals are weighted by
    :func:`even_distance_weights`."""
    # the band set as queries will have it: beyond it, the gap is 0
    ev = Evidence(grids, lows, cfg.voxel, torch.zeros(2), torch.zeros(1), surface_gap=cfg.surface_gap, band=cfg.band)
    res, gaps, dists, targets = [], [], [], []
    for s in range(len(x)):
        m = usable[s]
        if not m.any():
            continue
        xs = torch.as_tensor(x[s][m][None], dtype=torch.float32)
        qs = torch.as_tensor(q[s][None], dtype=torch.float32)
        d, g = gap(net, ev, xs, qs)
        # a one-sided target counts where the belief lies on its side of the surface too
        keep = (np.ones(int(m.sum()), bool) if depth_bounds is None
                else ~depth_bounds[s][m] | (np.sign(d[0].numpy()) == np.sign(t[s][m])))
        res.append((d[0] - torch.as_tensor(t[s][m], dtype=torch.float32)).abs().numpy()[keep])
        targets.append(np.asarray(t[s][m], np.float64)[keep])
        gaps.append(g[0].numpy()[keep])
        dists.append((d[0].numpy() if cfg.signed_bands else d[0].abs().numpy())[keep])
    r = np.concatenate(res) if res else np.zeros(0)
    g = np.concatenate(gaps) if gaps else np.zeros(0)
    a = np.concatenate(dists) if dists else np.zeros(0)
    cuts = sorted(f * cfg.band for f in cfg.distance_bands)
    if cfg.signed_bands:
        dist_edges = np.array([-math.inf, *(-c for c in reversed(cuts)), 0.0, *cuts, math.inf])
    else:
        dist_edges = np.array([0.0, *cuts, math.inf])
    if len(r) < 50:
        # nothing to calibrate on: no trust
        edges, values, dist_edges = np.array([0.0, 1e9]), np.ones((1, 1)), np.array([0.0, math.inf])
    else:
        qs = np.unique(np.quantile(g, np.linspace(0, 1, cfg.bins + 1)))
        edges = np.concatenate([[0.0], qs[1:-1], [max(float(g.max()), 1e-6)]]) if len(qs) > 2 else np.array([0.0, max(float(g.max()), 1e-6)])
        b = np.clip(np.searchsorted(edges[1:-1], g, side="left"), 0, len(edges) - 2)
        j = np.searchsorted(dist_edges[1:-1], a, side="right")
        # outside the belief (the bands of a positive predicted distance), the residuals weighted
        # so that their targets spread evenly over the distance (module docstring)
        w = None
        if cfg.even_distance:
            out = dist_edges[j] >= 0
            w = np.ones(len(r))
            w[out] = even_distance_weights(np.abs(np.concatenate(targets))[out], cfg.band)
        pooled = _bin_quantiles(r, b, len(edges) - 1, cfg.coverage, None, 0)
        values = np.stack([_bin_quantiles(r[j == k], b[j == k], len(edges) - 1, cfg.coverage, pooled, cfg.min_cell,
                                          None if w is None or dist_edges[k] < 0 else w[j == k])
                           for k in range(len(dist_edges) - 1)])
    ev = Evidence(grids, lows, cfg.voxel, torch.as_tensor(edges), torch.as_tensor(values), surface_gap=cfg.surface_gap,
                  band=cfg.band, dist_edges=torch.as_tensor(dist_edges), gap_floor=cfg.gap_floor)
    info = {"samples": int(len(r)), "gap_edges": edges.tolist(), "bound_values": values.tolist(),
            "distance_edges": [float(v) for v in dist_edges[1:-1]], "signed_bands": bool(dist_edges[0] < 0),
            "gap_floor": bool(cfg.gap_floor),
            "empirical_coverage": float(np.mean(r <= ev.bound(torch.as_tensor(g), torch.as_tensor(a)).numpy()))
            if len(r) else float("nan")}
    ev.systematic = float(systematic)
    ev.inside_band = float(inside_band)
    info["systematic"] = float(systematic)
    info["band"] = float(cfg.band)
    info["inside_band"] = float(inside_band) if math.isfinite(inside_band) else None
    signed = GAP_KIND_SIGNED
    if cfg.one_sided_outside and cfg.even_distance:
        signed = GAP_KIND_EVEN
    elif cfg.one_sided_outside or cfg.even_distance:
        signed = GAP_KIND_SIGNED + (f"; unknown outside samples {'used' if cfg.one_sided_outside else 'not used'}; "
                                    f"outside residuals {'weighted evenly over the distance' if cfg.even_distance else 'as sampled'}")
    info["gap"] = GAP_KIND if not cfg.surface_gap else (
        (signed if cfg.signed_bands and cfg.one_sided else GAP_KIND_BANDS)
        if cfg.distance_bands and cfg.gap_floor else GAP_KIND_SURFACE)
    return ev, info


__all__ = ["GAP_KIND_BANDS", "GAP_KIND_CURRENT", "GAP_KIND_EVEN", "GAP_KIND_SIGNED", "Evidence", "EvidenceConfig", "build_evidence", "calibrate", "gap",
           "usable_samples"]
