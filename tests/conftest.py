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
