"""Built-in robots and robots given by URDF path."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from .._quiet import import_pybullet
from ..errors import SelfModelError
from .robot import Robot, RobotSpec

ASSETS = Path(__file__).parent / "assets"

#: The paper's scene bounds for the WidowX 200, world metres.
WX200_BOUNDS_M = ((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))


def _pybullet_data(rel: str) -> str:
    _, pybullet_data = import_pybullet()

    return str(Path(pybullet_data.getDataPath()) / rel)


def _builtin_specs() -> dict[str, RobotSpec]:
    return {
        "wx200": RobotSpec(
            name="wx200",
            urdf_path=str(ASSETS / "wx200.urdf"),
            active_joints=("waist", "shoulder", "elbow", "wrist_angle"),
            ee_link="ee_link",
            bounds_m=WX200_BOUNDS_M,
            builtin=True,
        ),
        "kuka_iiwa": RobotSpec(
            name="kuka_iiwa",
            urdf_path=_pybullet_data("kuka_iiwa/model.urdf"),
            active_joints=tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8)),
            ee_link="lbr_iiwa_link_7",
            ee_offset_m=(0.0, 0.0, 0.045),
            builtin=True,
        ),
        "panda": RobotSpec(
            name="panda",
            urdf_path=_pybullet_data("franka_panda/panda.urdf"),
            active_joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
            ee_link="panda_grasptarget",
            fixed_joint_values=(("panda_finger_joint1", 0.02), ("panda_finger_joint2", 0.02)),
            builtin=True,
        ),
        "xarm6": RobotSpec(
            name="xarm6",
            urdf_path=_pybullet_data("xarm/xarm6_robot.urdf"),
            active_joints=tuple(f"joint{i}" for i in range(1, 7)),
            ee_link="link6",
            builtin=True,
        ),
    }


BUILTIN_NAMES = ("wx200", "kuka_iiwa", "panda", "xarm6")


def builtin_spec(name: str) -> RobotSpec:
    specs = _builtin_specs()
    if name not in specs:
        raise SelfModelError(f"unknown robot {name!r}; built-in robots: {', '.join(BUILTIN_NAMES)} (or give a URDF path)")
    return specs[name]


def resolve_spec(
    robot: str,
    joints: Sequence[str] | None = None,
    ee_link: str | None = None,
    ee_offset_m: Sequence[float] | None = None,
) -> RobotSpec:
    """A built-in name, or a path to a URDF (then ``joints`` and ``ee_link`` are required)."""
    looks_like_path = robot.endswith(".urdf") or "/" in robot or Path(robot).suffix != ""
    if not looks_like_path:
        spec = builtin_spec(robot)
        if joints or ee_link:
            spec = RobotSpec(
                name=spec.name,
                urdf_path=spec.urdf_path,
                active_joints=tuple(joints) if joints else spec.active_joints,
                ee_link=ee_link or spec.ee_link,
                ee_offset_m=tuple(ee_offset_m) if ee_offset_m else spec.ee_offset_m,
                fixed_joint_values=spec.fixed_joint_values,
                bounds_m=spec.bounds_m,
                builtin=True,
            )
        return spec
    path = Path(robot).expanduser()
    if not path.exists():
        raise SelfModelError(f"URDF not found: {path}")
    if not joints:
        raise SelfModelError(f"a robot given by URDF path needs its active joints (--joints NAME ...): {path}")
    if not ee_link:
        raise SelfModelError(f"a robot given by URDF path needs its end-effector link (--ee-link NAME): {path}")
    return RobotSpec(
        name=path.stem,
        urdf_path=str(path.resolve()),
        active_joints=tuple(joints),
        ee_link=ee_link,
        ee_offset_m=tuple(ee_offset_m) if ee_offset_m else (0.0, 0.0, 0.0),
    )


def spec_from_record(d: dict) -> RobotSpec:
    """A spec stored in a dataset or run: built-ins are re-resolved by name on this machine."""
    spec = RobotSpec.from_dict(d)
    if spec.builtin and spec.name in BUILTIN_NAMES:
        here = builtin_spec(spec.name)
        return RobotSpec(
            name=spec.name,
            urdf_path=here.urdf_path,
            active_joints=spec.active_joints,
            ee_link=spec.ee_link,
            ee_offset_m=spec.ee_offset_m,
            fixed_joint_values=spec.fixed_joint_values,
            bounds_m=spec.bounds_m,
            builtin=True,
        )
    return spec


def load_robot(robot: str | RobotSpec, **kw) -> Robot:
    """A :class:`Robot` from a built-in name, a URDF path (with ``joints=``, ``ee_link=``) or a spec."""
    spec = robot if isinstance(robot, RobotSpec) else resolve_spec(robot, **kw)
    return Robot(spec)
