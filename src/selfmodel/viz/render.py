"""Headless PNG renders of meshes with PyBullet's TinyRenderer (no display, no GPU).

Every render builds the scene afresh in one private PyBullet DIRECT client: each mesh
becomes a visual shape made from its vertices and triangles, and ``getCameraImage`` with
``ER_TINY_RENDERER`` draws it. A render returns the colour image and a per-pixel mask of
which item is seen there (``-1`` background, ``-2`` floor), so tests and callers can check
where things landed; :meth:`Camera.project` maps world points to the same pixel grid.

The figures this module draws, after the paper:

* :func:`render_belief_vs_true`: the belief mesh beside the true robot from chosen
  viewpoints (Fig. 5B);
* :func:`render_interpolation`: belief (and true) meshes along a straight joint-space path
  (Fig. 6);
* :func:`render_task`: a task answer: the target sphere, the end-effector point, an
  obstacle box, and snapshots of a trajectory (Fig. 7A);
* :func:`render_damage`: original belief, updated belief and the true (damaged) body
  (Fig. 8B).

Colours: the belief is orange (violet where its error bound marks it unobserved), the true
robot grey-blue, targets green, obstacles red.
"""

from __future__ import annotations

import io
import sys
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from .._io import atomic_write_bytes
from .._quiet import import_pybullet, quiet_stdout
from ..errors import SelfModelError
from ..query.base import SelfModel
from ..query.meshing import model_mesh

BELIEF_RGBA = (0.93, 0.55, 0.20, 1.0)
TRUE_RGBA = (0.45, 0.58, 0.75, 1.0)
UPDATED_RGBA = (0.30, 0.70, 0.35, 1.0)
TARGET_RGBA = (0.10, 0.75, 0.25, 1.0)
EE_RGBA = (0.60, 0.15, 0.80, 1.0)
OBSTACLE_RGBA = (0.85, 0.15, 0.15, 1.0)
#: Belief surface the model never (or hardly) observed: its error bound is above the mark.
UNOBSERVED_RGBA = (0.62, 0.40, 0.80, 1.0)
FLOOR_RGBA = (0.88, 0.88, 0.88, 1.0)
BACKGROUND_RGB = (255, 255, 255)

BACKGROUND, FLOOR = -1, -2
VIEW_NAMES = ("front", "side", "back", "top", "iso", "iso2")

#: Directions from the look-at point to the eye for the named viewpoints (world frame, z up).
_VIEW_DIRS = {
    "front": (1.0, 0.0, 0.25),
    "back": (-1.0, 0.0, 0.25),
    "side": (0.0, -1.0, 0.25),
    "top": (0.0001, 0.0, 1.0),
    "iso": (1.0, -1.0, 0.7),
    "iso2": (-1.0, -1.0, 0.7),
}


# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Camera:
    """A pinhole camera: where it is, where it looks, and its image."""

    eye: tuple[float, float, float]
    """Camera position, world metres."""
    target: tuple[float, float, float]
    """Look-at point, world metres."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Up direction."""
    fov_deg: float = 40.0
    """Vertical field of view, degrees."""
    width: int = 320
    """Image width, pixels."""
    height: int = 240
    """Image height, pixels."""
    near_m: float = 0.01
    far_m: float = 10.0

    def view_matrix(self) -> list[float]:
        pb, _ = import_pybullet()
        return list(pb.computeViewMatrix(list(self.eye), list(self.target), list(self.up)))

    def projection_matrix(self) -> list[float]:
        pb, _ = import_pybullet()
        return list(pb.computeProjectionMatrixFOV(self.fov_deg, self.width / self.height, self.near_m, self.far_m))

    def project(self, points_world_m: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) as (column, row) floats, and whether each point is in front
        of the camera, of world points (N, 3). Row 0 is the top of the image."""
        p = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
        V = np.asarray(self.view_matrix()).reshape(4, 4).T  # PyBullet's matrices are column-major
        P = np.asarray(self.projection_matrix()).reshape(4, 4).T
        clip = (P @ V @ np.c_[p, np.ones(len(p))].T).T
        w = clip[:, 3]
        front = w > 1e-9
        with np.errstate(divide="ignore", invalid="ignore"):
            ndc = clip[:, :3] / w[:, None]
        col = (ndc[:, 0] + 1.0) * 0.5 * self.width
        row = (1.0 - ndc[:, 1]) * 0.5 * self.height
        return np.c_[col, row], front


def framing_camera(
    points_world_m: Any,
    view: str | Sequence[float] = "iso",
    size: tuple[int, int] = (320, 240),
    fov_deg: float = 40.0,
    margin: float = 1.08,
) -> Camera:
    """A camera that sees every one of ``points_world_m`` (N, 3), from a named viewpoint
    (one of :data:`VIEW_NAMES`) or a direction (3,) from the points' centre to the eye."""
    p = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0 or not np.all(np.isfinite(p)):
        raise SelfModelError("nothing to frame: no finite points")
    if isinstance(view, str):
        if view not in _VIEW_DIRS:
            raise SelfModelError(f"unknown view {view!r}; use one of {', '.join(VIEW_NAMES)}")
        d = np.asarray(_VIEW_DIRS[view], dtype=np.float64)
    else:
        d = np.asarray(view, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(d)) or np.linalg.norm(d) < 1e-9:
        raise SelfModelError("the view direction must be a finite non-zero 3-vector")
    d = d / np.linalg.norm(d)
    lo, hi = p.min(0), p.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    w, h = int(size[0]), int(size[1])
    half_v = np.radians(fov_deg) / 2
    half = min(half_v, np.arctan(np.tan(half_v) * w / h))  # the narrower of the two fields of view
    dist = margin * radius / np.sin(half)
    up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.99 else (0.0, 1.0, 0.0)
    return Camera(tuple(centre + d * dist), tuple(centre), up, fov_deg, w, h, near_m=max(dist - 3 * radius, 0.01),
                  far_m=dist + 3 * radius)


# ----------------------------------------------------------------------------------------
@dataclass
class Item:
    """One mesh of a scene and its colour (RGBA, 0-1)."""

    mesh: Any
    """A trimesh.Trimesh in world metres."""
    rgba: tuple[float, float, float, float] = BELIEF_RGBA
    label: str = ""


@dataclass
class RenderResult:
    rgb: np.ndarray
    """(H, W, 3) uint8 image."""
    mask: np.ndarray
    """(H, W) int: index of the item seen at each pixel, ``-1`` background, ``-2`` floor."""
    depth: np.ndarray = field(repr=False)
    """(H, W) float32 depth buffer (0-1, non-linear) as TinyRenderer returns it."""
    seconds: float = 0.0
    """Wall time of the draw call."""


class Renderer:
    """Draws scenes of meshes in a private PyBullet DIRECT client. Use as a context manager
    or call :meth:`close`."""

    def __init__(self) -> None:
        pb, _ = import_pybullet()
        self._pb = pb
        with quiet_stdout():
            self._cid = pb.connect(pb.DIRECT)
        if self._cid < 0:
            raise SelfModelError("cannot start a PyBullet client for rendering")

    def __enter__(self) -> "Renderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if getattr(self, "_cid", -1) >= 0:
            try:
                self._pb.disconnect(physicsClientId=self._cid)
            except Exception:  # pragma: no cover - already gone
                pass
            self._cid = -1

    def __del__(self) -> None:  # pragma: no cover - best effort
        self.close()

    def _add_mesh(self, mesh, rgba) -> int:
        pb, cid = self._pb, self._cid
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        if len(v) == 0 or len(f) == 0:
            raise SelfModelError("cannot render an empty mesh")
        vs = pb.createVisualShape(pb.GEOM_MESH, vertices=v.tolist(), indices=f.reshape(-1).tolist(),
                                  rgbaColor=list(rgba), physicsClientId=cid)
        if vs < 0:
            raise SelfModelError(f"PyBullet refused a mesh of {len(v)} vertices and {len(f)} triangles")
        return pb.createMultiBody(baseMass=0, baseVisualShapeIndex=vs, physicsClientId=cid)

    def render(self, items: Sequence[Item], camera: Camera, floor_z: float | None = 0.0) -> RenderResult:
        """Draw ``items`` seen by ``camera``; a floor slab at ``floor_z`` unless None."""
        import time

        import trimesh

        pb, cid = self._pb, self._cid
        if cid < 0:
            raise SelfModelError("the renderer is closed")
        pb.resetSimulation(physicsClientId=cid)
        body_to_item = {}
        for k, it in enumerate(items):
            body_to_item[self._add_mesh(it.mesh, it.rgba)] = k
        floor_body = None
        if floor_z is not None:
            pts = np.concatenate([np.asarray(it.mesh.vertices) for it in items]) if items else np.zeros((1, 3))
            c = (pts.min(0) + pts.max(0)) / 2
            ext = max(float(np.ptp(pts[:, :2], axis=0).max()) * 2.0, 0.5)
            slab = trimesh.creation.box(extents=(ext, ext, 0.004))
            slab.apply_translation((c[0], c[1], floor_z - 0.0021))
            floor_body = self._add_mesh(slab, FLOOR_RGBA)
        t0 = time.perf_counter()
        w, h, rgba, depth, seg = pb.getCameraImage(
            camera.width, camera.height, camera.view_matrix(), camera.projection_matrix(),
            renderer=pb.ER_TINY_RENDERER, lightDirection=[0.6, -0.4, 1.0], shadow=0, physicsClientId=cid,
        )
        dt = time.perf_counter() - t0
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[..., :3].copy()
        seg = np.asarray(seg, dtype=np.int64).reshape(h, w)
        obj = seg  # the body's unique id (-1: nothing)
        mask = np.full((h, w), BACKGROUND, dtype=np.int32)
        for body, k in body_to_item.items():
            mask[obj == body] = k
        if floor_body is not None:
            mask[obj == floor_body] = FLOOR
        rgb[mask == BACKGROUND] = BACKGROUND_RGB
        return RenderResult(rgb, mask, np.asarray(depth, dtype=np.float32).reshape(h, w), dt)


# ----------------------------------------------------------------------------------------
# composition and PNG output
# ----------------------------------------------------------------------------------------

@contextmanager
def _using(renderer: "Renderer | None"):
    """The caller's renderer, or a new one closed on exit."""
    if renderer is not None:
        yield renderer
        return
    with Renderer() as r:
        yield r


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1
        return ImageFont.load_default()


def label_image(img: np.ndarray, text: str) -> np.ndarray:
    """The image with ``text`` written in its top-left corner."""
    if not text:
        return img
    from PIL import Image, ImageDraw

    im = Image.fromarray(img)
    d = ImageDraw.Draw(im)
    d.text((6, 4), text, fill=(20, 20, 20), font=_font(max(10, img.shape[0] // 18)))
    return np.asarray(im)


def grid(panels: Sequence[Sequence[np.ndarray]], gap: int = 4) -> np.ndarray:
    """Tile rows of equally sized (H, W, 3) images into one image, white gaps between."""
    rows = [list(r) for r in panels if len(r)]
    if not rows:
        raise SelfModelError("nothing to tile")
    h, w = rows[0][0].shape[:2]
    ncol = max(len(r) for r in rows)
    out = np.full((len(rows) * h + (len(rows) - 1) * gap, ncol * w + (ncol - 1) * gap, 3), 255, np.uint8)
    for i, r in enumerate(rows):
        for j, im in enumerate(r):
            if im.shape[:2] != (h, w):
                raise SelfModelError("panels of a grid must have one size")
            out[i * (h + gap) : i * (h + gap) + h, j * (w + gap) : j * (w + gap) + w] = im
    return out


def png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def save_png(path: str | Path, img: np.ndarray) -> Path:
    """Write ``img`` as a PNG, atomically. Returns the path."""
    path = Path(path)
    if path.parent and not path.parent.exists():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SelfModelError(f"cannot create {path.parent}: {e.strerror or e}") from None
    atomic_write_bytes(path, png_bytes(img))
    return path


# ----------------------------------------------------------------------------------------
# meshes of the scene elements
# ----------------------------------------------------------------------------------------
def sphere_mesh(center_m: Sequence[float], radius_m: float, subdivisions: int = 3):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=float(radius_m))
    m.apply_translation(np.asarray(center_m, dtype=np.float64).reshape(3))
    return m


def box_mesh(center_m: Sequence[float], size_m: Sequence[float] | float):
    """A box of full extents ``size_m`` (a number: a cube) centred at ``center_m``."""
    import trimesh

    s = np.broadcast_to(np.asarray(size_m, dtype=np.float64), (3,))
    m = trimesh.creation.box(extents=s)
    m.apply_translation(np.asarray(center_m, dtype=np.float64).reshape(3))
    return m


def belief_mesh(model, joints_rad, resolution: int = 128):
    """The belief mesh of a :class:`~selfmodel.query.SelfModel` at one pose (coarse to fine)."""
    return model_mesh(model, np.asarray(joints_rad, dtype=np.float64), resolution)


def belief_items(model, mesh, joints_rad, mark_unobserved_m: float | None = None) -> list[Item]:
    """The belief mesh as scene items: orange, and with ``mark_unobserved_m`` (for a model with
    an error bound, ``model.has_bound``) its faces whose bound exceeds that many metres (at the
    mean of their vertices) apart in :data:`UNOBSERVED_RGBA`: surface the rig never showed,
    such as the base's underside on the floor, which the model can only guess."""
    if mark_unobserved_m is None or model is None or not model.has_bound:
        return [Item(mesh, BELIEF_RGBA, "belief")]
    _, b = model.sdf(np.asarray(mesh.vertices, np.float64), np.asarray(joints_rad, np.float64), return_bound=True)
    far = np.asarray(b, np.float64)[np.asarray(mesh.faces)].mean(axis=1) > float(mark_unobserved_m)
    items = []
    for sel, rgba, label in ((~far, BELIEF_RGBA, "belief"), (far, UNOBSERVED_RGBA, "unobserved")):
        if sel.any():
            items.append(Item(mesh.submesh([np.flatnonzero(sel)], append=True), rgba, label))
    return items


def _robot_mesh(robot, q):
    return robot.posed_mesh(np.asarray(q, dtype=np.float64))


def _views(views: Sequence[str] | str) -> tuple[str, ...]:
    v = (views,) if isinstance(views, str) else tuple(views)
    if not v:
        raise SelfModelError("give at least one view")
    for name in v:
        if name not in _VIEW_DIRS:
            raise SelfModelError(f"unknown view {name!r}; use one of {', '.join(VIEW_NAMES)}")
    return v


# ----------------------------------------------------------------------------------------
# the paper's pictures
# ----------------------------------------------------------------------------------------
def render_belief_vs_true(
    model,
    robot,
    joints_rad,
    views: Sequence[str] = ("front", "iso"),
    size: tuple[int, int] = (320, 240),
    resolution: int = 128,
    belief=None,
    renderer: Renderer | None = None,
    mark_unobserved_m: float | None = None,
) -> np.ndarray:
    """Belief mesh (left) beside the true robot (right), one row per view (Fig. 5B).

    ``model``: a SelfModel (its mesh is not made when ``belief``, a precomputed mesh, is
    given); ``robot``: a :class:`~selfmodel.robots.Robot` for the true body. Both panels of a
    row share one camera framed on both meshes. ``mark_unobserved_m``: draw the belief's
    surface whose error bound exceeds this apart (:func:`belief_items`)."""
    views = _views(views)
    q = np.asarray(joints_rad, dtype=np.float64)
    bmesh = belief if belief is not None else belief_mesh(model, q, resolution)
    tmesh = _robot_mesh(robot, q)
    pts = np.concatenate([bmesh.vertices, tmesh.vertices])
    with _using(renderer) as r:
        rows = []
        for v in views:
            cam = framing_camera(pts, v, size)
            a = r.render(belief_items(model, bmesh, q, mark_unobserved_m), cam).rgb
            b = r.render([Item(tmesh, TRUE_RGBA)], cam).rgb
            rows.append([label_image(a, f"belief ({v})"), label_image(b, f"true ({v})")])
        return grid(rows)


def render_interpolation(
    model,
    robot,
    q_from,
    q_to,
    steps: int = 5,
    view: str = "iso",
    size: tuple[int, int] = (240, 180),
    resolution: int = 96,
    with_true: bool = True,
    renderer: Renderer | None = None,
    progress: bool = False,
    mark_unobserved_m: float | None = None,
) -> np.ndarray:
    """Belief meshes along the straight joint-space path ``q_from -> q_to`` (Fig. 6): one
    column per step; a second row with the true robot when ``with_true`` (and ``robot``).
    All panels share one camera so the motion reads left to right. ``progress``: a bar of
    the belief meshes on stderr. ``mark_unobserved_m``: as :func:`render_belief_vs_true`."""
    if steps < 2:
        raise SelfModelError(f"an interpolation needs at least 2 steps; got {steps}")
    q0, q1 = np.asarray(q_from, np.float64), np.asarray(q_to, np.float64)
    qs = [(1 - a) * q0 + a * q1 for a in np.linspace(0.0, 1.0, steps)]
    beliefs = [belief_mesh(model, q, resolution)
               for q in tqdm(qs, desc="belief meshes", unit="mesh", disable=not progress, file=sys.stderr)]
    trues = [_robot_mesh(robot, q) for q in qs] if with_true and robot is not None else []
    pts = np.concatenate([m.vertices for m in beliefs + trues])
    cam = framing_camera(pts, _views(view)[0], size)
    with _using(renderer) as r:
        rows = [[label_image(r.render(belief_items(model, m, q, mark_unobserved_m), cam).rgb, f"belief {k}")
                 for k, (m, q) in enumerate(zip(beliefs, qs))]]
        if trues:
            rows.append([label_image(r.render([Item(m, TRUE_RGBA)], cam).rgb, f"true {k}") for k, m in enumerate(trues)])
        return grid(rows)


def task_items(
    body_mesh,
    body_rgba=BELIEF_RGBA,
    target: tuple[Sequence[float], float] | None = None,
    ee_m: Sequence[float] | None = None,
    obstacle: tuple[Sequence[float], Sequence[float] | float] | None = None,
    ee_radius_m: float = 0.012,
) -> list[Item]:
    """Scene items of a task answer: the body, the target sphere (centre, radius), the
    end-effector point (a small sphere), an obstacle box (centre, full size)."""
    items = [Item(body_mesh, body_rgba, "body")]
    if target is not None:
        c, rad = target
        items.append(Item(sphere_mesh(c, rad), TARGET_RGBA, "target"))
    if ee_m is not None:
        items.append(Item(sphere_mesh(ee_m, ee_radius_m, 2), EE_RGBA, "ee"))
    if obstacle is not None:
        c, s = obstacle
        items.append(Item(box_mesh(c, s), OBSTACLE_RGBA, "obstacle"))
    return items


def render_task(
    robot,
    joints_rad,
    target: tuple[Sequence[float], float] | None = None,
    obstacle: tuple[Sequence[float], Sequence[float] | float] | None = None,
    trajectory: Sequence[Sequence[float]] | None = None,
    snapshots: int = 4,
    model=None,
    views: Sequence[str] = ("iso", "front"),
    size: tuple[int, int] = (320, 240),
    resolution: int = 96,
    show_ee: bool = True,
    renderer: Renderer | None = None,
) -> np.ndarray:
    """A task answer (Fig. 7A): the body at the answer ``joints_rad`` with the target sphere,
    the end-effector point and the obstacle, one panel per view; then, when a
    ``trajectory`` (T, dof) is given, a row of ``snapshots`` evenly spaced poses along it.

    The body is the true robot (what is executed); with ``model`` the first row also shows
    the belief at the answer."""
    views = _views(views)
    q = np.asarray(joints_rad, dtype=np.float64)
    ee = robot.ee_position(q) if show_ee else None
    true_final = _robot_mesh(robot, q)
    scenes = [task_items(true_final, TRUE_RGBA, target, ee, obstacle)]
    titles = ["answer, true body"]
    if model is not None:
        scenes.append(task_items(belief_mesh(model, q, resolution), BELIEF_RGBA, target, ee, obstacle))
        titles.append("answer, belief")
    snaps = []
    if trajectory is not None and len(trajectory):
        traj = np.asarray(trajectory, dtype=np.float64)
        idx = np.unique(np.linspace(0, len(traj) - 1, max(2, snapshots)).round().astype(int))
        for k in idx:
            snaps.append((int(k), task_items(_robot_mesh(robot, traj[k]), TRUE_RGBA, target, None, obstacle)))
    pts = np.concatenate([it.mesh.vertices for s in scenes + [s for _, s in snaps] for it in s])
    with _using(renderer) as r:
        rows = []
        for v in views:
            cam = framing_camera(pts, v, size)
            rows.append([label_image(r.render(s, cam).rgb, f"{t} ({v})") for s, t in zip(scenes, titles)])
        if snaps:
            cam = framing_camera(pts, views[0], size)
            rows.append([label_image(r.render(s, cam).rgb, f"step {k}/{len(trajectory) - 1}") for k, s in snaps])
        width = max(len(rw) for rw in rows)
        blank = np.full((size[1], size[0], 3), 255, np.uint8)
        return grid([rw + [blank] * (width - len(rw)) for rw in rows])


def render_damage(
    original,
    updated,
    true_mesh,
    joints_rad,
    views: Sequence[str] = ("iso",),
    size: tuple[int, int] = (320, 240),
    resolution: int = 128,
    renderer: Renderer | None = None,
) -> np.ndarray:
    """Damage (Fig. 8B): the original belief, the updated belief and the true (damaged)
    body at the commanded ``joints_rad``; one row per view.

    ``original``/``updated``: SelfModels (or precomputed trimesh meshes; ``updated`` may be
    None before recovery); ``true_mesh``: the damaged robot's body as a trimesh."""
    views = _views(views)
    q = np.asarray(joints_rad, dtype=np.float64)

    def as_mesh(m):
        if m is None:
            return None
        return belief_mesh(m, q, resolution) if isinstance(m, SelfModel) else m

    panels = [(as_mesh(original), BELIEF_RGBA, "original belief"), (as_mesh(updated), UPDATED_RGBA, "updated belief"),
              (true_mesh, TRUE_RGBA, "true body")]
    panels = [p for p in panels if p[0] is not None]
    pts = np.concatenate([p[0].vertices for p in panels])
    with _using(renderer) as r:
        rows = []
        for v in views:
            cam = framing_camera(pts, v, size)
            rows.append([label_image(r.render([Item(m, c)], cam).rgb, f"{t} ({v})") for m, c, t in panels])
        return grid(rows)


__all__ = [
    "BELIEF_RGBA", "TRUE_RGBA", "UPDATED_RGBA", "TARGET_RGBA", "EE_RGBA", "OBSTACLE_RGBA", "UNOBSERVED_RGBA", "VIEW_NAMES",
    "BACKGROUND", "FLOOR", "Camera", "Item", "RenderResult", "Renderer", "framing_camera", "grid", "label_image",
    "save_png", "png_bytes", "sphere_mesh", "box_mesh", "belief_mesh", "belief_items", "task_items", "render_belief_vs_true",
    "render_interpolation", "render_task", "render_damage",
]
