"""Training self-models from datasets: presets, the loop, run folders."""

from .loop import PRESETS, FastTrainConfig, TrainConfig, preset_config, train, train_config_from_dict
from .samples import SampleConfig

__all__ = ["PRESETS", "FastTrainConfig", "SampleConfig", "TrainConfig", "preset_config", "train", "train_config_from_dict"]
