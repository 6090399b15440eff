"""Touch tasks on the exact oracle of the wx200: they must reach the sphere to a few millimetres."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from selfmodel.errors import SelfModelError
from selfmodel.tasks import TouchOptions, touch_any, touch_ee
from selfmodel.query.oracle import DifferentiableOracle
from selfmodel.tasks.problems import make_tasks
from selfmodel.tasks.scoring import GroundTruth


@pytest.fixture(scope="module")
def oracle(wx200):
    torch.set_num_threads(1)
    return DifferentiableOracle(wx200)


def test_touch_any_reaches_spheres(wx200, oracle):
    gt = GroundTruth(wx200)
    for t in make_tasks(wx200, 4, seed=11, kind="any"):
        res = touch_any(oracle, t.center_m, t.radius_m)
        err = abs(gt.sphere_distance(res.q_rad, t.center_m, t.radius_m)[0])
        assert res.status == "touched" and err < 0.003, (t, err)
        assert np.all(res.q_rad >= wx200.q_lower_rad) and np.all(res.q_rad <= wx200.q_upper_rad)
        assert res.iterations >= 1 and res.seconds > 0


def test_touch_ee_reaches_spheres(wx200, oracle):
    gt = GroundTruth(wx200)
    for t in make_tasks(wx200, 4, seed=11, kind="ee"):
        res = touch_ee(oracle, t.center_m, t.radius_m, ee=oracle.ee_position)
        err = gt.ee_sphere_distance(res.q_rad, t.center_m, t.radius_m)[0]
        assert res.status == "touched" and err < 0.003, (t, err)
        assert abs(res.predicted_distance_m - err) < 1e-6  # the oracle's prediction is the truth


def test_unreachable_sphere_is_reported_not_faked(oracle):
    res = touch_any(oracle, (1.5, 1.5, 1.5), 0.02, TouchOptions(starts=8, iterations=30))
    assert res.status == "unreachable" and res.predicted_distance_m > 0.5
    res = touch_ee(oracle, (0.0, 0.0, 2.0), 0.02, ee=oracle.ee_position, options=TouchOptions(starts=8, iterations=30))
    assert res.status == "unreachable"


@pytest.mark.parametrize("center", [(np.nan, 0.0, 0.3), (0.0, 0.0), "abc"])
def test_bad_targets_raise_one_line(oracle, center):
    with pytest.raises(SelfModelError) as e:
        touch_any(oracle, center, 0.02)
    assert "\n" not in str(e.value)


def test_bad_options_and_missing_ee(oracle):
    with pytest.raises(SelfModelError):
        TouchOptions(starts=0)
    with pytest.raises(SelfModelError):
        touch_any(oracle, (0.2, 0, 0.2), -1.0)
    with pytest.raises(SelfModelError):
        touch_ee(oracle, (0.2, 0, 0.2), 0.02, ee=None)
