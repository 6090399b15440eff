"""The one place where networks are built from a preset name and a stored config."""

from __future__ import annotations

from dataclasses import asdict, fields

import torch
from torch import nn

from ..errors import SelfModelError
from ..normalizer import Normalizer
from .fast import FastConfig, FastSDFNet
from .paper import PaperConfig, PaperSDFNet


def _config_class(preset: str):
    if preset == "fast":
        return FastConfig
    if preset == "paper":
        return PaperConfig
    raise SelfModelError(f"unknown preset {preset!r}; presets: fast, paper")


def model_config_for(preset: str) -> dict:
    """The default architecture config of a preset, as a JSON-able dict."""
    return asdict(_config_class(preset)())


def build_model(preset: str, normalizer: Normalizer, config: dict | None = None, seed: int = 0) -> nn.Module:
    """A freshly initialized network of ``preset`` with architecture ``config``."""
    cls = _config_class(preset)
    names = {f.name for f in fields(cls)}
    cfg_dict = dict(config or {})
    unknown = set(cfg_dict) - names
    if unknown:
        raise SelfModelError(f"unknown {preset} model settings: {', '.join(sorted(unknown))}")
    cfg = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in cfg_dict.items()})
    if preset == "fast":
        return FastSDFNet(normalizer, cfg, seed=seed)
    torch.manual_seed(seed)
    return PaperSDFNet(normalizer.dof, cfg)
