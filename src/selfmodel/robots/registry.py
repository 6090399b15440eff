"""Built-in robots and robots given by URDF path."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Sequence

from .._quiet import import_pybullet
from ..errors import SelfModelError
from .robot import Robot, RobotSpec

ASSETS = Path(__file__).parent / "assets"

#: The paper's scene bounds for the WidowX 200, world metres.
WX200_BOUNDS_M = ((-0.45, -0.45, 0.0), (0.45, 0.45, 0.84))

#: Where the Unitree A1's trunk is held (fixed), world metres. Every point of a leg lies within
#: 0.505 m of its hip joint in any configuration (the offsets between the joint frames plus the
#: link's radius, summed down the leg; the lowest point actually reached is 0.39 m below the
#: trunk), and the hips are level with the trunk's frame, so no foot reaches the floor (z = 0)
#: within the joint limits. The rig fitted to the A1's derived bounds looks at about this height.
A1_BASE_POSITION_M = (0.0, 0.0, 0.55)
A1_LEGS = ("FR", "FL", "RR", "RL")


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
        "panda_hand": RobotSpec(
            name="panda_hand",
            urdf_path=_pybullet_data("franka_panda/panda.urdf"),
            active_joints=(*(f"panda_joint{i}" for i in range(1, 8)), "panda_finger_joint1", "panda_finger_joint2"),
            ee_link="panda_grasptarget",
            builtin=True,
        ),
        "a1": RobotSpec(
            name="a1",
            urdf_path=_pybullet_data("a1/a1.urdf"),
            active_joints=tuple(f"{leg}_{part}_joint" for leg in A1_LEGS for part in ("hip", "upper", "lower")),
            ee_link="FR_toe",
            base_position_m=A1_BASE_POSITION_M,
            builtin=True,
        ),
    }


BUILTIN_NAMES = ("wx200", "kuka_iiwa", "panda", "xarm6", "panda_hand", "a1")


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
            spec = replace(
                spec,
                active_joints=tuple(joints) if joints else spec.active_joints,
                ee_link=ee_link or spec.ee_link,
                ee_offset_m=tuple(ee_offset_m) if ee_offset_m else spec.ee_offset_m,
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
        return replace(spec, urdf_path=here.urdf_path, builtin=True)
    return spec


def load_robot(robot: str | RobotSpec, **kw) -> Robot:
    """A :class:`Robot` from a built-in name, a URDF path (with ``joints=``, ``ee_link=``) or a spec."""
    spec = robot if isinstance(robot, RobotSpec) else resolve_spec(robot, **kw)
    return Robot(spec)
