"""What the web viewer draws: the belief mesh, coloured by its error bound, the true robot as
link meshes under moving frames, and the observed cloud.

* :func:`draw_belief` adds the belief mesh (plain, or with vertex colours), :func:`bound_legend`
  words the bound's range beside it.
* :class:`TrueBody` adds each link's true mesh to the scene once, under a frame of its own
  (as viser's ``ViserUrdf`` does); a new pose only sets each frame's ``wxyz`` and ``position``
  (``T_world_link``), all in one ``server.atomic()`` batch, so nothing is uploaded again.
* :func:`bound_colors` colours the belief mesh's vertices by the model's error bound there
  (``model.sdf(x, q, return_bound=True)``; :mod:`selfmodel.train.evidence`), with
  :func:`colorbar_image` as the legend.
* :class:`ObservedCloud` shows the fused cloud of the dataset pose nearest in joint space.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..query.base import SelfModel

BELIEF_RGB = (237, 140, 51)
CLOUD_RGB = (40, 40, 40)
TRUE_RGB = (115, 148, 191)
#: The colour map of the error bound (low: dark violet, high: yellow).
BOUND_CMAP = "viridis"


class TrueBody:
    """The true robot in a viser scene, posed by moving one frame per link.

    Args:
        server: a started ``viser.ViserServer``.
        robot: the :class:`~selfmodel.robots.Robot` whose visual geometry is drawn.
        q_rad: the first pose (dof,).
        root: the scene node under which the frames go.
        visible: whether it is shown at first.
    """

    def __init__(self, server, robot, q_rad, root: str = "/true", visible: bool = False,
                 rgb: tuple[int, int, int] = TRUE_RGB, opacity: float = 0.55) -> None:
        self.server = server
        self.robot = robot
        self.links = tuple(sorted({s.link for s in robot.visual_shapes}))
        q = np.asarray(q_rad, dtype=np.float64).reshape(robot.dof)
        T_world_link = robot.link_transforms(q)
        self.root = server.scene.add_frame(root, show_axes=False, visible=visible)
        self.frames: dict[int, Any] = {}
        self.link_vertices_m: dict[int, np.ndarray] = {}
        """Each link's mesh vertices in its own frame (V, 3)."""
        with server.atomic():
            for k in self.links:
                world = robot.posed_mesh(q, links=[k])
                T_link_world = np.linalg.inv(T_world_link[k])
                v_link = np.asarray(world.vertices) @ T_link_world[:3, :3].T + T_link_world[:3, 3]
                name = f"{root}/link{k}"
                wxyz, pos = _pose(T_world_link[k])
                self.frames[k] = server.scene.add_frame(name, show_axes=False, wxyz=wxyz, position=pos)
                server.scene.add_mesh_simple(f"{name}/mesh", v_link.astype(np.float32),
                                             np.asarray(world.faces, np.uint32), color=rgb, opacity=opacity)
                self.link_vertices_m[k] = v_link
        self.q_rad = q

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = bool(value)

    def move(self, q_rad) -> None:
        """Pose the body at ``q_rad``: set every link frame's T_world_link in one batch."""
        q = np.asarray(q_rad, dtype=np.float64).reshape(self.robot.dof)
        T_world_link = self.robot.link_transforms(q)
        with self.server.atomic():
            for k, frame in self.frames.items():
                frame.wxyz, frame.position = _pose(T_world_link[k])
        self.q_rad = q

    def world_vertices(self) -> np.ndarray:
        """The vertices as the scene places them now (world metres, (V, 3)): each link's
        vertices through its frame's pose."""
        import viser.transforms as tf

        out = []
        for k, frame in self.frames.items():
            R = tf.SO3(np.asarray(frame.wxyz, np.float64)).as_matrix()
            out.append(self.link_vertices_m[k] @ R.T + np.asarray(frame.position, np.float64))
        return np.concatenate(out)


def draw_belief(server, mesh, colors: np.ndarray | None, visible: bool, name: str = "/belief"):
    """Add (or replace) the belief ``mesh`` (trimesh, world metres) as the scene node ``name``:
    with ``colors`` (V, 3) uint8 as vertex colours, else in :data:`BELIEF_RGB`. Returns its handle."""
    import trimesh

    v = np.asarray(mesh.vertices, np.float32)
    f = np.asarray(mesh.faces, np.uint32)
    if colors is not None:
        rgba = np.c_[colors, np.full(len(v), 255, np.uint8)]
        return server.scene.add_mesh_trimesh(name, trimesh.Trimesh(v, f, vertex_colors=rgba, process=False),
                                             visible=visible)
    return server.scene.add_mesh_simple(name, v, f, color=BELIEF_RGB, visible=visible)


def bound_legend(bound_range_m: tuple[float, float], varies: bool, shown: bool) -> str:
    """The legend of the bound (min, max) metres over the belief's vertices: one value when it
    does not vary, the colour map's ends when it is ``shown`` as colours, else the range."""
    lo, hi = bound_range_m
    if not varies:
        return f"**error bound**: {1e3 * lo:.1f} mm at every vertex of the belief"
    if shown:
        return (f"**error bound** at the belief's vertices: {1e3 * lo:.1f} mm (dark violet) to "
                f"{1e3 * hi:.1f} mm (yellow)")
    return f"_error bound ({1e3 * lo:.1f} to {1e3 * hi:.1f} mm) not shown_"


class ObservedCloud:
    """The fused cloud of the dataset pose nearest in joint space to the shown joints (at most
    ``max_points`` of its points, a seeded subset); added anew only when that pose changes.

    Args:
        server: a started ``viser.ViserServer``.
        dataset: a :class:`~selfmodel.data.Dataset` (its joints and clouds are read).
        max_points: points shown.
        name: the scene node.
    """

    def __init__(self, server, dataset, max_points: int, name: str = "/cloud", rgb: tuple[int, int, int] = CLOUD_RGB,
                 point_size: float = 0.004) -> None:
        self.server = server
        self.dataset = dataset
        self.max_points = int(max_points)
        self.name = name
        self.rgb = rgb
        self.point_size = point_size
        self.handle = None
        """The point cloud node (None until first shown)."""
        self.pose: int | None = None
        """The dataset pose shown."""

    def show(self, q_rad) -> str:
        """Show the cloud of the pose nearest ``q_rad``; returns the note that says which."""
        q = np.asarray(q_rad, dtype=np.float64)
        qs = self.dataset.joints_rad
        k = int(np.argmin(np.linalg.norm(qs - q, axis=1)))
        if k != self.pose or self.handle is None:
            pts = self.dataset[k].points_m
            if len(pts) > self.max_points:
                pts = pts[np.random.default_rng(k).choice(len(pts), self.max_points, replace=False)]
            self.handle = self.server.scene.add_point_cloud(self.name, np.asarray(pts, np.float32), self.rgb,
                                                            point_size=self.point_size)
            self.pose = k
        self.handle.visible = True
        return f"observed cloud of dataset pose {k} (|dq| = {np.linalg.norm(qs[k] - q):.2f} rad from the sliders)"

    def hide(self) -> None:
        if self.handle is not None:
            self.handle.visible = False


def _pose(T: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """(wxyz, position) of a 4 x 4 transform."""
    import viser.transforms as tf

    wxyz = tf.SO3.from_matrix(np.asarray(T[:3, :3], np.float64)).wxyz
    return tuple(float(x) for x in wxyz), tuple(float(x) for x in T[:3, 3])


def bound_colors(model: SelfModel, vertices_m, q_rad) -> tuple[np.ndarray, float, float]:
    """(V, 3) uint8 colours of the belief's vertices by the model's error bound there, and the
    bound range (min, max) in metres that the colour map spans (:data:`BOUND_CMAP`, low to
    high). Needs ``model.has_bound``."""
    import matplotlib

    v = np.asarray(vertices_m, dtype=np.float64)
    _, b = model.sdf(v, np.asarray(q_rad, dtype=np.float64), return_bound=True)
    b = np.asarray(b, dtype=np.float64)
    lo, hi = float(b.min()), float(b.max())
    t = (b - lo) / (hi - lo) if hi > lo else np.zeros_like(b)
    rgb = matplotlib.colormaps[BOUND_CMAP](t)[:, :3]
    return np.round(255 * rgb).astype(np.uint8), lo, hi


def colorbar_image(width: int = 240, height: int = 14) -> np.ndarray:
    """(height, width, 3) uint8: the bound's colour map, low (left) to high (right)."""
    import matplotlib

    row = matplotlib.colormaps[BOUND_CMAP](np.linspace(0.0, 1.0, width))[:, :3]
    return np.repeat(np.round(255 * row).astype(np.uint8)[None], height, axis=0)


__all__ = ["BELIEF_RGB", "BOUND_CMAP", "CLOUD_RGB", "TRUE_RGB", "ObservedCloud", "TrueBody", "bound_colors",
           "bound_legend", "colorbar_image", "draw_belief"]
