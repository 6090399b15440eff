"""SIREN layers (Sitzmann et al. 2020): ``sin(w0 * (W x + b))`` with the published initialization.

Weights of a first layer are drawn from ``U(-1/in, 1/in)``; weights of every other layer
(hidden sine layers and the final linear layer) from ``U(-sqrt(6/in)/w0, +sqrt(6/in)/w0)``.
Biases keep PyTorch's :class:`torch.nn.Linear` default, ``U(-1/sqrt(in), 1/sqrt(in))``, as in
the official SIREN code and in the code released with Chen et al. 2022.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def siren_weight_bound(in_features: int, w0: float, first: bool) -> float:
    """Half-width of the uniform distribution the weights of a SIREN layer are drawn from."""
    return 1.0 / in_features if first else math.sqrt(6.0 / in_features) / w0


def siren_init_(linear: nn.Linear, w0: float, first: bool) -> nn.Linear:
    """Draw ``linear.weight`` in place from the SIREN distribution; the bias is left as is."""
    bound = siren_weight_bound(linear.in_features, w0, first)
    with torch.no_grad():
        linear.weight.uniform_(-bound, bound)
    return linear


class SineLayer(nn.Module):
    """One SIREN layer: ``sin(w0 * (W x + b))`` over the last axis of ``x``."""

    def __init__(self, in_features: int, out_features: int, w0: float = 30.0, first: bool = False) -> None:
        """``first`` selects the first-layer weight distribution ``U(-1/in, 1/in)``."""
        super().__init__()
        self.w0 = float(w0)
        self.first = bool(first)
        self.linear = siren_init_(nn.Linear(in_features, out_features), self.w0, self.first)

    @property
    def in_features(self) -> int:
        return self.linear.in_features

    @property
    def out_features(self) -> int:
        return self.linear.out_features

    def activate(self, pre_activation: torch.Tensor) -> torch.Tensor:
        """``sin(w0 * z)`` for a pre-activation ``z = W x + b`` computed by the caller."""
        return torch.sin(self.w0 * pre_activation)

    def forward(self, x_in: torch.Tensor) -> torch.Tensor:
        """``(..., in) -> (..., out)``."""
        return self.activate(self.linear(x_in))

    def extra_repr(self) -> str:
        return f"w0={self.w0:g}, first={self.first}"
