"""mpdiff: Movement Primitive Diffusion and its baselines for smooth, data-efficient imitation learning."""

from mpdiff.agent import Agent, load
from mpdiff.errors import InputError
from mpdiff.policies.registry import make_policy
from mpdiff.prodmp import ProDMP

__all__ = ["Agent", "InputError", "ProDMP", "load", "make_policy"]
__version__ = "0.1.0"
