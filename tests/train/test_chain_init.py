"""The kinematic-chain estimate recovers known axes from synthetic articulated clouds."""

from __future__ import annotations

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.train.chain_init import ChainInitConfig, estimate_chain, rotation_about


def _box_points(rng, centre, half, n):
    """n points on the surface of an axis-aligned box."""
    p = rng.uniform(-1, 1, (n, 3))
    face = rng.integers(0, 3, n)
    p[np.arange(n), face] = np.sign(p[np.arange(n), face] + 1e-9)
    return np.asarray(centre) + p * np.asarray(half)


def _chain_clouds(rng, q, axes, points, parts):
    """Each pose's cloud: part k moved by joints 1..k (product of exponentials, home = q 0)."""
    clouds = []
    for qi in q:
        pts = [parts[0]]
        R, t = np.eye(3), np.zeros(3)
        for k, (a, p) in enumerate(zip(axes, points)):
            Rj = rotation_about(a, np.array([qi[k]]))[0]
            tj = p - Rj @ p
            R, t = R @ Rj, R @ tj + t
            pts.append(parts[k + 1] @ R.T + t)
        clouds.append(np.concatenate(pts))
    return np.stack(clouds)


def test_two_joint_arm_axes_and_points():
    rng = np.random.default_rng(0)
    axes = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    points = np.array([[0.0, 0.0, 0.1], [0.02, 0.0, 0.2]])
    parts = [_box_points(rng, (0, 0, 0.05), (0.06, 0.06, 0.05), 400),   # static base
             _box_points(rng, (0, 0, 0.15), (0.03, 0.03, 0.05), 200),   # turret
             _box_points(rng, (0.15, 0, 0.2), (0.13, 0.02, 0.02), 400)]  # arm, out along +x
    q = rng.uniform([-2.5, -1.2], [2.5, 1.2], (600, 2))
    clouds = _chain_clouds(rng, q, axes, points, parts)
    est = estimate_chain(clouds.mean(1), q, clouds[:150], q[:150], ChainInitConfig())
    for j in range(2):
        assert np.degrees(np.arccos(np.clip(est.axes[j] @ axes[j], -1, 1))) < 2.0, est.axes
        # the estimated point lies on the true axis line (within 1 cm)
        d = est.points_m[j] - points[j]
        assert np.linalg.norm(d - (d @ axes[j]) * axes[j]) < 0.01, est.points_m
    # the arm's part is centred out along +x, the base at the origin
    assert est.part_centres_m[2][0] > 0.08 and abs(est.part_centres_m[0][0]) < 0.02


def test_too_few_poses_is_one_clear_error():
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (10, 3))
    with pytest.raises(SelfModelError, match="too few poses"):
        estimate_chain(rng.normal(size=(10, 3)), q, rng.normal(size=(10, 50, 3)), q)
