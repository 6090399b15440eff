"""Belief meshes: marching cubes on an SDF, coarse to fine.

The SDF is first sampled on a coarse grid; only the cells that can hold the surface are
refined: those with a corner whose |sdf| is below half the cell's diagonal times a safety
factor (every point of a cell is within half its diagonal of a corner, and a signed distance
changes by at most the distance travelled). The step halves level by level down to the fine
grid, so the band of fine samples is a few fine steps thick, not a coarse one. Far from the
surface every level but the last holds the value of the nearest vertex of the level above,
which has the right sign. The fine level is sparse: the SDF is evaluated at the fine vertices
of the marked cells alone, and marching cubes meshes only the fine cells inside marked cells,
in the box around them (no pass over the whole fine grid). The result equals a dense
fine-grid mesh wherever the SDF changes by at most ``safety`` times the distance travelled (a
learned SDF nearly is 1-Lipschitz; checked on trained wx200 and a1 models at 256^3: the same
faces as the dense grid).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from tqdm import tqdm

from .._io import atomic_write_bytes
from ..errors import SelfModelError
from ..run import RunFolder

if TYPE_CHECKING:
    from .base import SelfModel

SdfFn = Callable[[torch.Tensor], torch.Tensor]
"""Signed distance (M,) metres of world points (M, 3) metres, one fixed pose."""

CHUNK = 1 << 18
"""Points evaluated per call of the SDF."""


def _eval(sdf: SdfFn, lo: np.ndarray, step: float, idx: np.ndarray, dtype: torch.dtype, device) -> np.ndarray:
    """SDF (float32) at the grid points ``lo + idx * step`` (idx: (M, 3) integers), in chunks."""
    out = np.empty(len(idx), dtype=np.float32)
    lo_t = torch.as_tensor(lo, dtype=torch.float64)
    with torch.no_grad():
        for s in range(0, len(idx), CHUNK):
            p = lo_t + torch.from_numpy(idx[s : s + CHUNK]).to(torch.float64) * step
            out[s : s + CHUNK] = sdf(p.to(device=device, dtype=dtype)).float().cpu().numpy()
    return out


def _cell_min(v: np.ndarray) -> np.ndarray:
    """The least of the 8 corner values of every cell of a grid of vertex values (one axis at a time)."""
    v = np.minimum(v[:-1], v[1:])
    v = np.minimum(v[:, :-1], v[:, 1:])
    return np.minimum(v[:, :, :-1], v[:, :, 1:])


def _fine_level(sdf: SdfFn, vol: np.ndarray, marked: np.ndarray, r: int, lo: np.ndarray, h: float, dtype, device):
    """The fine level, sparse: the SDF at the fine vertices of the ``marked`` cells of the level
    above (``vol``: its vertices, ``r`` fine steps apart). Returns the volume and cell mask that
    marching cubes takes, and where the volume starts (``lo_p``, in fine steps of the grid
    padded by one layer).

    Only the fine cells inside marked cells are meshed (all their corners are evaluated), plus
    the cells of the padding beside those that touch the bounds (the padding holds ``h``, so a
    body the bounds cut is closed). The volume is the box around those cells; its other
    vertices stay 0 and are never read: the mask leaves out every cell that has one.
    (skimage's mask marks a cell by its far corner: ``mask[p]`` meshes the cell whose near
    corner is ``p - 1``.)"""
    n = np.array(vol.shape)
    nf = (n - 1) * r + 1
    if not marked.any():
        raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh")
    # each fine vertex has one owner cell of the level above (the cell it is the near corner
    # of, or a virtual cell past the last vertex): owner * r + o with o in [0, r)^3; a vertex is
    # needed when a marked cell has it, i.e. its owner or (where o is 0 on an axis) the owner's
    # neighbour below on that axis is marked
    owner = np.zeros(tuple(n), bool)
    owner[:-1, :-1, :-1] = marked
    kinds = [o for o in np.ndindex(r, r, r) if o != (0, 0, 0)]  # (0, 0, 0): the level above's, known
    if r == 2:
        # one bit per kind: dilate the owners down each axis where the kind's offset is 0
        dil = {(): owner}
        for axes in ((0,), (1,), (2,), (0, 1), (0, 2), (1, 2)):
            src = dil[axes[:-1]].copy()
            ax = axes[-1]
            hi_, lo_ = [slice(None)] * 3, [slice(None)] * 3
            hi_[ax], lo_[ax] = slice(1, None), slice(None, -1)
            src[tuple(hi_)] |= dil[axes[:-1]][tuple(lo_)]
            dil[axes] = src
        bits = np.zeros(tuple(n), np.uint8)
        for k, o in enumerate(kinds):
            bits |= dil[tuple(ax for ax in range(3) if o[ax] == 0)].view(np.uint8) << k
        flat = np.flatnonzero(bits)
        which = np.unpackbits(bits.ravel()[flat][:, None], axis=1, bitorder="little")[:, : len(kinds)]
        rows, cols = np.nonzero(which)
        own = np.stack(np.unravel_index(flat[rows], tuple(n)), -1)
        idx = own * r + np.array(kinds)[cols]
    else:
        new_idx = []
        for o in kinds:
            need = owner.copy()
            for ax in range(3):
                if o[ax] == 0:
                    hi_, lo_ = [slice(None)] * 3, [slice(None)] * 3
                    hi_[ax], lo_[ax] = slice(1, None), slice(None, -1)
                    need[tuple(hi_)] |= need[tuple(lo_)]
            new_idx.append(np.argwhere(need) * r + np.array(o))
        idx = np.concatenate(new_idx)
    # the fine cells meshed (near corners, padded coordinates): those of the marked cells, and
    # beside those that touch the bounds, the padding's cells
    cells = (np.argwhere(marked)[:, None, :] * r + np.array(list(np.ndindex(r, r, r)))[None]).reshape(-1, 3)
    low, high = cells == 0, cells == (nf - 2)
    side = low | high
    meshed = [cells + 1]
    edge = side.any(axis=1)
    if edge.any():
        c, lw, sd = cells[edge], low[edge], side[edge]
        for d in np.ndindex(2, 2, 2):
            d = np.array(d, bool)
            if d.any():
                ok = (sd | ~d).all(axis=1)  # step off the bounds only across a side the cell touches
                meshed.append(c[ok] + (np.where(lw, -1, 1) * d)[ok] + 1)
    meshed = np.concatenate(meshed)
    # the volume handed to marching cubes is the box around them (padded coordinates lo_p..hi_p)
    lo_p, hi_p = meshed.min(axis=0), meshed.max(axis=0) + 1
    fine = np.zeros(tuple(hi_p - lo_p + 1), np.float32)
    for ax in range(3):
        for end, at_bound in ((0, lo_p[ax] == 0), (-1, hi_p[ax] == nf[ax] + 1)):
            if at_bound:  # the padding's layer
                sl = [slice(None)] * 3
                sl[ax] = end
                fine[tuple(sl)] = h
    # the level above's vertices (padded fine coordinate r * i + 1) inside the box
    i_lo = np.maximum(0, -(-(lo_p - 1) // r))
    i_hi = np.minimum(n - 1, (hi_p - 1) // r)
    start = r * i_lo + 1 - lo_p
    fine[start[0]::r, start[1]::r, start[2]::r][: i_hi[0] - i_lo[0] + 1, : i_hi[1] - i_lo[1] + 1,
                                                : i_hi[2] - i_lo[2] + 1] = \
        vol[i_lo[0] : i_hi[0] + 1, i_lo[1] : i_hi[1] + 1, i_lo[2] : i_hi[2] + 1]
    if len(idx):
        at = idx + (1 - lo_p)
        fine[at[:, 0], at[:, 1], at[:, 2]] = _eval(sdf, lo, h, idx, dtype, device)
    mask = np.zeros(fine.shape, bool)
    at = meshed + (1 - lo_p)  # skimage's mask marks a cell by its far corner
    mask[at[:, 0], at[:, 1], at[:, 2]] = True
    return fine, mask, lo_p


def mesh_from_sdf(
    sdf: SdfFn,
    bounds_min_m,
    bounds_max_m,
    resolution: int = 256,
    coarse_factor: int = 4,
    safety: float = 1.5,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
):
    """Triangle mesh (trimesh, world metres) of the zero level set of ``sdf`` (negative inside).

    The faces wind counter-clockwise seen from outside, so the normals point out of the body
    and the volume is positive. The grid is isotropic, ``max(hi - lo) / (resolution - 1)``
    apart, and padded with one layer of positive values, so that a body cut by the bounds
    still gives a closed surface.

    ``resolution``: fine samples along the longest side of the bounds (>= 8);
    ``coarse_factor``: fine steps per coarse step (1: plain dense evaluation); ``safety``: how
    much faster than the distance travelled the SDF may change (a cell is refined when a
    corner's |sdf| is below ``safety`` times half its diagonal); ``dtype``, ``device``: of the
    points handed to ``sdf``."""
    import trimesh
    from skimage.measure import marching_cubes

    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 8:
        raise SelfModelError(f"mesh resolution must be an integer >= 8; got {resolution!r}")
    if isinstance(coarse_factor, bool) or not isinstance(coarse_factor, (int, np.integer)) or coarse_factor < 1:
        raise SelfModelError(f"coarse_factor must be an integer >= 1; got {coarse_factor!r}")
    lo, hi = np.asarray(bounds_min_m, np.float64), np.asarray(bounds_max_m, np.float64)
    f = int(coarse_factor)
    h = float(np.max(hi - lo)) / (int(resolution) - 1)
    nc = np.ceil((hi - lo) / (h * f) - 1e-9).astype(int) + 1  # coarse vertices per axis

    # the coarse grid, every vertex
    ci = np.stack(np.meshgrid(*[np.arange(n) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    vol = _eval(sdf, lo, h * f, ci, dtype, device).reshape(nc)
    g = f  # fine steps per step of the current level
    offset = np.zeros(3)  # of the meshed volume's first vertex, fine steps past the padding's
    while g > 1:
        # the next level halves the step (or goes straight to the fine grid from an odd one)
        g_next = g // 2 if g % 2 == 0 else 1
        r = g // g_next
        n = np.array(vol.shape)
        n_next = (n - 1) * r + 1
        # cells of this level that can hold the surface (an SDF changes by at most the distance
        # travelled); every other cell keeps one sign, which its nearest vertex gives the next level
        corner_min, signed_min = _cell_min(np.abs(vol)), _cell_min(vol)
        thr = safety * 0.5 * g * h * np.sqrt(3.0)  # half the cell's diagonal
        marked = corner_min < thr
        # the bounds close a body they cut (the padding is outside): a cell on the boundary
        # with a corner inside holds that closing surface
        edge = np.zeros(tuple(n - 1), bool)
        for ax in range(3):
            sl = [slice(None)] * 3
            for end in (0, -1):
                sl[ax] = end
                edge[tuple(sl)] = True
        marked |= edge & (signed_min < thr)
        if g_next == 1:
            padded, padded_mask, offset = _fine_level(sdf, vol, marked, r, lo, h, dtype, device)
            break
        up = torch.nn.functional.interpolate(torch.from_numpy(vol)[None, None], size=tuple(int(k) for k in n_next),
                                             mode="nearest")[0, 0].numpy()
        nxt, mask = up, np.zeros(tuple(n_next), bool)
        nxt[::r, ::r, ::r] = vol
        for a in range(r + 1):
            for b in range(r + 1):
                for c in range(r + 1):
                    mask[a : a + (n[0] - 1) * r : r, b : b + (n[1] - 1) * r : r, c : c + (n[2] - 1) * r : r] |= marked
        mask[::r, ::r, ::r] = False  # this level's vertices are known already
        idx = np.argwhere(mask)
        if len(idx):
            nxt[mask] = _eval(sdf, lo, h * g_next, idx, dtype, device)
        vol, g = nxt, g_next
    kw = {}
    if f == 1:
        padded = np.pad(vol, 1, constant_values=h)
        if padded.min() > 0 or padded.max() < 0:
            raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh")
    else:
        kw["mask"] = padded_mask
    # gradient_direction "descent": the values fall towards the body (an SDF's do), so the
    # faces wind counter-clockwise seen from outside; do not reverse them
    try:
        verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(h, h, h), gradient_direction="descent", **kw)
    except (ValueError, RuntimeError) as e:  # no face in the marked cells
        if "surface" not in str(e).lower():
            raise
        raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh") from None
    return trimesh.Trimesh(verts + (lo - h + offset * h), faces, process=False)


def model_mesh(model: SelfModel, joints_rad, resolution: int = 256, coarse_factor: int = 4):
    """The belief mesh of a :class:`SelfModel` at one pose: :meth:`SelfModel.mesh` (the same
    coarse-to-fine mesher, outward faces), with this module's default resolution."""
    return model.mesh(joints_rad, resolution=resolution, coarse_factor=coarse_factor)


def _joint_set(model: SelfModel, q, what: str) -> np.ndarray:
    """``q`` as (dof,) radians within the model's joint limits, else one clear error."""
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (model.dof,):
        raise SelfModelError(f"{what} needs {model.dof} joint values (radians); got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise SelfModelError(f"{what} contains NaN or infinity")
    lo, hi = model.joint_limits_rad
    for name, v, a_lo, a_hi in zip(model.joint_names, a, lo, hi):
        if not a_lo - 1e-9 <= v <= a_hi + 1e-9:
            raise SelfModelError(f"{what}: joint {name} = {v:.4f} rad is outside its limits [{a_lo:.4f}, {a_hi:.4f}] rad")
    return a


def write_interpolation(model: SelfModel, q_from_rad, q_to_rad, out_dir, poses: int = 5, resolution: int = 192, *,
                        progress: bool = False) -> list[tuple[Path, int]]:
    """Belief meshes at ``poses`` evenly spaced joint sets of the straight joint-space path
    ``q_from_rad -> q_to_rad`` (both ends included), written as ``OUT_DIR/step_XX.ply``
    (atomic writes; an existing file is refused before any work). ``progress``: a bar on
    stderr. Returns each file with its number of triangles."""
    q0, q1 = _joint_set(model, q_from_rad, "the start joints"), _joint_set(model, q_to_rad, "the end joints")
    if isinstance(poses, bool) or not isinstance(poses, (int, np.integer)) or poses < 2:
        raise SelfModelError(f"an interpolation needs at least 2 poses; got {poses!r}")
    out = Path(out_dir)
    paths = [out / RunFolder.INTERPOLATION_STEP.format(k=k) for k in range(poses)]
    for path in paths:
        if path.exists():
            raise SelfModelError(f"output file exists: {path}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SelfModelError(f"cannot create {out}: {e.strerror or e}") from None
    written = []
    for path, a in tqdm(list(zip(paths, np.linspace(0.0, 1.0, poses))), desc="interpolate", unit="mesh",
                        disable=not progress, file=sys.stderr):
        mesh = model_mesh(model, (1 - a) * q0 + a * q1, resolution)
        atomic_write_bytes(path, mesh.export(file_type="ply"))
        written.append((path, int(len(mesh.faces))))
    return written
