"""Planning through the self-model: the paper's three 3D self-aware motion-planning tasks.

* :func:`touch_any` / :func:`touch_ee` (:mod:`.touch`): batched gradient descent on the joints.
* :func:`train_ee_head` / :class:`EEPredictor` (:mod:`.ee_head`): the end-effector head.
* :class:`CollisionChecker`, :func:`plan`, :func:`avoid` (:mod:`.planning`): OMPL with the
  self-model as the (batched) collision checker.
* :class:`GroundTruth` (:mod:`.scoring`): scoring against the true geometry.
* :func:`make_tasks` (:mod:`.problems`): seeded tasks on the shapes of :mod:`.geometry`;
  :mod:`.experiment` runs them three ways.
* :class:`DifferentiableOracle` (:mod:`selfmodel.query.oracle`, re-exported here): the exact
  oracle, differentiable w.r.t. the joints, for the oracle upper bound.
"""

from ..query.oracle import DifferentiableOracle
from .ee_head import EEHeadConfig, EEPredictor, train_ee_head
from .geometry import Box, box_surface_points, sphere_surface_points
from .planning import AvoidResult, CollisionChecker, PlanResult, avoid, plan
from .problems import SphereTask, make_tasks, paper_obstacle
from .scoring import GroundTruth
from .touch import TouchOptions, TouchResult, touch, touch_any, touch_ee

__all__ = [
    "AvoidResult", "Box", "CollisionChecker", "DifferentiableOracle", "EEHeadConfig", "EEPredictor", "GroundTruth",
    "PlanResult", "SphereTask", "TouchOptions", "TouchResult", "avoid", "box_surface_points",
    "make_tasks", "paper_obstacle", "plan", "sphere_surface_points", "touch", "touch_any", "touch_ee", "train_ee_head",
]
