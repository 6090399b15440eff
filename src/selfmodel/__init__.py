"""selfmodel: full-body visual self-models of robots (Chen et al., Science Robotics 2022).

The pipeline: collect (a robot seen by depth cameras) -> data (datasets) -> learn sdf(x, q)
-> query -> plan -> diagnose -> see. This package's public entry points are re-exported here.
"""

from .data import Dataset
from .errors import SelfModelError
from .normalizer import Normalizer
from .robots import Robot, RobotSpec, load_robot

__version__ = "0.1.0"

__all__ = ["Dataset", "Normalizer", "Robot", "RobotSpec", "SelfModelError", "load_robot", "__version__"]
