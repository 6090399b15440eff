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
   product parallel to ``a``, and they are summed. Joint ``j`` is
   estimated in the frame where joints ``1 .. j-1`` are undone (each cloud's centroid is moved
   by the same rigid motion as its points).
2. **Points on the axes, by alignment.** Undoing joint ``j`` about the right line makes the
   link right after it static across poses. Points that an earlier frame already explains
   (their voxel is occupied in many poses in that frame: the base, then link 1, ...) are
   set aside, and the line's position in the plane across the axis is searched coarse to fine
   for the most concentrated voxel histogram of the rest.
3. **Parts.** The points explained in each frame give each part a centre and a radius, where
   the part's shape network starts (a ball).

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
    search_poses: int = 300
    """Poses used in the alignment search for the points on the axes."""
    points_per_pose: int = 2048
    """Cloud points per pose used (a random subset)."""
    voxel_m: float = 0.01
    """Voxel size of the alignment histograms, metres."""
    static_fraction: float = 0.3
    """A voxel occupied in at least this fraction of the poses holds an explained (static) part."""
    interactions: int = 2
    """Later joints whose (sin, cos) multiply joint j's in the centroid regression (0: joint j alone)."""
    search: tuple[tuple[float, int], ...] = ((0.2, 11), (0.04, 9), (0.01, 5))
    """Coarse-to-fine search of an axis' position: (half-width in metres, samples per side)."""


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


class _Voxels:
    def __init__(self, h: float):
        self.h = h

    def keys(self, X: np.ndarray) -> np.ndarray:
        k = np.floor(X / self.h).astype(np.int64) + (1 << 20)
        return (k[..., 0] << 42) | (k[..., 1] << 21) | k[..., 2]

    def concentration(self, X: np.ndarray, mask: np.ndarray) -> float:
        _, c = np.unique(self.keys(X)[mask], return_counts=True)
        return float(np.square(c, dtype=np.float64).sum())

    def static(self, X: np.ndarray, mask: np.ndarray, fraction: float) -> np.ndarray:
        """Points of ``mask`` whose voxel is occupied in at least ``fraction`` of the poses."""
        n = X.shape[0]
        k = self.keys(X)
        pose = np.broadcast_to(np.arange(n)[:, None], k.shape)
        pairs = np.unique(np.stack([k[mask], pose[mask]], 1), axis=0)
        vk, count = np.unique(pairs[:, 0], return_counts=True)
        pos = np.clip(np.searchsorted(vk, k), 0, len(vk) - 1)
        occ = np.where(vk[pos] == k, count[pos], 0)
        return mask & (occ >= fraction * n)


def estimate_chain(
    centroids_m: np.ndarray,
    centroid_joints_rad: np.ndarray,
    clouds_m: np.ndarray,
    cloud_joints_rad: np.ndarray,
    cfg: ChainInitConfig = ChainInitConfig(),
) -> ChainEstimate:
    """Estimate the chain from cloud centroids (n, 3) at joints (n, dof) and a smaller set of
    clouds (m, P, 3) at joints (m, dof); see the module docstring."""
    C = np.asarray(centroids_m, np.float64)
    Qc = np.asarray(centroid_joints_rad, np.float64)
    X = np.asarray(clouds_m, np.float64)
    Qs = np.asarray(cloud_joints_rad, np.float64)
    dof = Qc.shape[1]
    if len(C) < 20 or len(X) < 8:
        raise SelfModelError(f"too few poses to estimate the kinematic chain ({len(C)} centroids, {len(X)} clouds)")
    vox = _Voxels(cfg.voxel_m)
    axes, points, strength = [], [], []
    mask = np.ones(X.shape[:2], bool)
    centres, radii = [], []

    def part(st: np.ndarray) -> None:
        """Centre and radius of a part's explained points, in its home frame (the current X)."""
        pts = X[st]
        if len(pts) < 10:  # nothing explained: start the part at the previous one
            centres.append(centres[-1] if centres else X.reshape(-1, 3).mean(0))
            radii.append(0.03)
            return
        c = pts.mean(0)
        centres.append(c)
        radii.append(float(np.sqrt(np.square(pts - c).sum(1).mean())))

    st = vox.static(X, mask, cfg.static_fraction)
    part(st)
    mask &= ~st
    for j in range(dof):
        q = Qc[:, j]
        # (1, sin q_j, cos q_j) times products of (1, sin, cos) of the next joints: the swing
        # of the links after joint j, which averages out for a roll joint when they are ignored
        g = [np.ones_like(q)]
        for k in range(j + 1, min(j + 1 + cfg.interactions, dof)):
            g = [a * b for a in g for b in (np.ones_like(q), np.sin(Qc[:, k]), np.cos(Qc[:, k]))]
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
        p = A[0] - a * float(a @ A[0])  # the centroid circle's centre: a first guess
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        v = np.cross(a, u)
        qs = Qs[:, j]
        if mask.any():
            for half, n in cfg.search:
                offs = np.linspace(-half, half, n)
                cands = [p + du * u + dv * v for du in offs for dv in offs]
                scores = [vox.concentration(_undo(X, a, c, qs), mask) for c in cands]
                p = cands[int(np.argmax(scores))]
        axes.append(a)
        points.append(p)
        strength.append(amp)
        C = _undo(C[:, None, :], a, p, q)[:, 0]
        X = _undo(X, a, p, qs)
        st = vox.static(X, mask, cfg.static_fraction) if j < dof - 1 else mask.copy()
        part(st)
        mask &= ~st
    return ChainEstimate(np.array(axes), np.array(points), np.array(centres), np.array(radii), np.array(strength))


def estimate_chain_from_dataset(ds, idx: np.ndarray, cfg: ChainInitConfig = ChainInitConfig(), seed: int = 0) -> ChainEstimate:
    """:func:`estimate_chain` on the poses ``idx`` of a :class:`selfmodel.Dataset`."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    idx = np.asarray(idx)
    cidx = np.sort(rng.choice(idx, min(cfg.centroid_poses, len(idx)), replace=False))
    sidx = np.sort(rng.choice(idx, min(cfg.search_poses, len(idx)), replace=False))
    P = ds.points_per_pose
    cols = np.sort(rng.choice(P, min(cfg.points_per_pose, P), replace=False))
    cents = []
    for s in range(0, len(cidx), 256):
        pts = ds.gather("points_m", cidx[s : s + 256], dtype=np.float32)
        cents.append(pts[:, cols].mean(1))
    clouds = ds.gather("points_m", sidx, dtype=np.float32)[:, cols]
    return estimate_chain(np.concatenate(cents), ds.joints_rad[cidx], clouds, ds.joints_rad[sidx], cfg)
