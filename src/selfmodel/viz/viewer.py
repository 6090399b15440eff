"""The interactive web viewer: ``selfmodel view --run RUN`` (needs the ``view`` extra, viser).

A viser server, on 127.0.0.1 unless another host is asked for explicitly
(``allow_remote=True``, the CLI's ``--host``). Open the printed URL in a browser:

* one slider per joint (radians; metres for a prismatic joint, named with "(m)", in steps of
  1/100 of its range); the **belief mesh** (orange) follows the sliders: each change is
  meshed coarse to fine (:meth:`selfmodel.query.SelfModel.mesh`), first at
  ``preview_resolution`` (about a second on 2 CPU cores), then, if the sliders rest, at
  ``resolution``; the panel shows how long each took;
* when the model has an error bound (``model.has_bound``), the belief is coloured by the
  bound at its vertices (a colour map with the range in mm; a checkbox turns it off);
* toggles for the **true robot** (blue, from the URDF; ground truth the model never saw: its
  link meshes are added once and their frames move, :class:`~selfmodel.viz.viewer_scene.TrueBody`)
  and the **observed cloud** (the fused cloud of the dataset pose nearest in joint space; the
  panel says which pose and how far);
* a **target sphere** (position and radius) and the tasks of :mod:`selfmodel.tasks`: touch
  with any part, touch with the end effector (with an EE head), plan around the **obstacle**
  box (:mod:`selfmodel.viz.viewer_tasks`); the answer's trajectory plays back through the sliders;
* the **damage diagnosis** beside the run folder, when there is one.

Everything the viewer does with the self-model goes through the
:class:`~selfmodel.query.SelfModel` interface. The jobs live in their own modules: where it
listens (:mod:`~selfmodel.viz.viewer_server`), the meshing thread
(:mod:`~selfmodel.viz.viewer_mesher`), what it draws (:mod:`~selfmodel.viz.viewer_scene`) and
the tasks' panel (:mod:`~selfmodel.viz.viewer_tasks`); this module holds the viewer itself.
"""

from __future__ import annotations

import contextlib
import io
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.open import open_run
from ..tasks import Box, EEPredictor
from .viewer_mesher import MeshScheduler, MeshTiming
from .viewer_scene import BELIEF_RGB, ObservedCloud, TrueBody, bound_colors, bound_legend, colorbar_image, draw_belief
from .viewer_server import LOOPBACK, check_host, check_port_free, import_viser
from .viewer_tasks import TaskPanel, damage_summary, default_obstacle, load_ee_predictor


# ----------------------------------------------------------------------------------------
class SelfModelViewer:
    """A viser server showing a self-model's belief.

    Args:
        model: any :class:`~selfmodel.query.SelfModel`.
        robot: the true robot (:class:`~selfmodel.robots.Robot`) for the true-body toggle and
            the default obstacle; None hides it. The sliders span the model's
            :attr:`~selfmodel.query.SelfModel.joint_limits_rad`.
        dataset: a :class:`~selfmodel.data.Dataset` for the observed-cloud toggle, or None.
        run_dir: the run folder (EE head, damage records), or None.
        host, port: where to listen (port 0: any free port; see :attr:`port`).
        allow_remote: needed for a host other than the loopback.
        resolution, preview_resolution: marching-cubes resolutions of the refined and the
            first mesh after a slider change.
        cloud_points: points of the observed cloud shown.
        initial_joints: the first pose (default all 0, clipped to the limits).
        ee_predictor: the end-effector predictor of the tasks (default: the run's EE head, or
            the oracle's exact EE point).
    """

    def __init__(self, model: SelfModel, robot=None, dataset=None, run_dir: Path | None = None, *,
                 host: str = "127.0.0.1", port: int = 8080, allow_remote: bool = False, resolution: int = 80,
                 preview_resolution: int = 40, cloud_points: int = 4000, initial_joints=None,
                 ee_predictor: EEPredictor | None = None, verbose: bool = False) -> None:
        self.model = model
        self.robot = robot
        self.dataset = dataset
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.host = check_host(host, allow_remote)
        self.requested_port = int(port)
        self.resolution = int(resolution)
        self.preview_resolution = int(min(preview_resolution, resolution))
        self.cloud_points = int(cloud_points)
        self.verbose = verbose
        self.q_lower, self.q_upper = model.joint_limits_rad
        q0 = np.zeros(model.dof) if initial_joints is None else np.asarray(initial_joints, float).reshape(model.dof)
        self.q = np.clip(q0, self.q_lower, self.q_upper)
        self.ee_predictor = ee_predictor
        self.ee_note = ""
        if ee_predictor is None:
            try:
                self.ee_predictor = load_ee_predictor(self.run_dir, model)
            except SelfModelError as e:
                self.ee_note = f"the run's EE head does not load: {e}"
        self.server = None
        self.timings: list[MeshTiming] = []
        self.mesh_version = 0
        self.belief_mesh = None
        """The belief mesh drawn last (trimesh, world metres)."""
        self.belief_colors: np.ndarray | None = None
        """(V, 3) uint8 colours of its vertices by the error bound (None: the model has no bound)."""
        self.bound_range_m: tuple[float, float] | None = None
        """(min, max) of the bound over those vertices, metres."""
        self.true_body: TrueBody | None = None
        self.cloud: ObservedCloud | None = None
        self.tasks = TaskPanel(self)
        """The "Tasks" folder (target, obstacle, the tasks' buttons, playback)."""
        self._mesher = MeshScheduler(self._update_mesh, lambda e: self._set_status(f"**error**: {e}"),
                                     self.preview_resolution, self.resolution)
        self._draw_lock = threading.Lock()
        self._suspend_sliders = False
        self.handles: dict[str, Any] = {}
        self.gui: dict[str, Any] = {}

    # ----- life cycle ---------------------------------------------------------------------
    @property
    def port(self) -> int:
        if self.server is None:
            raise SelfModelError("the viewer is not running")
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        h = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{h}:{self.port}/"

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._mesher.stopped

    def start(self) -> "SelfModelViewer":
        """Start the server and draw the first belief (returns once it is drawn)."""
        viser = import_viser()
        check_port_free(self.host, self.requested_port)
        with contextlib.redirect_stdout(io.StringIO()) if not self.verbose else contextlib.nullcontext():
            server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=self.verbose)
        self.server = server
        if self.requested_port != 0 and server.get_port() != self.requested_port:  # viser moved to another port
            self.stop()
            raise SelfModelError(f"port {self.requested_port} on {self.host} is in use; pick another with --port")
        try:
            self._build_scene()
            self._build_gui()
            self._update_mesh(self.q, self.preview_resolution)
        except BaseException:
            self.stop()
            raise
        # the mesher refines the first mesh
        self._mesher.start(refine=self.q.copy() if self.preview_resolution < self.resolution else None)
        return self

    def stop(self) -> None:
        """Stop the server and its threads; the port is free when this returns."""
        self._mesher.stop()
        self.tasks.join()
        if self.server is not None:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
            self.server = None

    def __enter__(self) -> "SelfModelViewer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_idle(self, timeout: float = 60.0) -> bool:
        """Block until every requested mesh is drawn (True) or ``timeout`` passes (False)."""
        return self._mesher.wait_idle(timeout)

    # ----- scene --------------------------------------------------------------------------
    def _build_scene(self) -> None:
        s = self.server
        s.scene.set_up_direction("+z")
        lo, hi = (np.asarray(b, float) for b in self.model.bounds_m)
        c = (lo + hi) / 2
        c[2] = lo[2] + 0.35 * (hi[2] - lo[2])
        ext = float(np.max(hi - lo))
        s.initial_camera.look_at = tuple(c)
        s.initial_camera.position = tuple(c + np.array([1.1, -1.1, 0.75]) * ext * 0.75)
        s.scene.add_grid("/floor", width=float(hi[0] - lo[0]), height=float(hi[1] - lo[1]),
                         position=(float(c[0]), float(c[1]), float(lo[2])), cell_size=0.05)
        self.handles["cloud"] = None
        self.handles["belief"] = None
        if self.robot is not None:  # its link meshes, once; the sliders move their frames
            self.true_body = TrueBody(s, self.robot, self.q, visible=False)
        if self.dataset is not None:
            self.cloud = ObservedCloud(s, self.dataset, self.cloud_points)

    def _build_gui(self) -> None:
        s = self.server
        s.gui.main_panel.dock_right()
        gui = self.gui
        gui["status"] = s.gui.add_markdown("starting...")
        kinds = self.model.joint_kinds
        with s.gui.add_folder("Joints (rad; m for prismatic)" if "prismatic" in kinds else "Joints (rad)"):
            sliders = []
            for name, kind, lo, hi, v in zip(self.model.joint_names, kinds, self.q_lower, self.q_upper, self.q):
                label = f"{name} (m)" if kind == "prismatic" else name
                step = min(0.01, float(hi - lo) / 100.0)  # a finger's 4 cm in 0.4 mm steps
                h = s.gui.add_slider(label, min=float(lo), max=float(hi), step=step, initial_value=float(v))
                h.on_update(lambda _e: self._on_slider())
                sliders.append(h)
            gui["sliders"] = sliders
        with s.gui.add_folder("Show"):
            gui["show_belief"] = s.gui.add_checkbox("belief mesh", True)
            has_bound = self.model.has_bound
            gui["show_bound"] = s.gui.add_checkbox(
                "colour by error bound", has_bound, disabled=not has_bound,
                hint="the model's bound on |true - predicted| SDF at each vertex" if has_bound
                else "this model has no error bound")
            gui["bound_legend"] = s.gui.add_markdown("" if has_bound else "_This model has no error bound._")
            gui["bound_bar"] = s.gui.add_image(colorbar_image(), label="error bound, low to high", format="png",
                                               visible=has_bound)
            gui["show_true"] = s.gui.add_checkbox("true robot", False, disabled=self.robot is None,
                                                  hint=None if self.robot else "no robot given")
            gui["show_cloud"] = s.gui.add_checkbox("observed cloud", False, disabled=self.dataset is None,
                                                   hint=None if self.dataset is not None else "no dataset")
            gui["show_belief"].on_update(lambda _e: self._refresh_visibility())
            gui["show_bound"].on_update(lambda _e: self._redraw_belief())
            gui["show_true"].on_update(lambda _e: self._redraw_extras())
            gui["show_cloud"].on_update(lambda _e: self._redraw_extras())
            gui["cloud_note"] = s.gui.add_markdown("")
        self.tasks.build()
        dmg = damage_summary(self.run_dir)
        with s.gui.add_folder("Damage diagnosis", expand_by_default=bool(dmg)):
            gui["damage"] = s.gui.add_markdown(dmg or self._damage_note())

    def _damage_note(self) -> str:
        run = self.run_dir or "RUN"
        return f"_No diagnosis beside the run folder: run `selfmodel damage-experiment --run {run}` to make one._"

    def default_obstacle(self) -> Box:
        """The paper's obstacle for the robot (scaled to its bounds), or one over the middle of
        the scene bounds without a robot."""
        return default_obstacle(self.model, self.robot)

    def obstacle(self) -> Box:
        """The obstacle box the panel describes (a cube)."""
        return self.tasks.obstacle()

    # ----- joints and meshes --------------------------------------------------------------
    def slider_joints(self) -> np.ndarray:
        return np.array([h.value for h in self.gui["sliders"]], dtype=np.float64)

    def set_joints(self, q, wait: bool = False) -> None:
        """Move the sliders (and so the belief) to ``q``; with ``wait``, return once it is meshed."""
        q = np.clip(np.asarray(q, float).reshape(self.model.dof), self.q_lower, self.q_upper)
        self._suspend_sliders = True
        try:
            for h, v in zip(self.gui["sliders"], q):
                h.value = float(v)
        finally:
            self._suspend_sliders = False
        self._mesher.request(q)
        if wait:
            self.wait_idle()

    def _on_slider(self) -> None:
        if not self._suspend_sliders:
            self._mesher.request(self.slider_joints())

    def _update_mesh(self, q: np.ndarray, resolution: int) -> None:
        """Mesh the belief at ``q``, colour it by its bound, and draw it with the true body and
        the cloud at ``q`` in one batch."""
        q = np.asarray(q, float)
        t0 = time.perf_counter()
        try:
            mesh = self.model.mesh(q, resolution)
        except SelfModelError as e:
            mesh = None
            self._set_status(f"belief: {e}")
        dt = time.perf_counter() - t0
        colors, rng = None, None
        if mesh is not None and self.model.has_bound:
            colors, lo, hi = bound_colors(self.model, mesh.vertices, q)
            rng = (lo, hi)
            if hi - lo < 1e-6:  # one bound everywhere (the exact oracle's 0): nothing to colour
                colors = None
        with self._draw_lock, self.server.atomic():
            self.q = q
            if mesh is not None:
                self.belief_mesh, self.belief_colors, self.bound_range_m = mesh, colors, rng
                self._draw_belief()
                self.timings.append(MeshTiming(resolution, dt, len(mesh.faces)))
                self.mesh_version += 1
                self._set_status(f"belief at q = [{', '.join(f'{v:+.2f}' for v in q)}] rad: "
                                 f"{len(mesh.faces)} triangles, meshed at {resolution} in {dt:.2f} s")
            self._refresh_extras()

    def _draw_belief(self) -> None:
        """(Re)draw :attr:`belief_mesh`: vertex colours by the bound when shown, else plain."""
        gui = self.gui
        if self.belief_mesh is None:
            return
        colored = self.belief_colors is not None and bool(gui["show_bound"].value)
        self.handles["belief"] = draw_belief(self.server, self.belief_mesh, self.belief_colors if colored else None,
                                             visible=bool(gui["show_belief"].value))
        if self.bound_range_m is not None:
            gui["bound_legend"].content = bound_legend(self.bound_range_m, self.belief_colors is not None, colored)
        gui["bound_bar"].visible = colored

    def _redraw_belief(self) -> None:
        with self._draw_lock, self.server.atomic():
            self._draw_belief()

    def _redraw_extras(self) -> None:
        with self._draw_lock, self.server.atomic():
            self._refresh_extras()

    def _set_status(self, text: str) -> None:
        if "status" in self.gui:
            self.gui["status"].content = text

    def _refresh_visibility(self) -> None:
        if self.handles.get("belief") is not None:
            self.handles["belief"].visible = bool(self.gui["show_belief"].value)

    def _refresh_extras(self) -> None:
        """Pose the true robot at the current joints and show the nearest observed cloud, if shown."""
        s, gui = self.server, self.gui
        if s is None or "show_true" not in gui:
            return
        if self.true_body is not None:
            show = bool(gui["show_true"].value)
            if show and not np.array_equal(self.true_body.q_rad, self.q):
                self.true_body.move(self.q)
            self.true_body.visible = show
        if self.cloud is not None and gui["show_cloud"].value:
            gui["cloud_note"].content = self.cloud.show(self.q)
        else:
            if self.cloud is not None:
                self.cloud.hide()
            gui["cloud_note"].content = ""
        if self.cloud is not None:
            self.handles["cloud"] = self.cloud.handle

    # ----- tasks --------------------------------------------------------------------------
    @property
    def trajectory(self) -> np.ndarray | None:
        """(K, dof) the last task answer's joints, which :meth:`play` plays (None: none)."""
        return self.tasks.trajectory

    @trajectory.setter
    def trajectory(self, path) -> None:
        self.tasks.trajectory = None if path is None else np.asarray(path, dtype=np.float64)

    @property
    def last_task(self) -> dict | None:
        """The summary of the last :meth:`run_task`."""
        return self.tasks.last_task

    def run_task(self, task: str) -> dict:
        """Run one of :data:`~selfmodel.viz.viewer_tasks.TASKS` on the panel's target (and
        obstacle) from the current joints and play its trajectory. Returns a summary dict (also
        :attr:`last_task`); a task that fails says why in the panel and in ``error``."""
        return self.tasks.run(task)

    def play(self, seconds_per_step: float = 0.05, wait: bool = False) -> None:
        """Play :attr:`trajectory` through the sliders (the belief follows at preview resolution)."""
        self.tasks.play(seconds_per_step, wait)


def serve_run(run_dir: Path, host: str = "127.0.0.1", port: int = 8080, allow_remote: bool = False,
              resolution: int = 80, preview_resolution: int = 40, oracle: bool = False, *,
              data: str | Path | None = None, device: str = "cpu") -> SelfModelViewer:
    """A started viewer of a run folder's learned model (``oracle``: the exact SDF instead,
    differentiable w.r.t. the joints so that the touch tasks can descend on it), with its robot
    and dataset when they can be found (a URDF or a dataset that moved: no true body, no
    observed cloud; ``data``: the run's dataset at another place). The model computes on
    ``device``."""
    run_dir = Path(run_dir)
    model, robot, dataset = open_run(run_dir, oracle=oracle, robot_required=False, data=data, device=device)
    v = SelfModelViewer(model, robot, dataset, run_dir, host=host, port=port, allow_remote=allow_remote,
                        resolution=resolution, preview_resolution=preview_resolution)
    return v.start()


__all__ = ["BELIEF_RGB", "LOOPBACK", "SelfModelViewer", "check_host", "check_port_free", "damage_summary", "serve_run"]
