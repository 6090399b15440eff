"""Damage in the simulator: the Damage record, the stick's derived URDF, stuck joints, and
damaged datasets (commanded joints recorded, actual ground truth, the intact scene bounds)."""

import json
import math

import numpy as np
import pytest

from conftest import small_rig
from selfmodel.query.commanded import damaged_oracle
from selfmodel.robots.damage import STICK_LINK, Damage, damaged_robot
from selfmodel.data.collect_job import collect_dataset
from selfmodel.errors import SelfModelError


def test_parse_and_records():
    assert Damage.parse("intact").is_intact
    d = Damage.parse("stuck:elbow:90")
    assert (d.kind, d.joint, d.angle_deg) == ("stuck", "elbow", 90.0)
    assert Damage.parse("stuck:2:45").joint == 2
    s = Damage.parse("stick:0.2:0.015:0,0,1")
    assert (s.length_m, s.radius_m, s.direction) == (0.2, 0.015, (0.0, 0.0, 1.0))
    for d in (Damage(), Damage.parse("stuck:elbow:90"), s):
        assert Damage.from_dict(json.loads(json.dumps(d.to_dict()))) == d
    assert Damage.from_dict(None).is_intact
    for bad in ("broken", "stuck:elbow", "stuck:elbow:x", "stick:-1:0.01", "stick:0.1:0.01:0,0,0", "stick:0.1:0"):
        with pytest.raises(SelfModelError):
            Damage.parse(bad)


def test_a_stuck_value_in_the_joints_own_units():
    """Degrees (the default, or with deg / rad) for a revolute joint; metres, written with the
    unit (m / mm), for a prismatic one; records and descriptions keep the unit."""
    assert Damage.parse("stuck:elbow:90deg").angle_deg == 90.0
    assert Damage.parse("stuck:elbow:1.5rad").angle_deg == pytest.approx(np.degrees(1.5))
    f = Damage.parse("stuck:finger:0.02m")
    assert (f.angle_deg, f.position_m, f.joint_value) == (None, 0.02, 0.02)
    assert Damage.parse("stuck:finger:20mm").position_m == pytest.approx(0.02)
    assert f.describe().endswith("20.0 mm")
    assert Damage.from_dict(json.loads(json.dumps(f.to_dict()))) == f
    assert Damage.parse("stuck:elbow:90").joint_value == pytest.approx(np.pi / 2)
    for bad in ("stuck:elbow:90km", "stuck:elbow:m", "stuck:elbow:1e400m"):
        with pytest.raises(SelfModelError):
            Damage.parse(bad)


def test_a_prismatic_joint_is_stuck_in_metres(tmp_path):
    """The panda hand's finger (prismatic): a position in metres within its limits takes
    effect as metres; an angle is refused with the reason, as a position is on a revolute joint."""
    from selfmodel.robots import load_robot

    robot = load_robot("panda_hand")
    try:
        j = robot.joint_names.index("panda_finger_joint1")
        d = damaged_robot(robot, "stuck:panda_finger_joint1:0.03m")
        q = robot.sample_valid(2, np.random.default_rng(0))
        qa = d.actual_joints(q)
        assert np.allclose(qa[:, j], 0.03) and np.allclose(np.delete(qa, j, 1), np.delete(q, j, 1))
        with pytest.raises(SelfModelError, match="prismatic: give the position"):
            Damage.parse("stuck:panda_finger_joint1:2").resolved(robot)
        with pytest.raises(SelfModelError, match="outside the limits.*m$"):
            Damage.parse("stuck:panda_finger_joint1:0.5m").resolved(robot)
        with pytest.raises(SelfModelError, match="revolute: give the angle"):
            Damage.parse("stuck:panda_joint4:0.01m").resolved(robot)
    finally:
        robot.close()


def test_resolved_against_the_robot(wx200):
    assert Damage.parse("stuck:2:90").resolved(wx200).joint == "elbow"
    with pytest.raises(SelfModelError, match="outside the limits"):
        Damage.parse("stuck:elbow:150").resolved(wx200)
    with pytest.raises(SelfModelError, match="not an active joint"):
        Damage.parse("stuck:gripper:10").resolved(wx200)
    with pytest.raises(SelfModelError, match="out of range"):
        Damage.parse("stuck:7:10").resolved(wx200)


def test_stuck_joint_takes_its_angle_whatever_is_commanded(wx200):
    d = damaged_robot(wx200, "stuck:elbow:90")
    q = np.array([[0.3, -0.2, 0.4, 0.1], [0.0, 0.5, -1.0, 0.3]])
    qa = d.actual_joints(q)
    assert np.allclose(qa[:, 2], math.pi / 2) and np.allclose(qa[:, [0, 1, 3]], q[:, [0, 1, 3]])
    assert np.allclose(d.link_transforms(q[0]), wx200.link_transforms(qa[0]))
    assert d.body is wx200


def test_stick_is_a_new_link_on_the_end_effector(wx200, tmp_path):
    d = damaged_robot(wx200, Damage.stick(0.15, 0.01), cache_dir=tmp_path)
    try:
        assert STICK_LINK in d.body.link_names and d.body.joint_names == wx200.joint_names
        assert np.allclose(d.body.q_lower_rad, wx200.q_lower_rad)
        lo, hi = d.body.scene_bounds()
        assert np.allclose(lo, wx200.scene_bounds()[0]) and np.allclose(hi, wx200.scene_bounds()[1])
        q = np.array([0.3, -0.2, 0.4, 0.1])
        # the stick runs 15 cm along the end-effector link's x axis from the EE point
        T = d.body.link_transforms(q)[d.body.link_names.index("ee_link")]
        tip = T[:3, :3] @ np.array([0.15, 0, 0]) + T[:3, 3]
        oracle = damaged_oracle(d)
        assert abs(float(oracle.sdf(tip[None], q)[0])) < 1e-6
        from selfmodel.query import OracleSelfModel

        assert float(OracleSelfModel(wx200).sdf(tip[None], q)[0]) > 0.05  # the intact body is far from it
        m = d.posed_mesh(q)
        assert len(m.vertices) > len(wx200.posed_mesh(q).vertices)
        # the derived URDF is written once, in the cache folder
        assert len(list(tmp_path.glob("*.urdf"))) == 1
        damaged_robot(wx200, Damage.stick(0.15, 0.01), cache_dir=tmp_path).close()
        assert len(list(tmp_path.glob("*.urdf"))) == 1
    finally:
        d.close()


def test_damaged_datasets_record_commanded_joints(wx200, tmp_path):
    rig = small_rig(points=512)
    intact = collect_dataset(tmp_path / "intact", wx200, 6, rig=rig, shard_size=3, progress=False)
    stuck = collect_dataset(tmp_path / "stuck", wx200, 6, rig=rig, shard_size=3, progress=False,
                            damage=Damage.parse("stuck:elbow:90"))
    assert stuck.manifest["damage"] == {"kind": "stuck", "joint": "elbow", "angle_deg": 90.0}
    assert intact.manifest["damage"] == {"kind": "intact"}
    assert stuck.normalizer.to_dict() == intact.normalizer.to_dict()
    # the commands are drawn as for the intact robot: the same seed gives the same commands
    same = np.all(stuck.joints_rad == intact.joints_rad, axis=1)
    assert same.mean() >= 0.5
    # recorded joints are the commands; the ground truth is the actual body
    for i in range(len(stuck)):
        p = stuck[i]
        qa = p.joints_rad.copy()
        qa[2] = math.pi / 2
        assert np.allclose(p.T_world_link, wx200.link_transforms(qa), atol=1e-5)
    # resuming with another damage is refused
    with pytest.raises(SelfModelError, match="different damage"):
        collect_dataset(tmp_path / "stuck", wx200, 8, rig=rig, shard_size=3, progress=False, resume=True)
    stick = collect_dataset(tmp_path / "stick", wx200, 3, rig=rig, progress=False, damage=Damage.stick(0.15, 0.01))
    assert stick.link_names[-1] == STICK_LINK and stick[0].T_world_link.shape[0] == len(stick.link_names)
    assert stick.normalizer.to_dict() == intact.normalizer.to_dict()
    # an intact dataset made before damage existed resumes as intact
    m = json.loads((tmp_path / "intact" / "dataset.json").read_text())
    del m["damage"]
    (tmp_path / "intact" / "dataset.json").write_text(json.dumps(m))
    assert len(collect_dataset(tmp_path / "intact", wx200, 7, rig=rig, shard_size=3, progress=False, resume=True)) == 7


def test_collect_cli_damage_option(tmp_path, capsys, small_rig_json):
    from selfmodel.cli import main

    out = tmp_path / "d"
    assert main(["collect", "--out", str(out), "--poses", "2", "--rig", str(small_rig_json), "--quiet",
                 "--damage", "stuck:wrist_angle:-30"]) == 0
    assert json.loads((out / "dataset.json").read_text())["damage"]["angle_deg"] == -30.0
    capsys.readouterr()
    rc = main(["collect", "--out", str(tmp_path / "e"), "--poses", "2", "--damage", "stuck:elbow:170"])
    err = capsys.readouterr().err.strip()
    assert rc != 0 and err.startswith("selfmodel: error:") and len(err.splitlines()) == 1 and "limits" in err
    assert not (tmp_path / "e").exists()
