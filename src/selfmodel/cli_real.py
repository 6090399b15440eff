"""The real-robot subcommands: ``selfmodel plan-poses`` and the options of
``selfmodel ingest --format rosbag`` (see docs/real-robot.md)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from .cli_common import print_summary
from .errors import SelfModelError


@dataclass(frozen=True)
class PlanPoses:
    """Plan the joint sets to command on a real robot while its cameras record (the first step of
    docs/real-robot.md): N valid poses (within the limits, free of self-collision, above the floor,
    inside the scene bounds), ordered to keep the motion between them short, written as CSV with a
    header of joint names (radians)."""

    out: Path
    """Output CSV file (refused if it exists, unless --overwrite)."""
    n: int
    """Number of poses (the fast model needs at least about 110 training poses; 1,000-3,000 recommended)."""
    robot: str = "wx200"
    """A built-in robot name or a URDF path."""
    joints: tuple[str, ...] = ()
    """Active joints, for a robot given by URDF path."""
    ee_link: str | None = None
    """End-effector link, for a robot given by URDF path."""
    seed: int = 0
    """Seed of the poses."""
    bounds: tuple[float, float, float, float, float, float] | None = None
    """Scene bounds, world metres: XMIN YMIN ZMIN XMAX YMAX ZMAX (default: the robot's); the whole body stays inside."""
    check_step_rad: float = 0.05
    """Largest joint step (rad) when checking the straight joint-space moves between consecutive poses; 0 skips the check."""
    overwrite: bool = False
    """Replace an existing file at --out."""

    def execute(self) -> None:
        from .collect.plan_poses import plan_poses, write_poses_csv
        from .robots import load_robot

        if self.n < 1:
            raise SelfModelError(f"--n must be at least 1; got {self.n}")
        if self.check_step_rad < 0:
            raise SelfModelError(f"--check-step-rad must be >= 0 (0 skips the check); got {self.check_step_rad}")
        if self.out.is_dir():
            raise SelfModelError(f"--out is a folder: {self.out}")
        if self.out.exists() and not self.overwrite:  # before minutes of planning
            raise SelfModelError(f"output file exists: {self.out} (use --overwrite to replace it)")
        if not self.out.parent.is_dir():
            raise SelfModelError(f"folder does not exist: {self.out.parent}")
        robot = load_robot(self.robot, joints=self.joints or None, ee_link=self.ee_link)
        bounds = None
        if self.bounds is not None:
            bounds = (self.bounds[:3], self.bounds[3:])
        plan = plan_poses(robot, self.n, seed=self.seed, bounds_m=bounds, check_step_rad=self.check_step_rad or None)
        write_poses_csv(self.out, plan, overwrite=self.overwrite)
        moves = max(plan.n - 1, 1)
        print(f"wrote {self.out}: {plan.n} poses of {robot.name} ({', '.join(plan.joint_names)}), radians")
        print(f"joint travel   {plan.travel_sampled_rad:.1f} rad in the order drawn -> {plan.travel_nearest_rad:.1f} "
              f"after nearest neighbour -> {plan.travel_rad:.1f} after 2-opt ({plan.two_opt_passes} passes"
              f"{'' if plan.two_opt_converged else ', budget spent'}); {plan.travel_rad / moves:.3f} rad a move on average")
        if not plan.moves_checked:
            print("moves          not checked (--check-step-rad 0)")
        elif plan.blocked_moves:
            shown = ", ".join(f"{i}->{i + 1}" for i in plan.blocked_moves[:8])
            more = "" if len(plan.blocked_moves) <= 8 else f" and {len(plan.blocked_moves) - 8} more"
            print(f"moves          {len(plan.blocked_moves)} of {plan.n - 1} straight joint-space moves pass an invalid "
                  f"configuration (rows {shown}{more}, counting the first pose as 0): let a motion planner make those")
        else:
            print(f"moves          all {plan.n - 1} straight joint-space moves stay valid (checked every {self.check_step_rad:g} rad)")


@dataclass(frozen=True)
class RosbagOptions:
    """Options of `selfmodel ingest --format rosbag` (refused with the other formats)."""

    sync_tolerance_s: float = 0.01
    """Largest time between a frame and the joint reading it is paired with, seconds; frames with
    no reading this close are skipped and counted."""
    world_frame: str | None = None
    """The tf frame of the robot's base, the dataset's world frame (default: the URDF's root link)."""
    rig: Path | None = None
    """A rig JSON file whose cameras give the frame topics' poses, in --topics order, instead of /tf_static."""
    topics: tuple[str, ...] = ()
    """Depth image (with CameraInfo) or PointCloud2 topics to use (default: every depth image topic, or
    every PointCloud2 topic)."""
    joint_topic: str | None = None
    """The sensor_msgs/JointState topic (default: every JointState topic)."""
    table: Literal["ransac", "none"] = "ransac"
    """Remove the table under the robot by a RANSAC plane fit ('ransac'), or keep it ('none')."""
    table_distance_m: float = 0.01
    """Points less than this above the table plane (and all below it) are removed, metres."""
    max_joint_speed_rad_s: float | None = None
    """Keep only poses whose joints move slower than this at their reading, rad/s (default: keep moving poses too)."""
    min_joint_change_rad: float = 0.0
    """Keep a pose only when some joint moved at least this much since the last kept pose (0 keeps all). With
    --max-joint-speed-rad-s (e.g. 0.02 and 0.01): one pose per stop of a stop-and-go recording."""

    def config(self):
        from .collect.table import TableConfig
        from .data.rosbag import RosbagConfig

        return RosbagConfig(
            sync_tolerance_s=self.sync_tolerance_s,
            world_frame=self.world_frame,
            rig=None if self.rig is None else str(self.rig),
            topics=tuple(self.topics),
            joint_topic=self.joint_topic,
            max_joint_speed_rad_s=self.max_joint_speed_rad_s,
            min_joint_change_rad=self.min_joint_change_rad,
            table=TableConfig(enabled=self.table == "ransac", distance_m=self.table_distance_m),
        )

    def check_unused(self, fmt: str) -> None:
        """Refuse rosbag options given with another format."""
        default = RosbagOptions()
        given = [name for name in self.__dataclass_fields__ if getattr(self, name) != getattr(default, name)]
        if given:
            flags = ", ".join("--" + g.replace("_", "-") for g in given)
            verb = "applies" if len(given) == 1 else "apply"
            raise SelfModelError(f"{flags} {verb} to --format rosbag only, not --format {fmt}")


def ingest_rosbag_command(cmd, robot) -> None:
    """`selfmodel ingest --format rosbag`: ``cmd`` is the Ingest command, ``robot`` loaded."""
    from .data.rosbag import ingest_rosbag, report_lines

    ds = ingest_rosbag(
        cmd.src,
        cmd.out,
        robot,
        cmd.rosbag.config(),
        points_per_pose=cmd.points,
        bounds_m=cmd.bounds,
        seed=cmd.seed,
        overwrite=cmd.overwrite,
        progress=not cmd.quiet,
    )
    print_summary(ds.summary())
    for line in report_lines(ds.manifest):
        print(line)
