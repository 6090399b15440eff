"""Belief meshes: marching cubes on an SDF, coarse to fine.

The SDF is first sampled on a coarse grid; only the coarse cells that can hold the surface
(|sdf| at a corner below the cell's diagonal, since a signed distance changes by at most the
distance travelled) are refined to the fine grid, and marching cubes runs on the fine
vertices that were evaluated. Far from the surface the fine volume holds the coarse values
upsampled, which have the right sign. The result equals a dense fine-grid mesh wherever the
SDF is 1-Lipschitz (a learned SDF nearly is; a safety factor covers the rest).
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
    nf = (nc - 1) * f + 1  # fine vertices per axis

    # coarse pass
    ci = np.stack(np.meshgrid(*[np.arange(n) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    vc = _eval(sdf, lo, h * f, ci, dtype, device).reshape(nc)
    if f == 1:
        vol = vc
        mask = None
    else:
        corner_min = np.full(tuple(nc - 1), np.inf, np.float32)
        for a in (0, 1):
            for b in (0, 1):
                for c in (0, 1):
                    corner_min = np.minimum(corner_min, np.abs(vc[a : a + nc[0] - 1, b : b + nc[1] - 1, c : c + nc[2] - 1]))
        marked = corner_min < safety * f * h * np.sqrt(3.0)
        vol = torch.nn.functional.interpolate(
            torch.from_numpy(vc)[None, None], size=tuple(int(n) for n in nf), mode="trilinear", align_corners=True
        )[0, 0].numpy()
        mask = np.zeros(tuple(nf), bool)
        for a in range(f + 1):
            for b in range(f + 1):
                for c in range(f + 1):
                    mask[a : a + (nc[0] - 1) * f : f, b : b + (nc[1] - 1) * f : f, c : c + (nc[2] - 1) * f : f] |= marked
        fi = np.argwhere(mask)
        if len(fi):
            vol[mask] = _eval(sdf, lo, h, fi, dtype, device)
    padded = np.pad(vol, 1, constant_values=h)
    if padded.min() > 0 or padded.max() < 0:
        raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh")
    kw = {}
    if mask is not None:
        kw["mask"] = np.pad(mask, 1, constant_values=True)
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
