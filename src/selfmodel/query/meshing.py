"""Belief meshes: marching cubes on an SDF, coarse to fine.

The SDF is first sampled on a coarse grid; only the coarse cells that can hold the surface
(|sdf| at a corner below the cell's diagonal, since a signed distance changes by at most the
distance travelled) are refined to the fine grid, and marching cubes runs on the fine
vertices that were evaluated. Far from the surface the fine volume holds the coarse values
upsampled, which have the right sign. The result equals a dense fine-grid mesh wherever the
SDF is 1-Lipschitz (a learned SDF nearly is; a safety factor covers the rest).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ..errors import SelfModelError

SdfFn = Callable[[torch.Tensor], torch.Tensor]
"""Signed distance (M,) metres of world points (M, 3) metres, one fixed pose."""

CHUNK = 1 << 18


def _eval(sdf: SdfFn, p: torch.Tensor) -> torch.Tensor:
    out = torch.empty(len(p), dtype=torch.float32)
    with torch.no_grad():
        for s in range(0, len(p), CHUNK):
            out[s : s + CHUNK] = sdf(p[s : s + CHUNK]).float().cpu()
    return out


def mesh_from_sdf(
    sdf: SdfFn,
    bounds_min_m,
    bounds_max_m,
    resolution: int = 256,
    coarse_factor: int = 4,
    safety: float = 1.5,
    device: torch.device | str = "cpu",
):
    """Triangle mesh (trimesh, world metres, outward faces) of the zero level set.

    ``resolution``: fine samples along the longest side of the bounds; ``coarse_factor``:
    fine steps per coarse step (1: plain dense evaluation)."""
    import trimesh
    from skimage.measure import marching_cubes

    lo, hi = np.asarray(bounds_min_m, np.float64), np.asarray(bounds_max_m, np.float64)
    if resolution < 8:
        raise SelfModelError(f"mesh resolution must be >= 8; got {resolution}")
    f = max(1, int(coarse_factor))
    h = float(np.max(hi - lo)) / (resolution - 1)
    nc = np.ceil((hi - lo) / (h * f) - 1e-9).astype(int) + 1  # coarse vertices per axis
    nf = (nc - 1) * f + 1  # fine vertices per axis

    def grid_points(idx: np.ndarray, step: float) -> torch.Tensor:
        return torch.as_tensor(lo + idx * step, dtype=torch.float32, device=device)

    # coarse pass
    ci = np.stack(np.meshgrid(*[np.arange(n) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    vc = _eval(sdf, grid_points(ci, h * f)).numpy().reshape(nc)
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
            vol[mask] = _eval(sdf, grid_points(fi, h)).numpy()
    padded = np.pad(vol, 1, constant_values=h)
    if padded.min() > 0 or padded.max() < 0:
        raise SelfModelError("the SDF does not cross zero inside the bounds: there is no surface to mesh")
    kw = {}
    if mask is not None:
        kw["mask"] = np.pad(mask, 1, constant_values=True)
    verts, faces, _, _ = marching_cubes(padded, level=0.0, spacing=(h, h, h), **kw)
    return trimesh.Trimesh(verts + (lo - h), faces[:, ::-1], process=False)


def model_mesh(model, joints_rad, resolution: int = 256, coarse_factor: int = 4):
    """The belief mesh of a :class:`SelfModel` at one pose (coarse to fine)."""
    q, _, _ = model._check_joints(joints_rad)
    if q.shape[0] != 1:
        raise SelfModelError(f"a mesh takes one pose; got {q.shape[0]}")

    def sdf(p: torch.Tensor) -> torch.Tensor:
        return model._sdf(p[None].to(model.compute_dtype), q)[0]

    lo, hi = model.bounds_m
    return mesh_from_sdf(sdf, lo, hi, resolution, coarse_factor, device=model.device)
