"""A first estimate of the robot's kinematic tree from joint angles and observed clouds.

The fast model (:mod:`selfmodel.model.fast`) poses its rigid parts with a learned tree of
revolute and prismatic joints. Learned from a random start, the joint axes fall into wrong
local minima; started from this estimate they converge to the true axes. The estimate reads
only what a real robot has: the commanded joint values and the fused clouds (no URDF, no
link poses). The home configuration q = 0 is the reference frame of every part. Nothing
about the order of the joint vector is assumed: which joint carries which (the tree), and
whether a joint turns or slides, are found from the data.

A *frame* is a map, per pose, from world points to home coordinates that undoes the motion of
a set of joints (the path from the base to a part). The base's frame is the identity. Undoing
joint ``j`` in the frame of its parent makes the part right after ``j`` static across poses:
its points pile up in the same voxels. Points that a frame already explains (their voxel is
occupied in at least ``static_fraction`` of the poses in that frame) are set aside.

1. **Structure, by greedy growth.** Every (joint, frame) pair not yet used is screened on a
   small subset of the unexplained points: how much the points that get more crowded (the
   number of points sharing their voxel) gain when the joint is undone in that frame, as a
   rotation about its best line or as a slide along its best direction (each candidate
   direction with both signs), beyond what the same undo with the joint's values shuffled
   gains by chance. (Only the points that gain count: undoing one joint also spreads the
   points of other parts, and a part that moves little, such as a finger, would lose as much
   as it wins. A slide and a turn that tie within ``slide_margin`` are a slide when the turn,
   over the joint's range, moves the points as a translation would to within a voxel: a short
   slide is imitated by a small turn about a far line.) The best pair is accepted (lazily: its score is re-measured on the current
   points first; when an ancestor frame scores within ``tie_margin`` of it, the ancestor: the
   simpler tree), the joint estimated in full (below), its frame added, and its part's points
   explained: those static in the new frame, except voxels whose occupancy depends on a joint
   not placed yet (a finger on a hand). A joint whose best pair gains nothing moved nothing
   the cameras saw: it is reported *unobserved* (placed where it gains most, with an empty
   part). A joint accepted before its true parent (a small parent link) is then re-parented:
   with its line fixed, every frame that is not its descendant is tried, and the structure is
   estimated once more with the parents known.
2. **Axis directions, by regression of cloud centroids.** A rotation about a fixed axis ``a``
   by ``q`` moves any point as ``m_par + cos(q) m_perp + sin(q) (a x m_perp)``. Averaged over
   the other (independent, random) joints, the centroid of the clouds regressed on
   ``(1, sin q_j, cos q_j)`` gives coefficients ``A_sin, A_cos`` with
   ``A_cos x A_sin = a |m_perp|^2``: the axis direction, in closed form. With the tree known,
   the regressors are multiplied by the (1, sin, cos) of the joint's first descendants, so
   that the swing of the later links (which averages to nothing for a roll joint) is kept. A
   slide moves the centroid along its direction: the regression on ``(1, q)``.
3. **Axis lines, by alignment.** Candidate directions (the regression's, the joints found so
   far and the three world axes: arms mostly have joints parallel or perpendicular at home)
   are each refined, on a subsample of the points, by a coarse-to-fine search of the line's
   position across the axis and of its tilt, for the most concentrated voxel histogram; the
   best candidate is then refined on all the points that the undo makes more concentrated.
4. **Parts.** With the tree complete, every point goes to the frame that holds it most still
   (its voxel occupied in the most poses; frames within ``tie_margin`` of each other, as for a
   shape symmetric about a joint's axis, give it to the one farther from the base). The
   growth explained each part with what was static in its frame when the frame was added,
   which is not always that part: a round turret looks static in the base's frame as well.
   Each part's points give it a centre and a radius, where the part's shape network starts (a
   ball). A part that no point explains (a link that its joint turns about its own axis of
   symmetry, such as a flange: that joint is invisible) starts as an empty ball.

Gradient descent then refines the axes, points and shapes together (the tree and the joint
types stay as found). Part of the way through, training looks again for the joints reported
unobserved, in the frames of the refined model (:func:`find_unobserved_joints`,
:mod:`selfmodel.train.rediscover`): a finger lost in this estimate's coarse frames is found there.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ChainInitConfig:
    """How the kinematic tree is estimated before training."""

    structure: str = "discover"
    """'discover': find each joint's parent and type (revolute or prismatic) from the data;
    'chain': assume a serial chain of revolute joints in the order of the joint vector."""
    centroid_poses: int = 20000
    """Poses (at most) whose cloud centroids are regressed for the axis directions."""
    centroid_points_per_pose: int = 256
    """Cloud points per pose (a random subset) of the centroid poses."""
    search_poses: int = 600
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
    static_relative: float = 0.2
    """... and in at least this fraction of the poses that the frame's most often occupied voxels
    are (a part after a short slide or turn sweeps voxels that are occupied often, but less often
    than its parent's)."""
    interactions: int = 2
    """Descendant joints whose (sin, cos) multiply joint j's in the centroid regression (0: joint j alone)."""
    search: tuple[tuple[float, int], ...] = ((0.2, 11), (0.04, 9), (0.01, 5))
    """Coarse-to-fine search of an axis line's position: (half-width in metres, samples per side)."""
    tilt_search: tuple[tuple[float, int], ...] = ((0.45, 9), (0.1, 7), (0.025, 5))
    """Coarse-to-fine search of an axis' direction: (half-width as the tangent of the tilt, samples per side)."""
    refine_rounds: int = 2
    """Rounds of direction-then-position refinement of the chosen candidate."""
    screen_points: int = 30000
    """Points (a random subset of the unexplained ones) on which the candidate directions are compared."""
    screen_stages: int = 2
    """Stages of :attr:`search` used when screening a (joint, frame) pair."""
    discovery_points: int = 4000
    """Points (a random subset of the unexplained ones) on which every (joint, frame) pair is screened."""
    min_gain: float = 0.02
    """A joint whose best undo raises the concentration of the unexplained points by less than this
    fraction moved nothing the cameras saw (reported unobserved)."""
    moved_gain: float = 1.5
    """A point moves with an accepted slide when undoing it makes the point's voxel occupied in
    this many times more poses (a slide is short: the points of a neighbouring part, shifted a
    little at random, often get a little more crowded by chance). A turn takes every point it
    makes more crowded."""
    dependence_bins: int = 4
    """A voxel static in a frame is left unexplained when its occupancy depends on a joint not
    placed yet: tested over this many equal shares of that joint's range (0: no test)."""
    dependence_ratio: float = 0.3
    """... when in one share it is occupied less than this fraction of the other poses' rate ..."""
    dependence_p: float = 1e-6
    """... and that is this unlikely by chance (binomial tail, times the shares)."""
    tie_margin: float = 0.1
    """A joint goes to an ancestor of its best frame when that frame's gain is within this fraction
    of the best (the tree nearest the base that explains the data)."""
    slide_margin: float = 0.5
    """A joint is a slide when its best slide gains within this fraction of its best turn and that
    turn, over the joint's range, moves its points as a translation would to within a voxel (a
    short slide is imitated by a small turn about a far line). Such a turn is a translation at
    the voxels' resolution, with two more degrees of freedom (a line, not a direction; its
    distance sets how fast the part moves per unit of the joint) to fit a part smeared with its
    neighbours: at 0.1 a finger found partway through training (the panda's) was still taken for
    a turn about a line 0.7 m away, moving it at 0.7 of the slide's rate. A genuine turn over a
    range of a radian or more moves any part wider than a few millimetres by more than a voxel
    from a translation, so this margin does not reach it."""
    reparent_margin: float = 0.25
    """A joint moves to another parent frame when its part's points get this fraction more
    concentrated there."""


@dataclass(frozen=True)
class ChainEstimate:
    """The estimated tree in the world frame at q = 0 (metres, unit axes), in the joint vector's order."""

    axes: np.ndarray
    """(dof, 3) joint axis directions (a revolute joint's rotation axis; a prismatic joint's slide)."""
    points_m: np.ndarray
    """(dof, 3) one point on each revolute joint's axis (a prismatic joint: its part's centre)."""
    part_centres_m: np.ndarray
    """(dof + 1, 3) centre of each rigid part (part 0: the static base; part j + 1: moved by joint j) at q = 0."""
    part_radii_m: np.ndarray
    """(dof + 1,) RMS radius of each part's explained points."""
    axis_strength_m: np.ndarray
    """(dof,) amplitude of the centroid's motion with each joint (small: a weakly observed joint)."""
    parents: np.ndarray
    """(dof,) the joint whose part carries each joint; -1: the base."""
    prismatic: np.ndarray
    """(dof,) True for a sliding joint, False for a turning one."""
    observed: np.ndarray
    """(dof,) False for a joint whose motion no camera saw (its place and axis are not known)."""

    def to_dict(self) -> dict:
        d = {k: np.asarray(getattr(self, k)).round(6).tolist() for k in
             ("axes", "points_m", "part_centres_m", "part_radii_m", "axis_strength_m")}
        d["parents"] = [int(x) for x in self.parents]
        d["prismatic"] = [bool(x) for x in self.prismatic]
        d["observed"] = [bool(x) for x in self.observed]
        return d


def rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) about a unit ``axis`` (3,) by angles (n,) radians."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * K + (1.0 - c) * (K @ K)


def _rotate(P: np.ndarray, axis: np.ndarray, point: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Points P (M, 3), each rotated by its own angle (M,) about the line (Rodrigues)."""
    v = P - point
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return point + v * c + np.cross(axis, v) * s + axis * (v @ axis)[:, None] * (1.0 - c)


def _undo_points(P: np.ndarray, prismatic: bool, axis: np.ndarray, point: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points P (M, 3) with each one's joint motion by q (M,) undone."""
    if prismatic:
        return P - q[:, None] * axis
    return _rotate(P, axis, point, -q)


def _frame(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane across the unit axis ``a``."""
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


class _Voxels:
    def __init__(self, h: float):
        self.h = h

    def keys(self, X: np.ndarray) -> np.ndarray:
        k = np.floor(X / self.h).astype(np.int64)
        k += 1 << 20
        k[..., 0] <<= 42
        k[..., 1] <<= 21
        return k[..., 0] | k[..., 1] | k[..., 2]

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

    def point_counts(self, P: np.ndarray) -> np.ndarray:
        """For each point of P (M, 3): how many points of P share its voxel."""
        # one unstable argsort (np.unique's inverse takes a stable one, 3x slower)
        k = self.keys(P)
        order = np.argsort(k)
        s = k[order]
        run = np.empty(len(s), np.int64)
        if len(s):
            run[0] = 0
            np.cumsum(s[1:] != s[:-1], out=run[1:])
        out = np.empty(len(s), np.int64)
        out[order] = np.bincount(run)[run]
        return out


class _LineSearch:
    """Coarse-to-fine search of a joint's axis (a line to turn about, or a direction to slide
    along) maximizing the concentration of points P (M, 3) with each one's motion by q (M,)
    undone.

    ``gain_only``: maximize instead what the points that get more crowded gain (the sum over
    points of the rise, where positive, of how many points share their voxel). Among points of
    several parts, undoing one joint crowds its own part and spreads the others; the plain
    concentration counts the spreading against the joint, and a part that moves little (a
    finger's short slide) spreads about as much as its own part gains."""

    def __init__(self, vox: _Voxels, P: np.ndarray, q: np.ndarray, cfg: ChainInitConfig, prismatic: bool = False,
                 gain_only: bool = False):
        self.vox, self.P, self.q, self.cfg, self.prismatic = vox, P, q, cfg, prismatic
        # the angles are fixed during a search: their cosines and sines once
        self.c, self.s = np.cos(-q)[:, None], np.sin(-q)[:, None]
        self._cs = np.concatenate([1.0 - self.c, -self.s], 1)
        self._key: bytes | None = None
        self._before = vox.point_counts(P) if gain_only else None

    def undo(self, a: np.ndarray, p: np.ndarray) -> np.ndarray:
        if self.prismatic:
            return self.P - self.q[:, None] * a
        # R (P - p) + p = [R P] + (1 - c) (p - a (a.p)) - s (a x p): the bracket depends on the
        # direction only, so a search over positions across one direction reuses it
        key = a.tobytes()
        if self._key != key:
            P = self.P
            x, y, z = P[:, 0:1], P[:, 1:2], P[:, 2:3]
            cross = np.concatenate([a[1] * z - a[2] * y, a[2] * x - a[0] * z, a[0] * y - a[1] * x], 1)
            self._RP = P * self.c + cross * self.s + a * ((P @ a)[:, None] * (1.0 - self.c))
            self._key = key
        u = p - a * float(a @ p)
        w = np.array([a[1] * p[2] - a[2] * p[1], a[2] * p[0] - a[0] * p[2], a[0] * p[1] - a[1] * p[0]])
        # [RP] + (1 - c) u - s w as one (M, 2) x (2, 3) product
        return self._RP + self._cs @ np.stack([u, w])

    def score(self, a: np.ndarray, p: np.ndarray) -> float:
        if self._before is None:
            return self.vox.concentration(self.undo(a, p))
        return float(np.maximum(self.vox.point_counts(self.undo(a, p)) - self._before, 0).sum(dtype=np.float64))

    def gainers(self, a: np.ndarray, p: np.ndarray) -> np.ndarray:
        """(M,) the points that the undo makes more crowded (``gain_only`` searches)."""
        return self.vox.point_counts(self.undo(a, p)) > self._before

    def position(self, a, p, stages):
        if self.prismatic:  # a slide has no line to place
            return p, self.score(a, p)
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


def _regression_axis(C: np.ndarray, Q: np.ndarray, j: int, inter: list[int], prismatic: bool = False
                     ) -> tuple[np.ndarray, np.ndarray, float]:
    """Axis direction of joint ``j`` from centroids C (n, 3) at joints Q (n, dof), with the
    (1, sin, cos) of joints ``inter`` multiplied in: (axis, a point, amplitude in metres)."""
    q = Q[:, j]
    g = [np.ones_like(q)]
    for k in inter:
        g = [a * b for a in g for b in (np.ones_like(q), np.sin(Q[:, k]), np.cos(Q[:, k]))]
    G = len(g)
    basis = (np.ones_like(q), q) if prismatic else (np.ones_like(q), np.sin(q), np.cos(q))
    F = np.stack([b * h for b in basis for h in g], 1)
    if len(C) < 4 * F.shape[1]:
        raise SelfModelError(f"too few poses ({len(C)}) to estimate the kinematic chain: at least {4 * F.shape[1]} are needed")
    A, *_ = np.linalg.lstsq(F, C, rcond=None)
    if prismatic:
        a = A[G] if np.linalg.norm(A[G]) > 1e-12 else np.array([0.0, 0.0, 1.0])
        amp = float(np.linalg.norm(A[G]) * (q.max() - q.min()) / 2)
        return a / np.linalg.norm(a), A[0], amp
    a = sum(np.cross(A[2 * G + k], A[G + k]) for k in range(G))
    amp = float(np.sqrt(sum(np.square(A[2 * G + k]).sum() for k in range(G))))
    if np.linalg.norm(a) < 1e-12:
        return np.array([0.0, 0.0, 1.0]), A[0], 0.0
    a = a / np.linalg.norm(a)
    return a, A[0] - a * float(a @ A[0]), amp


def _compose(R: np.ndarray, t: np.ndarray, prismatic: bool, a: np.ndarray, p: np.ndarray, q: np.ndarray):
    """A frame map x -> R x + t (per pose) followed by the undo of a joint's motion by q (n,)."""
    if prismatic:
        return R, t - q[:, None] * a
    Rr = rotation_about(a, -q)
    return np.einsum("nij,njk->nik", Rr, R), p + np.einsum("nij,nj->ni", Rr, t - p)


def _apply(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Points X (n, M, 3) of n poses through the frame maps (n, 3, 3), (n, 3)."""
    return np.einsum("nij,nmj->nmi", R, X) + t[:, None, :]


class _Estimator:
    """The growing tree: frames, explained points, and each joint's estimate."""

    def __init__(self, Y, Qc, X, Qs, cfg: ChainInitConfig, seed: int):
        self.Y, self.Qc, self.X, self.Qs, self.cfg = Y, Qc, X, Qs, cfg
        self.dof = Qc.shape[1]
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 29]))
        self.vox = _Voxels(cfg.voxel_m)
        m, n = len(X), len(Y)
        self.pose_s = np.broadcast_to(np.arange(m)[:, None], X.shape[:2])
        self.pid = self.pose_s.reshape(-1)
        self.Xflat = X.reshape(-1, 3)
        eye = lambda k: np.broadcast_to(np.eye(3), (k, 3, 3)).copy()  # noqa: E731
        self.frames = {-1: (eye(m), np.zeros((m, 3)), eye(n), np.zeros((n, 3)))}
        self.mask = np.ones(X.shape[:2], bool)      # search points no frame explains
        self.mask_c = np.ones(Y.shape[:2], bool)    # the same for the centroid clouds (by voxel lookup)
        self.parents = np.full(self.dof, -1)
        self.prismatic = np.zeros(self.dof, bool)
        self.observed = np.ones(self.dof, bool)
        self.axes = np.zeros((self.dof, 3))
        self.points = np.zeros((self.dof, 3))
        self.strength = np.zeros(self.dof)
        self.centres = np.zeros((self.dof + 1, 3))
        self.radii = np.zeros(self.dof + 1)
        self.found: list[int] = []
        self.known = False
        self.explained: dict[int, np.ndarray] = {}

    # ----- frames and points -------------------------------------------------------------
    def frame_points(self, f: int, idx: np.ndarray) -> np.ndarray:
        """Search points (flat indices ``idx``) in frame f's home coordinates."""
        Rs, ts, _, _ = self.frames[f]
        pid = self.pid[idx]
        return np.einsum("mij,mj->mi", Rs[pid], self.Xflat[idx]) + ts[pid]

    def centroids(self, f: int) -> tuple[np.ndarray, np.ndarray]:
        """Per centroid pose, the centroid of its unexplained points in frame f, and which poses show enough."""
        count = self.mask_c.sum(1)
        seen = count >= 8
        Cw = (self.Y * self.mask_c[..., None]).sum(1)[seen] / count[seen, None]
        _, _, Rc, tc = self.frames[f]
        return np.einsum("nij,nj->ni", Rc[seen], Cw) + tc[seen], seen

    def explain(self, f: int, ok: np.ndarray) -> int:
        """Set aside the points (among ``ok``) whose voxel is static in frame f; the part of
        frame f gets their centre and radius. Returns how many points were explained."""
        cfg, vox = self.cfg, self.vox
        Rs, ts, Rc, tc = self.frames[f]
        Xf = _apply(Rs, ts, self.X)
        k_ok = vox.keys(Xf[ok])
        pairs = np.unique(np.stack([k_ok, self.pose_s[ok]], 1), axis=0)  # (voxel, pose) once
        vk, count = np.unique(pairs[:, 0], return_counts=True)
        occ = count[np.searchsorted(vk, k_ok)]  # per point: in how many poses its voxel is occupied
        level = float(np.percentile(occ, 95)) if len(occ) else 0.0
        static = count >= max(cfg.static_fraction * len(self.X), cfg.static_min_poses, cfg.static_relative * level)
        keys = vk[static & ~self._moved_by_others(pairs, vk, count)]
        st = ok & np.isin(vox.keys(Xf), keys)
        self._set_part(f, Xf[st])
        self.mask[st] = False
        self.explained[f] = np.flatnonzero(st.reshape(-1))
        for s in range(0, len(self.Y), 2048):
            Yf = _apply(Rc[s : s + 2048], tc[s : s + 2048], self.Y[s : s + 2048])
            self.mask_c[s : s + 2048][np.isin(vox.keys(Yf), keys)] = False
        return int(st.sum())

    def _moved_by_others(self, pairs: np.ndarray, vk: np.ndarray, count: np.ndarray) -> np.ndarray:
        """(len(vk),) bool: the voxels (sorted keys ``vk``, occupied in ``count`` poses; ``pairs``
        the (voxel, pose) occupancies) whose occupancy depends on a joint not placed yet: in some
        part of that joint's range (one of ``dependence_bins`` equal shares of the poses) they are
        occupied far less often than the other poses predict. A finger that slides a few
        centimetres on its hand is static in the hand's frame often enough to pass for the hand;
        its voxels are empty whenever the finger is elsewhere, so they are left for its own joint."""
        from scipy.stats import binom

        cfg = self.cfg
        rest = [j for j in range(self.dof) if j not in self.found]
        flag = np.zeros(len(vk), bool)
        nb = cfg.dependence_bins
        if not rest or not len(vk) or nb < 2:
            return flag
        vi = np.searchsorted(vk, pairs[:, 0])
        m = len(self.X)
        for j in rest:
            qj = self.Qs[:, j]
            b_pose = np.searchsorted(np.quantile(qj, np.linspace(0, 1, nb + 1)[1:-1]), qj, side="right")
            share = np.bincount(b_pose, minlength=nb) / m
            if share.min() < 0.5 / nb:  # a joint that barely moves (or stays at a limit): no test
                continue
            c = np.bincount(vi * nb + b_pose[pairs[:, 1]], minlength=len(vk) * nb).reshape(-1, nb)
            ratio = c / (count[:, None] * share[None, :])
            b = ratio.argmin(1)
            low = ratio[np.arange(len(vk)), b] < cfg.dependence_ratio
            p = binom.cdf(c[np.arange(len(vk)), b], count, share[b]) * nb
            flag |= low & (p < cfg.dependence_p)
        return flag

    def unexplained(self, n: int) -> np.ndarray:
        idx = np.flatnonzero(self.mask.reshape(-1))
        if len(idx) > n:
            idx = np.sort(self.rng.choice(idx, n, replace=False))
        return idx

    # ----- candidates ----------------------------------------------------------------------
    def directions(self, a_reg: np.ndarray, prismatic: bool) -> list[np.ndarray]:
        """Candidate axis directions, the regression's first, each with both signs: undoing a
        turn (or a slide) along ``-a`` is another motion than along ``a``, and the regression's
        sign is not reliable when the part's centroid lies near the axis (a hand rolled about
        its own axis), nor are the signs of the other joints' axes or the world axes."""
        a0 = a_reg / np.linalg.norm(a_reg)
        out = [a0]
        for c in [-a0, *(self.axes[k] for k in self.found if self.prismatic[k] == prismatic), *np.eye(3)]:
            c = c / np.linalg.norm(c)
            for s in (c, -c):  # a world axis 5 deg from the regression's is still worth a try
                if all(float(s @ o) < 0.9995 for o in out):
                    out.append(s)
        return out

    def inter(self, j: int) -> list[int]:
        """Joint j's first descendants (the tree known), for the centroid regression."""
        if self.cfg.interactions <= 0 or not self.known:
            return []
        out, level = [], [j]
        while level and len(out) < self.cfg.interactions:
            level = [k for k in range(self.dof) if self.parents[k] in level]
            out += sorted(level)
        return out[: self.cfg.interactions]

    def screen(self, j: int, f: int, idx: np.ndarray, scale: float, searched_null: bool = False
               ) -> tuple[float, bool, np.ndarray, np.ndarray]:
        """Quick score of undoing joint j in frame f: (gain, prismatic, axis, point). The gain is
        what the points that get more crowded gain (:class:`_LineSearch`, ``gain_only``) beyond
        chance, as a fraction of ``scale`` (the same points' concentration in the world frame, so
        that gains in different frames compare). Chance is the same undo with the joint's values
        shuffled among the points: at the candidate's line (to rank candidates), or, with
        ``searched_null``, the best that the same search finds with shuffled values (the search
        picks the best of many lines, and picks chance gains with them: the test of whether a
        joint moves anything the cameras saw)."""
        P = self.frame_points(f, idx)
        q = self.Qs[self.pid[idx], j]
        C, seen = self.centroids(f)
        centre = P.mean(0)
        by_type = {pri: (-np.inf, pri, np.eye(3)[2], centre) for pri in (False, True)}
        perm = np.random.default_rng(np.random.SeedSequence([j, f + 1, len(idx), 31])).permutation(len(q))
        chance = 0.0
        for pri in (False, True):  # a turn, then a slide
            if len(C) < 20:
                a_reg, p_reg = np.eye(3)[2], centre
            else:
                a_reg, p_reg, _ = _regression_axis(C, self.Qc[seen], j, [], pri)
            search = _LineSearch(self.vox, P, q, self.cfg, pri, gain_only=True)
            null = _LineSearch(self.vox, P, q[perm], self.cfg, pri, gain_only=True)
            for i, c in enumerate(self.directions(a_reg, pri)):
                p0 = p_reg if i == 0 else centre - c * float(centre @ c)
                p, sc = search.position(c, p0, self.cfg.search[: self.cfg.screen_stages])
                c, sc = search.direction(c, p, self.cfg.tilt_search[:1])
                if searched_null:
                    pn, _ = null.position(c, p0, self.cfg.search[: self.cfg.screen_stages])
                    chance = max(chance, null.direction(c, pn, self.cfg.tilt_search[:1])[1])
                    gain = sc / scale
                else:
                    gain = (sc - null.score(c, p)) / scale
                if gain > by_type[pri][0]:
                    by_type[pri] = (gain, pri, c, p)
        best = self._simpler(by_type[False], by_type[True], P, q)
        if searched_null:
            best = (best[0] - chance / scale, *best[1:])
        return best

    def _simpler(self, turn: tuple, slide: tuple, P: np.ndarray, q: np.ndarray) -> tuple:
        """The better of a joint's best turn and best slide (screens of :meth:`screen`), or the
        slide when the two tie (within :attr:`ChainInitConfig.slide_margin`) and the turn, over
        the joint's range in the data, moves the points as a translation would to within a voxel.
        A short slide (a finger's few centimetres) is imitated by a turn through a few
        hundredths of a radian about a line far away, which gains as much at the voxels'
        resolution; it is the slide (one direction, not a line) that the data show."""
        if slide[0] >= turn[0]:
            return slide
        if slide[0] < (1.0 - self.cfg.slide_margin) * turn[0]:
            return turn
        a, p = turn[2], turn[3]
        span = float(q.max() - q.min())
        P = P[_LineSearch(self.vox, P, q, self.cfg, False, gain_only=True).gainers(a, p)]  # the part it moves
        if not len(P):
            return turn
        centre = P.mean(0)
        r = centre - p
        lever = float(np.linalg.norm(r - a * float(r @ a)))  # the points' distance from the axis line
        spread = float(np.sqrt(np.mean(np.sum(np.square(P - centre), 1))))
        # how far the turn departs from a translation: the points' spread turned through the
        # span, and the arc's sagitta about the line
        departure = max(spread * span, lever * (1.0 - np.cos(0.5 * span)))
        _log.debug("turn gain %.4f, slide %.4f: span %.3f, lever %.3f m, spread %.3f m, departure %.4f m",
                   turn[0], slide[0], span, lever, spread, departure)
        return slide if departure < self.vox.h else turn

    # ----- one joint in full ---------------------------------------------------------------
    def accept(self, j: int, f: int, prismatic: bool, hint: tuple[np.ndarray, np.ndarray] | None = None) -> int:
        """Estimate joint j in frame f in full, add its frame, explain its part."""
        cfg, vox = self.cfg, self.vox
        C, seen = self.centroids(f)
        if seen.sum() < 20:
            raise SelfModelError(f"joint {j}: too few poses show the links after it")
        a_reg, p_reg, amp = _regression_axis(C, self.Qc[seen], j, self.inter(j), prismatic)
        idx = np.flatnonzero(self.mask.reshape(-1))
        if len(idx) < 50:
            raise SelfModelError(f"joint {j}: too few cloud points move with it to place its axis")
        P_all, pid = self.frame_points(f, idx), self.pid[idx]
        q_all = self.Qs[pid, j]
        sub = self.rng.choice(len(idx), min(cfg.screen_points, len(idx)), replace=False)
        screen = _LineSearch(vox, P_all[sub], q_all[sub], cfg, prismatic, gain_only=True)
        centre = P_all[sub].mean(0)
        starts = [(c, p_reg if i == 0 else centre - c * float(centre @ c)) for i, c in enumerate(self.directions(a_reg, prismatic))]
        if hint is not None:  # the screen compared the candidates already: its best and the regression's
            starts = [hint, starts[0]]
        best = None
        for c, p0 in starts:
            cand = screen.refine(c, p0, 1)
            if best is None or cand[2] > best[2]:
                best = cand
        a, p = best[0], best[1]
        # refine on the points the undo makes more concentrated (not the ones an earlier frame explains better)
        floor = (cfg.moved_gain if prismatic else 1.0) * vox.occupancy(P_all, pid)

        def moves(a, p):  # the points the undo makes more crowded (enough more, for a slide)
            return vox.occupancy(_undo_points(P_all, prismatic, a, p, q_all), pid) > floor

        gain = moves(a, p)
        if gain.sum() >= 200:
            a, p, _ = _LineSearch(vox, P_all[gain], q_all[gain], cfg, prismatic).refine(a, p, cfg.refine_rounds, first=False)
            gain = moves(a, p)
        if prismatic and gain.any():
            p = P_all[gain].mean(0)
        self.parents[j], self.prismatic[j], self.observed[j] = f, prismatic, True
        self.axes[j], self.points[j], self.strength[j] = a, p, amp
        Rs, ts, Rc, tc = self.frames[f]
        self.frames[j] = (*_compose(Rs, ts, prismatic, a, p, self.Qs[:, j]), *_compose(Rc, tc, prismatic, a, p, self.Qc[:, j]))
        self.found.append(j)
        moved = np.zeros(self.X.shape[:2], bool)
        moved.reshape(-1)[idx[gain]] = True
        saved = (self.mask.copy(), self.mask_c.copy())
        n = self.explain(j, moved)
        if prismatic and self._slide_direction(j, f):
            # the part explained again with the finer direction (the rough one left part of it smeared)
            self.mask, self.mask_c = saved
            gain = moves(self.axes[j], p)
            moved[:] = False
            moved.reshape(-1)[idx[gain]] = True
            n = self.explain(j, moved)
        return n

    def _slide_direction(self, j: int, f: int) -> bool:
        """A slide is short against the voxels, so the alignment places its direction only
        roughly (and the points it explains are the ones that agree with that rough direction).
        In the parent's frame the centroid of whatever lies in the ball that the part sweeps
        moves by q a times the part's share of those points (the parent's own static points
        there, and other parts that move with other joints, dilute it but do not turn it): a
        regression of the per-pose centroids on q gives ``a`` finely. True when it changed the axis."""
        own = self.explained.get(j, np.zeros(0, np.int64))
        if len(own) < 50:
            return False
        q_all = self.Qs[:, j]
        a0 = self.axes[j]
        c0 = self.centres[j + 1] + a0 * float(np.mean(q_all))
        r = 2.0 * self.radii[j + 1] + 0.5 * float(q_all.max() - q_all.min())
        Xf = _apply(*self.frames[f][:2], self.X)
        inside = np.square(Xf - c0).sum(-1) <= r * r
        cnt = inside.sum(1)
        keep = cnt >= 5
        if keep.sum() < 10:
            return False
        C = (Xf * inside[..., None]).sum(1)[keep] / cnt[keep, None]
        q = q_all[keep]
        F = np.stack([np.ones_like(q), q], 1)
        A, *_ = np.linalg.lstsq(F, C, rcond=None)
        a = A[1]
        if not np.isfinite(a).all() or np.linalg.norm(a) < 0.05 or float(a @ a0) <= 0:
            return False  # no clear slide of the part (or one against the alignment's): keep the alignment's
        a = a / np.linalg.norm(a)
        self.axes[j] = a  # with its sign: the centroid moves by +q a
        Rs, ts, Rc, tc = self.frames[f]
        p = self.points[j]
        self.frames[j] = (*_compose(Rs, ts, True, self.axes[j], p, self.Qs[:, j]), *_compose(Rc, tc, True, self.axes[j], p, self.Qc[:, j]))
        return True

    def unobserved(self, j: int, f: int, prismatic: bool, a: np.ndarray, p: np.ndarray) -> None:
        """A joint whose motion nobody saw: its frame for later joints, an empty part."""
        self.parents[j], self.prismatic[j], self.observed[j] = f, prismatic, False
        self.axes[j], self.points[j], self.strength[j] = a, p, 0.0
        Rs, ts, Rc, tc = self.frames[f]
        self.frames[j] = (*_compose(Rs, ts, prismatic, a, p, self.Qs[:, j]), *_compose(Rc, tc, prismatic, a, p, self.Qc[:, j]))
        self.found.append(j)
        self.centres[j + 1], self.radii[j + 1] = self.centres[f + 1], 0.0

    # ----- the whole tree ------------------------------------------------------------------
    def run_known(self, parents: np.ndarray, prismatic: np.ndarray, observed: np.ndarray | None = None,
                  hints: dict | None = None) -> None:
        """Every joint in its known parent's frame, parents first."""
        self.known = True
        self.parents = np.asarray(parents).copy()
        self.explain(-1, self.mask.copy())
        done = {-1}
        order = []
        while len(order) < self.dof:
            ready = [j for j in range(self.dof) if j not in order and self.parents[j] in done]
            if not ready:
                raise SelfModelError("the joints' parents do not form a tree")
            for j in ready:
                order.append(j)
                done.add(j)
        for j in order:
            if observed is not None and not observed[j]:
                a, p = hints[j] if hints else (np.eye(3)[2], self.centres[self.parents[j] + 1])
                self.unobserved(j, int(self.parents[j]), bool(prismatic[j]), a, p)
            else:
                self.accept(j, int(self.parents[j]), bool(prismatic[j]), hints.get(j) if hints else None)

    def discover(self) -> None:
        """Greedy growth of the tree (see the module docstring)."""
        self.known = False
        self.explain(-1, self.mask.copy())
        remaining, scores = self._grow(set(range(self.dof)))
        for j in sorted(remaining):  # nothing the cameras saw moves with these joints
            cand = {f: v for (k, f), v in scores.items() if k == j and f in self.frames}
            f = max(cand, key=lambda f: cand[f][0]) if cand else -1
            v = cand.get(f, (0.0, False, np.eye(3)[2], self.centres[f + 1]))
            self.unobserved(j, f, v[1], v[2], v[3])

    def _grow(self, remaining: set[int]) -> tuple[set[int], dict]:
        """Accept joints of ``remaining`` one at a time, each in the frame where undoing it gains
        most, while the best gain passes the tests; returns the joints left and their last
        screens ({(joint, frame): (gain, prismatic, axis, point)})."""
        cfg = self.cfg
        remaining = set(remaining)
        scores: dict[tuple[int, int], tuple] = {}
        while remaining:
            idx = self.unexplained(cfg.discovery_points)
            if len(idx) < 50:
                break
            scale = self.vox.concentration(self.frame_points(-1, idx))
            for f in self.frames:
                for j in remaining:
                    if (j, f) not in scores:
                        scores[(j, f)] = self.screen(j, f, idx, scale)
            while True:  # lazy greedy: re-measure the best on the current points
                (j, f), s = max(scores.items(), key=lambda kv: kv[1][0])
                fresh = self.screen(j, f, idx, scale)
                scores[(j, f)] = fresh
                others = [v[0] for k, v in scores.items() if k != (j, f)]
                if not others or fresh[0] >= max(others) - 1e-12:
                    break
            # the simpler tree when two frames explain the joint about equally: the frame nearest
            # the base (two legs whose hip axes are collinear are no evidence that one carries the other)
            anc = f
            while anc >= 0:
                anc = int(self.parents[anc])
                alt = self.screen(j, anc, idx, scale)
                scores[(j, anc)] = alt
                if alt[0] >= (1.0 - cfg.tie_margin) * fresh[0]:
                    f, fresh = anc, alt
            _log.debug("joint %d on frame %d: gain %.4f (next: %s)", j, f, fresh[0],
                       sorted(((k, round(float(v[0]), 3)) for k, v in scores.items() if k != (j, f)), key=lambda x: -x[1])[:4])
            if fresh[0] < cfg.min_gain or self.screen(j, f, idx, scale, searched_null=True)[0] < cfg.min_gain:
                break
            self.accept(j, f, fresh[1], (fresh[2], fresh[3]))
            remaining.discard(j)
            scores = {k: v for k, v in scores.items() if k[0] != j}
        return remaining, scores

    def grow_in_frames(self, frames_s, frames_c, parents, prismatic, observed, axes, points) -> list[int]:
        """Given frames for the observed joints (per pose, world -> home: rotations (m, dof, 3, 3)
        and translations (m, dof, 3) of the search poses, the same of the centroid poses), explain
        every observed part in them and look again for the unobserved joints that carry no
        observed joint. Returns the joints found, in the order found."""
        self.known = True
        self.parents = np.asarray(parents, np.int64).copy()
        self.prismatic = np.asarray(prismatic, bool).copy()
        self.observed = np.asarray(observed, bool).copy()
        self.axes = np.asarray(axes, np.float64).copy()
        self.points = np.asarray(points, np.float64).copy()
        Rs, ts = (np.asarray(a, np.float64) for a in frames_s)
        Rc, tc = (np.asarray(a, np.float64) for a in frames_c)
        self.explain(-1, self.mask.copy())
        done, order = {-1}, []
        while len(order) < self.dof:
            ready = [j for j in range(self.dof) if j not in order and self.parents[j] in done]
            if not ready:
                raise SelfModelError("the joints' parents do not form a tree")
            order += ready
            done.update(ready)
        # a joint that carries an observed one keeps its place (moving it would move them): its
        # frame is kept, with an empty part; the others are looked for
        free = {j for j in range(self.dof) if not self.observed[j] and not any(self.observed[k] for k in self.descendants(j))}
        for j in order:
            if j not in free:
                self.frames[j] = (Rs[:, j], ts[:, j], Rc[:, j], tc[:, j])
                self.found.append(j)
                if self.observed[j]:
                    self.explain(j, self.mask.copy())
        left, _ = self._grow(free)
        return [j for j in self.found if j in free and j not in left]

    def descendants(self, j: int) -> set[int]:
        out, level = set(), {j}
        while level:
            level = {k for k in range(self.dof) if self.parents[k] in level and k not in out}
            out |= level
        return out

    def reparent(self) -> bool:
        """Move each joint to the frame where undoing it (line fixed) makes its own part's
        points most concentrated; True if any moved. (Only the part's points are scored: undoing
        a joint also moves the points its parent's frame holds still.)"""
        changed = False
        for j in list(self.found):
            own = self.explained.get(j, np.zeros(0, np.int64))
            if not self.observed[j] or len(own) < 50:
                continue
            if len(own) > self.cfg.discovery_points:
                own = np.sort(self.rng.choice(own, self.cfg.discovery_points, replace=False))
            q = self.Qs[self.pid[own], j]
            score = {}
            # the frames that existed when j was accepted lost to its parent then: only the later
            # ones (a true parent accepted after its child) are candidates
            later = self.found[self.found.index(j) + 1 :]
            for f in [int(self.parents[j]), *later]:
                if f == j or f in self.descendants(j) or (f >= 0 and not self.observed[f]):
                    continue
                P = self.frame_points(f, own)
                score[f] = self.vox.concentration(_undo_points(P, self.prismatic[j], self.axes[j], self.points[j], q))
            best = max(score, key=score.get)
            cur = int(self.parents[j])
            if best != cur and score[best] > score[cur] * (1.0 + self.cfg.reparent_margin):
                self.parents[j] = best
                changed = True
        return changed

    def assign_parts(self) -> None:
        """With the whole tree known, give every search point to the part whose frame holds it
        most still (its voxel occupied in the most poses), and set each part's centre and radius
        from its points. The greedy growth explains a part with whatever is static in its frame
        when the frame is added, which is not always the part: a turret turned about its own
        near-symmetric axis looks static in the base's frame (the base takes it, the turret's
        frame gets only bits of the arm near the next axis), and the arm near a joint's axis
        looks static in the frame before it. Where frames hold a point about equally still
        (within ``tie_margin``: a shape symmetric about the joint's axis), the point goes to the
        frame farthest from the base, the one that also moves it right where it is not
        symmetric. Unobserved joints keep their empty parts."""
        cfg, vox = self.cfg, self.vox
        frames = [-1] + [j for j in self.found if self.observed[j]]
        n = len(self.Xflat)
        idx = np.arange(n)
        occ = np.stack([vox.occupancy(self.frame_points(f, idx), self.pid) for f in frames])  # (F, n)
        best = occ.max(0)
        depth = np.array([self._depth(f) for f in frames])
        tied = occ >= (1.0 - cfg.tie_margin) * best[None]
        # among the tied frames, the deepest (then the later found, for a stable choice)
        rank = np.where(tied, depth[:, None] * (len(frames) + 1) + np.arange(len(frames))[:, None], -1)
        owner = rank.argmax(0)
        static = best >= max(cfg.static_fraction * len(self.X), cfg.static_min_poses)
        for i, f in enumerate(frames):
            sel = np.flatnonzero(static & (owner == i))
            if self._set_part(f, self.frame_points(f, sel) if len(sel) >= 10 else np.zeros((0, 3))):
                self.explained[f] = sel

    def _set_part(self, f: int, pts: np.ndarray) -> bool:
        """The centre and RMS radius of frame f's part from its points (f's frame, (M, 3)); with
        fewer than 10, an empty part at its parent's centre (the base's: the cloud's mean).
        Returns whether the part got points."""
        k = f + 1
        if len(pts) < 10:
            self.centres[k] = self.centres[self.parents[f] + 1] if f >= 0 else self.Xflat.mean(0)
            self.radii[k] = 0.0
            return False
        self.centres[k] = pts.mean(0)
        self.radii[k] = float(np.sqrt(np.square(pts - self.centres[k]).sum(1).mean()))
        return True

    def _depth(self, f: int) -> int:
        d = 0
        while f >= 0:
            f, d = int(self.parents[f]), d + 1
        return d

    def result(self) -> ChainEstimate:
        return ChainEstimate(self.axes.copy(), self.points.copy(), self.centres.copy(), self.radii.copy(),
                             self.strength.copy(), self.parents.copy(), self.prismatic.copy(), self.observed.copy())


def estimate_chain(
    centroid_clouds_m: np.ndarray,
    centroid_joints_rad: np.ndarray,
    clouds_m: np.ndarray,
    cloud_joints_rad: np.ndarray,
    cfg: ChainInitConfig = ChainInitConfig(),
    seed: int = 0,
) -> ChainEstimate:
    """Estimate the kinematic tree from small clouds (n, Pc, 3) at joints (n, dof), whose
    centroids are regressed, and a smaller set of denser clouds (m, P, 3) at joints (m, dof),
    which are aligned; see the module docstring. (The serial chain is the special case
    ``cfg.structure == 'chain'``, or what discovery finds for an arm.)"""
    Y = np.asarray(centroid_clouds_m, np.float64)
    Qc = np.asarray(centroid_joints_rad, np.float64)
    X = np.asarray(clouds_m, np.float64)
    Qs = np.asarray(cloud_joints_rad, np.float64)
    if Y.ndim != 3 or X.ndim != 3 or Y.shape[-1] != 3 or X.shape[-1] != 3:
        raise SelfModelError(f"clouds must be (poses, points, 3); got {Y.shape} and {X.shape}")
    if cfg.structure not in ("discover", "chain"):
        raise SelfModelError(f"unknown structure {cfg.structure!r}: 'discover' or 'chain'")
    dof = Qc.shape[1]
    if len(Y) < 20 or len(X) < 8:
        raise SelfModelError(f"too few poses to estimate the kinematic chain ({len(Y)} centroid clouds, {len(X)} clouds)")
    if cfg.structure == "chain":
        est = _Estimator(Y, Qc, X, Qs, cfg, seed)
        est.run_known(np.arange(dof) - 1, np.zeros(dof, bool))
        est.assign_parts()
        return est.result()
    est = _Estimator(Y, Qc, X, Qs, cfg, seed)
    est.discover()
    first = est.result()
    if not est.reparent():
        est.assign_parts()
        return est.result()
    # a joint moved to another parent: everything after it was estimated in a wrong frame, so the
    # whole tree is estimated once more with the parents known (started from the first lines)
    again = _Estimator(Y, Qc, X, Qs, cfg, seed)
    hints = {j: (first.axes[j], first.points_m[j]) for j in range(dof)}
    again.run_known(est.parents, first.prismatic, first.observed, hints)
    again.assign_parts()
    return again.result()


@dataclass(frozen=True)
class FoundJoints:
    """Joints that a first estimate reported unobserved and :func:`find_unobserved_joints`
    found (world metres at q = 0, as :class:`ChainEstimate`; row i is joint ``joints[i]``)."""

    joints: tuple[int, ...]
    """The joints found (indices into the joint vector)."""
    parents: np.ndarray
    """(n,) each one's parent joint (-1: the base)."""
    prismatic: np.ndarray
    """(n,) True for a slide."""
    axes: np.ndarray
    """(n, 3) unit axes."""
    points_m: np.ndarray
    """(n, 3) a point on each axis line (a slide's: the centre of its part)."""
    part_centres_m: np.ndarray
    """(n, 3) the centre of the part right after each joint (home coordinates)."""
    part_radii_m: np.ndarray
    """(n,) its RMS radius."""

    def to_dict(self) -> dict:
        return {"joints": list(self.joints), "parents": [int(x) for x in self.parents],
                "prismatic": [bool(x) for x in self.prismatic], "axes": np.round(self.axes, 6).tolist(),
                "points_m": np.round(self.points_m, 6).tolist(), "part_centres_m": np.round(self.part_centres_m, 6).tolist(),
                "part_radii_m": np.round(self.part_radii_m, 6).tolist()}


def find_unobserved_joints(
    centroid_clouds_m: np.ndarray,
    centroid_joints_rad: np.ndarray,
    clouds_m: np.ndarray,
    cloud_joints_rad: np.ndarray,
    centroid_frames: tuple[np.ndarray, np.ndarray],
    cloud_frames: tuple[np.ndarray, np.ndarray],
    parents: np.ndarray,
    prismatic: np.ndarray,
    observed: np.ndarray,
    axes: np.ndarray,
    points_m: np.ndarray,
    cfg: ChainInitConfig = ChainInitConfig(),
    seed: int = 0,
) -> FoundJoints:
    """Look again for the joints a first estimate reported unobserved, in better frames.

    The first estimate's frames are only as good as its own axes: a degree off at the shoulder
    smears the hand over a centimetre or more, and a finger that slides a few centimetres on
    that hand is lost among the points no frame explains. Once training has refined the axes
    (to hundredths of a degree), the model's part poses give frames in which every observed
    part is static; in them the parts are explained again and the greedy growth of
    :func:`estimate_chain` is run for the unobserved joints that carry no observed one (the
    same tests: a joint whose undo gains nothing beyond chance stays unobserved).

    ``*_frames`` are per pose and joint the maps from world points to the home coordinates of
    the part right after that joint: rotations (n, dof, 3, 3) and translations (n, dof, 3) (the
    inverse of the part's pose; the rows of the joints looked for are not read). ``parents``,
    ``prismatic``, ``observed``, ``axes`` (dof, 3) and ``points_m`` (dof, 3) are the current tree.
    """
    Y = np.asarray(centroid_clouds_m, np.float64)
    X = np.asarray(clouds_m, np.float64)
    Qc = np.asarray(centroid_joints_rad, np.float64)
    Qs = np.asarray(cloud_joints_rad, np.float64)
    dof = Qc.shape[1]
    for name, (R, t), n in (("centroid_frames", centroid_frames, len(Y)), ("cloud_frames", cloud_frames, len(X))):
        if np.shape(R) != (n, dof, 3, 3) or np.shape(t) != (n, dof, 3):
            raise SelfModelError(f"{name} must be rotations ({n}, {dof}, 3, 3) and translations ({n}, {dof}, 3); "
                                 f"got {np.shape(R)} and {np.shape(t)}")
    est = _Estimator(Y, Qc, X, Qs, cfg, seed)
    found = est.grow_in_frames(cloud_frames, centroid_frames, parents, prismatic, observed, axes, points_m)
    ix = np.asarray(found, np.int64)
    return FoundJoints(tuple(int(j) for j in found), est.parents[ix].copy(), est.prismatic[ix].copy(), est.axes[ix].copy(),
                       est.points[ix].copy(), est.centres[ix + 1].copy(), est.radii[ix + 1].copy())


def chain_clouds(ds, idx: np.ndarray, cfg: ChainInitConfig = ChainInitConfig(), seed: int = 0):
    """The clouds the estimate reads from the poses ``idx`` of a :class:`selfmodel.Dataset`:
    (centroid clouds, their joints, search clouds, their joints), seeded subsets."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 23]))
    idx = np.asarray(idx)
    cidx = np.sort(rng.choice(idx, min(cfg.centroid_poses, len(idx)), replace=False))
    sidx = np.sort(rng.choice(idx, min(cfg.search_poses, len(idx)), replace=False))
    P = ds.points_per_pose
    cols = np.sort(rng.choice(P, min(cfg.points_per_pose, P), replace=False))
    ccols = np.sort(rng.choice(P, min(cfg.centroid_points_per_pose, P), replace=False))
    small = [ds.gather("points_m", cidx[s : s + 256], dtype=np.float32)[:, ccols] for s in range(0, len(cidx), 256)]
    clouds = ds.gather("points_m", sidx, dtype=np.float32)[:, cols]
    return np.concatenate(small), ds.joints_rad[cidx], clouds, ds.joints_rad[sidx]


def estimate_chain_from_dataset(ds, idx: np.ndarray, cfg: ChainInitConfig = ChainInitConfig(), seed: int = 0) -> ChainEstimate:
    """:func:`estimate_chain` on the poses ``idx`` of a :class:`selfmodel.Dataset`."""
    return estimate_chain(*chain_clouds(ds, idx, cfg, seed), cfg, seed=seed)
