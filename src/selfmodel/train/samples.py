"""Training targets from observed clouds only: signed distances to the observed surface.

For each pose, query points are drawn near the cloud (cloud points pushed along their
normals by a random signed offset) and uniformly in the scene bounds, and each gets a
target: the signed distance to the observed surface, estimated from the nearest observed
point ``p`` with normal ``n``: within ``plane_radius_m`` of ``p`` the point-to-plane distance
``n . (x - p)`` (accurate where the cloud is locally flat, exact on the cloud; the median of it
over the ``target_k`` nearest points, see below), farther away ``sign(n . (x - p)) * |x - p|``. The cloud points themselves are targets of 0. No true
geometry is read: only the dataset's points and normals, and the cameras' nominal poses.

**What the cameras saw through.** A pose's cloud only shows the surfaces some camera saw; a
target "distance to the cloud" is wrong near surfaces that no camera saw (faces between links,
under a turret): there the nearest observed point is far, and its normal gives an arbitrary
sign. When the rig's cameras are known, every sample is tested against each camera's depth
(the cloud splatted into a coarse z-buffer, dilated by a pixel so that small holes do not
count): a sample in front of the observed depth by more than ``free_margin_m`` in some camera
lies on a ray that camera saw through, so it is outside the body (its target is made
positive). A sample that no camera saw through and that lies farther than ``unseen_band_m``
from the cloud is *unknown*: what is known there is that the body's surface is no farther than
the nearest observed point, and (less surely) on which side of that point's surface the sample
lies, so the loss asks only that the SDF lie between 0 and the target (``[min(0, t), max(0, t)]``)
instead of equal to it. Each
part's network is shared by all poses, in the part's own frame, so a side that one pose hides
is learned from the poses that show it.

**Noisy depth.** A real depth camera's error lies along its rays and grows with distance (a
D435 at 1.4 m: ~4 mm), as large as an arm's links are thin. Then the nearest observed point of
a query is the one displaced most towards it, one noisy point's plane gives a wrong sign to a
third of the targets 2-5 mm from the surface, and the targets' slope across the surface is a
quarter of the true one: the belief comes out flat near its surface and fat (measured on wx200
data of ``collect --noise``: the belief's SDF slope along the true normal 0.08, its volume
outside the truth 11% of the true volume and inside it 9%). So each camera's points are first
moved along their rays onto the local surface fitted to that camera's own points
(``denoise``, :func:`denoise_along_rays`; normals from the same fits with ``fit_normals``), and
a target is the median over the planes of the ``target_k`` nearest points. Measured on the same
data (fast preset, 2,500 steps, one core, 6 test poses, against the true mesh): IoU 0.835 ->
0.914, Chamfer-L1 (128^3) 2.98 -> 2.90 mm, SDF error within 1 cm 3.8 -> 2.8 mm, 1-5 cm 8.4 ->
6.0 mm, the volume outside / inside the truth 11% / 9% -> 5.6% / 3.5%; clean data unchanged
(IoU 0.950 -> 0.948, Chamfer-L1 2.51 -> 2.56 mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SelfModelError


@dataclass(frozen=True)
class SampleConfig:
    """How many training points per pose, and where."""

    surface: int = 1024
    """Cloud points per pose (target 0)."""
    near: int = 2048
    """Points near the cloud per pose."""
    near_sigma_m: tuple[float, ...] = (0.002, 0.01, 0.03, 0.06)
    """Standard deviations of the signed offsets along the normal (equal shares)."""
    uniform: int = 1536
    """Points uniform in the scene bounds per pose."""
    plane_radius_m: float = 0.004
    """Within this distance of the nearest observed point, use the point-to-plane distance."""
    free_space: bool = True
    """Label samples by what the cameras saw through (needs the rig's cameras; see above)."""
    free_margin_m: float | None = None
    """A sample this far in front of a camera's observed depth is on a ray it saw through. None:
    tied to the depth noise (:func:`free_margin`): ``free_margin_noise`` times the noise that the
    fits of ``denoise`` find on a few training poses, at least ``free_margin_min_m``; 15 mm where
    the noise cannot be estimated (no record of the camera of each point)."""
    free_margin_noise: float = 3.0
    """With ``free_margin_m`` None: the margin in multiples of the estimated depth noise."""
    free_margin_min_m: float = 0.006
    """With ``free_margin_m`` None: the smallest margin (the fits find 0.4-2.3 mm on clean
    simulated clouds, where the spread is the fits' own, not noise)."""
    unseen_band_m: float = 0.01
    """Samples that no camera saw through and farther than this from the cloud are unknown."""
    zbuffer_width: int = 320
    """Width (pixels) of the coarse z-buffers of the visibility test (each dilated by a pixel:
    a coarser one hides more of the free space near the body; see :func:`free_margin`)."""
    denoise: bool = True
    """Before any target is made, move each cloud point along the ray of the camera that saw
    it onto the surface its ``denoise_k`` nearest points of the same camera outline (see
    :func:`denoise_along_rays`). Needs the rig's cameras and the camera of every point;
    without them the cloud is used as stored."""
    denoise_min_noise_m: float = 0.003
    """Denoise only when the depth noise that the fits find on a few training poses (the median
    over the poses of the largest camera's) is at least this (metres); otherwise the cloud is
    used as stored, and the fits' cost (about 0.15 s a pose) is saved. 0: always. The fits' spread
    is not all noise: on the clean clouds of the built-in wx200 and a1 it is 0.1-2.3 mm (the
    quadratics miss edges and small curved links), against 4.1-4.5 mm on wx200 with the D435-like
    noise at 1.4 m; below the threshold the moves would reshape edges more than they remove noise."""
    denoise_k: int = 64
    """Neighbours (of the same camera) of each point's local fit."""
    denoise_clip: float = 3.0
    """A point moves at most this many times the noise level estimated from the fits' residuals
    (per camera and pose), so that a clean cloud stays as it is."""
    target_k: int = 8
    """Nearest cloud points whose point-to-plane distances give a sample's target (their median;
    see :func:`signed_distance_to_cloud`); 1: the nearest point's alone."""
    fit_normals: bool = True
    """With denoising: replace the stored normals by those of the local fits, turned towards
    the camera that saw each point."""

    def __post_init__(self):
        if self.denoise_k < 6 or not self.denoise_clip > 0 or self.target_k < 1:
            raise SelfModelError(f"sample settings: denoise_k >= 6, denoise_clip > 0 and target_k >= 1; got "
                                 f"{self.denoise_k}, {self.denoise_clip}, {self.target_k}")
        for name in ("free_margin_noise", "free_margin_min_m") + (("free_margin_m",) if self.free_margin_m is not None else ()):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0 and np.isfinite(v)):
                raise SelfModelError(f"sample setting {name} must be a finite number >= 0; got {v!r}")
        if isinstance(self.zbuffer_width, bool) or not isinstance(self.zbuffer_width, (int, np.integer)) or self.zbuffer_width < 8:
            raise SelfModelError(f"sample setting zbuffer_width must be an integer >= 8; got {self.zbuffer_width!r}")


#: The free-space margin where the depth noise is unknown (see :attr:`SampleConfig.free_margin_m`).
FALLBACK_FREE_MARGIN_M = 0.015


def free_margin(cfg: SampleConfig, noise_m: float | None) -> float:
    """The margin (metres) in front of a camera's observed depth beyond which a sample counts as
    seen through: ``cfg.free_margin_m`` if set, else ``cfg.free_margin_noise`` times the
    estimated depth noise ``noise_m``, at least ``cfg.free_margin_min_m`` (without an estimate:
    :data:`FALLBACK_FREE_MARGIN_M`).

    Why tied to the noise: the margin guards against a sample inside the body that looks in
    front of the observed depth only because that depth was measured short. With a fixed 15 mm
    and 160-pixel z-buffers, 77-96% of the outside samples 1-2 cm from the true surface were
    *unknown* on clean clouds (wx200, panda_hand), so the training asked only ``0 <= sdf <= t``
    there and the belief fell short of the distance (the panda's p90 shortfall 3.9 mm at 1 cm).
    Measured against the exact oracle (8 poses, 8,000 samples each, half near the cloud): on
    clean wx200 clouds, 6 mm and 320 pixels see through 96% of the samples 1-2 cm outside (15 mm
    and 160 pixels: 12%), and no sample inside the body is seen through either way; on D435-like noisy wx200 clouds (noise 4.0-4.5 mm, calibration errors not corrected),
    15 mm and 320 pixels see through 40% (160 pixels: 3%) and 9 of 35,193 samples seen through
    lie inside the body. Trained with 6 mm and 320 pixels against 15 mm and 160 (fast preset, 7
    min side by side on one core each, 8 test poses): the SDF error 1-5 cm from the body 5.9 ->
    5.3 mm on the panda_hand and 1.68 -> 1.43 mm on the wx200, the p90 of the shortfall 1-2 cm
    outside 5.8 -> 3.3 mm and 3.3 -> 1.6 mm, IoU 0.959 -> 0.966 and 0.964 -> 0.970; the |SDF| on
    the true surface 2.40 -> 2.49 mm and 0.79 -> 0.74 mm."""
    if cfg.free_margin_m is not None:
        return float(cfg.free_margin_m)
    if noise_m is None or not np.isfinite(noise_m):
        return FALLBACK_FREE_MARGIN_M
    return float(max(cfg.free_margin_min_m, cfg.free_margin_noise * noise_m))


#: Sample kinds: a signed target (regressed near the surface, a hinge far away), or an
#: interval only (the SDF between 0 and the target, where no camera saw).
KIND_TARGET, KIND_BOUND = 0, 1


class _ZBuffers:
    """The cloud of one pose splatted into a coarse depth image per camera (OpenCV axes)."""

    def __init__(self, cloud_m: np.ndarray, cameras, width: int, T_world_cameras: np.ndarray | None = None):
        """``T_world_cameras`` (C, 4, 4): the cameras' poses, if not their nominal ones (e.g.
        :func:`corrected_camera_poses` for a cloud moved by the cameras' corrections)."""
        from scipy.ndimage import minimum_filter

        self.cams = []
        for j, cam in enumerate(cameras):
            scale = min(1.0, width / cam.width)
            w, h = max(int(round(cam.width * scale)), 1), max(int(round(cam.height * scale)), 1)
            T = cam.T_world_camera() if T_world_cameras is None else np.asarray(T_world_cameras[j], np.float64)
            R, c = T[:3, :3], T[:3, 3]
            cx, cy = cam.principal_point
            K = (cam.fx * scale, cam.fy * scale, cx * scale, cy * scale)
            u, v, z = self._project(cloud_m, R, c, K)
            ok = (z > cam.near_m) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            zb = np.full(h * w, np.inf)
            np.minimum.at(zb, v[ok] * w + u[ok], z[ok])
            zb = minimum_filter(zb.reshape(h, w), size=3, mode="nearest")
            self.cams.append((R, c, K, w, h, cam.near_m, zb))

    @staticmethod
    def _project(x, R, c, K):
        p = (x - c) @ R  # world -> camera: R^T (x - c)
        z = p[:, 2]
        zs = np.where(z > 1e-9, z, 1e-9)
        u = np.floor(K[0] * p[:, 0] / zs + K[2]).astype(np.int64)
        v = np.floor(K[1] * p[:, 1] / zs + K[3]).astype(np.int64)
        return u, v, z

    def seen_through(self, x_m: np.ndarray, margin_m: float) -> np.ndarray:
        """(M,) bool: some camera saw through the point (it lies in front of the observed depth)."""
        free = np.zeros(len(x_m), bool)
        for R, c, K, w, h, near, zb in self.cams:
            u, v, z = self._project(x_m, R, c, K)
            ok = (z > near) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            i = np.flatnonzero(ok)
            free[i] |= z[i] < zb[v[i], u[i]] - margin_m
        return free


def denoise_along_rays(cloud_m: np.ndarray, camera_of_point: np.ndarray, T_world_cameras: np.ndarray, k: int = 64,
                       clip: float = 3.0, passes: int = 2, depth_weight: float = 0.25, stride: int = 4):
    """The cloud (N, 3) with each point moved along its camera's ray onto the surface that the
    nearby points seen by the same camera outline, that surface's unit normals (N, 3) turned
    towards the camera, and the noise level (C,) of each camera along its rays, metres.

    A depth camera's error lies along its rays: the pixel is exact, the depth is noisy. So the
    depth of each camera's points is regressed on their image coordinates by local quadratics
    (least squares is unbiased when only the regressed variable is noisy; a plane or quadric
    fitted in 3-D is not, and a plane also shrinks every convex part), and each point takes the
    fitted depth at its own pixel. Mixing cameras would not do: their noise and their residual
    calibration errors differ. The quadratics are fitted at every ``stride``-th point of a
    camera (an anchor) to its ``k`` nearest points, chosen by pixel and, weighted by
    ``depth_weight``, by depth (chosen by their noisy depth alone, a point's neighbours would
    share its error); each point takes its nearest anchor's fit. The noise level of a camera is
    the robust spread (1.4826 x median absolute value) of the moves of its points; a second pass
    refits without the neighbours whose depth is more than ``clip`` times it off the first fit
    (another surface behind a depth edge, an outlier), and no point moves farther than ``clip``
    times it, so that a clean cloud, whose moves are all near zero, stays put.
    ``T_world_cameras`` (C, 4, 4): camera-to-world, OpenCV axes. Cameras with fewer than ``k``
    points keep theirs (and their normals are NaN, for the caller to replace)."""
    from scipy.spatial import cKDTree

    P = np.asarray(cloud_m, np.float64)
    cam = np.asarray(camera_of_point).astype(np.int64)
    out, nrm = P.copy(), np.full_like(P, np.nan)
    sigma = np.zeros(len(T_world_cameras))
    for c, T in enumerate(np.asarray(T_world_cameras, np.float64)):
        sel = np.flatnonzero(cam == c)
        if len(sel) < max(k, 6):
            continue
        pc = (P[sel] - T[:3, 3]) @ T[:3, :3]  # camera frame
        z = np.maximum(pc[:, 2], 1e-9)
        ray = np.c_[pc[:, :2] / z[:, None], np.ones(len(z))]  # (a, b, 1): the pixel's ray, exact
        key = np.c_[ray[:, :2] * np.median(z), depth_weight * z]
        tree = cKDTree(key)
        anc = np.arange(0, len(z), max(int(stride), 1))
        _, nb = tree.query(key[anc], k=k)
        z0 = z[anc]

        def design(idx, a):  # (m, j, 6) monomials of the lateral offsets of points idx from anchors a
            d = (ray[idx, :2] - ray[anc[a], None, :2]) * z0[a, None, None]
            u, v = d[..., 0], d[..., 1]
            return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)

        A, zn = design(nb, np.arange(len(anc))), z[nb]
        w = np.ones_like(zn)
        _, own = cKDTree(key[anc]).query(key)  # each point's anchor
        Ap = design(np.arange(len(z))[:, None], own)[:, 0]  # (n, 6)
        for it in range(passes):
            Aw = np.swapaxes(A * w[..., None], 1, 2)  # (m, 6, k)
            beta = np.linalg.solve(Aw @ A + 1e-12 * np.eye(6), Aw @ zn[..., None])[..., 0]
            move = np.sum(Ap * beta[own], axis=1) - z
            s = 1.4826 * float(np.median(np.abs(move)))
            if it + 1 < passes:
                w = (np.abs(zn - (A @ beta[..., None])[..., 0]) <= clip * max(s, 1e-6)).astype(np.float64)
        sigma[c] = s * float(np.median(np.linalg.norm(ray, axis=1)))
        z_new = z + np.clip(move, -clip * s, clip * s)
        # tangents of X(u, v) = Z(u, v) (a0 + u / z0, b0 + v / z0, 1) at the point's pixel
        bo, u, v = beta[own], Ap[:, 1], Ap[:, 2]
        zu = bo[:, 1] + 2 * bo[:, 3] * u + bo[:, 4] * v
        zv = bo[:, 2] + bo[:, 4] * u + 2 * bo[:, 5] * v
        f = (z_new / z0[own])[:, None]
        tu = zu[:, None] * ray + f * np.array([1.0, 0.0, 0.0])
        tv = zv[:, None] * ray + f * np.array([0.0, 1.0, 0.0])
        n = np.cross(tu, tv)
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        n[np.sum(n * ray, axis=1) > 0] *= -1  # towards the camera
        out[sel] = (z_new[:, None] * ray) @ T[:3, :3].T + T[:3, 3]
        nrm[sel] = n @ T[:3, :3].T
    return out, nrm, sigma


def corrected_cloud(cloud_m: np.ndarray, normals: np.ndarray, camera_of_point: np.ndarray, corrections):
    """The cloud (N, 3) and normals (N, 3) with each camera's points moved by its correction:
    ``corrections`` = (rotation vectors (C, 3) rad, translations (C, 3) m, pivot (3,) m), to
    first order ``p + w x (p - s) + t`` as :class:`~selfmodel.train.calibration.CameraCalibration`
    moves them (e.g. the registration's estimate, :class:`~selfmodel.train.registration.CameraRegistration`)."""
    w, t, s = (np.asarray(a, np.float64) for a in corrections)
    c = np.asarray(camera_of_point).astype(np.int64)
    wc = w[c]
    p = cloud_m + np.cross(wc, cloud_m - s) + t[c]
    n = normals + np.cross(wc, normals)
    return p, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def corrected_camera_poses(T_world_cameras: np.ndarray, corrections) -> np.ndarray:
    """The cameras' poses (C, 4, 4) in the frame of the corrected cloud (:func:`corrected_cloud`):
    each camera moved by its own correction, its centre ``c + w x (c - s) + t`` and its axes
    rotated by ``w``. A cloud moved by the corrections is seen through from there, so the
    free-space test must project it through these poses, not the nominal ones."""
    from scipy.spatial.transform import Rotation

    w, t, s = (np.asarray(a, np.float64) for a in corrections)
    T = np.array(T_world_cameras, np.float64, copy=True)
    if len(T) != len(w):
        raise ValueError(f"{len(T)} cameras but {len(w)} corrections")
    c = T[:, :3, 3]
    T[:, :3, 3] = c + np.cross(w, c - s) + t
    T[:, :3, :3] = Rotation.from_rotvec(w).as_matrix() @ T[:, :3, :3]
    return T


def signed_distance_to_cloud(x_m: np.ndarray, cloud_m: np.ndarray, normals: np.ndarray, plane_radius_m: float, tree=None,
                             k: int = 1):
    """Estimated signed distance (M,) from points (M, 3) to the surface seen as a cloud.

    ``k`` > 1: within ``plane_radius_m`` the median of the point-to-plane distances to the ``k``
    nearest points (the sign beyond it also theirs): the nearest of many noisy points is the one
    displaced most towards the query, so that one point's plane places the surface too near."""
    from scipy.spatial import cKDTree

    tree = cKDTree(cloud_m) if tree is None else tree
    if k <= 1:
        d, i = tree.query(x_m)
        diff = x_m - cloud_m[i]
        plane = np.sum(diff * normals[i], axis=1)
        return np.where(d <= plane_radius_m, plane, np.sign(plane) * d)
    d, i = tree.query(x_m, k=k)
    plane = np.median(np.einsum("mkd,mkd->mk", x_m[:, None] - cloud_m[i], normals[i]), axis=1)
    return np.where(d[:, 0] <= plane_radius_m, plane, np.sign(plane) * d[:, 0])


def pose_samples(cloud_m: np.ndarray, normals: np.ndarray, bounds_min_m, bounds_max_m, cfg: SampleConfig,
                 rng: np.random.Generator, cameras=None, camera_of_point: np.ndarray | None = None,
                 corrections=None):
    """Query points (S, 3) in world metres, their targets (S,), their kinds (S,) int8
    (:data:`KIND_TARGET` or :data:`KIND_BOUND`) and the camera (S,) int8 whose point each
    sample was drawn from (-1: a uniform sample, or cameras unknown), for one pose.

    ``cameras``: the rig's :class:`~selfmodel.collect.rig.CameraConfig` s (nominal poses), for
    the visibility test; None: every sample gets a signed target. ``camera_of_point`` (N,):
    the camera that saw each cloud point, when the dataset knows it. ``corrections``: the
    cameras' estimated calibration errors (see :func:`corrected_cloud`; needs
    ``camera_of_point``): the targets are made from the corrected cloud, so that the cameras
    agree where they see the same surface, and the returned points are in that frame too
    (whoever corrects the points of each camera later must not correct these again); the
    visibility test then looks from the cameras moved the same way (:func:`corrected_camera_poses`)."""
    from scipy.spatial import cKDTree

    lo, hi = np.asarray(bounds_min_m, float), np.asarray(bounds_max_m, float)
    if cfg.denoise and cameras and camera_of_point is not None:
        Ts = np.array([c.T_world_camera() for c in cameras])
        cloud_m, fitted, _ = denoise_along_rays(cloud_m, camera_of_point, Ts, cfg.denoise_k, cfg.denoise_clip)
        if cfg.fit_normals:
            normals = np.where(np.isfinite(fitted), fitted, normals)
    T_cams = None
    if corrections is not None and camera_of_point is not None:
        cloud_m, normals = corrected_cloud(cloud_m, normals, camera_of_point, corrections)
        if cameras:
            T_cams = corrected_camera_poses(np.array([c.T_world_camera() for c in cameras]), corrections)
    n_pts = len(cloud_m)
    ks = rng.integers(0, n_pts, cfg.surface)
    surf = cloud_m[ks]
    k = rng.integers(0, n_pts, cfg.near)
    sig = np.asarray(cfg.near_sigma_m)[rng.integers(0, len(cfg.near_sigma_m), cfg.near)]
    near = cloud_m[k] + normals[k] * (rng.normal(size=cfg.near) * sig)[:, None]
    uni = rng.uniform(lo, hi, (cfg.uniform, 3))
    q = np.clip(np.concatenate([near, uni]), lo, hi)
    tree = cKDTree(cloud_m)
    t = signed_distance_to_cloud(q, cloud_m, normals, cfg.plane_radius_m, tree, cfg.target_k)
    kind = np.full(len(q), KIND_TARGET, np.int8)
    if cfg.free_space and cameras:
        free = _ZBuffers(cloud_m, cameras, cfg.zbuffer_width, T_cams).seen_through(q, free_margin(cfg, None))
        t = np.where(free, np.abs(t), t)
        kind[~free & (np.abs(t) > cfg.unseen_band_m)] = KIND_BOUND
    cam = np.full(cfg.surface + len(q), -1, np.int8)
    if camera_of_point is not None:
        cam[: cfg.surface] = camera_of_point[ks]
        cam[cfg.surface : cfg.surface + cfg.near] = camera_of_point[k]
    x = np.concatenate([surf, q])
    return x, np.concatenate([np.zeros(cfg.surface), t]), np.concatenate([np.zeros(cfg.surface, np.int8), kind]), cam
