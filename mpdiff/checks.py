"""Argument checks shared by the maths and the policies: errors that name the argument and the expected shape."""

from __future__ import annotations

from torch import Tensor


def check_tensor(name: str, x: object, shape: tuple[int, ...], text: str) -> None:
    """Raise TypeError unless x is a tensor, ValueError unless it is floating point of exactly `shape`.

    `text` is the shape as the docstrings write it, e.g. "(B, D=4)"."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {text}, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor of shape {text}, got dtype {x.dtype}")
    if tuple(x.shape) != shape:
        raise ValueError(f"{name} must have shape {text} = {shape}, got {tuple(x.shape)}")
