"""Self-calibration of the depth cameras, learned jointly with the body.

A camera whose believed pose is off by a rotation ``R_e`` about its centre ``c`` and a shift
``t_e`` of that centre places every point it sees at ``p`` instead of ``c + R_e^T (p_true -
c) - ...``: to first order the true point is ``p + w x (p - c) + t`` with a small rotation
vector ``w`` and a translation ``t`` per camera. No averaging over poses removes such an error
(a 0.3 deg rotation at 1.4 m moves a whole view by ~7 mm), but the cameras disagree about
every surface two of them see, and a body model that all of them must fit tells which way each
one is off. :class:`CameraCalibration` holds ``(w, t)`` per camera, in network units (the
point map is isotropic, so rotations carry over), and moves the training points of each camera
before the body's SDF is asked about them.

What a whole rig shares (a common rotation or shift of every camera) looks the same as the
robot standing elsewhere, so it cannot be learned from the clouds: the corrections are
constrained to a zero mean over the cameras (the errors of independent calibrations average
out), and the estimate is reported against the simulated errors with their mean removed.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class CameraCalibration(nn.Module):
    """Per-camera corrections (a rotation vector about the camera's centre and a translation)."""

    def __init__(self, centres_net: np.ndarray):
        super().__init__()
        c = torch.as_tensor(np.asarray(centres_net, np.float32)).reshape(-1, 3)
        self.register_buffer("centres", c)
        self.rot = nn.Parameter(torch.zeros_like(c))
        self.trans = nn.Parameter(torch.zeros_like(c))

    @property
    def cameras(self) -> int:
        return int(self.centres.shape[0])

    def corrections(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(C, 3) rotation vectors and (C, 3) translations, network units, zero mean."""
        return self.rot - self.rot.mean(0), self.trans - self.trans.mean(0)

    def forward(self, x: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
        """Move points (B, M, 3) by the correction of the camera (B, M) that saw each one
        (-1: no camera, the point stays)."""
        w, t = self.corrections()
        idx = camera.long().clamp_min(0)
        d = torch.cross(w[idx], x - self.centres[idx], dim=-1) + t[idx]
        return x + torch.where((camera >= 0).unsqueeze(-1), d, torch.zeros_like(d))

    def to_record(self, metres_per_unit: float) -> list[dict]:
        """The estimate per camera: rotation vector (rad) and translation (m)."""
        w, t = (a.detach().cpu().double().numpy() for a in self.corrections())
        return [{"rotation_rad": [float(v) for v in w[i]], "translation_m": [float(v * metres_per_unit) for v in t[i]]}
                for i in range(self.cameras)]


def simulated_errors(T_nominal: list[np.ndarray], T_true: list[np.ndarray]) -> list[dict]:
    """The corrections that would undo a simulated calibration error exactly (ground truth for
    scoring only): for each camera, the rotation vector of ``R_true R_nominal^T`` and the shift
    of its centre, both with their mean over the cameras removed (what can be learned)."""
    from scipy.spatial.transform import Rotation

    w = np.array([Rotation.from_matrix(Tt[:3, :3] @ Tn[:3, :3].T).as_rotvec() for Tn, Tt in zip(T_nominal, T_true)])
    t = np.array([Tt[:3, 3] - Tn[:3, 3] for Tn, Tt in zip(T_nominal, T_true)])
    w, t = w - w.mean(0), t - t.mean(0)
    return [{"rotation_rad": w[i].tolist(), "translation_m": t[i].tolist()} for i in range(len(w))]


def calibration_errors(estimate: list[dict], truth: list[dict], lever_m: float = 1.4) -> dict:
    """Per camera, how far the estimate is from the truth: rotation (deg), translation (mm) and
    the displacement at ``lever_m`` from the camera (mm); and the same for no correction."""
    rows = []
    for e, g in zip(estimate, truth):
        we, wg = np.asarray(e["rotation_rad"]), np.asarray(g["rotation_rad"])
        te, tg = np.asarray(e["translation_m"]), np.asarray(g["translation_m"])
        rows.append({
            "true_rotation_deg": float(np.degrees(np.linalg.norm(wg))),
            "rotation_error_deg": float(np.degrees(np.linalg.norm(we - wg))),
            "true_translation_mm": float(np.linalg.norm(tg) * 1e3),
            "translation_error_mm": float(np.linalg.norm(te - tg) * 1e3),
            "true_shift_at_lever_mm": float((np.linalg.norm(wg) * lever_m + np.linalg.norm(tg)) * 1e3),
            "shift_error_at_lever_mm": float((np.linalg.norm(we - wg) * lever_m + np.linalg.norm(te - tg)) * 1e3),
        })
    return {"lever_m": lever_m, "cameras": rows}


__all__ = ["CameraCalibration", "calibration_errors", "simulated_errors"]
