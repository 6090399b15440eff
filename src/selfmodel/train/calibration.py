"""Self-calibration of the depth cameras, learned jointly with the body.

A camera whose believed pose is off by a small rigid motion places every point it sees at ``p``
instead of where it is: to first order the true point is ``p + w x (p - s) + t``, with a small
rotation vector ``w`` and a translation ``t`` per camera, about a pivot ``s`` common to all
cameras (the scene's centre). No averaging over poses removes such an error
(a 0.3 deg rotation at 1.4 m moves a whole view by ~7 mm), but the cameras disagree about
every surface two of them see, and a body model that all of them must fit tells which way each
one is off. :class:`CameraCalibration` holds ``(w, t)`` per camera, in network units (the
point map is isotropic, so rotations carry over), and moves the training points of each camera
before the body's SDF is asked about them.

What a whole rig shares (a common rotation or shift of every camera) looks the same as the
robot standing elsewhere, so it cannot be learned from the clouds. With one pivot for all
cameras, such a common motion is exactly a common ``(w, t)``, so the corrections are constrained
to a zero mean over the cameras (the errors of independent calibrations average out), and the
estimate is reported against the simulated errors with their mean removed. (Rotations about
each camera's own centre would let a common rotation hide in the translations.)
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class CameraCalibration(nn.Module):
    """Per-camera corrections (a rotation vector about the camera's centre and a translation)."""

    def __init__(self, cameras: int, pivot_net=(0.0, 0.0, 0.0)):
        super().__init__()
        self.register_buffer("pivot", torch.as_tensor(np.asarray(pivot_net, np.float32)).reshape(3))
        self.rot = nn.Parameter(torch.zeros(int(cameras), 3))
        self.trans = nn.Parameter(torch.zeros(int(cameras), 3))

    @property
    def cameras(self) -> int:
        return int(self.rot.shape[0])

    def corrections(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, 3) rotation vectors and (C, 3) translations, network units, zero mean."""
        return self.rot - self.rot.mean(0), self.trans - self.trans.mean(0)

    def forward(self, x: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """Move points (B, M, 3) by the correction of the camera (B, M) that saw each one
        (-1: no camera, the point stays)."""
        w, t = self.corrections()
        idx = camera.long().clamp_min(0)
        d = torch.cross(w[idx], x - self.pivot, dim=-1) + t[idx]
        return x + torch.where((camera >= 0).unsqueeze(-1), d, torch.zeros_like(d))

    def to_record(self, metres_per_unit: float, pivot_m) -> list[dict]:
        """The estimate per camera: rotation vector (rad) about ``pivot_m`` (the pivot in world
        metres) and translation (m)."""
        w, t = (a.detach().cpu().double().numpy() for a in self.corrections())
        return [{"rotation_rad": [float(v) for v in w[i]], "translation_m": [float(v * metres_per_unit) for v in t[i]],
                 "pivot_m": [float(v) for v in pivot_m]} for i in range(self.cameras)]


def simulated_errors(T_nominal: list[np.ndarray], T_true: list[np.ndarray], pivot_m) -> list[dict]:
    """The corrections that would undo a simulated calibration error (ground truth for scoring
    only), to first order, in the form :class:`CameraCalibration` learns: for each camera the
    rotation vector ``w`` of ``R_true R_nominal^T`` and the translation about ``pivot_m``, both
    with their mean over the cameras removed (what can be learned)."""
    from scipy.spatial.transform import Rotation

    s = np.asarray(pivot_m, float)
    w = np.array([Rotation.from_matrix(Tt[:3, :3] @ Tn[:3, :3].T).as_rotvec() for Tn, Tt in zip(T_nominal, T_true)])
    # a point p placed by the nominal pose truly lies at M p, M = T_true T_nominal^-1
    t = np.array([(Tt @ np.linalg.inv(Tn))[:3, :3] @ s + (Tt @ np.linalg.inv(Tn))[:3, 3] - s
                  for Tn, Tt in zip(T_nominal, T_true)])
    w, t = w - w.mean(0), t - t.mean(0)
    return [{"rotation_rad": w[i].tolist(), "translation_m": t[i].tolist(), "pivot_m": s.tolist()} for i in range(len(w))]


def calibration_errors(estimate: list[dict], truth: list[dict], radius_m: float = 0.3) -> dict:
    """Per camera, the displacement of its points near the robot (at the pivot, and at most over
    a ball of ``radius_m`` around it) that the simulated error causes, and what is left of it
    after the learned correction (mm); and the rotation angles (deg)."""
    rows = []
    for e, g in zip(estimate, truth):
        we, wg = np.asarray(e["rotation_rad"]), np.asarray(g["rotation_rad"])
        te, tg = np.asarray(e["translation_m"]), np.asarray(g["translation_m"])
        rows.append({
            "true_rotation_deg": float(np.degrees(np.linalg.norm(wg))),
            "rotation_left_deg": float(np.degrees(np.linalg.norm(we - wg))),
            "true_shift_mm": float(np.linalg.norm(tg) * 1e3),
            "shift_left_mm": float(np.linalg.norm(te - tg) * 1e3),
            "true_shift_max_mm": float((np.linalg.norm(tg) + np.linalg.norm(wg) * radius_m) * 1e3),
            "shift_left_max_mm": float((np.linalg.norm(te - tg) + np.linalg.norm(we - wg) * radius_m) * 1e3),
        })
    return {"radius_m": radius_m, "cameras": rows}


__all__ = ["CameraCalibration", "calibration_errors", "simulated_errors"]
