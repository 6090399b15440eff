"""Resilience: detect, identify and recover from damage with the self-model (the paper's
"Damage Identification and Recovery").

- :mod:`.detect`: the prediction error at the commanded joints against an intact reference,
  with a calibrated threshold;
- :mod:`.identify`: the joints that explain each observation (random search), and the
  diagnosis: a stuck motor (which joint, at what angle) or a changed body (where);
- :mod:`.diagnose`: both from datasets (``selfmodel diagnose``);
- :mod:`.recover`: fine-tuning on a few new observations into a new run (``selfmodel adapt``);
- :mod:`.experiment`: the paper's resiliency figure as data (``selfmodel damage-experiment``).

Damaged robots live in :mod:`selfmodel.robots.damage` (observed by
:mod:`selfmodel.collect.damage`; their exact SDF is :func:`selfmodel.query.commanded.damaged_oracle`).
"""

from .detect import Calibration, DetectConfig, Detection, Observations, calibrate, detect
from .diagnose import diagnose
from .identify import Diagnosis, IdentifyConfig, SearchConfig, identify, infer_joints
from .recover import AdaptConfig, adapt

__all__ = [
    "AdaptConfig",
    "Calibration",
    "DetectConfig",
    "Detection",
    "Diagnosis",
    "IdentifyConfig",
    "Observations",
    "SearchConfig",
    "adapt",
    "calibrate",
    "detect",
    "diagnose",
    "identify",
    "infer_joints",
]
