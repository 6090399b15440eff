"""open_run: a run folder's model, robot and dataset from one read of its record."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from selfmodel.errors import SelfModelError
from selfmodel.query import OracleSelfModel
from selfmodel.query.learned import LearnedSelfModel
from selfmodel.query.open import open_run
from selfmodel.query.oracle import DifferentiableOracle


def test_open_run_gives_model_robot_and_dataset(box_arm_run, box_arm_dataset):
    model, robot, ds = open_run(box_arm_run)
    try:
        assert isinstance(model, LearnedSelfModel) and model.record.folder == box_arm_run
        assert robot.name == "box_arm" and robot.joint_names == model.joint_names
        assert ds.path.resolve() == box_arm_dataset.resolve()
        lo, hi = model.joint_limits_rad
        np.testing.assert_allclose(lo, robot.q_lower_rad)
        np.testing.assert_allclose(hi, robot.q_upper_rad)
        oracle, robot2, _ = open_run(box_arm_run, oracle=True)
        assert isinstance(oracle, DifferentiableOracle)
        p = np.array([[0.15, 0.0, 0.17], [0.0, 0.0, 0.3]])
        np.testing.assert_allclose(oracle.sdf(p, [0.3]), OracleSelfModel(robot).sdf(p, [0.3]), atol=1e-9)
        robot2.close()
    finally:
        robot.close()


def test_open_run_without_its_dataset(box_arm_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("snapshots"))
    rec = json.loads((run / "run.json").read_text())
    rec["dataset"]["path"] = rec["dataset"]["absolute_path"] = str(tmp_path / "moved")
    (run / "run.json").write_text(json.dumps(rec))
    model, robot, ds = open_run(run)
    assert ds is None and isinstance(model, LearnedSelfModel)
    robot.close()
    with pytest.raises(SelfModelError, match="is not at .*pass --data DIR"):
        open_run(run, dataset_required=True)


def test_open_run_without_its_robot(box_arm_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(box_arm_run, run, ignore=shutil.ignore_patterns("snapshots"))
    rec = json.loads((run / "run.json").read_text())
    rec["robot"]["urdf_path"] = str(tmp_path / "gone.urdf")
    (run / "run.json").write_text(json.dumps(rec))
    model, robot, ds = open_run(run, robot_required=False)
    assert robot is None and ds is not None and model.robot_spec.name == "box_arm"
    with pytest.raises(SelfModelError):
        open_run(run)
    with pytest.raises(SelfModelError):
        open_run(run, oracle=True, robot_required=False)  # the oracle is the robot
