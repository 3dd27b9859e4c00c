"""mpdiff: Movement Primitive Diffusion and its baselines for smooth, data-efficient imitation learning.

The public names are imported on first use, so that `import mpdiff.envs` (e.g. in an environment worker
process) does not load torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mpdiff.agent import Agent, load
    from mpdiff.errors import InputError
    from mpdiff.policies.registry import make_policy
    from mpdiff.prodmp import ProDMP

__all__ = ["Agent", "InputError", "ProDMP", "load", "make_policy"]
__version__ = "0.1.0"

_WHERE = {"Agent": "mpdiff.agent", "load": "mpdiff.agent", "InputError": "mpdiff.errors",
          "make_policy": "mpdiff.policies.registry", "ProDMP": "mpdiff.prodmp"}


def __getattr__(name: str) -> Any:
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name]), name)
    raise AttributeError(f"module 'mpdiff' has no attribute {name!r}")
