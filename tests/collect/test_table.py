"""The table plane: found by RANSAC among a noisy table and a body, refused when tilted or too
small, its stragglers removed, and a fit that would remove most of the body refused."""

from __future__ import annotations

import numpy as np
import pytest

from selfmodel.collect.table import TableConfig, TablePlane, check_body, fit_table, pool_points, stragglers
from selfmodel.errors import SelfModelError

BOUNDS = (np.array([-0.45, -0.45, 0.0]), np.array([0.45, 0.45, 0.84]))


def box_surface(rng, lo, hi, n):
    """Points on the surface of an axis-aligned box (a stand-in body)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    p = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def table_points(rng, n, z=0.0, sigma=0.003, tilt_deg=0.0, half=0.6):
    xy = rng.uniform(-half, half, (n, 2))
    zz = z + xy[:, 0] * np.tan(np.radians(tilt_deg)) + rng.normal(0, sigma, n)
    return np.column_stack([xy, zz])


def test_the_table_is_found_under_a_body():
    rng = np.random.default_rng(0)
    body = box_surface(rng, (-0.1, -0.1, 0.0), (0.1, 0.1, 0.4), 20000)
    P = np.concatenate([table_points(rng, 40000, z=0.002), body])
    plane = fit_table(pool_points(P, BOUNDS, TableConfig()), BOUNDS, TableConfig(), np.random.default_rng(1))
    assert plane is not None
    assert abs(plane.height_at_m() - 0.002) < 1e-3 and plane.tilt_deg < 0.5 and plane.area_share > 0.8
    assert plane.removes(np.array([[0.3, 0.3, 0.005], [0.3, 0.3, -0.2], [0.0, 0.0, 0.05]]), 0.01).tolist() == [True, True, False]
    check_body(plane, body, BOUNDS, TableConfig())  # the body stands on it: accepted


def test_tilted_or_small_planes_are_not_the_table():
    rng = np.random.default_rng(2)
    cfg = TableConfig()
    tilted = table_points(rng, 30000, z=0.1, tilt_deg=25.0, half=0.4)
    assert fit_table(pool_points(tilted, BOUNDS, cfg), BOUNDS, cfg, np.random.default_rng(0)) is None
    small = table_points(rng, 30000, z=0.05, half=0.05)  # 10 cm square: 1% of the footprint
    assert fit_table(pool_points(small, BOUNDS, cfg), BOUNDS, cfg, np.random.default_rng(0)) is None
    slightly = table_points(rng, 30000, z=0.0, tilt_deg=5.0)
    plane = fit_table(pool_points(slightly, BOUNDS, cfg), BOUNDS, cfg, np.random.default_rng(0))
    assert plane is not None and abs(plane.tilt_deg - 5.0) < 0.3


def test_stragglers_are_isolated_noise_not_the_body():
    rng = np.random.default_rng(3)
    plane = TablePlane((0.0, 0.0, 1.0), 0.0, 1000, 1.0)
    cfg = TableConfig()
    side = box_surface(rng, (-0.1, -0.1, 0.0), (0.1, 0.1, 0.2), 60000)
    side = side[side[:, 2] > cfg.distance_m]  # what the slab left of a body's base
    lone = np.array([[0.3, 0.3, 0.012], [-0.3, 0.2, 0.02], [0.3, -0.3, 0.05]])  # the last is above the band
    drop = stragglers(plane, np.concatenate([side, lone]), cfg)
    assert drop[-3:].tolist() == [True, True, False]
    assert drop[:-3].mean() < 0.002


def test_a_plane_above_most_of_the_body_is_refused_with_the_reason():
    rng = np.random.default_rng(4)
    column = box_surface(rng, (-0.03, -0.03, 0.0), (0.03, 0.03, 0.3), 20000)
    plate = table_points(rng, 20000, z=0.31, sigma=0.0, half=0.2)
    P = np.concatenate([column, plate])
    cfg = TableConfig()
    plane = fit_table(pool_points(P, BOUNDS, cfg), BOUNDS, cfg, np.random.default_rng(0))
    assert plane is not None and abs(plane.height_at_m() - 0.31) < 1e-3
    with pytest.raises(SelfModelError, match=r"pose 7: the table plane fit \(plane z = 0.310 m.* would remove most of the body: 100%"):
        check_body(plane, P, BOUNDS, cfg, "pose 7")


def test_settings_are_validated():
    with pytest.raises(SelfModelError, match="table distance"):
        TableConfig(distance_m=0.0).validate()
    with pytest.raises(SelfModelError, match="tilt"):
        TableConfig(max_tilt_deg=95).validate()
