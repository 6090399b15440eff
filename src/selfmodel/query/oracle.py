"""The exact self-model: the signed distance of the robot's true geometry.

:class:`OracleSelfModel` evaluates the SDF of the URDF visual shapes placed at the link
frames that PyBullet's forward kinematics gives. It is the ground truth a learned model is
measured against (and a stand-in for one while developing the planner and the diagnosis).

The SDF of the body is the minimum over its shapes of each shape's SDF (the usual union;
all mesh shapes of a link count as one shape). Outside the body and on its surface this is
the exact distance to the body; inside, it is minus the largest depth of the point in any
one shape, which, where shapes overlap, can be less than the depth below the union's surface.

Primitive shapes (box, cylinder, sphere, capsule) are evaluated analytically in float64:
exact to rounding. Mesh shapes (the pybullet_data arms) are evaluated from a signed-distance
grid precomputed once per link in the link frame (see :func:`build_mesh_sdf_grid`) and
interpolated trilinearly; :data:`MESH_GRID_ACCURACY` records what that costs.

Gradients: differentiable w.r.t. the points (unit norm almost everywhere on the primitive
path), not w.r.t. the joints (the link frames come from PyBullet as numpy).
:class:`DifferentiableOracle` is the same SDF with the link frames of
:class:`~selfmodel.robots.kinematics.TorchKinematics` (exact forward kinematics in torch):
differentiable w.r.t. the joints too, and batched over poses; the planning tasks run on it.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .._quiet import import_pybullet
from ..errors import SelfModelError
from ..model.structure import KinematicStructure, structure_from_arrays
from ..robots.kinematics import TorchKinematics
from ..robots.robot import Robot, RobotSpec
from .base import SelfModel

#: Version of the grid algorithm; part of every cache key.
GRID_VERSION = 1

#: Default node spacing of the mesh SDF grids, metres.
DEFAULT_MESH_GRID_M = 0.0025

#: Default margin of the mesh SDF grids around each link's mesh, metres.
DEFAULT_MESH_PAD_M = 0.05

#: Measured accuracy of the mesh path, by grid spacing (metres): absolute error of the
#: oracle against the exact distance to the posed mesh (trimesh closest point) for points
#: outside the body within 5 cm of its surface (3 random poses x 5000 points; 2.5 mm: worst
#: of kuka_iiwa, panda and xarm6; 5 mm: kuka_iiwa). Trilinear interpolation rounds sharp
#: edges and corners, where the largest errors are; signs agreed with the generalized
#: winding number of the posed mesh at every point tested farther than 2 mm from it.
MESH_GRID_ACCURACY = {
    0.0025: {"median_m": 1.3e-5, "p99_m": 3.5e-4, "max_m": 1.4e-3},
    0.005: {"median_m": 2.8e-5, "p99_m": 4.7e-4, "max_m": 1.5e-3},
}

#: Elements per shape kind and chunk of points (bounds the (B, S, n, 3) temporaries).
_CHUNK_ELEMENTS = 1 << 18

_GRID_CACHE: dict[str, "MeshSDFGrid"] = {}

# Closest-feature codes of :func:`closest_points_on_triangles`.
FACE, VERTEX_A, VERTEX_B, VERTEX_C, EDGE_AB, EDGE_BC, EDGE_CA = range(7)


# ----------------------------------------------------------------------------------------
# primitive SDFs, in the shape frame; p: (..., 3), parameters broadcast against p[..., 0]
# ----------------------------------------------------------------------------------------
def sdf_box(p_shape: torch.Tensor, half_extents: torch.Tensor) -> torch.Tensor:
    """Exact SDF of a box centred at the origin with ``half_extents`` (..., 3)."""
    d = p_shape.abs() - half_extents
    outside = torch.linalg.vector_norm(d.clamp(min=0.0), dim=-1)
    inside = d.amax(dim=-1).clamp(max=0.0)
    return outside + inside


def sdf_cylinder(p_shape: torch.Tensor, radius: torch.Tensor, half_length: torch.Tensor) -> torch.Tensor:
    """Exact SDF of a capped cylinder, axis z, centred at the origin."""
    d = torch.stack(
        (torch.linalg.vector_norm(p_shape[..., :2], dim=-1) - radius, p_shape[..., 2].abs() - half_length), dim=-1
    )
    outside = torch.linalg.vector_norm(d.clamp(min=0.0), dim=-1)
    inside = d.amax(dim=-1).clamp(max=0.0)
    return outside + inside


def sdf_sphere(p_shape: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Exact SDF of a sphere centred at the origin."""
    return torch.linalg.vector_norm(p_shape, dim=-1) - radius


def sdf_capsule(p_shape: torch.Tensor, radius: torch.Tensor, half_length: torch.Tensor) -> torch.Tensor:
    """Exact SDF of a capsule, axis z, sphere centres at z = +-half_length."""
    z = torch.maximum(torch.minimum(p_shape[..., 2], half_length), -half_length)
    axis_point = torch.stack((torch.zeros_like(z), torch.zeros_like(z), z), dim=-1)
    return torch.linalg.vector_norm(p_shape - axis_point, dim=-1) - radius


# ----------------------------------------------------------------------------------------
# triangle meshes: exact closest points, and the precomputed SDF grid
# ----------------------------------------------------------------------------------------
def closest_points_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest points of triangles (a, b, c) to points p, all (M, 3), pairwise.

    Returns the squared distances (M,), the closest feature (M,) (one of ``FACE``,
    ``VERTEX_A`` ... ``EDGE_CA``) and the closest points (M, 3). Ericson's region test
    (Real-Time Collision Detection, 5.1.5); triangles must not be degenerate.
    """
    ab, ac, ap = (b - a).T.copy(), (c - a).T.copy(), (p - a).T.copy()  # (3, M) each
    d1 = ab[0] * ap[0] + ab[1] * ap[1] + ab[2] * ap[2]
    d2 = ac[0] * ap[0] + ac[1] * ap[1] + ac[2] * ap[2]
    ab_ab = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2]
    ab_ac = ab[0] * ac[0] + ab[1] * ac[1] + ab[2] * ac[2]
    ac_ac = ac[0] * ac[0] + ac[1] * ac[1] + ac[2] * ac[2]
    d3, d4 = d1 - ab_ab, d2 - ab_ac  # ab.(p - b), ac.(p - b)
    d5, d6 = d1 - ab_ac, d2 - ac_ac  # ab.(p - c), ac.(p - c)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    feature = np.full(d1.shape, FACE, np.int8)
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        wb, wc = vb / denom, vc / denom  # barycentric weights of b and c of the closest point
        # regions from the lowest precedence to the highest, each overriding the previous
        m = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        feature[m], wb[m], wc[m] = EDGE_BC, 1.0 - t[m], t[m]
        m = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        t = d2 / (d2 - d6)
        feature[m], wb[m], wc[m] = EDGE_CA, 0.0, t[m]
        m = (d6 >= 0) & (d5 <= d6)
        feature[m], wb[m], wc[m] = VERTEX_C, 0.0, 1.0
        m = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        t = d1 / (d1 - d3)
        feature[m], wb[m], wc[m] = EDGE_AB, t[m], 0.0
        m = (d3 >= 0) & (d4 <= d3)
        feature[m], wb[m], wc[m] = VERTEX_B, 1.0, 0.0
        m = (d1 <= 0) & (d2 <= 0)
        feature[m], wb[m], wc[m] = VERTEX_A, 0.0, 0.0
    diff = ap - wb * ab - wc * ac  # (3, M): p - closest
    return (diff * diff).sum(axis=0), feature, p - diff.T


@dataclass(frozen=True)
class MeshSDFGrid:
    """Signed distances of one link's mesh at the nodes of a regular grid in the link frame."""

    origin_m: np.ndarray
    """(3,) link-frame position of node (0, 0, 0), metres."""
    spacing_m: float
    """Distance between neighbouring nodes, metres."""
    values_m: np.ndarray
    """(nx, ny, nz) float32 signed distances at the nodes, metres (negative inside)."""

    @property
    def upper_m(self) -> np.ndarray:
        """(3,) link-frame position of the last node."""
        return self.origin_m + (np.asarray(self.values_m.shape) - 1) * self.spacing_m


def _pseudonormals(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray, face_angles: np.ndarray,
                   face_edges: np.ndarray, n_edges: int) -> np.ndarray:
    """(F, 7, 3) angle-weighted pseudonormals of each triangle's features, indexed by the feature codes.

    A point's sign is that of the dot product of (point - closest point) with the
    pseudonormal of the closest feature (Baerentzen and Aanaes, 2005).
    """
    n_vertex = np.zeros((len(vertices), 3))
    np.add.at(n_vertex, faces.ravel(), (face_angles[:, :, None] * face_normals[:, None, :]).reshape(-1, 3))
    n_edge = np.zeros((n_edges, 3))
    np.add.at(n_edge, face_edges.ravel(), np.repeat(face_normals, 3, axis=0))
    pn = np.empty((len(faces), 7, 3))
    pn[:, FACE] = face_normals
    pn[:, VERTEX_A], pn[:, VERTEX_B], pn[:, VERTEX_C] = (n_vertex[faces[:, k]] for k in range(3))
    pn[:, EDGE_AB], pn[:, EDGE_BC], pn[:, EDGE_CA] = (n_edge[face_edges[:, k]] for k in range(3))
    return pn


def build_mesh_sdf_grid(
    vertices: np.ndarray,
    faces: np.ndarray,
    spacing_m: float = DEFAULT_MESH_GRID_M,
    pad_m: float = DEFAULT_MESH_PAD_M,
    band_nodes: int = 2,
    refine_passes: int = 2,
    max_pairs: int = 1 << 21,
) -> MeshSDFGrid:
    """Signed distances of a triangle mesh at the nodes of a grid around it.

    1. Nodes within ``band_nodes * spacing_m`` of the surface: exact distance, by testing
       every triangle against the nodes of its bounding box grown by the band.
    2. Other nodes: the distance to the closest triangle of the nearest node next to the
       surface (found by a Euclidean distance transform), then ``refine_passes`` passes in
       which every node also tries the triangles of its six neighbours. An upper bound of
       the distance, equal to it wherever one of those triangles is the closest.
    3. Sign: a node is outside when the angle-weighted pseudonormal of its closest feature
       says so (Baerentzen and Aanaes, 2005: needs outward-facing triangles, not
       watertightness, so holes and slits of visual meshes stay local) *and* it is connected
       to the grid's border through such nodes lying more than ``spacing_m`` from the
       surface (near-surface nodes join within two steps of those). Everything else is
       inside: voids enclosed by the mesh, cavities whose openings are narrower than about
       two node spacings, and the pockets between overlapping parts of a mesh soup, where
       the closest surface belongs to a part buried in another (a camera sees none of them).

    Args:
        vertices: (V, 3) mesh vertices, metres, in the frame the grid is built in.
        faces: (F, 3) triangles.
        spacing_m: node spacing.
        pad_m: margin of the grid around the mesh's bounding box.
        band_nodes: width of the exact band, in nodes.
        refine_passes: neighbour passes over the nodes outside the band.
        max_pairs: (node, triangle) pairs evaluated at once (bounds memory).
    """
    import trimesh
    from scipy import ndimage

    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)
    mesh.update_faces(mesh.nondegenerate_faces(height=1e-12))
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise SelfModelError("a link mesh has no triangles with area")
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    face_normals = np.asarray(mesh.face_normals)
    pn = _pseudonormals(v, f, face_normals, np.asarray(mesh.face_angles),
                        np.asarray(mesh.faces_unique_edges), len(mesh.edges_unique))
    tri = v[f]  # (F, 3, 3)

    origin = v.min(axis=0) - pad_m
    shape = tuple(int(n) for n in np.ceil((v.max(axis=0) + pad_m - origin) / spacing_m).astype(np.int64) + 1)
    band_m = band_nodes * spacing_m
    best_d2 = np.full(int(np.prod(shape)), np.inf)
    best_tri = np.zeros(best_d2.shape, np.int64)
    sign = np.ones(best_d2.shape, np.int8)

    def node_xyz(nodes: np.ndarray) -> np.ndarray:
        return origin + np.stack(np.unravel_index(nodes, shape), axis=1) * spacing_m

    def offer(nodes: np.ndarray, tris: np.ndarray, p: np.ndarray | None = None, unique: bool = True) -> None:
        """Keep, per node, the closest of the offered triangles when it beats the current one
        (``unique``: each node is offered once)."""
        p = node_xyz(nodes) if p is None else p
        d2, feat, closest = closest_points_on_triangles(p, tri[tris, 0], tri[tris, 1], tri[tris, 2])
        if unique:
            sel = np.arange(len(nodes))
        else:
            order = np.lexsort((d2, nodes))
            first = np.ones(len(order), bool)
            first[1:] = nodes[order[1:]] != nodes[order[:-1]]
            sel = order[first]
        sel = sel[d2[sel] < best_d2[nodes[sel]]]
        n_sel, t_sel = nodes[sel], tris[sel]
        best_d2[n_sel] = d2[sel]
        best_tri[n_sel] = t_sel
        dots = np.einsum("ij,ij->i", p[sel] - closest[sel], pn[t_sel, feat[sel]])
        sign[n_sel] = np.where(dots < 0, -1, 1)

    # 1. exact band: each triangle against the nodes of its grown bounding box near its plane
    lo_idx = np.clip(np.ceil((tri.min(axis=1) - band_m - origin) / spacing_m), 0, None).astype(np.int64)
    hi_idx = np.minimum(np.floor((tri.max(axis=1) + band_m - origin) / spacing_m).astype(np.int64),
                        np.asarray(shape) - 1)
    box = np.maximum(hi_idx - lo_idx + 1, 0)
    n_pairs = box.prod(axis=1)
    ends = np.cumsum(n_pairs)
    start = 0
    while start < len(f):
        done = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, done + max_pairs, "right")), start + 1)
        t_ids = np.arange(start, stop)
        counts = n_pairs[t_ids]
        pair_tri = np.repeat(t_ids, counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        bx = box[pair_tri]
        ijk = lo_idx[pair_tri] + np.stack(
            (local // (bx[:, 1] * bx[:, 2]), (local // bx[:, 2]) % bx[:, 1], local % bx[:, 2]), axis=1
        )
        p = origin + ijk * spacing_m
        near_plane = np.abs(np.einsum("ij,ij->i", p - tri[pair_tri, 0], face_normals[pair_tri])) <= band_m
        offer(np.ravel_multi_index(ijk[near_plane].T, shape), pair_tri[near_plane], p[near_plane], unique=False)
        start = stop

    # 2. the rest: the triangle of the nearest node next to the surface, then neighbour passes
    in_band = (best_d2 <= band_m * band_m).reshape(shape)
    seeds = (best_d2 <= spacing_m * spacing_m).reshape(shape)
    if not seeds.any():
        raise SelfModelError("a link mesh is smaller than its SDF grid can resolve")
    nearest = ndimage.distance_transform_edt(~seeds, return_distances=False, return_indices=True)
    far = np.flatnonzero(~in_band)
    t_far = best_tri[np.ravel_multi_index(tuple(ix.ravel()[far] for ix in nearest), shape)]
    del nearest
    for s in range(0, len(far), max_pairs):
        offer(far[s : s + max_pairs], t_far[s : s + max_pairs])
    for _ in range(refine_passes):
        tri_grid = best_tri.reshape(shape)
        for axis in range(3):
            for step in (1, -1):
                cand = np.roll(tri_grid, step, axis=axis).ravel()
                todo = far[cand[far] != best_tri[far]]
                for s in range(0, len(todo), max_pairs):
                    offer(todo[s : s + max_pairs], cand[todo[s : s + max_pairs]])

    # 3. outside = what the grid's border reaches through nodes that are outside and more
    #    than a node spacing from the surface, plus the near-surface outside nodes next to it
    distance = np.sqrt(best_d2).reshape(shape)
    positive = sign.reshape(shape) > 0
    near = distance <= spacing_m
    labels, _ = ndimage.label(positive & ~near)
    border = np.unique(np.concatenate([
        labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(),
        labels[:, -1].ravel(), labels[:, :, 0].ravel(), labels[:, :, -1].ravel(),
    ]))
    outside = (labels > 0) & np.isin(labels, border)
    for _ in range(2):
        outside |= ndimage.binary_dilation(outside) & positive & near

    values = np.where(outside, distance, -distance).astype(np.float32)
    return MeshSDFGrid(origin_m=origin, spacing_m=float(spacing_m), values_m=values)


def default_cache_dir() -> Path:
    """Where mesh SDF grids are kept between runs: ``$SELFMODEL_CACHE_DIR`` or ``~/.cache/selfmodel``."""
    root = os.environ.get("SELFMODEL_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "selfmodel") / "oracle_grids"


def cached_mesh_sdf_grid(
    vertices: np.ndarray,
    faces: np.ndarray,
    spacing_m: float,
    pad_m: float,
    cache_dir: Path | None,
) -> MeshSDFGrid:
    """:func:`build_mesh_sdf_grid`, computed once per mesh and settings: kept in memory,
    and as a file in ``cache_dir`` when one is given (unwritable folders are skipped)."""
    v = np.ascontiguousarray(vertices, np.float64)
    f = np.ascontiguousarray(faces, np.int64)
    h = hashlib.sha256(f"v{GRID_VERSION} {spacing_m!r} {pad_m!r}".encode())
    h.update(v.tobytes())
    h.update(f.tobytes())
    key = h.hexdigest()
    if key in _GRID_CACHE:
        return _GRID_CACHE[key]
    path = None if cache_dir is None else Path(cache_dir) / f"{key}.npz"
    grid = None
    if path is not None and path.is_file():
        try:
            with np.load(path) as z:
                grid = MeshSDFGrid(z["origin_m"], float(z["spacing_m"]), z["values_m"])
        except (OSError, ValueError, KeyError):
            grid = None
    if grid is None:
        grid = build_mesh_sdf_grid(v, f, spacing_m, pad_m)
        if path is not None:
            try:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
                np.savez(tmp, origin_m=grid.origin_m, spacing_m=grid.spacing_m, values_m=grid.values_m)
                os.replace(tmp, path)
            except OSError:
                pass
    _GRID_CACHE[key] = grid
    return grid


# ----------------------------------------------------------------------------------------
def urdf_structure(robot: Robot) -> KinematicStructure:
    """The TRUE kinematic tree of ``robot``'s active joints, read from its URDF as PyBullet loads
    it: ground truth for scoring a learned structure (a learned model never sees it).

    Per active joint (joint-vector order): its parent, the nearest active joint among its
    ancestors in the URDF tree (fixed and held joints in between are skipped; -1: none, the
    joint rides on the base); its type; its axis in the world frame at q = 0 (held joints at
    their held values); the joint origin as its point (for a revolute joint a point on the
    axis); the robot's joint limits; ``observed`` True. What :meth:`OracleSelfModel.structure`
    returns."""
    pb, _ = import_pybullet()
    body, cid = robot.body_id, robot.client_id
    info = [pb.getJointInfo(body, j, physicsClientId=cid) for j in range(pb.getNumJoints(body, physicsClientId=cid))]
    index = {ji[1].decode(): j for j, ji in enumerate(info)}
    position = {index[name]: k for k, name in enumerate(robot.joint_names)}  # PyBullet joint -> place in q
    T0 = robot.link_transforms(np.zeros(robot.dof))  # link k + 1 is PyBullet link k: joint k's child
    parents, prismatic, axes, points = [], [], [], []
    for name in robot.joint_names:
        j = index[name]
        if info[j][2] not in (pb.JOINT_REVOLUTE, pb.JOINT_PRISMATIC):
            raise SelfModelError(f"joint {name!r} of {robot.spec.urdf_path} is neither revolute nor prismatic")
        a_local = np.asarray(info[j][13], dtype=np.float64)
        if not np.linalg.norm(a_local) > 0:
            raise SelfModelError(f"joint {name!r} of {robot.spec.urdf_path} has a zero axis")
        link = info[j][16]  # the parent link of joint j; PyBullet link a is the child of joint a
        while link >= 0 and link not in position:
            link = info[link][16]
        parents.append(position[link] if link >= 0 else -1)
        prismatic.append(info[j][2] == pb.JOINT_PRISMATIC)
        axes.append(T0[j + 1, :3, :3] @ (a_local / np.linalg.norm(a_local)))
        points.append(T0[j + 1, :3, 3])
    return structure_from_arrays(robot.joint_names, parents, prismatic, axes, points, robot.q_lower_rad,
                                 robot.q_upper_rad, np.ones(robot.dof, dtype=bool))


# ----------------------------------------------------------------------------------------
@dataclass
class _PrimitiveGroup:
    """All primitive shapes of one kind, stacked."""

    kind: str
    link: torch.Tensor
    """(S,) link index of each shape."""
    T_link_shape: torch.Tensor
    """(S, 4, 4) shape poses in their link frames."""
    params: torch.Tensor
    """(S, k): box half extents (3); cylinder/capsule (radius, half length); sphere (radius,)."""


@dataclass
class _MeshLink:
    """The mesh shapes of one link, as an SDF grid in the link frame."""

    link: int
    grid: MeshSDFGrid
    values: torch.Tensor
    """(1, 1, nz, ny, nx) float32 grid values, laid out for ``grid_sample``."""
    lower: torch.Tensor
    """(3,) first node, link frame."""
    upper: torch.Tensor
    """(3,) last node, link frame."""


class OracleSelfModel(SelfModel):
    """The exact SDF of a robot's true geometry (its URDF visual shapes, posed by PyBullet).

    Args:
        robot: the robot; its PyBullet client computes the link frames.
        mesh_grid_m: node spacing of the SDF grids of mesh shapes, metres.
        mesh_pad_m: margin of those grids around each link's mesh, metres. Beyond it the
            distance is the distance to the grid box plus the value at the nearest boundary
            point: an upper bound of the true distance, continuous across the box.
        cache_dir: where to keep mesh grids between runs; default :func:`default_cache_dir`.
        disk_cache: False keeps grids in memory only.

    Building the grids of a pybullet_data arm at the default spacing takes 20-50 s on two
    CPU cores, once per mesh and settings; later models read them from the cache.

    :meth:`kinematic_features` returns the link frames ``T_world_link`` flattened: for each
    link (in :attr:`Robot.link_names` order) the first three rows of its 4x4 world transform,
    row-major: (B, 12 * L). Results are float64 (numpy) or the input's dtype (torch);
    gradients flow to the points, not to the joints.
    """

    compute_dtype = torch.float64

    def __init__(
        self,
        robot: Robot,
        mesh_grid_m: float = DEFAULT_MESH_GRID_M,
        mesh_pad_m: float = DEFAULT_MESH_PAD_M,
        cache_dir: str | os.PathLike | None = None,
        disk_cache: bool = True,
    ) -> None:
        super().__init__()
        if not (np.isfinite(mesh_grid_m) and mesh_grid_m > 0 and np.isfinite(mesh_pad_m) and mesh_pad_m >= 0):
            raise SelfModelError("mesh_grid_m must be > 0 and mesh_pad_m >= 0 (metres)")
        self.robot = robot
        self.mesh_grid_m = float(mesh_grid_m)
        self.mesh_pad_m = float(mesh_pad_m)
        self._cache_dir = (Path(cache_dir) if cache_dir is not None else default_cache_dir()) if disk_cache else None
        self._groups = self._build_primitive_groups()
        self._mesh_links = self._build_mesh_links()

    # ----- set-up ---------------------------------------------------------------------------
    def _build_primitive_groups(self) -> list[_PrimitiveGroup]:
        groups = []
        for kind in ("box", "cylinder", "sphere", "capsule"):
            shapes = [s for s in self.robot.visual_shapes if s.kind == kind]
            if not shapes:
                continue
            if kind == "box":
                params = [[x / 2.0 for x in s.size] for s in shapes]
            elif kind == "sphere":
                params = [[s.size[0]] for s in shapes]
            else:
                params = [[s.size[0], s.size[1] / 2.0] for s in shapes]
            groups.append(
                _PrimitiveGroup(
                    kind=kind,
                    link=torch.tensor([s.link for s in shapes], dtype=torch.long),
                    T_link_shape=torch.as_tensor(np.stack([s.T_link_shape for s in shapes]), dtype=self.compute_dtype),
                    params=torch.tensor(params, dtype=self.compute_dtype),
                )
            )
        return groups

    def _build_mesh_links(self) -> list[_MeshLink]:
        import trimesh

        per_link: dict[int, list] = {}
        for s in self.robot.visual_shapes:
            if s.kind != "mesh":
                continue
            try:
                m = trimesh.load(s.mesh_path, force="mesh", process=False).copy()
            except Exception as e:  # trimesh raises many kinds on bad files
                raise SelfModelError(f"cannot read mesh {s.mesh_path}: {e}") from None
            m.apply_scale(np.asarray(s.size))
            m.apply_transform(s.T_link_shape)
            per_link.setdefault(s.link, []).append(m)
        out = []
        for link, meshes in sorted(per_link.items()):
            m = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
            grid = cached_mesh_sdf_grid(m.vertices, m.faces, self.mesh_grid_m, self.mesh_pad_m, self._cache_dir)
            values = torch.as_tensor(np.ascontiguousarray(grid.values_m.transpose(2, 1, 0)))[None, None]
            out.append(
                _MeshLink(
                    link=link,
                    grid=grid,
                    values=values,
                    lower=torch.as_tensor(grid.origin_m, dtype=torch.float32),
                    upper=torch.as_tensor(grid.upper_m, dtype=torch.float32),
                )
            )
        return out

    def _move_to(self, device: torch.device) -> None:
        for g in self._groups:
            g.link, g.T_link_shape, g.params = g.link.to(device), g.T_link_shape.to(device), g.params.to(device)
        for ml in self._mesh_links:
            ml.values, ml.lower, ml.upper = ml.values.to(device), ml.lower.to(device), ml.upper.to(device)

    # ----- SelfModel ----------------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.robot.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.robot.joint_names

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return self.robot.scene_bounds()

    @property
    def joint_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.robot.q_lower_rad, dtype=np.float64), np.array(self.robot.q_upper_rad, dtype=np.float64)

    @property
    def robot_spec(self) -> RobotSpec:
        return self.robot.spec

    def link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        """``T_world_link`` (B, L, 4, 4) of joints ``q`` (B, dof), from PyBullet (not differentiable)."""
        T = self.robot.link_transforms(q.detach().cpu().numpy().astype(np.float64))
        return torch.as_tensor(T, dtype=self.compute_dtype, device=self.device)

    def _kinematic_features(self, q: torch.Tensor) -> torch.Tensor:
        T_world_link = self.link_transforms(q)
        return T_world_link[..., :3, :].reshape(q.shape[0], -1)

    def structure(self) -> KinematicStructure:
        """The robot's TRUE tree of active joints from its URDF (:func:`urdf_structure`): ground
        truth for scoring a learned model's :meth:`~SelfModel.structure`
        (:func:`selfmodel.query.evaluate.structure_errors`)."""
        return urdf_structure(self.robot)

    @property
    def has_bound(self) -> bool:
        return True

    def _sdf_and_bound(self, p_world: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The exact SDF has no error (primitives; a mesh link's grid is exact to its spacing)."""
        d = self._sdf(p_world, q)
        return d, torch.zeros_like(d)

    def _sdf(self, p_world: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        T_world_link = self.link_transforms(q)
        B, N = p_world.shape[:2]
        widest = max([len(g.link) for g in self._groups] + [1])
        chunk = max(1, _CHUNK_ELEMENTS // (B * widest * 3))
        parts = [self._sdf_chunk(p_world[:, s : s + chunk], T_world_link) for s in range(0, N, chunk)]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)

    def _sdf_chunk(self, p_world: torch.Tensor, T_world_link: torch.Tensor) -> torch.Tensor:
        """SDF (B, n) of points (B, n, 3) with link frames (B, L, 4, 4)."""
        per_kind = [self._sdf_primitives(g, p_world, T_world_link) for g in self._groups]
        per_kind += [self._sdf_mesh_link(ml, p_world, T_world_link[:, ml.link]) for ml in self._mesh_links]
        return torch.stack(per_kind, dim=0).amin(dim=0)

    @staticmethod
    def _sdf_primitives(g: _PrimitiveGroup, p_world: torch.Tensor, T_world_link: torch.Tensor) -> torch.Tensor:
        """min over the group's shapes, (B, n)."""
        T_world_shape = T_world_link[:, g.link] @ g.T_link_shape  # (B, S, 4, 4)
        R, t = T_world_shape[..., :3, :3], T_world_shape[..., :3, 3]
        t_rot = (t[:, :, None] @ R)  # (B, S, 1, 3)
        p_shape = p_world[:, None] @ R - t_rot  # (B, S, n, 3): R^T (p - t)
        prm = g.params[None, :, None]  # (1, S, 1, k)
        if g.kind == "box":
            d = sdf_box(p_shape, prm)
        elif g.kind == "cylinder":
            d = sdf_cylinder(p_shape, prm[..., 0], prm[..., 1])
        elif g.kind == "sphere":
            d = sdf_sphere(p_shape, prm[..., 0])
        else:
            d = sdf_capsule(p_shape, prm[..., 0], prm[..., 1])
        return d.amin(dim=1)

    @staticmethod
    def _sdf_mesh_link(ml: _MeshLink, p_world: torch.Tensor, T_world_link: torch.Tensor) -> torch.Tensor:
        """SDF (B, n) of one link's mesh grid: trilinear inside the grid, box distance plus
        the boundary value outside it."""
        R, t = T_world_link[:, :3, :3], T_world_link[:, :3, 3]
        p_link = ((p_world - t[:, None]) @ R).to(torch.float32)  # (B, n, 3)
        p_in = torch.maximum(torch.minimum(p_link, ml.upper), ml.lower)
        outside = torch.linalg.vector_norm(p_link - p_in, dim=-1)
        g = (p_in - ml.lower) / (ml.upper - ml.lower) * 2.0 - 1.0
        inside = torch.nn.functional.grid_sample(
            ml.values, g.reshape(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border", align_corners=True
        ).reshape(p_link.shape[:2])
        return (inside + outside).to(p_world.dtype)

    def __repr__(self) -> str:
        return f"OracleSelfModel({self.robot.name}, dof={self.dof}, device={self.device})"


class DifferentiableOracle(OracleSelfModel):
    """:class:`OracleSelfModel` whose link frames come from :class:`TorchKinematics`: the same
    exact SDF, now differentiable w.r.t. the joints as well as the points, and batched over
    poses without a PyBullet call per pose.

    It also has :meth:`ee_position` (exact, differentiable), the oracle's "end-effector head".
    """

    def __init__(self, robot: Robot, **kwargs) -> None:
        super().__init__(robot, **kwargs)
        self.kinematics = TorchKinematics(robot, dtype=self.compute_dtype)

    def _move_to(self, device: torch.device) -> None:
        super()._move_to(device)
        self.kinematics.to(device)

    def link_transforms(self, q: torch.Tensor) -> torch.Tensor:
        return self.kinematics.link_transforms(q.to(self.compute_dtype))

    def ee_position(self, q: torch.Tensor) -> torch.Tensor:
        """Exact end-effector point (B, 3), world metres; torch in, torch out (differentiable)."""
        return self.kinematics.ee_position(q.to(device=self.device, dtype=self.compute_dtype))

    def __repr__(self) -> str:
        return f"DifferentiableOracle({self.robot.name}, dof={self.dof}, device={self.device})"
