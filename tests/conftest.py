"""Shared fixtures: robots are loaded once per test module (PyBullet start-up is ~0.1-0.5 s)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from selfmodel.collect.rig import RigConfig
from selfmodel.robots import load_robot


@pytest.fixture(scope="module")
def wx200():
    r = load_robot("wx200")
    yield r
    r.close()


def small_rig(width: int = 160, height: int = 120, points: int = 1024) -> RigConfig:
    """The paper's five cameras at a tiny resolution (for fast tests)."""
    rig = RigConfig()
    cams = tuple(replace(c, width=width, height=height) for c in rig.cameras)
    return replace(rig, cameras=cams, fusion=replace(rig.fusion, points_per_pose=points, voxel_m=0.004))


@pytest.fixture()
def small_rig_json(tmp_path) -> Path:
    p = tmp_path / "rig.json"
    p.write_text(json.dumps(small_rig().to_dict()))
    return p


BOX_ARM_URDF = """<?xml version="1.0"?>
<robot name="box_arm">
  <link name="base"><visual><origin xyz="0 0 0.05"/><geometry><box size="0.2 0.2 0.1"/></geometry></visual>
    <collision><origin xyz="0 0 0.05"/><geometry><box size="0.2 0.2 0.1"/></geometry></collision></link>
  <joint name="turn" type="revolute"><parent link="base"/><child link="arm"/><origin xyz="0 0 0.12"/>
    <axis xyz="0 0 1"/><limit lower="-1.5" upper="1.5" effort="1" velocity="1"/></joint>
  <link name="arm"><visual><origin xyz="0.15 0 0.05"/><geometry><box size="0.3 0.08 0.08"/></geometry></visual>
    <collision><origin xyz="0.15 0 0.05"/><geometry><box size="0.3 0.08 0.08"/></geometry></collision></link>
</robot>
"""


@pytest.fixture(scope="session")
def box_arm_dataset(tmp_path_factory):
    """A tiny dataset of a 1-DoF arm made of two boxes (30 poses, small rig)."""
    from selfmodel.data.collect_job import collect_dataset
    from selfmodel.robots import RobotSpec

    d = tmp_path_factory.mktemp("box_arm")
    urdf = d / "box_arm.urdf"
    urdf.write_text(BOX_ARM_URDF)
    spec = RobotSpec(name="box_arm", urdf_path=str(urdf), active_joints=("turn",), ee_link="arm",
                     ee_offset_m=(0.3, 0.0, 0.05), bounds_m=((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84)))
    robot = load_robot(spec)
    ds = collect_dataset(d / "data", robot, 30, rig=small_rig(points=2048), shard_size=10, progress=False)
    robot.close()
    return ds.path


@pytest.fixture(scope="session")
def box_arm_run(box_arm_dataset, tmp_path_factory):
    """A fast model trained for a few seconds on the box arm."""
    from selfmodel.train import preset_config, train

    cfg = preset_config("fast", steps=250, poses_per_step=4, points_per_pose=512, val_every_s=1e9,
                        checkpoint_every_s=1e9, threads=1)
    return train(box_arm_dataset, tmp_path_factory.mktemp("runs") / "box", cfg, progress=False)


def fails_cleanly(capsys, argv, match: str) -> str:
    """Run the CLI on ``argv``: it must fail with ONE ``selfmodel: error:`` line containing
    ``match`` (no traceback, a non-zero exit). Returns that line."""
    from selfmodel.cli import main

    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("selfmodel: error:")
    assert match in err, err
    return err
