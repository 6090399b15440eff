"""Observing a damaged robot in the simulator.

:class:`DamagedSimulator` renders the actual body of a
:class:`~selfmodel.robots.damage.DamagedRobot` (what :mod:`selfmodel.robots.damage` describes:
a stuck joint or a stick on the end effector). As on a real robot, a dataset of a damaged robot
records the **commanded** joint angles as ``joints_rad``; the ground truth stored beside them
(``T_world_link``, ``ee_m``) is that of the **actual** body (the stuck joint at its stuck angle;
the stick's link included). Commanded poses are drawn exactly as for the intact robot, so with
the same seed most poses of a damaged dataset have the same commanded joints as those of the
intact dataset.
"""

from __future__ import annotations

import numpy as np

from ..robots.damage import Damage, DamagedRobot, damaged_robot
from ..robots.robot import Robot
from .rig import RigConfig
from .simulator import Observation, Simulator, pose_rng


class DamagedSimulator(Simulator):
    """A :class:`Simulator` of a damaged robot: renders the actual body, records the
    commanded joints (``Observation.q_rad``) and the actual ground truth."""

    def __init__(self, damaged: DamagedRobot, rig: RigConfig, bounds_m, seed: int = 0):
        super().__init__(damaged.body, rig, bounds_m, seed)
        self.damaged = damaged

    def observe(self, q_rad: np.ndarray, rng: np.random.Generator) -> Observation:
        q_cmd = self.damaged.intact.check_joints(q_rad)[0]
        q_act = self.damaged.actual_joints(q_cmd)
        obs = super().observe(q_act, rng)
        obs.q_rad = q_cmd
        return obs

    def sample_and_observe(self, index: int) -> Observation:
        rng = pose_rng(self.seed, index)
        q = self.damaged.sample_commanded(rng)
        return self.observe(q, rng)


def damaged_link_names(robot: Robot, damage: Damage) -> list[str]:
    """The link names of the body after ``damage`` (the stick adds a link)."""
    if damage.kind != "stick":
        return list(robot.link_names)
    d = damaged_robot(robot, damage)
    try:
        return list(d.body.link_names)
    finally:
        d.close()


def make_simulator(robot: Robot, rig: RigConfig, bounds_m, seed: int, damage: Damage | None) -> Simulator:
    """The simulator of ``robot`` as built (``damage`` None or intact) or after ``damage``."""
    if damage is None or damage.is_intact:
        return Simulator(robot, rig, bounds_m, seed)
    return DamagedSimulator(damaged_robot(robot, damage), rig, bounds_m, seed)


__all__ = ["DamagedSimulator", "damaged_link_names", "make_simulator"]
