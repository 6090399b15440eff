"""A trained self-model behind the :class:`SelfModel` interface, loaded from a run folder."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import SelfModelError
from ..normalizer import Normalizer
from .base import SelfModel


class LearnedSelfModel(SelfModel):
    """``sdf(points_world_m, joints_rad)`` of a trained network (preset ``fast`` or ``paper``).

    Differentiable w.r.t. points and joints. Points outside the scene bounds get
    ``sdf(clamp(p)) + |p - clamp(p)|``, where ``clamp`` projects onto the bounds box: the body
    lies inside the bounds, so this is an upper bound of the distance to it that is exact
    along the box's normals and continuous at the boundary.

    :meth:`kinematic_features` is the network's per-pose branch: for ``fast`` the poses of
    its learned rigid parts (12 numbers a part), for ``paper`` the 128 outputs of the
    kinematic network.
    """

    def __init__(self, net: torch.nn.Module, normalizer: Normalizer, joint_names, preset: str, record: dict | None = None):
        super().__init__()
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.normalizer = normalizer
        self._joint_names = tuple(joint_names)
        self.preset = preset
        self.record = record or {}
        lo = torch.tensor(normalizer.bounds_min_m, dtype=torch.float32)
        hi = torch.tensor(normalizer.bounds_max_m, dtype=torch.float32)
        self._lo, self._hi = lo, hi

    # ----- loading ------------------------------------------------------------------------
    @classmethod
    def load(cls, run_dir: str | Path, device: str = "cpu") -> "LearnedSelfModel":
        from ..model.registry import build_model
        from ..train.checkpoint import load_tensors, read_run

        run_dir = Path(run_dir)
        rec = read_run(run_dir)
        norm = Normalizer.from_dict(rec["normalizer"])
        net = build_model(rec["preset"], norm, rec["model_config"])
        state = load_tensors(run_dir / "weights.safetensors")
        try:
            net.load_state_dict(state)
        except RuntimeError as e:
            first = str(e).splitlines()[0] if str(e) else "mismatched tensors"
            raise SelfModelError(f"weights in {run_dir} do not fit the {rec['preset']} model: {first}") from None
        for k, v in state.items():
            if v.is_floating_point() and not torch.isfinite(v).all():
                raise SelfModelError(f"weights in {run_dir} are corrupted: {k} holds NaN or infinity")
        model = cls(net, norm, rec.get("joint_names") or rec["robot"]["active_joints"], rec["preset"], rec)
        return model.to(device)

    # ----- SelfModel ----------------------------------------------------------------------
    @property
    def dof(self) -> int:
        return self.normalizer.dof

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self._joint_names

    @property
    def bounds_m(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.normalizer.bounds_min_m), np.asarray(self.normalizer.bounds_max_m)

    def _move_to(self, device: torch.device) -> None:
        self.net.to(device)
        self._lo, self._hi = self._lo.to(device), self._hi.to(device)

    def _sdf(self, p_world: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        lo, hi = self._lo.to(p_world.dtype), self._hi.to(p_world.dtype)
        p_in = torch.maximum(torch.minimum(p_world, hi), lo)
        outside = (p_world - p_in).norm(dim=-1)
        x_net = self.normalizer.points_to_net(p_in)
        q_net = self.normalizer.joints_to_net(q)
        d = self.normalizer.distance_to_world(self.net(x_net.float(), q_net.float()).to(p_world.dtype))
        return d + outside

    def _kinematic_features(self, q: torch.Tensor) -> torch.Tensor:
        q_net = self.normalizer.joints_to_net(q).float()
        if hasattr(self.net, "kinematic_features"):
            return self.net.kinematic_features(q_net)
        return self.net.kinematic(q_net)
