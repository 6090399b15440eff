"""The ``selfmodel`` command line. Every subcommand is a frozen dataclass; ``--help`` shows
each field's docstring. User errors print one line and exit non-zero."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from .cli_common import parse_joints, print_summary, print_table
from .cli_damage import Adapt, DamageExperiment, Diagnose  # resilience subcommands
from .cli_real import PlanPoses, RosbagOptions  # real-robot subcommands (imports nothing heavy)
from .cli_tasks import EEHead, Task  # planning subcommands
from .cli_viz import Figures, Render, Report, View  # seeing subcommands
from .cli_export import ExportMesh, ExportUrdf, Structure  # the learned body for other tools
from .demo import DemoConfig, run_demo
from .errors import SelfModelError
from .query.learned import LearnedSelfModel
from .query.meshing import write_interpolation
from .run import RunFolder
from .train import PRESETS, TrainConfig, train


# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Robots:
    """List the robots (`selfmodel robots`) or show one (`selfmodel robots show NAME`)."""

    action: tyro.conf.Positional[Literal["list", "show"]] = "list"
    """'list' every built-in robot, or 'show' one."""
    name: tyro.conf.Positional[str | None] = None
    """With 'show': a built-in name or a URDF path (then also --joints and --ee-link)."""
    joints: tuple[str, ...] = ()
    """Active joints, for a robot given by URDF path."""
    ee_link: str | None = None
    """End-effector link, for a robot given by URDF path."""

    def execute(self) -> None:
        from .robots import BUILTIN_NAMES, load_robot

        if self.action == "list":
            for n in BUILTIN_NAMES:
                r = load_robot(n)
                print(f"{n:<10} {r.dof} DoF   ee link: {r.spec.ee_link}   urdf: {r.spec.urdf_path}")
                for j, t, l, u in zip(r.joint_names, r.joint_types, r.q_lower_rad, r.q_upper_rad):
                    print(f"    {j:<19} [{l:+.4f}, {u:+.4f}] {'m' if t == 'prismatic' else 'rad'}")
                r.close()
            print("\nAny URDF works too: --robot path/to/robot.urdf --joints J1 J2 ... --ee-link LINK")
            return
        if not self.name:
            raise SelfModelError("usage: selfmodel robots show NAME")
        r = load_robot(self.name, joints=self.joints or None, ee_link=self.ee_link)
        d = r.describe()
        print(f"robot     {d['name']}")
        print(f"urdf      {d['urdf']}")
        print(f"dof       {d['dof']}")
        print(f"ee link   {d['ee_link']}  offset {d['ee_offset_m']} m")
        if any(d["base_position_m"]):
            print(f"base      fixed at {d['base_position_m']} m")
        lo, hi = r.scene_bounds()
        print(f"bounds    min {lo.tolist()} max {hi.tolist()} m")
        print_table(
            [[j["name"], j["type"], f"{j['lower_rad']:+.4f}", f"{j['upper_rad']:+.4f}",
              "m" if j["type"] == "prismatic" else "rad"] for j in d["joints"]],
            ["joint", "type", "lower", "upper", "unit"],
        )


@dataclass(frozen=True)
class Collect:
    """Collect a dataset in simulation: random valid poses seen by the depth rig."""

    out: Path
    """Output dataset folder (refused if it exists, unless --resume or --overwrite)."""
    robot: str = "wx200"
    """A built-in robot name or a URDF path."""
    poses: int = 10000
    """Number of poses (with --resume: the new total)."""
    workers: int = 1
    """Parallel worker processes."""
    seed: int = 0
    """Seed of the poses, the sensor noise and the split."""
    noise: bool = False
    """Sensor realism: depth noise, camera calibration error, grazing-angle dropout."""
    joint_lag_s: float = 0.0
    """Simulate joint readings taken this long before the depth frame while the arm moves (e.g. 0.03);
    the speed is the rig's noise.joint_speed_rad_s (0.5 rad/s unless a --rig says otherwise)."""
    resume: bool = False
    """Continue (or extend) an existing dataset made with the same settings."""
    overwrite: bool = False
    """Replace an existing dataset at --out."""
    rig: Path | None = None
    """A rig JSON file (cameras, noise, fusion); default: the paper's five cameras."""
    points: int | None = None
    """Points kept per pose (default 16384)."""
    joints: tuple[str, ...] = ()
    """Active joints, for a robot given by URDF path."""
    ee_link: str | None = None
    """End-effector link, for a robot given by URDF path."""
    shard_size: int = 100
    """Poses per shard file (the unit of atomic writes and of resume)."""
    quiet: bool = False
    """No progress bar."""
    damage: str = "intact"
    """Observe the robot after a damage: 'intact', 'stuck:JOINT:VALUE' (a broken motor: degrees, e.g. stuck:elbow:90;
    a prismatic joint in metres with the unit, e.g. stuck:finger:0.02m) or
    'stick:LENGTH_M:RADIUS_M[:DX,DY,DZ]' (a stick on the end effector, e.g. stick:0.15:0.01). The joints recorded are
    the commanded ones; the scene bounds stay the intact robot's."""
    ray: str | None = None
    """Simulate the shards on Ray (pip install "selfmodel[ray]"): --ray alone starts a local instance with --workers
    CPUs; --ray auto, HOST:PORT or ray://HOST:PORT uses a running cluster (all its CPUs). The same dataset, file for
    file, as without; selfmodel (and a URDF given by path) must be installed alike on every node."""

    def execute(self) -> None:
        from .robots.damage import Damage
        from .data.collect_job import collect_dataset, rig_for
        from .robots import load_robot

        if self.ray is not None:
            from functools import partial

            from .data.collect_ray import collect_dataset_ray

            collect_dataset = partial(collect_dataset_ray, address=self.ray)  # connects before writing anything

        damage = Damage.parse(self.damage)
        robot = load_robot(self.robot, joints=self.joints or None, ee_link=self.ee_link)
        rig = rig_for(robot, self.rig, self.noise, self.points, self.joint_lag_s)
        ds = collect_dataset(
            self.out,
            robot,
            self.poses,
            rig=rig,
            seed=self.seed,
            workers=self.workers,
            resume=self.resume,
            overwrite=self.overwrite,
            shard_size=self.shard_size,
            progress=not self.quiet,
            damage=damage,
        )
        print_summary(ds.summary())


@dataclass(frozen=True)
class Ingest:
    """Ingest real recordings (depth images, point clouds, the paper's official data, or a ROS 1/2 bag) as a dataset."""

    format: Literal["depth", "cloud", "official", "rosbag"]
    """'depth' (cameras + depth images), 'cloud' (fused clouds), 'official' (the paper's release) or 'rosbag'
    (a ROS 1 or ROS 2 bag; see docs/real-robot.md); see the README."""
    src: Path
    """Source folder of the recording (for rosbag: the .bag file, ROS 2 bag folder or .mcap file)."""
    out: Path
    """Output dataset folder (refused if it exists, unless --overwrite)."""
    robot: str = "wx200"
    """A built-in robot name or a URDF path."""
    joints: tuple[str, ...] = ()
    """Active joints, for a robot given by URDF path."""
    ee_link: str | None = None
    """End-effector link, for a robot given by URDF path."""
    points: int | None = None
    """Points kept per pose (default 16384)."""
    bounds: tuple[float, float, float, float, float, float] | None = None
    """Scene bounds, world metres: XMIN YMIN ZMIN XMAX YMAX ZMAX (default: the robot's); points outside are dropped."""
    seed: int = 0
    """Seed of the point selection, the mesh sampling and the split."""
    overwrite: bool = False
    """Replace an existing dataset at --out (only once the new one is complete)."""
    quiet: bool = False
    """No progress bar."""
    rosbag: Annotated[RosbagOptions, tyro.conf.OmitArgPrefixes] = RosbagOptions()
    """Options of --format rosbag."""

    def execute(self) -> None:
        from .data.ingest import ingest_dataset
        from .robots import load_robot

        if self.format != "rosbag":
            self.rosbag.check_unused(self.format)
        robot = load_robot(self.robot, joints=self.joints or None, ee_link=self.ee_link)
        if self.format == "rosbag":
            from .cli_real import ingest_rosbag_command

            return ingest_rosbag_command(self, robot)
        ds = ingest_dataset(
            self.format,
            self.src,
            self.out,
            robot,
            points_per_pose=self.points,
            bounds_m=self.bounds,
            seed=self.seed,
            overwrite=self.overwrite,
            progress=not self.quiet,
        )
        print_summary(ds.summary())


@dataclass(frozen=True)
class Info:
    """Summarize a dataset (opening it checks every shard file's shape and size)."""

    data: Path
    """Dataset folder."""
    json: bool = False
    """Print JSON instead of text."""
    verify: bool = False
    """Also recompute the sha256 of every shard file and compare with the checksums written at collection."""

    def execute(self) -> None:
        from .data import Dataset

        ds = Dataset(self.data)
        s = ds.summary()
        if self.verify:
            v = ds.verify_checksums()
            if v["mismatches"]:
                bad = v["mismatches"]
                raise SelfModelError(f"{len(bad)} file(s) of {ds.path} do not match the checksums written at collection: "
                                     f"{', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}")
            if v["verified_shards"] == 0:
                raise SelfModelError(f"cannot verify {ds.path}: its shards carry no checksums (written before selfmodel "
                                     "recorded them); the shapes and sizes of its files are as the manifest says")
            s["verified"] = v
        if self.json:
            print(json.dumps(s, indent=2))
        else:
            print_summary(s)
            if self.verify:
                old = len(s["verified"]["without_checksums"])
                print(f"verified       sha256 of {s['verified']['files']} files in {s['verified']['verified_shards']} shards match"
                      + (f" ({old} older shards carry no checksums)" if old else ""))


@dataclass(frozen=True)
class ExportPly:
    """Write one pose's fused cloud (with normals) as a PLY file."""

    data: Path
    """Dataset folder."""
    pose: int
    """Pose index."""
    out: Path
    """Output .ply file (refused if it exists, unless --overwrite)."""
    overwrite: bool = False
    """Replace an existing file."""

    def execute(self) -> None:
        from .data import Dataset

        if self.out.exists() and not self.overwrite:
            raise SelfModelError(f"output file exists: {self.out} (use --overwrite to replace it)")
        if self.pose < 0:
            raise SelfModelError(f"--pose must be a pose index >= 0; got {self.pose}")
        ds = Dataset(self.data)
        try:
            path = ds.export_ply(self.pose, self.out)
        except IndexError as e:
            raise SelfModelError(str(e)) from None
        print(f"wrote {path} ({ds.points_per_pose} points with normals)")


@dataclass(frozen=True)
class Train:
    """Train a self-model sdf(x, q) from a dataset's joint angles and observed clouds. Every
    setting of the training is a flag below; its default is the --preset's (this help shows
    fast's; `selfmodel train --preset paper --help` shows paper's). Flags override the preset."""

    data: Path
    """Dataset folder."""
    out: Path
    """Run folder (weights, config, normalizer, split, metrics)."""
    config: Annotated[TrainConfig, tyro.conf.arg(name="")] = PRESETS["fast"]
    """How to train: the --preset's settings."""
    resume: bool = False
    """Continue a killed or finished run (up to the new budget)."""
    overwrite: bool = False
    """Replace an existing run at --out, with everything derived from its weights (EE heads,
    eval, tasks/, figures/)."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        cfg = self.config
        if not cfg.minutes > 0:
            raise SelfModelError(f"--minutes must be positive; got {cfg.minutes}")
        if cfg.steps is not None and cfg.steps < 1:
            raise SelfModelError(f"--steps must be at least 1; got {cfg.steps}")
        out = train(self.data, self.out, cfg, resume=self.resume, overwrite=self.overwrite, progress=not self.quiet)
        st = RunFolder(out).read().status
        print(f"trained {cfg.preset} for {st.step} steps ({st.seconds / 60:.1f} min) -> {out}")


@dataclass(frozen=True)
class Eval:
    """Evaluate a run on held-out poses: Chamfer-L1 to the true mesh and to the observed cloud,
    nearest-neighbour and random baselines, SDF error vs the exact oracle, IoU, mesh time."""

    run: Path
    """Run folder."""
    data: Path | None = None
    """The run's dataset, if it moved since training (default: where run.json says; it must be that dataset)."""
    split: Literal["test", "val", "train"] = "test"
    """Which poses."""
    poses: int | None = None
    """Only the first N poses of the split."""
    resolution: int = 256
    """Marching-cubes resolution along the longest side of the bounds."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        from .query.evaluate import EvalConfig, evaluate, markdown_table

        if self.poses is not None and self.poses < 1:
            raise SelfModelError(f"--poses must be at least 1; got {self.poses}")
        res = evaluate(self.run, self.data, EvalConfig(split=self.split, poses=self.poses, resolution=self.resolution),
                       progress=not self.quiet, device=self.device)
        print(markdown_table(res))
        print(f"wrote {RunFolder(self.run).eval_json} and {RunFolder(self.run).eval_md}")


@dataclass(frozen=True)
class Interpolate:
    """Write belief meshes (PLY) at poses along a straight path in joint space."""

    run: Path
    """Run folder."""
    from_: Annotated[str, tyro.conf.arg(name="from")]
    """Start joint angles, radians, comma-separated (use --from=... for a leading minus)."""
    to: str
    """End joint angles, radians, comma-separated."""
    poses: int = 5
    """Poses along the path (>= 2), both ends included; one mesh each."""
    out: Path | None = None
    """Output folder for step_XX.ply (default: RUN/interpolation)."""
    resolution: int = 192
    """Marching-cubes resolution."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        model = LearnedSelfModel.load(self.run).to(self.device)
        limits = (model.joint_names, *model.joint_limits_rad)
        q0 = parse_joints(self.from_, model.dof, "--from", limits)
        q1 = parse_joints(self.to, model.dof, "--to", limits)
        if self.poses < 2:
            raise SelfModelError(f"--poses must be at least 2; got {self.poses}")
        out = self.out if self.out is not None else RunFolder(self.run).interpolation
        for path, triangles in write_interpolation(model, q0, q1, out, self.poses, self.resolution,
                                                   progress=not self.quiet):
            print(f"wrote {path} ({triangles} triangles)")


@dataclass(frozen=True)
class Demo:
    """The tour on the built-in arm, end to end: collect a dataset, train the fast self-model,
    evaluate it against the true geometry and the baselines, train its end-effector head, run
    the three planning tasks, diagnose one damage case and recover from it by training on 50 new
    observations, and write report.html."""

    config: Annotated[DemoConfig, tyro.conf.arg(name="")] = DemoConfig()
    """The tour's settings."""
    quiet: bool = False
    """No progress bars (the narration stays)."""

    def execute(self) -> None:
        run_demo(self.config, progress=not self.quiet)


#: Every subcommand: its name and the dataclass that parses its flags and runs it.
SUBCOMMANDS: dict[str, type] = {
    "robots": Robots,
    "collect": Collect,
    "ingest": Ingest,
    "plan-poses": PlanPoses,
    "info": Info,
    "export-ply": ExportPly,
    "train": Train,
    "eval": Eval,
    "interpolate": Interpolate,
    "demo": Demo,
    "task": Task,
    "ee-head": EEHead,
    "diagnose": Diagnose,
    "adapt": Adapt,
    "damage-experiment": DamageExperiment,
    "view": View,
    "render": Render,
    "figures": Figures,
    "report": Report,
    "structure": Structure,
    "export-urdf": ExportUrdf,
    "export-mesh": ExportMesh,
}


def commands(train_preset: str = "fast"):
    """The parser's union of :data:`SUBCOMMANDS`; ``train``'s settings default to those of the
    preset ``train_preset``."""
    entries = []
    for name, cls in SUBCOMMANDS.items():
        if cls is Train:
            default = Train(data=tyro.MISSING, out=tyro.MISSING, config=PRESETS[train_preset])
            entries.append(Annotated[cls, tyro.conf.subcommand(name, default=default)])
        else:
            entries.append(Annotated[cls, tyro.conf.subcommand(name)])
    return Union[tuple(entries)]


COMMANDS = commands()


def _train_preset(argv: list[str]) -> str:
    """The preset `selfmodel train ... --preset NAME` names (the last one given), else 'fast';
    an unknown name is left to the parser to refuse."""
    name = "fast"
    if argv[:1] == ["train"]:
        for i, a in enumerate(argv):
            if a == "--preset" and i + 1 < len(argv):
                name = argv[i + 1]
            elif a.startswith("--preset="):
                name = a.split("=", 1)[1]
    return name if name in PRESETS else "fast"


def _ray_alone(argv: list[str]) -> list[str]:
    """`selfmodel collect ... --ray` without a value (the last argument, or followed by an option)
    means a local Ray instance: `--ray local`."""
    if argv[:1] != ["collect"] or "--ray" not in argv:
        return argv
    from .data.collect_ray import LOCAL

    out = []
    for i, a in enumerate(argv):
        out.append(a)
        if a == "--ray" and (i + 1 == len(argv) or argv[i + 1].startswith("-")):
            out.append(LOCAL)
    return out


def _parse(argv: list[str] | None):
    """The subcommand the arguments describe. tyro reports an argument error as a box of 6-9
    lines on stderr and exits 2; here it becomes one :class:`SelfModelError` line, with the
    subcommand's --help named. Help (exit 0) and tyro's warnings pass through unchanged."""
    import contextlib
    import io

    buf = io.StringIO()
    given = _ray_alone(list(sys.argv[1:] if argv is None else argv))
    try:
        with contextlib.redirect_stderr(buf):
            args = tyro.cli(commands(_train_preset(given)), args=given, prog="selfmodel",
                            description="Full-body visual self-models of robots.")
    except SystemExit as e:
        if e.code in (0, None):
            sys.stderr.write(buf.getvalue())
            raise
        raise SelfModelError(_one_line_parse_error(buf.getvalue(), given)) from None
    sys.stderr.write(buf.getvalue())
    return args


def _one_line_parse_error(box: str, argv: list[str]) -> str:
    """tyro's error box as one line: its first section (without the indented help texts), a
    list of subcommands if it gives one, and where to find the help. tyro draws the box with
    UTF-8 borders (the title in the top border) or, depending on the terminal, without
    borders (the title on a line of its own above a rule of dashes); both are read."""
    import re

    title, items = "", []  # items: None for a rule, else a content line with its indentation
    for line in re.sub(r"\x1b\[[0-9;]*m", "", box).splitlines():
        s = line.strip()
        if s.startswith("╭"):
            title = title or s.strip("╭╮─ ")
            continue
        if s.startswith("╰") or not s.strip("│|"):
            continue
        inner = line.rstrip()
        inner = inner.strip()[1:-1] if s[:1] in "│|" and s[-1:] in "│|" and len(s) > 1 else inner
        if inner.strip() and set(inner.strip()) <= set("─-"):
            items.append(None)
        elif inner.strip():
            items.append(inner)
    if not title and len(items) > 1 and items[0] is not None and items[1] is None:
        title, items = items[0].strip(), items[2:]
    sections: list[list[str]] = [[]]
    for item in items:
        if item is None:
            sections.append([])
        else:
            sections[-1].append(item)
    sections = [sec for sec in sections if sec]
    message = ""
    if sections:
        base = len(sections[0][0]) - len(sections[0][0].lstrip())
        message = " ".join(ln.strip() for ln in sections[0] if len(ln) - len(ln.lstrip()) - base <= 4)
        message += "".join("; " + " ".join(ln.strip() for ln in sec) for sec in sections[1:]
                           if sec[0].strip().startswith("Available subcommands"))
    if title and message.startswith("Expected"):  # e.g. "Missing subcommand": "Expected one of {...}"
        message = f"{title}: {message}"
    message = message[:1].lower() + message[1:]
    sub = argv[0] if argv and argv[0] in SUBCOMMANDS else None
    see = f"selfmodel {sub} --help" if sub else "selfmodel --help"
    return f"{' '.join(message.split()) or 'invalid arguments'} (see {see})"


def main(argv: list[str] | None = None) -> int:
    try:
        _parse(argv).execute()
    except SelfModelError as e:
        print(f"selfmodel: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("selfmodel: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `selfmodel robots | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
