"""A first estimate of the robot's kinematic chain from joint angles and observed clouds.

The fast model (:mod:`selfmodel.model.fast`) poses its rigid parts with a learned serial
chain of revolute joints. Learned from a random start, the joint axes fall into wrong local
minima; started from this estimate they converge to the true axes. The estimate reads only
what a real robot has: the commanded joint angles and the fused clouds (no URDF, no link
poses). It assumes a serial chain of revolute joints in the order of the joint vector, with
the home configuration q = 0 as the reference frame.

1. **Axis directions, by regression of cloud centroids.** A rotation about a fixed axis ``a``
   by ``q`` moves any point as ``m_par + cos(q) m_perp + sin(q) (a x m_perp)``. Averaged over
   the other (independent, random) joints, the centroid of the clouds regressed on
   ``(1, sin q_j, cos q_j)`` gives coefficients ``A_sin, A_cos`` with
   ``A_cos x A_sin = a |m_perp|^2``: the axis direction, in closed form. The regressors are
   multiplied by the (1, sin, cos) of the next joints, so that the swing of the later links
   (which averages to nothing for a roll joint) is kept: every product term gives a cross
   product parallel to ``a``, and they are summed. Joint ``j`` is estimated in the frame where
   joints ``1 .. j-1`` are undone, from the centroid of the points that no earlier part
   explains (the base and the earlier links would only add noise).
2. **Axis lines, by alignment.** Undoing joint ``j`` about the right line makes the link right
   after it static across poses: its points pile up in the same voxels. Points that an
   earlier frame already explains (their voxel is occupied in at least ``static_fraction``
   of the poses in that frame) are set aside. Candidate directions (the regression's, the
   earlier joints' and the three world axes: serial arms mostly have joints parallel or
   perpendicular at home) are each refined, on a subsample of the points, by a
   coarse-to-fine search of the line's position across the axis and of its tilt, for the
   most concentrated voxel histogram; the best candidate is then refined on all the points
   that the undo makes more concentrated (not on points an earlier frame explains better).
3. **Parts.** The points explained in each frame give each part a centre and a radius, where
   the part's shape network starts (a ball). A part that no point explains (a link that its
   joint turns about its own axis of symmetry, such as a flange: that joint is invisible)
   starts as an empty ball.

Gradient descent then refines everything (axes, points, shapes) together.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class ChainInitConfig:
    """How the kinematic chain is estimated before training."""

    centroid_poses: int = 20000
    """Poses (at most) whose cloud centroids are regressed for the axis directions."""
    centroid_points_per_pose: int = 256
    """Cloud points per pose (a random subset) of the centroid poses."""
    search_poses: int = 300
    """Poses used in the alignment search for the axis lines."""
    points_per_pose: int = 2048
    """Cloud points per pose (a random subset) of the search poses."""
    voxel_m: float = 0.01
    """Voxel size of the alignment histograms, metres."""
    static_fraction: float = 0.05
    """A voxel occupied in at least this fraction of the poses holds an explained (static) part."""
    static_min_poses: int = 6
    """... and in at least this many poses (with few poses, a moving link passes through a voxel
    in a few of them)."""
    interactions: int = 2
    """Later joints whose (sin, cos) multiply joint j's in the centroid regression (0: joint j alone)."""
    search: tuple[tuple[float, int], ...] = ((0.2, 11), (0.04, 9), (0.01, 5))
    """Coarse-to-fine search of an axis line's position: (half-width in metres, samples per side)."""
    tilt_search: tuple[tuple[float, int], ...] = ((0.45, 9), (0.1, 7), (0.025, 5))
    """Coarse-to-fine search of an axis' direction: (half-width as the tangent of the tilt, samples per side)."""
    refine_rounds: int = 2
    """Rounds of direction-then-position refinement of the chosen candidate."""
    screen_points: int = 30000
    """Points (a random subset of the unexplained ones) on which the candidate directions are compared."""


@dataclass(frozen=True)
class ChainEstimate:
    """The estimated chain in the world frame at q = 0 (metres, unit axes)."""

    axes: np.ndarray
    """(dof, 3) joint axis directions."""
    points_m: np.ndarray
    """(dof, 3) one point on each joint axis."""
    part_centres_m: np.ndarray
    """(dof + 1, 3) centre of each rigid part (part 0: the static base) at q = 0."""
    part_radii_m: np.ndarray
    """(dof + 1,) RMS radius of each part's explained points."""
    axis_strength_m: np.ndarray
    """(dof,) amplitude of the centroid circle of each joint (small: a weakly observed joint)."""

    def to_dict(self) -> dict:
        return {k: np.asarray(getattr(self, k)).round(6).tolist() for k in
                ("axes", "points_m", "part_centres_m", "part_radii_m", "axis_strength_m")}


def rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) about a unit ``axis`` (3,) by angles (n,) radians."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _undo(X: np.ndarray, axis: np.ndarray, point: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points X (n, ..., 3) of n poses with the rotation by q (n,) about the line undone."""
    R = rotation_about(axis, -q)
    flat = X.reshape(len(X), -1, 3)
    out = point + np.einsum("nij,nmj->nmi", R, flat - point)
    return out.reshape(X.shape)


def _rotate(P: np.ndarray, axis: np.ndarray, point: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Points P (M, 3), each rotated by its own angle (M,) about the line (Rodrigues)."""
    v = P - point
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return point + v * c + np.cross(axis, v) * s + axis * (v @ axis)[:, None] * (1.0 - c)


def _frame(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane across the unit axis ``a``."""
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


class _Voxels:
    def __init__(self, h: float):
        self.h = h

    def keys(self, X: np.ndarray) -> np.ndarray:
        k = np.floor(X / self.h).astype(np.int64) + (1 << 20)
        return (k[..., 0] << 42) | (k[..., 1] << 21) | k[..., 2]

    def concentration(self, P: np.ndarray) -> float:
        """Sum of squared voxel counts of points P (M, 3): larger when they pile up."""
        _, c = np.unique(self.keys(P), return_counts=True)
        return float(np.square(c, dtype=np.float64).sum())

    def occupancy(self, P: np.ndarray, pose: np.ndarray) -> np.ndarray:
        """For each point of P (M, 3) from pose ``pose`` (M,): in how many poses its voxel is occupied."""
        k = self.keys(P)
        pairs = np.unique(np.stack([k, pose], 1), axis=0)
        vk, count = np.unique(pairs[:, 0], return_counts=True)
        return count[np.searchsorted(vk, k)]

    def static_keys(self, P: np.ndarray, pose: np.ndarray, min_poses: float) -> np.ndarray:
        """Voxel keys occupied in at least ``min_poses`` poses."""
        k = self.keys(P)
        pairs = np.unique(np.stack([k, pose], 1), axis=0)
        vk, count = np.unique(pairs[:, 0], return_counts=True)
        return vk[count >= min_poses]


class _LineSearch:
    """Coarse-to-fine search of a joint's axis line maximizing the concentration of points P
    (M, 3) after each is rotated by its angle (M,) about the line."""

    def __init__(self, vox: _Voxels, P: np.ndarray, angle: np.ndarray, cfg: ChainInitConfig):
        self.vox, self.P, self.angle, self.cfg = vox, P, angle, cfg

    def score(self, a: np.ndarray, p: np.ndarray) -> float:
        return self.vox.concentration(_rotate(self.P, a, p, self.angle))

    def position(self, a, p, stages):
        u, v = _frame(a)
        for half, n in stages:
            offs = np.linspace(-half, half, n)
            cands = [p + du * u + dv * v for du in offs for dv in offs]
            sc = [self.score(a, c) for c in cands]
            p = cands[int(np.argmax(sc))]
        return p, max(sc)

    def direction(self, a, p, stages):
        for half, n in stages:
            u, v = _frame(a)
            offs = np.linspace(-half, half, n)
            cands = [a + du * u + dv * v for du in offs for dv in offs]
            cands = [c / np.linalg.norm(c) for c in cands]
            sc = [self.score(c, p) for c in cands]
            a = cands[int(np.argmax(sc))]
        return a, max(sc)

    def refine(self, a, p, rounds: int, first: bool = True):
        """Position, then ``rounds`` x (tilt about the point next to the points, position)."""
        cfg = self.cfg
        if first:
            p, sc = self.position(a, p, cfg.search)
        else:
            sc = self.score(a, p)
        centre = self.P.mean(0)
        for r in range(rounds):
            p = p + a * float((centre - p) @ a)
            tilt = cfg.tilt_search if (r == 0 and first) else tuple((h / 4, n) for h, n in cfg.tilt_search[-2:])
            a, sc = self.direction(a, p, tilt)
            p, sc = self.position(a, p, cfg.search[1:] if (r == 0 and first) else cfg.search[-1:])
        return a, p, sc


def _regression_axis(C: np.ndarray, Q: np.ndarray, j: int, interactions: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Axis direction of joint ``j`` from centroids C (n, 3) at joints Q (n, dof): (axis, centroid
    circle's centre, amplitude)."""
    q = Q[:, j]
    g = [np.ones_like(q)]
    for k in range(j + 1, min(j + 1 + interactions, Q.shape[1])):
        g = [a * b for a in g for b in (np.ones_like(q), np.sin(Q[:, k]), np.cos(Q[:, k]))]
    G = len(g)
    F = np.stack([b * h for b in (np.ones_like(q), np.sin(q), np.cos(q)) for h in g], 1)
    if len(C) < 4 * F.shape[1]:
        raise SelfModelError(f"too few poses ({len(C)}) to estimate the kinematic chain: at least {4 * F.shape[1]} are needed")
    A, *_ = np.linalg.lstsq(F, C, rcond=None)
    a = sum(np.cross(A[2 * G + k], A[G + k]) for k in range(G))
    amp = float(np.sqrt(sum(np.square(A[2 * G + k]).sum() for k in range(G))))
    if np.linalg.norm(a) < 1e-12:
        raise SelfModelError(f"joint {j} moves nothing the cameras see: its axis cannot be estimated")
    a = a / np.linalg.norm(a)
    return a, A[0] - a * float(a @ A[0]), amp


def estimate_chain(
    centroid_clouds_m: np.ndarray,
    centroid_joints_rad: np.ndarray,
    clouds_m: np.ndarray,
    cloud_joints_rad: np.ndarray,
    cfg: ChainInitConfig = ChainInitConfig(),
    seed: int = 0,
) -> ChainEstimate:
    """Estimate the chain from small clouds (n, Pc, 3) at joints (n, dof), whose centroids are
    regressed, and a smaller set of denser clouds (m, P, 3) at joints (m, dof), which are
    aligned; see the module docstring."""
    Y = np.asarray(centroid_clouds_m, np.float64)
    Qc = np.asarray(centroid_joints_rad, np.float64)
    X = np.asarray(clouds_m, np.float64)
    Qs = np.asarray(cloud_joints_rad, np.float64)
    if Y.ndim != 3 or X.ndim != 3 or Y.shape[-1] != 3 or X.shape[-1] != 3:
        raise SelfModelError(f"clouds must be (poses, points, 3); got {Y.shape} and {X.shape}")
    dof = Qc.shape[1]
    if len(Y) < 20 or len(X) < 8:
        raise SelfModelError(f"too few poses to estimate the kinematic chain ({len(Y)} centroid clouds, {len(X)} clouds)")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 29]))
    vox = _Voxels(cfg.voxel_m)
    m = len(X)
    pose_s = np.broadcast_to(np.arange(m)[:, None], X.shape[:2])
    mask = np.ones(X.shape[:2], bool)      # search points no earlier frame explains
    mask_c = np.ones(Y.shape[:2], bool)    # the same for the centroid clouds (by voxel lookup)
    axes, points, strength, centres, radii = [], [], [], [], []

    def part(pts: np.ndarray) -> None:
        """Centre and radius of a part's explained points (in its home frame); an empty ball
        (radius 0) when nothing is explained."""
        if len(pts) < 10:
            centres.append(centres[-1] if centres else X.reshape(-1, 3).mean(0))
            radii.append(0.0)
            return
        c = pts.mean(0)
        centres.append(c)
        radii.append(float(np.sqrt(np.square(pts - c).sum(1).mean())))

    def explain(ok: np.ndarray) -> None:
        """Set aside the points (among ``ok``) whose voxel is static in the current frame."""
        keys = vox.static_keys(X[ok], pose_s[ok], max(cfg.static_fraction * m, cfg.static_min_poses))
        st = ok & np.isin(vox.keys(X), keys)
        part(X[st])
        mask[st] = False
        mask_c[np.isin(vox.keys(Y), keys)] = False

    explain(mask.copy())
    for j in range(dof):
        count = mask_c.sum(1)
        seen = count >= 8
        if seen.sum() < 20:
            raise SelfModelError(f"joint {j}: too few poses show the links after it")
        C = (Y * mask_c[..., None]).sum(1)[seen] / count[seen, None]
        a_reg, p_reg, amp = _regression_axis(C, Qc[seen], j, cfg.interactions)
        idx = np.flatnonzero(mask.reshape(-1))
        if len(idx) < 50:
            raise SelfModelError(f"joint {j}: too few cloud points move with it to place its axis")
        P_all, pid = X.reshape(-1, 3)[idx], pose_s.reshape(-1)[idx]
        ang_all = -Qs[pid, j]
        sub = rng.choice(len(idx), min(cfg.screen_points, len(idx)), replace=False)
        screen = _LineSearch(vox, P_all[sub], ang_all[sub], cfg)
        centre = P_all[sub].mean(0)
        best = None
        for i, c in enumerate([a_reg, *axes, *np.eye(3)]):
            c = c / np.linalg.norm(c)
            p0 = p_reg if i == 0 else centre - c * float(centre @ c)
            cand = screen.refine(c, p0, 1)
            if best is None or cand[2] > best[2]:
                best = cand
        a, p = best[0], best[1]
        # refine on the points the undo makes more concentrated (not the ones an earlier frame explains better)
        gain = vox.occupancy(_rotate(P_all, a, p, ang_all), pid) > vox.occupancy(P_all, pid)
        if gain.sum() >= 200:
            a, p, _ = _LineSearch(vox, P_all[gain], ang_all[gain], cfg).refine(a, p, cfg.refine_rounds, first=False)
            gain = vox.occupancy(_rotate(P_all, a, p, ang_all), pid) > vox.occupancy(P_all, pid)
        axes.append(a)
        points.append(p)
        strength.append(amp)
        Y = _undo(Y, a, p, Qc[:, j])
        X = _undo(X, a, p, Qs[:, j])
        moved = np.zeros(X.shape[:2], bool)
        moved.reshape(-1)[idx[gain]] = True
        explain(moved)
    return ChainEstimate(np.array(axes), np.array(points), np.array(centres), np.array(radii), np.array(strength))


def estimate_chain_from_dataset(ds, idx: np.ndarray, cfg: ChainInitConfig = ChainInitConfig(), seed: int = 0) -> ChainEstimate:
    """:func:`estimate_chain` on the poses ``idx`` of a :class:`selfmodel.Dataset`."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    idx = np.asarray(idx)
    cidx = np.sort(rng.choice(idx, min(cfg.centroid_poses, len(idx)), replace=False))
    sidx = np.sort(rng.choice(idx, min(cfg.search_poses, len(idx)), replace=False))
    P = ds.points_per_pose
    cols = np.sort(rng.choice(P, min(cfg.points_per_pose, P), replace=False))
    ccols = np.sort(rng.choice(P, min(cfg.centroid_points_per_pose, P), replace=False))
    small = [ds.gather("points_m", cidx[s : s + 256], dtype=np.float32)[:, ccols] for s in range(0, len(cidx), 256)]
    clouds = ds.gather("points_m", sidx, dtype=np.float32)[:, cols]
    return estimate_chain(np.concatenate(small), ds.joints_rad[cidx], clouds, ds.joints_rad[sidx], cfg, seed=seed)
