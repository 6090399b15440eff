"""The interactive web viewer: ``selfmodel view --run RUN`` (needs the ``view`` extra, viser).

A viser server, on 127.0.0.1 unless another host is asked for explicitly
(``allow_remote=True``, the CLI's ``--host``). Open the printed URL in a browser:

* one slider per joint; the **belief mesh** (orange) follows the sliders: each change is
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
:class:`~selfmodel.query.SelfModel` interface.
"""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.open import open_run
from ..tasks import Box, EEPredictor, paper_obstacle
from .viewer_scene import TrueBody, bound_colors, colorbar_image
from .viewer_tasks import TASKS, TaskOutcome, damage_summary, load_ee_predictor, resample_path, run_task

LOOPBACK = ("127.0.0.1", "localhost", "::1")
BELIEF_RGB = (237, 140, 51)
CLOUD_RGB = (40, 40, 40)
TARGET_RGB = (26, 191, 64)
OBSTACLE_RGB = (217, 38, 38)
TASK_LABELS = {"touch_any": "touch with any part", "touch_ee": "touch with the end effector",
               "avoid": "plan around the obstacle"}


def check_port_free(host: str, port: int) -> None:
    """Raise a one-line error if ``host:port`` cannot be bound (port 0: any free port)."""
    if port == 0:
        return
    if not (0 < port < 65536):
        raise SelfModelError(f"port must be between 1 and 65535; got {port}")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    s = socket.socket(family, socket.SOCK_STREAM)
    try:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds (ignores TIME_WAIT)
        s.bind((host, port))
    except OSError as e:
        if e.errno in (98, 48, 10048):  # EADDRINUSE on Linux, macOS, Windows
            raise SelfModelError(f"port {port} on {host} is in use; pick another with --port") from None
        raise SelfModelError(f"cannot listen on {host}:{port}: {e.strerror or e}") from None
    finally:
        s.close()


def check_host(host: str, allow_remote: bool) -> str:
    if host in LOOPBACK:
        return host
    if not allow_remote:
        raise SelfModelError(f"the viewer serves on 127.0.0.1 only unless asked: to listen on {host}, "
                             "pass allow_remote=True (the CLI does so for an explicit --host)")
    return host


@dataclass
class MeshTiming:
    resolution: int
    seconds: float
    triangles: int


def _import_viser():
    try:
        import viser
    except ImportError:
        raise SelfModelError("the viewer needs viser: pip install 'selfmodel[view]'") from None
    return viser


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
        self.trajectory: np.ndarray | None = None
        self.last_task: dict | None = None
        self._cloud_pose: int | None = None
        self._cond = threading.Condition()
        self._draw_lock = threading.Lock()
        self._pending: np.ndarray | None = None
        self._refine: np.ndarray | None = None
        self._stop = False
        self._busy = False
        self._worker: threading.Thread | None = None
        self._play_thread: threading.Thread | None = None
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

    def start(self) -> "SelfModelViewer":
        """Start the server and draw the first belief (returns once it is drawn)."""
        viser = _import_viser()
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
        if self.preview_resolution < self.resolution:
            self._refine = self.q.copy()  # the worker refines the first mesh
        self._worker = threading.Thread(target=self._work, name="selfmodel-viewer-mesher", daemon=True)
        self._worker.start()
        return self

    def stop(self) -> None:
        """Stop the server and its threads; the port is free when this returns."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        for t in (self._worker, self._play_thread):
            if t is not None and t is not threading.current_thread():
                t.join(timeout=30)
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
        t_end = time.monotonic() + timeout
        with self._cond:
            while self._pending is not None or self._busy or self._refine is not None:
                left = t_end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
        return True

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

    def _build_gui(self) -> None:
        s = self.server
        s.gui.main_panel.dock_right()
        gui = self.gui
        gui["status"] = s.gui.add_markdown("starting...")
        with s.gui.add_folder("Joints (rad)"):
            sliders = []
            for name, lo, hi, v in zip(self.model.joint_names, self.q_lower, self.q_upper, self.q):
                h = s.gui.add_slider(name, min=float(lo), max=float(hi), step=0.01, initial_value=float(v))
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
        self._build_task_gui()
        dmg = damage_summary(self.run_dir)
        with s.gui.add_folder("Damage diagnosis", expand_by_default=bool(dmg)):
            gui["damage"] = s.gui.add_markdown(dmg or self._damage_note())

    def _damage_note(self) -> str:
        run = self.run_dir or "RUN"
        return f"_No diagnosis beside the run folder: run `selfmodel damage-experiment --run {run}` to make one._"

    def default_obstacle(self) -> Box:
        """The paper's obstacle for the robot (scaled to its bounds), or one over the middle of
        the scene bounds without a robot."""
        if self.robot is not None:
            return paper_obstacle(self.robot)
        lo, hi = (np.asarray(b, float) for b in self.model.bounds_m)
        edge = 0.2 * (hi[2] - lo[2]) / 0.84
        c = ((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.4 * (hi[2] - lo[2]) / 0.84 + edge / 2)
        return Box(tuple(float(x) for x in c), (edge, edge, edge))

    def _build_task_gui(self) -> None:
        s, gui = self.server, self.gui
        lo, hi = (np.asarray(b, float) for b in self.model.bounds_m)
        tgt0 = lo + (hi - lo) * np.array([0.75, 0.5, 0.3])
        box = self.default_obstacle()
        no_ee = self.ee_predictor is None
        with s.gui.add_folder("Tasks"):
            gui["target"] = s.gui.add_vector3("target (m)", tuple(float(x) for x in tgt0), step=0.01)
            gui["radius"] = s.gui.add_number("radius (m)", 0.02, min=0.005, max=0.2, step=0.005)
            gui["show_obstacle"] = s.gui.add_checkbox("obstacle", False)
            gui["obstacle"] = s.gui.add_vector3("obstacle centre (m)", tuple(float(x) for x in box.center_m), step=0.01)
            gui["obstacle_size"] = s.gui.add_number("obstacle size (m)", float(box.size_m[0]), min=0.02, max=1.0,
                                                    step=0.01)
            gui["margin"] = s.gui.add_number("collision margin (m)", 0.02, min=0.0, max=0.2, step=0.005)
            gui["margin_bound"] = s.gui.add_checkbox("margin: the error bound", False, disabled=not self.model.has_bound,
                                                     hint=None if self.model.has_bound else "this model has no error bound")
            for t in TASKS:
                gui[t] = s.gui.add_button(TASK_LABELS[t], disabled=t != "touch_any" and no_ee)
            gui["play"] = s.gui.add_button("play the trajectory", disabled=True)
            note = self.ee_note or ("touching with the end effector and planning need the run's EE head "
                                    "(`selfmodel ee-head --run RUN`)" if no_ee else "")
            gui["task_note"] = s.gui.add_markdown(f"_{note}_" if note else "")
        for k in ("target", "radius", "show_obstacle", "obstacle", "obstacle_size"):
            gui[k].on_update(lambda _e: self._draw_task_objects())
        for t in TASKS:
            gui[t].on_click(lambda _e, t=t: self.run_task(t))
        gui["play"].on_click(lambda _e: self.play())
        self._draw_task_objects()

    def obstacle(self) -> Box:
        """The obstacle box the panel describes (a cube)."""
        size = float(self.gui["obstacle_size"].value)
        return Box(tuple(float(x) for x in self.gui["obstacle"].value), (size, size, size))

    def _draw_task_objects(self) -> None:
        s, gui = self.server, self.gui
        c = np.asarray(gui["target"].value, float)
        r = float(gui["radius"].value)
        box = self.obstacle()
        with s.atomic():
            self.handles["target"] = s.scene.add_icosphere("/target", radius=r, color=TARGET_RGB, position=tuple(c))
            self.handles["obstacle"] = s.scene.add_box("/obstacle", color=OBSTACLE_RGB, dimensions=box.size_m,
                                                       position=box.center_m, opacity=0.6,
                                                       visible=bool(gui["show_obstacle"].value))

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
        self._request(q)
        if wait:
            self.wait_idle()

    def _on_slider(self) -> None:
        if not self._suspend_sliders:
            self._request(self.slider_joints())

    def _request(self, q: np.ndarray) -> None:
        with self._cond:
            self._pending = np.array(q, dtype=np.float64)
            self._cond.notify_all()

    def _work(self) -> None:
        """Mesh the latest requested joints at the preview resolution, then, unless another
        request comes within 0.3 s, at the full resolution."""
        while True:
            with self._cond:
                while self._pending is None and self._refine is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                if self._pending is None:
                    self._cond.wait_for(lambda: self._pending is not None or self._stop, timeout=0.3)
                    if self._stop:
                        return
                if self._pending is not None:
                    q, res = self._pending, self.preview_resolution
                    self._pending = None
                else:
                    q, res = self._refine, self.resolution
                self._refine = None
                self._busy = True
            refine = None
            try:
                self._update_mesh(q, res)
                if res < self.resolution:
                    refine = q
            except Exception as e:  # keep serving; say what went wrong
                self._set_status(f"**error**: {e}")
            finally:
                with self._cond:
                    self._busy = False
                    if self._pending is None:
                        self._refine = refine
                    self._cond.notify_all()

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
        import trimesh

        mesh, gui, s = self.belief_mesh, self.gui, self.server
        if mesh is None:
            return
        visible = bool(gui["show_belief"].value)
        v = np.asarray(mesh.vertices, np.float32)
        f = np.asarray(mesh.faces, np.uint32)
        colored = self.belief_colors is not None and bool(gui["show_bound"].value)
        if colored:
            rgba = np.c_[self.belief_colors, np.full(len(v), 255, np.uint8)]
            self.handles["belief"] = s.scene.add_mesh_trimesh(
                "/belief", trimesh.Trimesh(v, f, vertex_colors=rgba, process=False), visible=visible)
        else:
            self.handles["belief"] = s.scene.add_mesh_simple("/belief", v, f, color=BELIEF_RGB, visible=visible)
        if self.bound_range_m is not None:
            lo, hi = self.bound_range_m
            if self.belief_colors is None:
                text = f"**error bound**: {1e3 * lo:.1f} mm at every vertex of the belief"
            elif colored:
                text = (f"**error bound** at the belief's vertices: {1e3 * lo:.1f} mm (dark violet) to "
                        f"{1e3 * hi:.1f} mm (yellow)")
            else:
                text = f"_error bound ({1e3 * lo:.1f} to {1e3 * hi:.1f} mm) not shown_"
            gui["bound_legend"].content = text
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
        if self.dataset is not None and gui["show_cloud"].value:
            qs = self.dataset.joints_rad
            k = int(np.argmin(np.linalg.norm(qs - self.q, axis=1)))
            if k != self._cloud_pose or self.handles.get("cloud") is None:
                pts = self.dataset[k].points_m
                if len(pts) > self.cloud_points:
                    pts = pts[np.random.default_rng(k).choice(len(pts), self.cloud_points, replace=False)]
                self.handles["cloud"] = s.scene.add_point_cloud("/cloud", np.asarray(pts, np.float32), CLOUD_RGB,
                                                                point_size=0.004)
                self._cloud_pose = k
            self.handles["cloud"].visible = True
            gui["cloud_note"].content = (f"observed cloud of dataset pose {k} "
                                         f"(|dq| = {np.linalg.norm(qs[k] - self.q):.2f} rad from the sliders)")
        else:
            if self.handles.get("cloud") is not None:
                self.handles["cloud"].visible = False
            gui["cloud_note"].content = ""

    # ----- tasks --------------------------------------------------------------------------
    def run_task(self, task: str) -> dict:
        """Run one of :data:`~selfmodel.viz.viewer_tasks.TASKS` on the panel's target (and
        obstacle) from the current joints and play its trajectory. Returns a summary dict (also
        :attr:`last_task`); a task that fails says why in the panel and in ``error``."""
        gui = self.gui
        gui["task_note"].content = f"running {TASK_LABELS.get(task, task)}..."
        try:
            if task == "avoid" and not gui["show_obstacle"].value:
                gui["show_obstacle"].value = True
            margin = "bound" if gui["margin_bound"].value else float(gui["margin"].value)
            out: TaskOutcome = run_task(task, self.model, np.asarray(gui["target"].value, float), float(gui["radius"].value),
                                        self.q.copy(), ee=self.ee_predictor, obstacle=self.obstacle(), margin_m=margin)
        except SelfModelError as e:
            gui["task_note"].content = f"**{TASK_LABELS.get(task, task)} failed**: {e}"
            self.last_task = {"task": task, "error": str(e)}
            return self.last_task
        path = resample_path(out.path_rad) if out.path_rad is not None else None
        self.trajectory = path
        gui["play"].disabled = path is None
        msg = f"{TASK_LABELS[task]}: {out.status} in {out.seconds:.2f} s"
        if np.isfinite(out.predicted_distance_m):
            msg += f", predicted distance {1e3 * out.predicted_distance_m:.1f} mm"
        if path is None:
            msg += " (no trajectory to play)"
        gui["task_note"].content = msg
        self.last_task = {**out.to_dict(), "steps": 0 if path is None else len(path)}
        self.play()
        return self.last_task

    def play(self, seconds_per_step: float = 0.05, wait: bool = False) -> None:
        """Play :attr:`trajectory` through the sliders (the belief follows at preview resolution)."""
        if self.trajectory is None:
            return
        traj = self.trajectory

        def run():
            for q in traj:
                if self._stop:
                    return
                self.set_joints(q)
                time.sleep(seconds_per_step)

        if self._play_thread is None or not self._play_thread.is_alive():
            self._play_thread = threading.Thread(target=run, name="selfmodel-viewer-play", daemon=True)
            self._play_thread.start()
        if wait:
            self._play_thread.join()
            self.wait_idle()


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
