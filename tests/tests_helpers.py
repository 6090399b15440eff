"""Helpers shared by tests (importable because pytest puts tests/ on sys.path)."""

from __future__ import annotations

from dataclasses import replace

from conftest import small_rig
from selfmodel.collect import Simulator


def tiny_sim(robot, seed: int = 0, noise: bool = False, points: int = 1024) -> Simulator:
    rig = small_rig(points=points)
    if noise:
        rig = replace(rig, noise=replace(rig.noise, enabled=True))
    return Simulator(robot, rig, robot.scene_bounds(), seed=seed)
