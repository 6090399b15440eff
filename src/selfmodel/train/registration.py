"""Multi-view registration of the depth cameras from the robot's own clouds, before training.

Every pose of a dataset shows parts of the body to two or more cameras at once. Where camera
``c`` and camera ``d`` see the same surface in the same pose, a correct rig puts ``c``'s points on
``d``'s surface; a miscalibrated one leaves them a few millimetres off it, always the same way
for that pair. The corrections are those of :class:`~selfmodel.train.calibration.CameraCalibration`:
the true point of a point ``p`` seen by camera ``c`` is ``p + w_c x (p - s) + t_c``, a small
rotation vector ``w_c`` about the pivot ``s`` common to all cameras and a translation ``t_c``.

For each pose and each ordered pair of cameras ``(c, d)``, a sample of ``c``'s points is matched
to its nearest neighbour in ``d``'s cloud of the same pose (within ``match_radius_m``). ``d``'s
surface there is a small quadric height field fitted to the neighbour's ``normal_k`` nearest
points of ``d`` in ``d``'s view directions (:func:`_patch`: a depth camera's noise lies along its
rays, so neighbours chosen in space, or a PCA plane, would be biased by it; fitted along the ray,
the fit is not), and ``q`` and ``n`` are its point and normal across the ray from ``p``. The
corrected point must lie on the corrected surface::

    n . (p + w_c x (p - s) + t_c - q - w_d x (q - s) - t_d) = 0

which, for fixed matches and normals, is linear in the corrections. Matches are kept only where
the surface faces both cameras within ``max_grazing_deg``, where ``c``'s own local normal agrees
with ``d``'s (no match across a thin part to its other side) and where the neighbourhood is not
clearly curved beyond the fit. All poses and pairs make one least-squares problem for the
``6 C`` unknowns, solved with Huber weights and trimmed residuals (iteratively reweighted), with
the corrections held to a zero mean over the cameras: a common motion of the whole rig looks
like the robot standing elsewhere and cannot be seen. The points are then moved by the estimate
and matched again, a few times.

Only what a real rig has is used: the clouds, which camera saw each point and the nominal camera
positions of the dataset's rig (to orient normals and judge grazing views). The result starts the
learned :class:`~selfmodel.train.calibration.CameraCalibration`, which training then refines.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class RegistrationConfig:
    """How the cameras are registered to each other before training (fast preset, when the
    dataset records which camera saw each point and camera calibration is on)."""

    enabled: bool = True
    """Estimate the cameras' corrections from the clouds and start the learned calibration there
    (False: the learned calibration starts at zero)."""
    poses: int = 150
    """Training poses used (a seeded subset; 0: all of them)."""
    points_per_camera: int = 300
    """Points of each camera in each pose that are matched to the other cameras' clouds (a
    seeded sample, the same in every iteration)."""
    iterations: int = 4
    """Rounds of matching and solving (each matches the points moved by the last estimate)."""
    tolerance: float = 1e-5
    """Rounds stop early once no correction changes by more than this (radians and metres)."""
    first_radius_m: float = 0.015
    """Largest distance of a match in the first round, before any correction (metres)."""
    match_radius_m: float = 0.01
    """Largest distance of a match in the later rounds (metres)."""
    normal_k: int = 24
    """Neighbours (nearest in the camera's view directions) of the other camera's surface fit
    that a point is matched to (~24 for clouds ~3 mm apart; fewer for sparser clouds)."""
    depth_gate_m: float = 0.02
    """Neighbours farther than this in range from their median belong to another surface and
    are left out of a surface fit (metres)."""
    max_grazing_deg: float = 75.0
    """Matches whose surface is seen at more than this angle from its normal by either camera
    are dropped."""
    max_normal_angle_deg: float = 35.0
    """Matches whose two cameras' local normals differ by more than this are dropped."""
    max_flatness: float = 0.5
    """Matches whose neighbourhood the quadric does not fit are dropped: its residual variance
    over the neighbourhood's total variance at most this (edges, corners)."""
    huber: float = 1.345
    """Huber threshold, in robust standard deviations of the residuals (MAD)."""
    trim: float = 3.0
    """Residuals beyond this many robust standard deviations get no weight."""
    reweight_rounds: int = 3
    """Reweighted least-squares solves per round."""
    min_matches: int = 300
    """Fewest matches a camera must have with the others (over all poses) to be registered; a
    rig where one camera has fewer is not registered (the step is skipped and says why)."""
    max_rotation_deg: float = 3.0
    """An estimate rotating a camera by more than this is refused (the first-order model does
    not hold; the step is skipped and says why)."""
    max_translation_m: float = 0.03
    """An estimate moving a camera by more than this at the pivot is refused (metres)."""


@dataclass
class CameraRegistration:
    """The cameras' corrections estimated by :func:`register_clouds` (zero mean over the
    cameras, in the form :class:`~selfmodel.train.calibration.CameraCalibration` learns)."""

    rotation_rad: np.ndarray
    """(C, 3) rotation vectors about ``pivot_m``, radians."""
    translation_m: np.ndarray
    """(C, 3) translations, metres."""
    pivot_m: np.ndarray
    """(3,) the common pivot, world metres."""
    matches: np.ndarray
    """(C,) matches of each camera with the others that carry weight in the last solve."""
    residual_before_m: float
    """Robust standard deviation (MAD) of the point-to-surface residuals of the last round's
    matches with no correction (metres)."""
    residual_after_m: float
    """The same with the estimate applied (metres)."""
    rounds: int
    """Rounds of matching and solving run."""
    poses: int
    """Poses used."""
    seconds: float = 0.0
    """Wall time of the estimate (seconds)."""

    def to_record(self) -> list[dict]:
        """Per camera, as :meth:`CameraCalibration.to_record` writes it."""
        s = [float(v) for v in self.pivot_m]
        return [{"rotation_rad": [float(v) for v in w], "translation_m": [float(v) for v in t], "pivot_m": s}
                for w, t in zip(self.rotation_rad, self.translation_m)]

    def summary(self) -> dict:
        """What run.json records (``camera_registration``)."""
        return {"cameras": self.to_record(), "matches": [int(m) for m in self.matches],
                "residual_before_mm": round(self.residual_before_m * 1e3, 4),
                "residual_after_mm": round(self.residual_after_m * 1e3, 4),
                "rounds": int(self.rounds), "poses": int(self.poses), "seconds": round(self.seconds, 2)}


def _as_array(a, name: str, dtype) -> np.ndarray:
    if hasattr(a, "detach"):
        a = a.detach().cpu().numpy()
    try:
        return np.asarray(a, dtype=dtype)
    except (TypeError, ValueError) as e:
        raise SelfModelError(f"registration: {name} is not numeric: {e}") from None


def _patch(view: "_View", j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The surface of a camera's cloud around its points ``j``, as a quadric height field over
    the directions across the ray: origin (M, 3) (the neighbours' centroid), frame (M, 3, 3)
    (rows e1, e2 across the ray and r along it, towards the camera), coefficients (M, 6) of
    ``h = c0 + a u + b v + A u^2 + B u v + D v^2`` and flatness (residual over total variance).

    A depth camera's noise lies along its rays. So the neighbours are the ``normal_k`` nearest
    in the camera's view directions (not in space, which would prefer those displaced like the
    point itself), within ``depth_gate_m`` of their median range (one surface, not the one
    behind), and the surface is fitted as the range along the ray over the two directions
    across it, by least squares whose only noisy variable is the fitted one: unbiased where a
    PCA normal would tilt towards the ray; the quadratic terms follow the curvature of the
    patch, which a plane through the centroid would cut."""
    _, nb = view.dir_tree.query(view.dirs[j], k=view.k)
    X = view.P[nb]  # (M, k, 3)
    rg = view.range[nb]
    m = (np.abs(rg - np.median(rg, axis=1, keepdims=True)) <= view.gate).astype(np.float64)
    cnt = np.maximum(m.sum(1), 1.0)
    c = (X * m[..., None]).sum(1) / cnt[:, None]
    X = X - c[:, None]
    r = view.eye - c
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    a = np.where(np.abs(r[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = _cross(r, a)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = _cross(r, e1)
    frame = np.stack([e1, e2, r], axis=1)
    Y = np.matmul(X, frame.transpose(0, 2, 1))  # (M, k, 3): across, across, along the ray
    u, v, z = Y[..., 0], Y[..., 1], Y[..., 2]
    F = np.stack([m, u * m, v * m, u * u * m, u * v * m, v * v * m], axis=-1)  # (M, k, 6)
    Ft = F.transpose(0, 2, 1)
    FtF = np.matmul(Ft, F)
    scale = np.maximum(FtF.trace(axis1=1, axis2=2), 1e-30)
    FtF += (1e-9 * scale)[:, None, None] * np.eye(6)
    zm = (z * m)[..., None]
    coef = np.linalg.solve(FtF, np.matmul(Ft, zm))
    res = ((zm - np.matmul(F, coef)) ** 2).sum((1, 2))
    tot = ((Y * Y).sum(-1) * m).sum(1)
    flat = np.where(cnt >= 8, res / np.maximum(tot, 1e-30), np.inf)
    return c, frame, coef[..., 0], flat


def _on_patch(c: np.ndarray, frame: np.ndarray, coef: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The point of each patch across the ray from ``x`` (M, 3), and the patch's unit normal
    there (towards the camera)."""
    d = x - c
    u, v = np.sum(d * frame[:, 0], 1), np.sum(d * frame[:, 1], 1)
    c0, a, b, A, B, D = coef.T
    h = c0 + a * u + b * v + A * u * u + B * u * v + D * v * v
    hu, hv = a + 2 * A * u + B * v, b + B * u + 2 * D * v
    q = c + u[:, None] * frame[:, 0] + v[:, None] * frame[:, 1] + h[:, None] * frame[:, 2]
    n = frame[:, 2] - hu[:, None] * frame[:, 0] - hv[:, None] * frame[:, 1]
    return q, n / np.linalg.norm(n, axis=1, keepdims=True)


class _View:
    """One camera's cloud in one pose: its points, trees over them (in space and in the camera's
    view directions), the surface fits made so far and the sample of its points matched to the
    other cameras."""

    def __init__(self, P: np.ndarray, eye: np.ndarray, cfg: RegistrationConfig, rng: np.random.Generator):
        from scipy.spatial import cKDTree

        self.P, self.eye = P, eye
        self.tree = cKDTree(P)
        ray = P - eye
        self.range = np.linalg.norm(ray, axis=1)
        self.dirs = ray / np.maximum(self.range, 1e-12)[:, None]
        self.dir_tree = cKDTree(self.dirs)
        self.gate = cfg.depth_gate_m
        self.k = min(cfg.normal_k, len(P))
        self.center = np.full((len(P), 3), np.nan)
        self.frame = np.full((len(P), 3, 3), np.nan)
        self.coef = np.full((len(P), 6), np.nan)
        self.flat = np.full(len(P), np.nan)
        q = rng.choice(len(P), min(cfg.points_per_camera, len(P)), replace=False)
        self.q = q
        self.q_normal = self.surface(q, P[q])[1]

    def surface(self, j: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The surface near this cloud's points ``j``, across the ray from the points ``x``
        (this camera's uncorrected frame): point, normal (towards the camera), flatness."""
        new = np.unique(j[np.isnan(self.flat[j])])
        if len(new):
            self.center[new], self.frame[new], self.coef[new], self.flat[new] = _patch(self, new)
        q, n = _on_patch(self.center[j], self.frame[j], self.coef[j], x)
        return q, n, self.flat[j]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (M, 3) arrays (or a (3,) and an (M, 3))."""
    a, b = np.broadcast_arrays(a, b)
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _cross_rows(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Rows [x cross n, n] (M, 6): n . (w x x + t) = row . (w, t)."""
    return np.concatenate([_cross(x, n), n], axis=1)


def _solve(rows: tuple, C: int, x0: np.ndarray, cfg: RegistrationConfig) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust zero-mean least squares over the matches ``rows`` = (c (M,), d (M,), A (M, 6),
    B (M, 6), r0 (M,)): residual r = r0 + A x_c - B x_d. Returns the solution (C, 6), the
    weight-carrying matches per camera and the robust sigma of the residuals at the solution."""
    cc, dd, A, B, r0 = rows
    key = cc * C + dd
    groups = [(int(k) // C, int(k) % C, np.flatnonzero(key == k)) for k in np.unique(key)]
    x = x0.copy()
    used = np.zeros(C, int)
    G = np.tile(np.eye(6), (1, C))  # sum over cameras
    for _ in range(max(1, cfg.reweight_rounds)):
        r = r0 + np.sum(A * x[cc], 1) - np.sum(B * x[dd], 1)
        sigma = max(_robust_sigma(r), 1e-6)
        a = np.abs(r)
        wt = np.where(a <= cfg.huber * sigma, 1.0, cfg.huber * sigma / np.maximum(a, 1e-12))
        wt[a > cfg.trim * sigma] = 0.0
        H = np.zeros((6 * C, 6 * C))
        g = np.zeros(6 * C)
        for c, d, idx in groups:
            Ai, Bi, wi = A[idx], B[idx], wt[idx]
            Aw, Bw = Ai * wi[:, None], Bi * wi[:, None]
            sc, sd = slice(6 * c, 6 * c + 6), slice(6 * d, 6 * d + 6)
            H[sc, sc] += Aw.T @ Ai
            H[sd, sd] += Bw.T @ Bi
            H[sc, sd] -= Aw.T @ Bi
            H[sd, sc] -= Bw.T @ Ai
            g[sc] += Aw.T @ r0[idx]
            g[sd] -= Bw.T @ r0[idx]
        used = np.bincount(cc, wt > 0, C).astype(int) + np.bincount(dd, wt > 0, C).astype(int)
        lam = max(np.trace(H) / (6 * C), 1e-12)
        try:
            x = np.linalg.solve(H + lam * G.T @ G, -g).reshape(C, 6)
        except np.linalg.LinAlgError:
            raise SelfModelError("registration: the cameras' overlap does not determine their corrections") from None
        x -= x.mean(0)
    r = r0 + np.sum(A * x[cc], 1) - np.sum(B * x[dd], 1)
    return x, used, _robust_sigma(r)


def _robust_sigma(r: np.ndarray) -> float:
    """1.4826 x the median absolute deviation."""
    return 1.4826 * float(np.median(np.abs(r - np.median(r)))) if len(r) else float("nan")


def register_clouds(points_m, cameras, camera_positions_m, pivot_m, cfg: RegistrationConfig = RegistrationConfig(),
                    seed: int = 0) -> CameraRegistration:
    """Estimate each camera's correction from clouds of the same body seen by several cameras.

    ``points_m`` (P, N, 3) world points of P poses (numpy or torch), ``cameras`` (P, N) the index
    of the camera that saw each point (negative: unknown, not used), ``camera_positions_m``
    (C, 3) the nominal optical centres, ``pivot_m`` (3,) the common pivot of the corrections.
    Raises :class:`SelfModelError` on malformed input, fewer than two cameras, too little
    overlap between them, or an estimate beyond the first-order model's range."""
    t0 = time.perf_counter()
    P = _as_array(points_m, "points_m", np.float64)
    cam = _as_array(cameras, "cameras", np.float64)
    eyes = _as_array(camera_positions_m, "camera_positions_m", np.float64)
    s = _as_array(pivot_m, "pivot_m", np.float64).reshape(-1)
    if P.ndim != 3 or P.shape[2] != 3 or cam.shape != P.shape[:2]:
        raise SelfModelError(f"registration: points must be (poses, N, 3) with cameras (poses, N); got {P.shape} and {cam.shape}")
    if eyes.ndim != 2 or eyes.shape[1] != 3 or s.shape != (3,):
        raise SelfModelError(f"registration: camera positions must be (C, 3) and the pivot a 3-vector; "
                             f"got {eyes.shape} and {s.shape}")
    if not (np.all(np.isfinite(P)) and np.all(np.isfinite(cam)) and np.all(np.isfinite(eyes)) and np.all(np.isfinite(s))):
        raise SelfModelError("registration: points, camera ids, camera positions and pivot must be finite")
    if np.any(cam != np.round(cam)):
        raise SelfModelError("registration: camera ids must be integers")
    cam = cam.astype(np.int64)
    C = len(eyes)
    if C < 2:
        raise SelfModelError(f"registration needs at least two cameras; the rig has {C}")
    if cam.size and cam.max() >= C:
        raise SelfModelError(f"registration: a point names camera {int(cam.max())} but the rig has {C} cameras")
    if (cfg.iterations < 1 or cfg.points_per_camera < 1 or cfg.normal_k < 8 or cfg.match_radius_m <= 0
            or cfg.first_radius_m <= 0 or cfg.depth_gate_m <= 0 or cfg.min_matches < 1):
        raise SelfModelError("registration settings: iterations >= 1, points_per_camera >= 1, normal_k >= 8, "
                             "radii and depth gate > 0, min_matches >= 1")

    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 53]))
    poses = []  # per pose: its views, and the samples of all its cameras stacked
    for i in range(len(P)):
        vi = {}
        for c in range(C):
            mine = cam[i] == c
            if mine.sum() >= cfg.normal_k:
                vi[c] = _View(P[i][mine], eyes[c], cfg, rng)
        if len(vi) < 2:
            continue
        sp = np.concatenate([v.P[v.q] for v in vi.values()])
        sc = np.concatenate([np.full(len(v.q), c) for c, v in vi.items()])
        sn = np.concatenate([v.q_normal for v in vi.values()])
        poses.append((vi, sp, sc, sn, {d: sc != d for d in vi}))
    cos_graze = np.cos(np.radians(cfg.max_grazing_deg))
    cos_normal = np.cos(np.radians(cfg.max_normal_angle_deg))
    x = np.zeros((C, 6))  # (w, t) per camera
    rows = None
    used = np.zeros(C, int)
    sigma_after = np.nan
    rounds = 0
    for it in range(cfg.iterations):
        radius = cfg.first_radius_m if it == 0 else cfg.match_radius_m
        w, t = x[:, :3], x[:, 3:]
        found: list = []
        for vi, sp, sc, sn, cand in poses:
            corrected = sp + _cross(w[sc], sp - s) + t[sc]
            for d, vd in vi.items():
                # later rounds look again only at the samples that had a match in the first
                sel = np.flatnonzero(cand[d])
                if len(sel) == 0:
                    continue
                pc = corrected[sel]
                into_d = pc - (_cross(w[d], pc - s) + t[d])  # into d's uncorrected frame
                dist, j = vd.tree.query(into_d, distance_upper_bound=radius)
                ok = np.isfinite(dist)
                if it == 0:
                    cand[d][sel[~ok]] = False
                if not ok.any():
                    continue
                q, n, flat = vd.surface(j[ok], into_d[ok])
                k = sel[ok]
                found.append((sc[k], np.full(len(k), d), sp[k], sn[k], q, n, flat))
        if not found:
            raise SelfModelError(f"registration: no two cameras see the same surface in any of the {len(P)} poses")
        cc, dd, pp, nc, q, n, flat = (np.concatenate(a) for a in zip(*found))
        ray_c = eyes[cc] - pp
        ray_c /= np.linalg.norm(ray_c, axis=1, keepdims=True)
        ray_d = eyes[dd] - q
        ray_d /= np.linalg.norm(ray_d, axis=1, keepdims=True)
        good = ((flat <= cfg.max_flatness) & (np.sum(n * ray_c, 1) >= cos_graze)
                & (np.sum(n * ray_d, 1) >= cos_graze) & (np.sum(n * nc, 1) >= cos_normal))
        cc, dd, pp, q, n = cc[good], dd[good], pp[good], q[good], n[good]
        rows = (cc, dd, _cross_rows(pp - s, n), _cross_rows(q - s, n), np.sum(n * (pp - q), 1))
        counts = np.bincount(cc, minlength=C) + np.bincount(dd, minlength=C)
        if counts.min() < cfg.min_matches:
            worst = int(np.argmin(counts))
            raise SelfModelError(
                f"registration: camera {worst} shares too little surface with the other cameras "
                f"({int(counts[worst])} matches over {len(P)} poses; at least {cfg.min_matches} needed)")
        x_new, used, sigma_after = _solve(rows, C, x, cfg)
        rounds = it + 1
        step = np.abs(x_new - x)
        x = x_new
        if step.max() < cfg.tolerance:
            break
    r0 = rows[4]
    sigma_before = _robust_sigma(r0)
    w, t = x[:, :3], x[:, 3:]
    rot_deg, shift_m = np.degrees(np.linalg.norm(w, axis=1)).max(), np.linalg.norm(t, axis=1).max()
    if not (rot_deg <= cfg.max_rotation_deg and shift_m <= cfg.max_translation_m):
        raise SelfModelError(
            f"registration: the estimate ({rot_deg:.2f} deg, {shift_m * 1e3:.1f} mm) is beyond the small errors it can correct "
            f"({cfg.max_rotation_deg} deg, {cfg.max_translation_m * 1e3:.0f} mm); check the rig's extrinsics")
    return CameraRegistration(w.copy(), t.copy(), s.copy(), used, sigma_before, sigma_after, rounds, len(P),
                              time.perf_counter() - t0)


def register_dataset(ds, indices, pivot_m, cfg: RegistrationConfig = RegistrationConfig(), seed: int = 0) -> CameraRegistration:
    """:func:`register_clouds` on poses of a dataset (a seeded subset of ``indices`` of at most
    ``cfg.poses``), with the nominal camera positions of its rig. Raises
    :class:`SelfModelError` when the dataset does not record which camera saw each point, names no
    rig, or the registration cannot be made."""
    from ..collect.rig import RigConfig

    t0 = time.perf_counter()
    if not ds.has_camera_ids:
        raise SelfModelError(f"registration: dataset {ds.path} does not record which camera saw each point")
    rig = ds.manifest.get("rig")
    if not isinstance(rig, dict) or not rig.get("cameras"):
        raise SelfModelError(f"registration: dataset {ds.path} names no camera rig")
    cams = RigConfig.from_dict(rig).cameras
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    if len(idx) == 0:
        raise SelfModelError("registration: no poses to register the cameras with")
    if cfg.poses and len(idx) > cfg.poses:
        pick = np.random.default_rng(np.random.SeedSequence([int(seed), 59])).choice(len(idx), cfg.poses, replace=False)
        idx = idx[np.sort(pick)]
    P = ds.gather("points_m", idx)
    Cid = ds.gather("camera", idx)
    eyes = np.array([c.position_m for c in cams], float)
    reg = register_clouds(P, Cid, eyes, pivot_m, cfg, seed)
    reg.seconds = time.perf_counter() - t0
    return reg


def start_calibration(calib, ds, indices, norm, cfg: RegistrationConfig = RegistrationConfig(), seed: int = 0) -> dict:
    """Register the cameras on poses ``indices`` of ``ds`` and start the learned calibration
    ``calib`` (a :class:`~selfmodel.train.calibration.CameraCalibration`, network units, about its
    own pivot) at the estimate; returns what run.json records (``camera_registration``). Where the
    cameras cannot be registered, ``calib`` is left as it was and the record says why
    (``skipped``)."""
    import torch

    t0 = time.perf_counter()
    pivot_m = norm.points_to_world(calib.pivot.detach().cpu().double().numpy())
    try:
        if calib.cameras < 2:
            raise SelfModelError(f"registration needs at least two cameras; the calibration has {calib.cameras}")
        reg = register_dataset(ds, indices, pivot_m, cfg, seed)
        if reg.rotation_rad.shape[0] != calib.cameras:
            raise SelfModelError(f"registration estimated {reg.rotation_rad.shape[0]} cameras; "
                                 f"the calibration has {calib.cameras}")
    except SelfModelError as e:
        return {"skipped": str(e), "seconds": round(time.perf_counter() - t0, 2)}
    with torch.no_grad():
        calib.rot.copy_(torch.as_tensor(reg.rotation_rad, dtype=calib.rot.dtype))
        calib.trans.copy_(torch.as_tensor(norm.distance_to_net(reg.translation_m), dtype=calib.trans.dtype))
    return reg.summary()


__all__ = ["CameraRegistration", "RegistrationConfig", "register_clouds", "register_dataset", "start_calibration"]
