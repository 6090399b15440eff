"""Detect and identify on the exact oracle of the wx200: a stuck joint is found with the right
index and angle, a stick is a topology change near the end effector, intact raises no alarm."""

import math

import numpy as np
import pytest

from damage_fixtures import dmg_data, one_thread, oracle_wx200  # noqa: F401  (fixtures)

pytestmark = pytest.mark.usefixtures("one_thread")
from selfmodel.damage.detect import DetectConfig, Observations, calibrate, detect
from selfmodel.damage.diagnose import diagnose
from selfmodel.damage.identify import infer_joints
from selfmodel.data import Dataset
from selfmodel.errors import SelfModelError


@pytest.mark.parametrize("case,joint,index,angle", [("stuck_elbow", "elbow", 2, 90.0), ("stuck_wrist", "wrist_angle", 3, -45.0)])
def test_stuck_joint_identified(dmg_data, oracle_wx200, case, joint, index, angle):
    dg, rec = diagnose(oracle_wx200, dmg_data[case], dmg_data["intact"], poses=4)
    assert dg.detection.damaged and all(dg.detection.flagged)
    assert dg.kind == "stuck", dg.text()
    assert dg.joint == joint and dg.joint_index == index
    assert abs(dg.angle_deg - angle) < 1.5, dg.text()
    assert dg.summary == f"joint {joint} is stuck at {dg.angle_deg:.1f} deg"
    # the other joints follow their commands
    d = np.degrees(np.abs(np.asarray(dg.inferred_rad) - np.asarray(dg.commanded_rad)))
    assert np.all(np.delete(d, index, axis=1) < 3.0)
    assert rec["recorded_damage"]["joint"] == joint  # ground truth, reported beside
    assert any(dg.detection.paired)  # same seed: commands of intact poses, compared pairwise
    assert "stuck at" in dg.text() and "cmd -> inferred" in dg.text()


def test_stick_is_a_topology_change_near_the_end_effector(dmg_data, oracle_wx200):
    dg, rec = diagnose(oracle_wx200, dmg_data["stick"], dmg_data["intact"], poses=4)
    assert dg.detection.damaged
    assert dg.kind == "topology", dg.text()
    assert dg.summary == "the body changed shape near the end effector"
    assert max(dg.off_share) == 0.0
    L = dg.localization
    assert L.last_moving_joint == 3 and 0.01 < L.unexplained_share < 0.3 and 0.03 < L.reach_m < 0.16


def test_intact_raises_no_alarm(dmg_data, oracle_wx200):
    dg, _ = diagnose(oracle_wx200, dmg_data["intact_more"], dmg_data["intact"], poses=4)
    assert not dg.detection.damaged and not any(dg.detection.flagged)
    assert dg.kind == "intact" and not dg.inferred_rad  # no search without a change
    assert dg.summary.startswith("no change detected")
    dg, _ = diagnose(oracle_wx200, dmg_data["intact_more"], dmg_data["intact"], poses=2, always_identify=True)
    assert dg.kind == "intact" and max(dg.off_share) == 0.0  # the search recovers the commands


def test_threshold_rule(dmg_data, oracle_wx200):
    ds = Dataset(dmg_data["intact"])
    ref = Observations.from_dataset(ds, range(6))
    cfg = DetectConfig(points=512)
    cal = calibrate(oracle_wx200, ref, cfg)
    E = np.asarray(cal.reference_errors_m)
    assert cal.threshold_m >= 1.5 * E.max() and cal.threshold_m >= np.median(E)
    det = detect(oracle_wx200, ref, cal, cfg)
    assert not det.damaged
    with pytest.raises(SelfModelError, match="no intact reference"):
        calibrate(oracle_wx200, Observations.from_dataset(ds, range(2)), cfg)


def test_infer_joints_recovers_a_displaced_joint(dmg_data, oracle_wx200):
    ds = Dataset(dmg_data["stuck_elbow"])
    p = ds[0]
    q, score = infer_joints(oracle_wx200, p.points_m, p.joints_rad)
    assert abs(math.degrees(q[2]) - 90.0) < 1.5
    assert np.all(np.abs(np.degrees(np.delete(q - p.joints_rad, 2))) < 2.0)
    assert score < 0.001


def test_a_joint_off_at_varying_angles_is_a_joint_fault(dmg_data, oracle_wx200):
    from selfmodel.damage.diagnose import reference_indices
    from selfmodel.damage.identify import identify

    a, b = Dataset(dmg_data["stuck_elbow"]), Dataset(dmg_data["stuck_elbow30"])
    oa, ob = Observations.from_dataset(a, [0, 1]), Observations.from_dataset(b, [0, 1])
    obs = Observations(np.concatenate([oa.joints_rad, ob.joints_rad]), np.concatenate([oa.points_m, ob.points_m]))
    intact = Dataset(dmg_data["intact"])
    cal = calibrate(oracle_wx200, Observations.from_dataset(intact, reference_indices(intact, DetectConfig())))
    dg = identify(oracle_wx200, obs, detect(oracle_wx200, obs, cal), cal)
    assert dg.kind == "joint_fault" and dg.joint == "elbow", dg.text()
    assert "does not follow its commands" in dg.summary and dg.angle_spread_deg > 10
