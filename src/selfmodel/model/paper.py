"""The network and loss of Chen et al. 2022, as published: a replica to compare against.

:class:`PaperSDFNet` maps a point ``x`` and joint angles ``q`` (both in network units, see
:class:`selfmodel.normalizer.Normalizer`) to a signed distance in network units:

* coordinate network C: one SIREN layer 3 -> 128 (first-layer init);
* kinematic network K: four SIREN layers dof -> 128 -> 128 -> 128 -> 128 (first-layer init
  for the first);
* fusion F: ``[C(x) | K(q)]`` (256) -> three SIREN layers 256 -> 256 -> a linear layer 256 -> 1.

For dof 4 that is 248,321 parameters. The first fusion layer's weight is split
``W = [Wc | Wk]`` so that its pre-activation is ``Wc C(x) + (Wk K(q) + b)``, the second term
computed once per pose and broadcast over that pose's points: the same function as the
concatenation, with K and the kinematic half of that layer evaluated per pose, not per point.

:func:`paper_sdf_loss` is the SIREN SDF loss with the weights the paper's code uses.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import SelfModelError
from .siren import SineLayer, siren_init_


@dataclass(frozen=True)
class PaperConfig:
    """Sizes, loss weights and training schedule of the published model."""

    coord_features: int = 128
    """Width of the coordinate network C (one SIREN layer 3 -> coord_features)."""
    kinematic_features: int = 128
    """Width of every layer of the kinematic network K."""
    kinematic_layers: int = 4
    """Number of SIREN layers of K (dof -> kinematic_features, then kinematic_features ->
    kinematic_features)."""
    fusion_features: int = 256
    """Width of the fusion SIREN layers; the first takes coord_features + kinematic_features."""
    fusion_layers: int = 3
    """Number of SIREN layers of the fusion network F before its final linear layer."""
    w0: float = 30.0
    """SIREN frequency factor of every sine layer."""
    weight_on_surface: float = 3e3
    """Weight of the on-surface term, mean of ``|f|`` over the on-surface points."""
    weight_off_surface: float = 1e2
    """Weight of the off-surface term, mean of ``exp(-alpha |f|)`` over the off-surface points."""
    off_surface_alpha: float = 100.0
    """Decay ``alpha`` of the off-surface term ``exp(-alpha |f|)`` (f in network units)."""
    weight_normal: float = 1e2
    """Weight of the normal term, mean of ``1 - cos(grad_x f, n)`` over the on-surface points."""
    weight_eikonal: float = 5e1
    """Weight of the eikonal term, mean of ``| ||grad_x f|| - 1 |`` over all points."""
    lr: float = 5e-5
    """Adam learning rate."""
    poses_per_step: int = 32
    """Poses in one optimizer step."""
    on_points: int = 4800
    """On-surface points per pose per step, drawn from that pose's cloud."""
    off_points: int = 4800
    """Off-surface points per pose per step, uniform in the normalized cube [-1, 1]^3."""
    epochs: int = 2000
    """Passes over the training poses."""

    def __post_init__(self) -> None:
        counts = {
            "coord_features": self.coord_features,
            "kinematic_features": self.kinematic_features,
            "kinematic_layers": self.kinematic_layers,
            "fusion_features": self.fusion_features,
            "fusion_layers": self.fusion_layers,
            "poses_per_step": self.poses_per_step,
            "on_points": self.on_points,
            "off_points": self.off_points,
            "epochs": self.epochs,
        }
        for name, value in counts.items():
            if not isinstance(value, int) or value < 1:
                raise SelfModelError(f"PaperConfig.{name} must be a positive integer, got {value!r}")
        positives = {"w0": self.w0, "off_surface_alpha": self.off_surface_alpha, "lr": self.lr}
        for name, value in positives.items():
            if not value > 0:
                raise SelfModelError(f"PaperConfig.{name} must be positive, got {value!r}")
        weights = {
            "weight_on_surface": self.weight_on_surface,
            "weight_off_surface": self.weight_off_surface,
            "weight_normal": self.weight_normal,
            "weight_eikonal": self.weight_eikonal,
        }
        for name, value in weights.items():
            if not value >= 0:
                raise SelfModelError(f"PaperConfig.{name} must be non-negative, got {value!r}")


class PaperSDFNet(nn.Module):
    """``sdf(x_net, q_net)`` with the published architecture (C, K, F; see the module docstring)."""

    def __init__(self, dof: int, cfg: PaperConfig | None = None) -> None:
        super().__init__()
        if not isinstance(dof, int) or dof < 1:
            raise SelfModelError(f"dof must be a positive integer, got {dof!r}")
        self.dof = dof
        self.cfg = cfg if cfg is not None else PaperConfig()
        c = self.cfg
        self.coord = SineLayer(3, c.coord_features, c.w0, first=True)
        self.kin = nn.Sequential(
            SineLayer(dof, c.kinematic_features, c.w0, first=True),
            *(SineLayer(c.kinematic_features, c.kinematic_features, c.w0) for _ in range(c.kinematic_layers - 1)),
        )
        fusion_in = c.coord_features + c.kinematic_features
        self.fusion = nn.Sequential(
            SineLayer(fusion_in, c.fusion_features, c.w0),
            *(SineLayer(c.fusion_features, c.fusion_features, c.w0) for _ in range(c.fusion_layers - 1)),
        )
        self.head = siren_init_(nn.Linear(c.fusion_features, 1), c.w0, first=False)

    def calibration_parameters(self) -> list[nn.Parameter]:
        """The joint-reading corrections the training may learn: none (the published network
        has no joints to correct; :class:`selfmodel.model.fast.FastSDFNet` has)."""
        return []

    def kinematic(self, q_net: torch.Tensor) -> torch.Tensor:
        """Kinematic features ``K(q)``: ``(B, dof) -> (B, kinematic_features)``, once per pose."""
        if q_net.ndim != 2 or q_net.shape[-1] != self.dof:
            raise SelfModelError(f"joints must be (B, {self.dof}), got {tuple(q_net.shape)}")
        return self.kin(q_net)

    def kinematic_features(self, q_net: torch.Tensor) -> torch.Tensor:
        """The per-pose features a head can read: the kinematic branch's output ``K(q)``,
        ``(B, dof) -> (B, kinematic_features)`` (the paper's EE head trains on these)."""
        return self.kinematic(q_net)

    def forward_with_features(self, x_net: torch.Tensor, k_feat: torch.Tensor) -> torch.Tensor:
        """SDF from points ``(B, N, 3)`` and precomputed kinematic features ``(B, K)``: ``(B, N)``."""
        if x_net.ndim != 3 or x_net.shape[-1] != 3:
            raise SelfModelError(f"points must be (B, N, 3), got {tuple(x_net.shape)}")
        if k_feat.ndim != 2 or k_feat.shape[0] != x_net.shape[0] or k_feat.shape[1] != self.cfg.kinematic_features:
            raise SelfModelError(
                f"kinematic features must be ({x_net.shape[0]}, {self.cfg.kinematic_features}), "
                f"got {tuple(k_feat.shape)}"
            )
        first = self.fusion[0]
        n_coord = self.cfg.coord_features
        w_coord = first.linear.weight[:, :n_coord]
        w_kin = first.linear.weight[:, n_coord:]
        c_bnc = self.coord(x_net)
        pose_term_b1h = F.linear(k_feat, w_kin, first.linear.bias).unsqueeze(1)
        h_bnh = first.activate(F.linear(c_bnc, w_coord) + pose_term_b1h)
        for layer in self.fusion[1:]:
            h_bnh = layer(h_bnh)
        return self.head(h_bnh).squeeze(-1)

    def forward(self, x_net: torch.Tensor, q_net: torch.Tensor) -> torch.Tensor:
        """SDF in network units: points ``(B, N, 3)``, joints ``(B, dof)`` -> ``(B, N)``."""
        if x_net.ndim != 3 or q_net.ndim != 2 or x_net.shape[0] != q_net.shape[0]:
            raise SelfModelError(
                f"points must be (B, N, 3) and joints (B, {self.dof}) with the same B, "
                f"got {tuple(x_net.shape)} and {tuple(q_net.shape)}"
            )
        return self.forward_with_features(x_net, self.kinematic(q_net))


def paper_sdf_loss(
    model: nn.Module,
    x_on: torch.Tensor,
    n_on: torch.Tensor,
    q: torch.Tensor,
    x_off: torch.Tensor,
    cfg: PaperConfig | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The SIREN SDF loss of the paper, everything in network units.

    ``model(x (B, N, 3), q (B, dof)) -> (B, N)`` is any SDF network with that signature.
    ``x_on`` ``(B, N_on, 3)`` are points of each pose's cloud with unit normals ``n_on``
    ``(B, N_on, 3)``; ``x_off`` ``(B, N_off, 3)`` are points uniform in the cube; ``q`` ``(B, dof)``.
    Weights come from ``cfg``, else ``model.cfg``, else :class:`PaperConfig` defaults.

    Terms, each already multiplied by its weight:

    * ``on_surface``: mean over on-surface points of ``|f|``;
    * ``off_surface``: mean over off-surface points of ``exp(-alpha |f|)``;
    * ``normal``: mean over on-surface points of ``1 - cos(grad_x f, n)``;
    * ``eikonal``: mean over all points of ``| ||grad_x f|| - 1 |``.

    Each term is the mean over the points it constrains. (The paper's released code takes
    every mean over all on + off points with the other set's entries zeroed; with equal
    counts that halves the on-surface, off-surface and normal terms relative to these.)

    ``grad_x f`` comes from :func:`torch.autograd.grad` with ``create_graph=True`` when grad
    mode is on, so the total can be backpropagated; under :func:`torch.no_grad` the loss is
    still evaluated (the input gradient is taken regardless) and the returned tensors are
    detached. Returns ``(total, terms)``; ``total`` is the sum of the terms.
    """
    if cfg is None:
        cfg = getattr(model, "cfg", None)
        if not isinstance(cfg, PaperConfig):
            cfg = PaperConfig()
    _check_loss_inputs(x_on, n_on, q, x_off)
    n_on_points = x_on.shape[1]
    differentiable = torch.is_grad_enabled()
    with torch.enable_grad():
        x_bn3 = torch.cat([x_on, x_off], dim=1).detach().requires_grad_(True)
        f_bn = model(x_bn3, q)
        (grad_bn3,) = torch.autograd.grad(f_bn.sum(), x_bn3, create_graph=differentiable)
        f_on_bn = f_bn[:, :n_on_points]
        f_off_bn = f_bn[:, n_on_points:]
        grad_on_bn3 = grad_bn3[:, :n_on_points]
        terms = {
            "on_surface": f_on_bn.abs().mean() * cfg.weight_on_surface,
            "off_surface": torch.exp(-cfg.off_surface_alpha * f_off_bn.abs()).mean() * cfg.weight_off_surface,
            "normal": (1.0 - F.cosine_similarity(grad_on_bn3, n_on, dim=-1)).mean() * cfg.weight_normal,
            "eikonal": (grad_bn3.norm(dim=-1) - 1.0).abs().mean() * cfg.weight_eikonal,
        }
        total = terms["on_surface"] + terms["off_surface"] + terms["normal"] + terms["eikonal"]
    if not differentiable:
        total = total.detach()
        terms = {name: term.detach() for name, term in terms.items()}
    return total, terms


def _check_loss_inputs(x_on: torch.Tensor, n_on: torch.Tensor, q: torch.Tensor, x_off: torch.Tensor) -> None:
    """Raise :class:`SelfModelError` unless the loss inputs have consistent shapes."""
    if x_on.ndim != 3 or x_on.shape[-1] != 3 or x_on.shape[1] < 1:
        raise SelfModelError(f"on-surface points must be (B, N_on, 3) with N_on >= 1, got {tuple(x_on.shape)}")
    if n_on.shape != x_on.shape:
        raise SelfModelError(f"normals must match the on-surface points {tuple(x_on.shape)}, got {tuple(n_on.shape)}")
    if x_off.ndim != 3 or x_off.shape[-1] != 3 or x_off.shape[0] != x_on.shape[0] or x_off.shape[1] < 1:
        raise SelfModelError(
            f"off-surface points must be ({x_on.shape[0]}, N_off, 3) with N_off >= 1, got {tuple(x_off.shape)}"
        )
    if q.ndim != 2 or q.shape[0] != x_on.shape[0]:
        raise SelfModelError(f"joints must be ({x_on.shape[0]}, dof), got {tuple(q.shape)}")
