"""Training self-models from datasets: presets, the loop, run folders."""

from .loop import PRESETS, TrainConfig, preset_config, train
from .samples import SampleConfig

__all__ = ["PRESETS", "SampleConfig", "TrainConfig", "preset_config", "train"]
