"""A self-model seen through commanded joints: the ground truth of a damaged robot.

:class:`CommandedSelfModel` wraps a self-model of the *actual* body and maps commanded joints to
actual ones (a stuck joint takes its stuck angle) before every query, so it answers
``sdf(x, q_commanded)`` as the damaged robot's body really is. :func:`damaged_oracle` is that
for the exact oracle of a :class:`~selfmodel.robots.damage.DamagedRobot`: for tests, benchmarks
and the oracle upper bound, never a learned model.
"""

from __future__ import annotations

import numpy as np
import torch

from ..robots.damage import Damage, DamagedRobot
from ..robots.robot import RobotSpec
from .base import SelfModel
from .oracle import OracleSelfModel


class CommandedSelfModel(SelfModel):
    """A self-model of the actual body seen through commanded joints: ``sdf(x, q_cmd) =
    inner.sdf(x, actual(q_cmd))``. The ground truth of a damaged robot, for tests and
    benchmarks. Everything but the joint map (limits, robot, kinematic features of the actual
    pose) is the inner model's."""

    def __init__(self, inner: SelfModel, damage: Damage, joint_names):
        super().__init__()
        self.inner, self.damage = inner, damage
        self._names = tuple(joint_names)
        self._j = damage.joint_index(self._names) if damage.kind == "stuck" else None
        self.compute_dtype = inner.compute_dtype

    @property
    def dof(self) -> int:
        return self.inner.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._names

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.bounds_m

    @property
    def joint_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        return self.inner.joint_limits_rad

    @property
    def robot_spec(self) -> RobotSpec:
        return self.inner.robot_spec

    def _move_to(self, device: torch.device) -> None:
        self.inner.to(device)

    def _map(self, q: torch.Tensor) -> torch.Tensor:
        if self._j is None:
            return q
        q = q.clone()
        q[:, self._j] = self.damage.joint_value
        return q

    def _sdf(self, p_world: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return self.inner._sdf(p_world, self._map(q))

    def _kinematic_features(self, q: torch.Tensor) -> torch.Tensor:
        return self.inner._kinematic_features(self._map(q))


def damaged_oracle(damaged: DamagedRobot, **kw) -> CommandedSelfModel:
    """The exact SDF of the damaged body as a function of *commanded* joints (``kw``: the
    :class:`OracleSelfModel` settings)."""
    return CommandedSelfModel(OracleSelfModel(damaged.body, **kw), damaged.damage, damaged.joint_names)


__all__ = ["CommandedSelfModel", "damaged_oracle"]
