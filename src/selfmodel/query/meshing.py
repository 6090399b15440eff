"""Belief meshes: marching cubes on an SDF, coarse to fine.

The SDF is first sampled on a coarse grid; only the cells that can hold the surface (|sdf| at a
corner below the cell's diagonal, since a signed distance changes by at most the distance
travelled) are refined, halving the step level by level down to the fine grid (so the band
of fine samples is a few fine steps thick, not a coarse one), and marching cubes runs on the
fine vertices that were evaluated. Far from the surface every level holds the value of the
nearest vertex of the level above, which has the right sign. The result equals a dense
fine-grid mesh wherever the SDF is 1-Lipschitz (a learned SDF nearly is; a safety factor
covers the rest).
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
    ``coarse_factor``: fine steps per coarse step (1: plain dense evaluation); ``dtype``,
    ``device``: of the points handed to ``sdf``."""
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
    while g > 1:
        # the next level halves the step (or goes straight to the fine grid from an odd one)
        g_next = g // 2 if g % 2 == 0 else 1
        r = g // g_next
        n = np.array(vol.shape)
        n_next = (n - 1) * r + 1
        # cells of this level that can hold the surface (an SDF changes by at most the distance
        # travelled); every other cell keeps one sign, which its nearest vertex gives the next level
        corner_min = np.full(tuple(n - 1), np.inf, np.float32)
        signed_min = np.full(tuple(n - 1), np.inf, np.float32)
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    v = vol[a : a + n[0] - 1, b : b + n[1] - 1, c : c + n[2] - 1]
                    corner_min = np.minimum(corner_min, np.abs(v))
                    signed_min = np.minimum(signed_min, v)
        thr = safety * g * h * np.sqrt(3.0)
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
        up = torch.nn.functional.interpolate(torch.from_numpy(vol)[None, None], size=tuple(int(k) for k in n_next),
                                             mode="nearest")[0, 0].numpy()
        if g_next == 1:
            # the fine level is made padded (one layer of positive values, and of the mask)
            padded = np.full(tuple(n_next + 2), h, np.float32)
            padded_mask = np.ones(tuple(n_next + 2), bool)
            nxt, mask = padded[1:-1, 1:-1, 1:-1], padded_mask[1:-1, 1:-1, 1:-1]
            nxt[...] = up
            mask[...] = False
        else:
            nxt, mask = up.copy(), np.zeros(tuple(n_next), bool)
        nxt[::r, ::r, ::r] = vol
        for a in range(r + 1):
            for b in range(r + 1):
                for c in range(r + 1):
                    mask[a : a + (n[0] - 1) * r : r, b : b + (n[1] - 1) * r : r, c : c + (n[2] - 1) * r : r] |= marked
        todo = mask.copy()
        todo[::r, ::r, ::r] = False  # this level's vertices are known already
        idx = np.argwhere(todo)
        if len(idx):
            nxt[todo] = _eval(sdf, lo, h * g_next, idx, dtype, device)
        vol, g = nxt, g_next
    kw = {}
    if f == 1:
        padded = np.pad(vol, 1, constant_values=h)
    else:
        kw["mask"] = padded_mask
    if padded.min() > 0 or padded.max() < 0:
        raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh")
    # gradient_direction "descent": the values fall towards the body (an SDF's do), so the
    # faces wind counter-clockwise seen from outside; do not reverse them
    verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(h, h, h), gradient_direction="descent", **kw)
    return trimesh.Trimesh(verts + (lo - h), faces, process=False)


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
