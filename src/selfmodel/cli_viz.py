"""Subcommands that show a self-model: ``view``, ``render``, ``figures``, ``report``.

Registered in :data:`selfmodel.cli.COMMANDS`; each is a frozen dataclass whose fields are the
options (``--help`` shows their docstrings) and whose :meth:`execute` runs it."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

from .cli_common import parse_joints
from .errors import SelfModelError


def _check_run_records(root: Path) -> None:
    """Refuse a run folder (or a folder of runs) whose run.json is unreadable or not a run
    record, with eval's message (figures and the report need none of the model's fields)."""
    from ._io import read_json_record
    from .run import RUN_FORMAT, RunFolder

    root = Path(root)
    if not root.is_dir():
        return  # the command itself reports a missing folder
    runs = [RunFolder(root)] if RunFolder(root).exists() else [RunFolder(p) for p in sorted(root.iterdir()) if p.is_dir()]
    for run in runs:
        if run.exists():
            read_json_record(run.path, RunFolder.RECORD, RUN_FORMAT, "run", ())


def _is_loopback(host: str) -> bool:
    import ipaddress

    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class View:
    """Serve the interactive web viewer of a run (viser): joint sliders, the belief mesh, the
    true robot, the observed cloud, targets, tasks and the damage diagnosis."""

    run: Path
    """Run folder."""
    port: int = 8080
    """Port to listen on (0: any free port). A port in use is an error."""
    host: str | None = None
    """Address to listen on (default 127.0.0.1, this machine only); naming another (e.g. 0.0.0.0) exposes it."""
    resolution: int = 64
    """Marching-cubes resolution of the belief once the sliders rest."""
    preview_resolution: int = 40
    """Resolution of the first mesh after a slider moves (about a second on 2 cores)."""
    oracle: bool = False
    """Show the exact SDF of the run's robot instead of the learned model (the upper bound)."""
    data: Path | None = None
    """The run's dataset, if it moved since training (default: where run.json says; it must be that dataset)."""
    seconds: float | None = None
    """Stop after this many seconds (default: run until Ctrl-C)."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes the belief meshes."""

    def execute(self) -> None:
        import time

        from .viz.viewer import serve_run

        host = self.host or "127.0.0.1"
        for name, v in (("--resolution", self.resolution), ("--preview-resolution", self.preview_resolution)):
            if v < 8:
                raise SelfModelError(f"{name} must be at least 8; got {v}")
        viewer = serve_run(self.run, host=host, port=self.port, allow_remote=self.host is not None,
                           resolution=self.resolution, preview_resolution=self.preview_resolution, oracle=self.oracle,
                           data=self.data, device=self.device)
        try:
            if not _is_loopback(host):
                print(f"selfmodel: warning: the viewer listens on {host}, not only on this machine: anyone who can "
                      f"reach port {viewer.port} of it can see the model and drive the tasks",
                      file=sys.stderr, flush=True)
            print(f"viewer of {self.run} at {viewer.url}  (Ctrl-C to stop)", flush=True)
            t_end = None if self.seconds is None else time.monotonic() + self.seconds
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass
        finally:
            viewer.stop()
        print("viewer stopped")


@dataclass(frozen=True)
class Render:
    """Write PNG renders of a run's belief: beside the true robot at a pose (Fig. 5B), or
    along a joint-space path (Fig. 6) with --to."""

    run: Path
    """Run folder."""
    out: Path | None = None
    """Output folder (default RUN/renders)."""
    pose: int | None = None
    """Dataset pose whose joints to render (default: the first test pose)."""
    q: str | None = None
    """Joint angles instead of --pose, radians, comma-separated (use --q=... for a leading minus)."""
    to: str | None = None
    """End joint angles of an interpolation strip from the pose, radians, comma-separated."""
    columns: int = 5
    """Poses along the interpolation strip (>= 2), both ends included: its columns."""
    views: tuple[str, ...] = ("front", "iso")
    """Viewpoints: front, side, back, top, iso, iso2."""
    size: tuple[int, int] = (320, 240)
    """Panel width and height, pixels."""
    resolution: int = 128
    """Marching-cubes resolution of the belief mesh."""
    oracle: bool = False
    """Render the exact SDF of the robot instead of the learned model."""
    data: Path | None = None
    """The run's dataset, if it moved since training (default: where run.json says; it must be that dataset)."""
    overwrite: bool = False
    """Replace existing PNG files."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        import time

        import numpy as np

        from .query.open import open_run
        from .viz import render as R

        if self.size[0] < 16 or self.size[1] < 16 or self.size[0] > 4096 or self.size[1] > 4096:
            raise SelfModelError(f"--size must be 16 to 4096 pixels a side; got {self.size[0]} {self.size[1]}")
        if self.resolution < 8:
            raise SelfModelError(f"--resolution must be at least 8; got {self.resolution}")
        R._views(self.views)  # an unknown view name is an error before any work
        model, robot, ds = open_run(self.run, dataset_required=self.q is None, data=self.data)
        if self.q is not None and self.pose is not None:
            raise SelfModelError("give --pose or --q, not both")
        limits = (robot.joint_names, robot.q_lower_rad, robot.q_upper_rad)
        if self.q is not None:
            q = parse_joints(self.q, model.dof, "--q", limits)
            what = "joints"
        else:
            idx = self.pose
            if idx is None:
                test = [i for i in model.record.split["test"] if i < len(ds)]
                idx = test[0] if test else 0
            if not 0 <= idx < len(ds):
                raise SelfModelError(f"--pose must be in [0, {len(ds) - 1}]; got {idx}")
            q = ds.joints_rad[idx]
            what = f"pose {idx}"
        if self.oracle:
            from .query.oracle import OracleSelfModel

            model = OracleSelfModel(robot)
        model.to(self.device)
        q1 = None
        if self.to:
            if self.columns < 2:
                raise SelfModelError(f"--columns must be at least 2; got {self.columns}")
            q1 = parse_joints(self.to, model.dof, "--to", limits)
        from .run import RunFolder

        out = self.out if self.out is not None else RunFolder(self.run).renders
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SelfModelError(f"cannot create {out}: {e.strerror or e}") from None
        name = "interpolation.png" if self.to else "belief_vs_true.png"
        path = out / name
        if path.exists() and not self.overwrite:
            raise SelfModelError(f"output file exists: {path} (use --overwrite to replace it)")
        t0 = time.perf_counter()
        if q1 is not None:
            img = R.render_interpolation(model, robot, q, q1, self.columns, self.views[0] if self.views else "iso",
                                         self.size, self.resolution, progress=not self.quiet)
        else:
            img = R.render_belief_vs_true(model, robot, np.asarray(q), self.views, self.size, self.resolution)
        R.save_png(path, img)
        robot.close()
        print(f"wrote {path} ({img.shape[1]} x {img.shape[0]}, {what}, {time.perf_counter() - t0:.1f} s)")


@dataclass(frozen=True)
class Figures:
    """Make the paper's figures from the JSON a run's stages wrote (eval, training metrics,
    tasks, damage); say which inputs are missing."""

    run: Path
    """Run folder."""
    out: Path | None = None
    """Output folder (default RUN/figures)."""
    only: tuple[str, ...] = ()
    """Only these: chamfer, learning_curves, tasks, ee_generalization, damage."""

    def execute(self) -> None:
        from .viz.figures import make_figures

        _check_run_records(self.run)
        results = make_figures(self.run, self.out, self.only or None)
        wrote = 0
        for r in results:
            for p in r.paths:
                print(f"wrote {p}")
                wrote += 1
            if r.reason:
                print(f"skipped {r.name}: {r.reason}")
        if wrote == 0:
            raise SelfModelError(f"no figure could be made from {self.run} (see the reasons above)")


@dataclass(frozen=True)
class Report:
    """Write report.html in a run folder (or a folder of runs, like the demo's): figures,
    renders and tables beside the paper's numbers."""

    run: Path
    """Run folder, or a folder holding run folders."""
    no_renders: bool = False
    """Skip the belief renders (faster)."""
    resolution: int = 96
    """Marching-cubes resolution of the rendered belief meshes."""
    data: Path | None = None
    """With a single run: its dataset, if it moved since training (it must be that dataset)."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-models compute the rendered beliefs."""
    quiet: bool = False
    """No progress bar."""

    def execute(self) -> None:
        from .viz.report import write_report

        _check_run_records(self.run)
        path = write_report(self.run, renders=not self.no_renders, resolution=self.resolution, data=self.data,
                            device=self.device, progress=not self.quiet)
        print(f"wrote {path}")


__all__ = ["View", "Render", "Figures", "Report"]
