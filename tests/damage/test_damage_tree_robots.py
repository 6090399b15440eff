"""Detect, identify and adapt on the tree robots: a stuck joint of one of the A1's legs is named
(the other legs and joints keep their commands), a stick on its right front toe is located at
the end of that branch, a stuck finger of the panda (a prismatic joint: metres) is found at its
position in millimetres, and fine-tuning a run whose model has the A1's true tree keeps the tree."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from selfmodel.damage import IdentifyConfig, Observations, SearchConfig, calibrate, detect, diagnose, identify
from selfmodel.robots.damage import Damage
from tree_fixtures import grid_cache, one_thread, tree_dataset, tree_robot, tree_root  # noqa: F401 (fixtures)

#: A smaller search than the default (the oracle is exact: it needs few candidates).
SEARCH = IdentifyConfig(search=SearchConfig(sweep=24, uniform=64, per_round=64, rounds=4))


@pytest.fixture(scope="module")
def a1_data(grid_cache, tmp_path_factory):  # noqa: F811
    """The A1's datasets by name: 'intact' (6 poses), 'stuck' (FL_lower_joint at -100 deg) and
    'stick' (25 cm, 2 cm thick, on the right front toe), 4 poses each, all seed 0."""
    robot, _ = tree_robot("a1", grid_cache)
    root = tmp_path_factory.mktemp("a1_damage")
    cases = {"intact": (None, 6), "stuck": ("stuck:FL_lower_joint:-100", 4), "stick": ("stick:0.25:0.02", 4)}
    return {k: tree_dataset(robot, root / k, n, damage=None if d is None else Damage.parse(d)).path
            for k, (d, n) in cases.items()}


def test_a_stuck_joint_of_one_leg_is_named(grid_cache, a1_data):  # noqa: F811
    robot, oracle = tree_robot("a1", grid_cache)
    dg, rec = diagnose(oracle, a1_data["stuck"], a1_data["intact"], poses=4, identify_cfg=SEARCH)
    assert dg.kind == "stuck" and dg.joint == "FL_lower_joint", dg.summary
    assert abs(dg.angle_deg + 100.0) < 3.0 and dg.position_m is None
    off = dict(zip(dg.joint_names, dg.off_share))
    j = robot.joint_names.index("FL_lower_joint")
    far = np.abs(np.degrees(np.asarray(dg.commanded_rad)[:, j]) + 100.0) > 20.0  # commanded far from -100 deg
    inferred = np.degrees(np.asarray(dg.inferred_rad)[far, j])
    assert far.sum() >= 2 and np.all(np.abs(inferred + 100.0) < 3.0), inferred  # (near it, the coarse oracle
    assert off["FL_lower_joint"] >= 0.5  # may keep the command: a few degrees of the shin move little)
    assert all(v == 0.0 for k, v in off.items() if k != "FL_lower_joint")
    assert rec["diagnosis"]["joint_units"] == ["deg"] * 12 and rec["recorded_damage"]["joint"] == "FL_lower_joint"


def test_a_stick_on_the_right_front_toe_is_located_at_the_end_of_that_branch(grid_cache, a1_data):  # noqa: F811
    robot, oracle = tree_robot("a1", grid_cache)
    dg, _ = diagnose(oracle, a1_data["stick"], a1_data["intact"], poses=4, identify_cfg=SEARCH)
    assert dg.kind == "topology", dg.summary
    loc = dg.localization
    assert loc is not None and robot.joint_names[loc.last_moving_joint] == "FR_lower_joint"
    assert loc.region == "at the end of the branch moved by joint FR_lower_joint"
    assert set(loc.moving_joints) <= {"FR_hip_joint", "FR_upper_joint", "FR_lower_joint"}, loc.moving_joints


def test_a_stuck_finger_is_found_in_metres(grid_cache):  # noqa: F811
    """The panda's left finger stuck open at 38 mm while commanded nearly closed: a prismatic
    joint, off by 3 cm (under 2 degrees, were it read as an angle). Close-up clouds of the hand
    and the fingers (as many points on each)."""
    robot, oracle = tree_robot("panda_hand", grid_cache)
    links = [robot.link_names.index(n) for n in ("panda_hand", "panda_leftfinger", "panda_rightfinger")]
    finger = robot.joint_names.index("panda_finger_joint1")

    def observe(q_commanded, q_actual, seed):
        clouds = [np.concatenate([trimesh.sample.sample_surface(robot.posed_mesh(q, links=[k]), 700, seed=seed + i)[0]
                                  for k in links]) for i, q in enumerate(q_actual)]
        return Observations(np.asarray(q_commanded), np.stack(clouds))

    rng = np.random.default_rng(0)
    q = robot.sample_valid(7, rng)
    reference = observe(q[:4], q[:4], 0)
    cmd = q[4:].copy()
    cmd[:, finger] = rng.uniform(0.0, 0.005, 3)
    actual = cmd.copy()
    actual[:, finger] = 0.038
    obs = observe(cmd, actual, 100)
    cal = calibrate(oracle, reference)
    det = detect(oracle, obs, cal)
    assert det.damaged
    dg = identify(oracle, obs, det, cal, SEARCH)
    assert dg.kind == "stuck" and dg.joint == "panda_finger_joint1", dg.summary
    assert abs(dg.position_m - 0.038) < 0.003 and dg.angle_deg is None
    assert dg.summary.endswith(" mm") and "is stuck at 3" in dg.summary
    d = dg.to_dict()
    assert d["joint_units"] == ["deg"] * 7 + ["mm"] * 2
    assert abs(np.median(np.asarray(d["inferred_deg"])[:, finger]) - 38.0) < 3.0
    assert "panda_finger_joint1 cmd -> inferred (mm)" in dg.text()
    from selfmodel.damage.experiment import experiment_text

    md = experiment_text({"run": "RUN", "cases": [{"case": "finger", "summary": dg.summary, "diagnosis": d}]})
    assert "panda_finger_joint1: commanded -> inferred (mm)" in md and "panda_joint1: commanded -> inferred (deg)" in md


def test_adapting_a_true_tree_run_keeps_the_tree(grid_cache, tree_root, a1_data, tmp_path):  # noqa: F811
    from selfmodel.damage.recover import AdaptConfig, adapt
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.query.oracle import urdf_structure
    from tree_fixtures import tree_run

    robot, _ = tree_robot("a1", grid_cache)
    _, run = tree_run("a1", grid_cache, tree_root)
    res = adapt(run, a1_data["stuck"], tmp_path / "adapted", AdaptConfig(epochs=2, report_every=1, eval_poses=1,
                                                                      resolution=24, chamfer_samples=1000),
                progress=False)
    assert [c["epoch"] for c in res["curve"]] == [0, 1, 2]
    assert all(np.isfinite(c["chamfer_mean_m"]) and np.isfinite(c["prediction_error_m"]) for c in res["curve"])
    truth = urdf_structure(robot)
    learned = LearnedSelfModel.load(tmp_path / "adapted").structure()
    assert [j.parent for j in learned.joints] == [j.parent for j in truth.joints]
    assert [j.kind for j in learned.joints] == [j.kind for j in truth.joints]
