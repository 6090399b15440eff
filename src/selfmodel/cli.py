"""The ``selfmodel`` command line. Every subcommand is a frozen dataclass; ``--help`` shows
each field's docstring. User errors print one line and exit non-zero."""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Union

import tyro

from .cli_common import parse_joints, print_summary, print_table
from .cli_damage import Adapt, DamageExperiment, Diagnose  # resilience subcommands
from .cli_real import PlanPoses, RosbagOptions  # real-robot subcommands (imports nothing heavy)
from .cli_tasks import EEHead, Task  # planning subcommands
from .cli_viz import Figures, Render, Report, View  # seeing subcommands
from .errors import SelfModelError
from .run import RunFolder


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
                for j, l, u in zip(r.joint_names, r.q_lower_rad, r.q_upper_rad):
                    print(f"    {j:<18} [{l:+.4f}, {u:+.4f}] rad")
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
        lo, hi = r.scene_bounds()
        print(f"bounds    min {lo.tolist()} max {hi.tolist()} m")
        print_table(
            [[j["name"], f"{j['lower_rad']:+.4f}", f"{j['upper_rad']:+.4f}"] for j in d["joints"]],
            ["joint", "lower (rad)", "upper (rad)"],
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
    """Observe the robot after a damage: 'intact', 'stuck:JOINT:DEG' (a broken motor, e.g. stuck:elbow:90) or
    'stick:LENGTH_M:RADIUS_M[:DX,DY,DZ]' (a stick on the end effector, e.g. stick:0.15:0.01). The joints recorded are
    the commanded ones; the scene bounds stay the intact robot's."""

    def execute(self) -> None:
        from .robots.damage import Damage
        from .data.collect_job import collect_dataset, rig_for
        from .robots import load_robot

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
    """Train a self-model sdf(x, q) from a dataset's joint angles and observed clouds."""

    data: Path
    """Dataset folder."""
    out: Path
    """Run folder (weights, config, normalizer, split, metrics)."""
    preset: Literal["fast", "paper"] = "fast"
    """'fast' (ours, for CPUs) or 'paper' (the published network and loss)."""
    minutes: float | None = None
    """Training budget in minutes (default: the preset's, 15)."""
    steps: int | None = None
    """Stop after this many steps instead of a time budget (deterministic for a seed)."""
    seed: int | None = None
    """Seed (default 0)."""
    resume: bool = False
    """Continue a killed or finished run (up to the new budget)."""
    overwrite: bool = False
    """Replace an existing run at --out, with everything derived from its weights (EE heads,
    eval, tasks/, figures/)."""
    device: str | None = None
    """'cpu' (default) or 'cuda'."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        from .train import preset_config, train

        if self.minutes is not None and not self.minutes > 0:
            raise SelfModelError(f"--minutes must be positive; got {self.minutes}")
        if self.steps is not None and self.steps < 1:
            raise SelfModelError(f"--steps must be at least 1; got {self.steps}")
        cfg = preset_config(self.preset, minutes=self.minutes, steps=self.steps, seed=self.seed, device=self.device)
        out = train(self.data, self.out, cfg, resume=self.resume, overwrite=self.overwrite, progress=not self.quiet)
        from .train.checkpoint import read_run

        st = read_run(out)["status"]
        print(f"trained {self.preset} for {st['step']} steps ({st['seconds'] / 60:.1f} min) -> {out}")


@dataclass(frozen=True)
class Eval:
    """Evaluate a run on held-out poses: Chamfer-L1 to the true mesh and to the observed cloud,
    nearest-neighbour and random baselines, SDF error vs the exact oracle, IoU, mesh time."""

    run: Path
    """Run folder."""
    data: Path | None = None
    """Dataset (default: the one the run was trained on)."""
    split: Literal["test", "val", "train"] = "test"
    """Which poses."""
    poses: int | None = None
    """Only the first N poses of the split."""
    resolution: int = 256
    """Marching-cubes resolution along the longest side of the bounds."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        from .query.evaluate import EvalConfig, evaluate, markdown_table

        if self.poses is not None and self.poses < 1:
            raise SelfModelError(f"--poses must be at least 1; got {self.poses}")
        res = evaluate(self.run, self.data, EvalConfig(split=self.split, poses=self.poses, resolution=self.resolution),
                       progress=not self.quiet)
        print(markdown_table(res))
        print(f"wrote {RunFolder(self.run).eval_json} and {RunFolder(self.run).eval_md}")


@dataclass(frozen=True)
class Interpolate:
    """Write belief meshes along a straight path in joint space."""

    run: Path
    """Run folder."""
    from_: Annotated[str, tyro.conf.arg(name="from")]
    """Start joints, radians, comma-separated."""
    to: str
    """End joints, radians, comma-separated."""
    steps: int = 5
    """Number of meshes (>= 2), both ends included."""
    out: Path = Path("interpolation")
    """Output folder for step_XX.ply."""
    resolution: int = 192
    """Marching-cubes resolution."""

    def execute(self) -> None:
        import numpy as np

        from .query.learned import LearnedSelfModel
        from .query.meshing import model_mesh

        model = LearnedSelfModel.load(self.run)
        limits = (model.joint_names, model.normalizer.q_lower_rad, model.normalizer.q_upper_rad)
        q0 = parse_joints(self.from_, model.dof, "--from", limits)
        q1 = parse_joints(self.to, model.dof, "--to", limits)
        if self.steps < 2:
            raise SelfModelError(f"--steps must be at least 2; got {self.steps}")
        try:
            self.out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SelfModelError(f"cannot create {self.out}: {e.strerror or e}") from None
        for k, a in enumerate(np.linspace(0.0, 1.0, self.steps)):
            path = self.out / f"step_{k:02d}.ply"
            if path.exists():
                raise SelfModelError(f"output file exists: {path}")
            mesh = model_mesh(model, (1 - a) * q0 + a * q1, self.resolution)
            mesh.export(path)
            print(f"wrote {path} ({len(mesh.faces)} triangles)")


@dataclass(frozen=True)
class Demo:
    """The tour on the built-in arm, end to end: collect a dataset, train the fast self-model,
    evaluate it against the true geometry and the baselines, train its end-effector head, run
    the three planning tasks, diagnose one damage case and recover from it by training on 50 new
    observations, and write report.html."""

    out: Path = Path("runs/demo")
    """Demo folder (reused: finished steps are not repeated)."""
    poses: int = 1000
    """Poses to collect."""
    workers: int = 2
    """Parallel worker processes for the collection."""
    minutes: float = 5.0
    """Training budget of the fast model, minutes."""
    eval_poses: int = 5
    """Test poses to evaluate."""
    tasks: int = 10
    """Planning tasks of each kind (the benchmark runs 100)."""
    damage: str = "stuck:elbow:90"
    """The damage case to diagnose ('stuck:JOINT:DEG' or 'stick:LENGTH:RADIUS')."""
    recover: bool = True
    """Recover from the damage: continue training on 50 new observations (about 1.5 min; off in --quick)."""
    quick: bool = False
    """A first look in under 3 minutes: 300 poses, 1 minute of training, 3 tasks of each kind, no
    recovery step, lower accuracy (labelled so in the report)."""

    def execute(self) -> None:
        from .cli_tasks import EEHead, Task
        from .robots.damage import Damage
        from .damage.diagnose import diagnose
        from .damage.experiment import _slug, collect_case
        from .damage.recover import AdaptConfig, adapt, poses_for_train_count
        from .data.collect_job import collect_dataset, rig_for
        from ._io import atomic_write_json
        from .query.evaluate import EvalConfig, evaluate, markdown_table
        from .query.learned import LearnedSelfModel
        from .robots import load_robot
        from .train import preset_config, train
        from .train.checkpoint import read_run
        from .viz.report import write_report

        t_start = time.perf_counter()

        def say(text: str) -> None:
            el = int(time.perf_counter() - t_start)
            print(f"{text}  [{el // 60}:{el % 60:02d} elapsed]", flush=True)

        poses, minutes, n_tasks, n_eval = self.poses, self.minutes, self.tasks, self.eval_poses
        if self.quick:
            poses, minutes, n_tasks, n_eval = min(poses, 300), 1.0, 3, 2
        robot = load_robot("wx200")
        data = self.out / "data"
        say(f"[demo 1/7] collecting {poses} poses of wx200 with the paper's five-camera rig into {data}")
        resume = (data / "dataset.json").exists()
        ds = collect_dataset(data, robot, poses, rig=rig_for(robot), workers=self.workers, resume=resume)
        print_summary(ds.summary())
        ds.export_ply(0, self.out / "pose0.ply")
        run = self.out / "run-fast"
        cfg = preset_config("fast", minutes=minutes)
        done = RunFolder(run).exists() and read_run(run)["status"].get("done")
        if done:
            say(f"[demo 2/7] reusing the trained model in {run}")
        else:
            say(f"[demo 2/7] training the fast self-model for {minutes:g} min (joint angles + clouds only)")
            train(data, run, cfg, resume=RunFolder(run).exists())
        say(f"[demo 3/7] evaluating on {n_eval} test poses (belief meshes vs the true robot and the baselines)")
        res = evaluate(run, data, EvalConfig(poses=n_eval))
        print(markdown_table(res))
        say("[demo 4/7] training the end-effector head on the frozen kinematic branch, and the from-scratch baseline")
        if not RunFolder(run).ee_head.exists():
            EEHead(run=run).execute()
        if not RunFolder(run).ee_scratch.exists():
            EEHead(run=run, scratch=True).execute()
        say(f"[demo 5/7] the three planning tasks through the self-model, {n_tasks} each, scored in the true geometry")
        for kind in ("touch-any", "touch-ee", "avoid"):
            try:
                Task(kind=kind, run=str(run), n=n_tasks, overwrite=True).execute()
            except SelfModelError as e:  # the tour goes on; the report lists what is missing
                print(f"[demo] {kind} not run: {e}")
        say(f"[demo 6/7] damage: the robot is changed ({self.damage}); the self-model notices and says what changed")
        dmg = Damage.parse(self.damage)
        obs = self.out / f"observed-{_slug(self.damage)}"
        collect_case(ds, dmg, obs, 5, seed=1)
        model = LearnedSelfModel.load(run)
        diag, record = diagnose(model, obs, data, poses=5)
        print(diag.text())
        RunFolder(run).damage.mkdir(exist_ok=True)
        atomic_write_json(RunFolder(run).damage / "diagnosis.json", {**record, "quick": self.quick})
        if self.recover and not self.quick:
            adapted = RunFolder(run).damage / "adapted"
            if RunFolder(adapted).adapt.exists():
                say(f"[demo 7/7] reusing the recovered model in {adapted}")
            else:
                say("[demo 7/7] recovery: continued training on 50 new observations of the changed robot")
                new = collect_case(ds, dmg, self.out / f"observed-{_slug(self.damage)}-50", poses_for_train_count(50, 1000), seed=1000,
                                  workers=self.workers)
                res_a = adapt(run, new.path, adapted, AdaptConfig(epochs=100, report_every=25, eval_poses=3, resolution=96),
                              eval_data=obs, overwrite=adapted.exists(), progress=True)
                print(f"belief error on the changed robot: {res_a['before_m'] * 1e3:.1f} mm before, "
                      f"{res_a['after_m'] * 1e3:.1f} mm after ({res_a['train_seconds']:.0f} s of training)")
        else:
            say("[demo 7/7] recovery skipped" + (" (--quick)" if self.quick else ""))
        report = write_report(self.out)
        label = " (quick: lower accuracy than the full demo)" if self.quick else ""
        say(f"[demo] done{label}: report {report.resolve()}")
        print(f"[demo] dataset {data}, run {run} (eval.json, eval.md, tasks/), pose 0 cloud {self.out / 'pose0.ply'}")


COMMANDS = Union[
    Annotated[Robots, tyro.conf.subcommand("robots")],
    Annotated[Collect, tyro.conf.subcommand("collect")],
    Annotated[Ingest, tyro.conf.subcommand("ingest")],
    Annotated[PlanPoses, tyro.conf.subcommand("plan-poses")],
    Annotated[Info, tyro.conf.subcommand("info")],
    Annotated[ExportPly, tyro.conf.subcommand("export-ply")],
    Annotated[Train, tyro.conf.subcommand("train")],
    Annotated[Eval, tyro.conf.subcommand("eval")],
    Annotated[Interpolate, tyro.conf.subcommand("interpolate")],
    Annotated[Demo, tyro.conf.subcommand("demo")],
    Annotated[Task, tyro.conf.subcommand("task")],
    Annotated[EEHead, tyro.conf.subcommand("ee-head")],
    Annotated[Diagnose, tyro.conf.subcommand("diagnose")],
    Annotated[Adapt, tyro.conf.subcommand("adapt")],
    Annotated[DamageExperiment, tyro.conf.subcommand("damage-experiment")],
    Annotated[View, tyro.conf.subcommand("view")],
    Annotated[Render, tyro.conf.subcommand("render")],
    Annotated[Figures, tyro.conf.subcommand("figures")],
    Annotated[Report, tyro.conf.subcommand("report")],
]


def _parse(argv: list[str] | None):
    """The subcommand the arguments describe. tyro reports an argument error as a box of 6-9
    lines on stderr and exits 2; here it becomes one :class:`SelfModelError` line, with the
    subcommand's --help named. Help (exit 0) and tyro's warnings pass through unchanged."""
    import contextlib
    import io

    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            args = tyro.cli(COMMANDS, args=argv, prog="selfmodel", description="Full-body visual self-models of robots.")
    except SystemExit as e:
        if e.code in (0, None):
            sys.stderr.write(buf.getvalue())
            raise
        given = list(sys.argv[1:] if argv is None else argv)
        raise SelfModelError(_one_line_parse_error(buf.getvalue(), given)) from None
    sys.stderr.write(buf.getvalue())
    return args


def _one_line_parse_error(box: str, argv: list[str]) -> str:
    """tyro's error box as one line: its first section (without the indented help texts), a
    list of subcommands if it gives one, and where to find the help. tyro draws the box with
    UTF-8 borders (the title in the top border) or, depending on the terminal, without
    borders (the title on a line of its own above a rule of dashes); both are read."""
    import re
    import typing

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
    names = {getattr(m, "name", None) for a in typing.get_args(COMMANDS) for m in typing.get_args(a)[1:]}
    sub = argv[0] if argv and argv[0] in names else None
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
