"""Networks that learn ``sdf(x, q)`` in network units, and their losses."""

from .paper import PaperConfig, PaperSDFNet, paper_sdf_loss
from .siren import SineLayer, siren_init_, siren_weight_bound

__all__ = ["PaperConfig", "PaperSDFNet", "SineLayer", "paper_sdf_loss", "siren_init_", "siren_weight_bound"]
