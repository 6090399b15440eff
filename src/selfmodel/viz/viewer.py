"""The interactive web viewer: ``selfmodel view --run RUN`` (needs the ``view`` extra, viser).

A viser server, on 127.0.0.1 unless another host is asked for explicitly
(``allow_remote=True``, the CLI's ``--host``). Open the printed URL in a browser:

* one slider per joint; the **belief mesh** (orange) follows the sliders: each change is
  meshed with the coarse-to-fine mesher of :mod:`selfmodel.query.meshing`, first at
  ``preview_resolution`` (about a second on 2 CPU cores), then, if the sliders rest, at
  ``resolution``; the panel shows how long each took;
* toggles for the **true robot** (blue, from the URDF; ground truth the model never saw) and
  the **observed cloud** (the fused cloud of the dataset pose nearest in joint space; the
  panel says which pose and how far);
* a **target sphere** (position and radius) and the tasks of :mod:`selfmodel.tasks` when that
  package offers them: touch with any part, touch with the end effector (with an EE head),
  plan around the **obstacle** box; the answer's trajectory plays back through the sliders;
* the **damage diagnosis** of the run folder's damage JSON, when there is one.

Everything the viewer does with the self-model goes through the
:class:`~selfmodel.query.SelfModel` interface.
"""

from __future__ import annotations

import inspect
import json
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.learned import LearnedSelfModel
from ..query.meshing import model_mesh
from ..query.oracle import DifferentiableOracle
from ..query.open import open_run
from ..run import RunFolder
from ..tasks.ee_head import EEPredictor
from ..tasks.geometry import Box, box_surface_points
from ..tasks.planning import CollisionChecker
from .figures import damage_files

LOOPBACK = ("127.0.0.1", "localhost", "::1")
BELIEF_RGB = (237, 140, 51)
TRUE_RGB = (115, 148, 191)
CLOUD_RGB = (40, 40, 40)
TARGET_RGB = (26, 191, 64)
OBSTACLE_RGB = (217, 38, 38)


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
# optional stages, imported lazily
# ----------------------------------------------------------------------------------------
def _call_mapped(fn: Callable, values: dict[str, Any]):
    """Call ``fn`` with the arguments among ``values`` that its signature names; raise
    SelfModelError when a required one is missing."""
    sig = inspect.signature(fn)
    kwargs, args = {}, []
    for name, p in sig.parameters.items():
        if name in values:
            if p.kind == p.POSITIONAL_ONLY:
                args.append(values[name])
            else:
                kwargs[name] = values[name]
        elif p.default is p.empty and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            raise SelfModelError(f"{fn.__module__}.{fn.__name__} needs {name!r}, which the viewer does not have")
    return fn(*args, **kwargs)


def tasks_api() -> tuple[dict[str, Callable], str]:
    """The task functions :mod:`selfmodel.tasks` offers (touch_any, touch_ee, avoid), and a
    note about those it does not."""
    try:
        import selfmodel.tasks as T
    except Exception as e:  # ImportError, or a package still being written
        return {}, f"planning tasks unavailable: selfmodel.tasks cannot be imported ({type(e).__name__})"
    found = {}
    subs = []
    for sub in ("touch", "avoid", "plan", "planning"):
        try:
            subs.append(__import__(f"selfmodel.tasks.{sub}", fromlist=["_"]))
        except Exception:
            pass
    for name, aliases in (("touch_any", ("touch_any",)), ("touch_ee", ("touch_ee",)),
                          ("avoid", ("avoid", "plan_avoid", "touch_ee_avoid", "plan_around"))):
        for mod in (T, *subs):
            fn = next((getattr(mod, a) for a in aliases if callable(getattr(mod, a, None))), None)
            if fn is not None:
                found[name] = fn
                break
    missing = [n for n in ("touch_any", "touch_ee", "avoid") if n not in found]
    note = f"not offered by selfmodel.tasks yet: {', '.join(missing)}" if missing else ""
    return found, note


def load_ee_predictor(run_dir: Path | None, model: SelfModel) -> EEPredictor | None:
    """An end-effector predictor (torch (B, dof) -> (B, 3)): for a learned model the run's EE
    head saved by ``selfmodel ee-head`` (:class:`selfmodel.tasks.ee_head.EEPredictor`), for the
    differentiable oracle its exact EE point; None when there is neither (or the head does not
    load)."""
    if isinstance(model, DifferentiableOracle):
        return EEPredictor.exact(model)
    if isinstance(model, LearnedSelfModel) and run_dir is not None and RunFolder(run_dir).ee_head.exists():
        try:
            return EEPredictor.from_run(run_dir, model=model, record=model.record)
        except SelfModelError:
            return None
    return None


def damage_summary(run_dir: Path | None) -> str:
    """Markdown of the damage diagnosis found in the run folder's JSON (empty if none)."""
    if run_dir is None:
        return ""
    lines = []
    for f in damage_files(run_dir)[:4]:
        try:
            d = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        texts = []

        def walk(o, depth=0):
            if depth > 4 or len(texts) >= 6:
                return
            if isinstance(o, dict):
                for k, v in o.items():
                    if isinstance(v, str) and k in ("diagnosis", "text", "summary", "message", "verdict", "kind"):
                        texts.append(v)
                    elif isinstance(v, bool) and k in ("damaged", "detected", "alarm"):
                        texts.append(f"{k}: {'yes' if v else 'no'}")
                    else:
                        walk(v, depth + 1)
            elif isinstance(o, list):
                for v in o[:8]:
                    walk(v, depth + 1)

        walk(d)
        if texts:
            lines.append(f"**{f.name}**: " + "; ".join(dict.fromkeys(texts)))
    return "\n\n".join(lines)


# ----------------------------------------------------------------------------------------
class SelfModelViewer:
    """A viser server showing a self-model's belief.

    Args:
        model: any :class:`~selfmodel.query.SelfModel`.
        robot: the true robot (:class:`~selfmodel.robots.Robot`) for the true-body toggle; None
            hides it. The sliders span the model's :attr:`~selfmodel.query.SelfModel.joint_limits_rad`.
        dataset: a :class:`~selfmodel.data.Dataset` for the observed-cloud toggle, or None.
        run_dir: the run folder (EE head, damage JSON), or None.
        host, port: where to listen (port 0: any free port; see :attr:`port`).
        allow_remote: needed for a host other than the loopback.
        resolution, preview_resolution: marching-cubes resolutions of the refined and the
            first mesh after a slider change.
        cloud_points: points of the observed cloud shown.
    """

    def __init__(self, model, robot=None, dataset=None, run_dir: Path | None = None, *, host: str = "127.0.0.1",
                 port: int = 8080, allow_remote: bool = False, resolution: int = 80, preview_resolution: int = 40,
                 cloud_points: int = 4000, initial_joints=None, verbose: bool = False) -> None:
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
        dof = model.dof
        self.q_lower, self.q_upper = model.joint_limits_rad
        q0 = np.zeros(dof) if initial_joints is None else np.asarray(initial_joints, float).reshape(dof)
        self.q = np.clip(q0, self.q_lower, self.q_upper)
        self.server = None
        self.timings: list[MeshTiming] = []
        self.mesh_version = 0
        self.trajectory: np.ndarray | None = None
        self.last_task: dict | None = None
        self._cond = threading.Condition()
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
        import contextlib
        import io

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
            import contextlib
            import io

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
        self.handles["true"] = None
        self.handles["cloud"] = None
        self.handles["belief"] = None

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
            gui["show_true"] = s.gui.add_checkbox("true robot", False, disabled=self.robot is None,
                                                  hint=None if self.robot else "no robot given")
            gui["show_cloud"] = s.gui.add_checkbox("observed cloud", False, disabled=self.dataset is None,
                                                   hint=None if self.dataset is not None else "no dataset")
            gui["show_belief"].on_update(lambda _e: self._refresh_visibility())
            gui["show_true"].on_update(lambda _e: self._refresh_extras())
            gui["show_cloud"].on_update(lambda _e: self._refresh_extras())
            gui["cloud_note"] = s.gui.add_markdown("")
        self._build_task_gui()
        dmg = damage_summary(self.run_dir)
        with s.gui.add_folder("Damage diagnosis", expand_by_default=bool(dmg)):
            gui["damage"] = s.gui.add_markdown(dmg or self._damage_note())

    def _damage_note(self) -> str:
        run = self.run_dir or "RUN"
        return f"_No diagnosis in the run folder: run `selfmodel diagnose --run {run} --data OBS` to make one._"

    def _build_task_gui(self) -> None:
        s, gui = self.server, self.gui
        lo, hi = (np.asarray(b, float) for b in self.model.bounds_m)
        funcs, note = tasks_api()
        self.task_functions = funcs
        self.ee_predictor = load_ee_predictor(self.run_dir, self.model) if ("touch_ee" in funcs or "avoid" in funcs) else None
        tgt0 = lo + (hi - lo) * np.array([0.75, 0.5, 0.3])
        obs_size = 0.2 * (hi[2] - lo[2]) / 0.84
        obs0 = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.4 * (hi[2] - lo[2]) / 0.84 + obs_size / 2])
        with s.gui.add_folder("Tasks"):
            gui["target"] = s.gui.add_vector3("target (m)", tuple(float(x) for x in tgt0), step=0.01)
            gui["radius"] = s.gui.add_number("radius (m)", 0.02, min=0.005, max=0.2, step=0.005)
            gui["show_obstacle"] = s.gui.add_checkbox("obstacle", False)
            gui["obstacle"] = s.gui.add_vector3("obstacle centre (m)", tuple(float(x) for x in obs0), step=0.01)
            gui["obstacle_size"] = s.gui.add_number("obstacle size (m)", float(obs_size), min=0.02, max=1.0, step=0.01)
            gui["touch_any"] = s.gui.add_button("touch with any part", disabled="touch_any" not in funcs)
            gui["touch_ee"] = s.gui.add_button("touch with the end effector",
                                               disabled="touch_ee" not in funcs or self.ee_predictor is None)
            gui["avoid"] = s.gui.add_button("plan around the obstacle",
                                            disabled="avoid" not in funcs or self.ee_predictor is None)
            gui["play"] = s.gui.add_button("play the trajectory", disabled=True)
            notes = [note] if note else []
            if ("touch_ee" in funcs or "avoid" in funcs) and self.ee_predictor is None:
                notes.append("touching with the EE and planning need an EE head in the run folder "
                             "(`selfmodel ee-head --run RUN`)")
            gui["task_note"] = s.gui.add_markdown("; ".join(f"_{n}_" for n in notes))
        for k in ("target", "radius", "show_obstacle", "obstacle", "obstacle_size"):
            gui[k].on_update(lambda _e: self._draw_task_objects())
        gui["touch_any"].on_click(lambda _e: self._run_task("touch_any"))
        gui["touch_ee"].on_click(lambda _e: self._run_task("touch_ee"))
        gui["avoid"].on_click(lambda _e: self._run_task("avoid"))
        gui["play"].on_click(lambda _e: self.play())
        self._draw_task_objects()

    def _draw_task_objects(self) -> None:
        s, gui = self.server, self.gui
        c = np.asarray(gui["target"].value, float)
        r = float(gui["radius"].value)
        self.handles["target"] = s.scene.add_icosphere("/target", radius=r, color=TARGET_RGB, position=tuple(c))
        size = float(gui["obstacle_size"].value)
        self.handles["obstacle"] = s.scene.add_box("/obstacle", color=OBSTACLE_RGB, dimensions=(size, size, size),
                                                   position=tuple(np.asarray(gui["obstacle"].value, float)),
                                                   opacity=0.6, visible=bool(gui["show_obstacle"].value))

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
        self.q = np.asarray(q, float)
        t0 = time.perf_counter()
        try:
            mesh = model_mesh(self.model, self.q, resolution)
        except SelfModelError as e:
            mesh = None
            self._set_status(f"belief: {e}")
        dt = time.perf_counter() - t0
        if mesh is not None:
            self.handles["belief"] = self.server.scene.add_mesh_simple(
                "/belief", np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32), color=BELIEF_RGB,
                visible=bool(self.gui["show_belief"].value))
            self.timings.append(MeshTiming(resolution, dt, len(mesh.faces)))
            self.mesh_version += 1
            self._set_status(f"belief at q = [{', '.join(f'{v:+.2f}' for v in self.q)}] rad: "
                             f"{len(mesh.faces)} triangles, meshed at {resolution} in {dt:.2f} s")
        self._refresh_extras()

    def _set_status(self, text: str) -> None:
        if "status" in self.gui:
            self.gui["status"].content = text

    def _refresh_visibility(self) -> None:
        if self.handles.get("belief") is not None:
            self.handles["belief"].visible = bool(self.gui["show_belief"].value)

    def _refresh_extras(self) -> None:
        """Redraw the true robot and the observed cloud at the current joints, if shown."""
        s, gui = self.server, self.gui
        if s is None or "show_true" not in gui:
            return
        if self.robot is not None and gui["show_true"].value:
            m = self.robot.posed_mesh(self.q)
            self.handles["true"] = s.scene.add_mesh_simple(
                "/true", np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32), color=TRUE_RGB, opacity=0.55)
        elif self.handles.get("true") is not None:
            self.handles["true"].visible = False
        if self.dataset is not None and gui["show_cloud"].value:
            qs = self.dataset.joints_rad
            k = int(np.argmin(np.linalg.norm(qs - self.q, axis=1)))
            pts = self.dataset[k].points_m
            if len(pts) > self.cloud_points:
                pts = pts[np.random.default_rng(k).choice(len(pts), self.cloud_points, replace=False)]
            self.handles["cloud"] = s.scene.add_point_cloud("/cloud", np.asarray(pts, np.float32), CLOUD_RGB,
                                                            point_size=0.004)
            gui["cloud_note"].content = (f"observed cloud of dataset pose {k} "
                                         f"(|dq| = {np.linalg.norm(qs[k] - self.q):.2f} rad from the sliders)")
        else:
            if self.handles.get("cloud") is not None:
                self.handles["cloud"].visible = False
            gui["cloud_note"].content = ""

    # ----- tasks --------------------------------------------------------------------------
    def _task_values(self) -> dict[str, Any]:
        gui = self.gui
        c = np.asarray(gui["target"].value, float)
        r = float(gui["radius"].value)
        size = float(gui["obstacle_size"].value)
        ctr = np.asarray(gui["obstacle"].value, float)
        values = {"model": self.model, "center_m": c, "target_m": c, "center": c, "radius_m": r, "radius": r,
                  "q_start": self.q.copy(), "start_rad": self.q.copy(), "q_start_rad": self.q.copy(),
                  "robot": self.robot}
        if self.ee_predictor is not None:
            values["ee"] = self.ee_predictor
        box = Box(tuple(map(float, ctr)), (size, size, size))
        values.update(box=box, obstacle=box)
        return values

    def _checker(self, values: dict[str, Any]):
        """The collision checker of :mod:`selfmodel.tasks.planning` for the obstacle box."""
        return CollisionChecker(self.model, box_surface_points(values["box"]), limits=(self.q_lower, self.q_upper))

    def _run_task(self, name: str) -> dict:
        """Run a task of :mod:`selfmodel.tasks` on the current target (and obstacle) and play
        its trajectory. Returns a summary dict (also in :attr:`last_task`)."""
        fn = self.task_functions.get(name)
        if fn is None:
            raise SelfModelError(f"selfmodel.tasks does not offer {name}")
        self.gui["task_note"].content = f"running {name}..."
        t0 = time.perf_counter()
        try:
            values = self._task_values()
            if name == "avoid":
                if not self.gui["show_obstacle"].value:
                    self.gui["show_obstacle"].value = True
                values["checker"] = self._checker(values)
            res = _call_mapped(fn, values)
        except Exception as e:
            self.gui["task_note"].content = f"**{name} failed**: {e}"
            self.last_task = {"task": name, "error": str(e)}
            return self.last_task
        dt = time.perf_counter() - t0
        q = getattr(res, "q_rad", None)
        if q is None and getattr(res, "goal", None) is not None:  # the avoid task's answer
            q = getattr(res.goal, "q_rad", None)
        q = np.asarray(q if q is not None else np.full(self.model.dof, np.nan), float)
        path = None
        for attr in ("path_rad", "trajectory_rad", "trajectory", "path"):
            v = res.get(attr) if isinstance(res, dict) else getattr(res, attr, None)
            if v is not None and np.ndim(v) == 2:
                path = np.asarray(v, float)
                break
        if path is None and q.shape == (self.model.dof,) and np.all(np.isfinite(q)):
            path = np.stack([self.q, q])
        if path is not None and len(path) < 30:  # resample along the segments for a smooth playback
            seg = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
            if seg[-1] > 0:
                t = np.linspace(0.0, seg[-1], 30)
                path = np.stack([np.interp(t, seg, path[:, j]) for j in range(path.shape[1])], axis=1)
        status = res.get("status") if isinstance(res, dict) else getattr(res, "status", "")
        pred = res.get("predicted_distance_m") if isinstance(res, dict) else getattr(res, "predicted_distance_m", None)
        self.trajectory = path
        self.gui["play"].disabled = path is None
        msg = f"{name}: {status or 'done'} in {dt:.2f} s"
        if pred is not None and np.isfinite(pred):
            msg += f", predicted distance {1e3 * float(pred):.1f} mm"
        self.gui["task_note"].content = msg
        self.last_task = {"task": name, "status": status, "seconds": dt, "q_rad": q.tolist(),
                          "steps": 0 if path is None else len(path)}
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
              resolution: int = 80, preview_resolution: int = 40, oracle: bool = False) -> SelfModelViewer:
    """A started viewer of a run folder's learned model (``oracle``: the exact SDF instead,
    differentiable w.r.t. the joints so that the touch tasks can descend on it), with its robot
    and dataset when they can be found (a URDF or a dataset that moved: no true body, no
    observed cloud)."""
    run_dir = Path(run_dir)
    model, robot, dataset = open_run(run_dir, oracle=oracle, robot_required=False)
    v = SelfModelViewer(model, robot, dataset, run_dir, host=host, port=port, allow_remote=allow_remote,
                        resolution=resolution, preview_resolution=preview_resolution)
    return v.start()


__all__ = ["SelfModelViewer", "serve_run", "check_port_free", "check_host", "tasks_api", "damage_summary", "LOOPBACK"]
