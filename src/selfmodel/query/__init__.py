"""Query a self-model: ``sdf(x, q)`` behind one interface, learned or exact."""

from .base import SelfModel
from .oracle import DifferentiableOracle, OracleSelfModel

__all__ = ["DifferentiableOracle", "OracleSelfModel", "SelfModel"]
