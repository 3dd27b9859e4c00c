"""mpdiff: Movement Primitive Diffusion and its baselines for smooth, data-efficient imitation learning."""

from mpdiff.errors import InputError
# registry added below
from mpdiff.prodmp import ProDMP

__all__ = ["InputError", "ProDMP", "make_policy"]
__version__ = "0.1.0"
