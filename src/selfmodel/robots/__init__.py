"""Robots: built-in arms, any URDF, forward kinematics and true geometry (PyBullet)."""

from .registry import BUILTIN_NAMES, WX200_BOUNDS_M, builtin_spec, load_robot, resolve_spec, spec_from_record
from .robot import Robot, RobotSpec, VisualShape, transform_points, validate_urdf

__all__ = [
    "BUILTIN_NAMES",
    "WX200_BOUNDS_M",
    "Robot",
    "RobotSpec",
    "VisualShape",
    "builtin_spec",
    "load_robot",
    "resolve_spec",
    "spec_from_record",
    "transform_points",
    "validate_urdf",
]
