"""Inference-time convolutions as matrix products with oneDNN pre-packed weights (issue 21).

At batch 1 the U-Net's convolutions see a length of 3 to 12, and their cost is reading the weight from memory
(DP-C's paper U-Net: 244 MB of convolution weights per denoising step). For such inputs torch's Conv1d takes
ATen's `slow_conv2d` (its heuristic sends a batch-1 convolution with a 1 x k kernel there), which read the weight
at a third of the memory bandwidth on the development VM (4.9 ms against 1.5 ms for 1024 x 1024 x 5 at length 4).
Here the weight is reordered once into oneDNN's blocked layout (the packing inductor's freezing does), reused by
every call until the parameter changes, and a convolution becomes one product of its unfolded input with it. Same
maths, other rounding (about 1e-7 relative). The same packing for the transformers' linear layers measured no
faster in interleaved A/B runs, so they keep torch's Linear.

Only for inference: under autograd, on other devices or dtypes, or with `ENABLED` False (the `unpacked()`
context), every function here falls back to the plain torch operation, so training is untouched and the two
paths can be compared: `benchmarks/latency_ab.py packed` (docs/experiments/latency.md).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ENABLED = True
MIN_WEIGHT = 256 * 512  # smaller weights stay with torch's kernels (no gain measured there)
_AVAILABLE = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


@contextlib.contextmanager
def unpacked() -> Iterator[None]:
    """Run the block with the plain torch operations (to compare, or to rule this module out)."""
    global ENABLED
    before, ENABLED = ENABLED, False
    try:
        yield
    finally:
        ENABLED = before


def _use(x: Tensor, weight: Tensor) -> bool:
    return (ENABLED and _AVAILABLE and x.device.type == "cpu" and x.dtype == torch.float32
            and weight.dtype == torch.float32 and weight.numel() >= MIN_WEIGHT
            and not (torch.is_grad_enabled() and (x.requires_grad or weight.requires_grad)))


def _packed(module: nn.Module, weight: Tensor) -> Tensor:
    """The oneDNN layout of `weight` (out, in), cached on `module` until the parameter is changed."""
    key = (weight.data_ptr(), weight._version)
    cache = module.__dict__.get("_packed_weight")
    if cache is None or cache[0] != key:
        with torch.inference_mode(False), torch.no_grad():
            cache = (key, torch.ops.mkldnn._reorder_linear_weight(weight.detach().contiguous(), 1))
        module.__dict__["_packed_weight"] = cache
    return cache[1]


def conv1d(module: nn.Conv1d, x: Tensor) -> Tensor:
    """module(x) for x (B, C_in, L) -> (B, C_out, L'): in inference one product of the unfolded input
    (B L', C_in k) with the packed (C_out, C_in k) weight. Zero padding, no dilation or groups."""
    if (not _use(x, module.weight) or module.groups != 1 or module.dilation != (1,)
            or module.padding_mode != "zeros" or not isinstance(module.padding, tuple)):
        return module(x)
    (k,), (stride,), (pad,) = module.kernel_size, module.stride, module.padding
    B, C, _ = x.shape
    cols = F.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C_in, L', k)
    L = cols.shape[2]
    cols = cols.permute(0, 2, 1, 3).reshape(B * L, C * k)
    weight = module.weight.view(module.out_channels, C * k)
    y = torch.ops.mkldnn._linear_pointwise(cols, _packed(module, weight), module.bias, "none", [], "")
    return y.view(B, L, -1).transpose(1, 2)


def conv_transpose1d(module: nn.ConvTranspose1d, x: Tensor) -> Tensor:
    """module(x) for x (B, C_in, L) -> (B, C_out, (L - 1) stride - 2 padding + k): in inference one product of
    the input (B L, C_in) with the packed (C_out k, C_in) weight, then the overlap-add of its k taps (F.fold).
    No output padding, dilation or groups."""
    if (not _use(x, module.weight) or module.groups != 1 or module.dilation != (1,)
            or module.output_padding != (0,) or not isinstance(module.padding, tuple)):
        return module(x)
    (k,), (stride,), (pad,) = module.kernel_size, module.stride, module.padding
    B, C, L = x.shape
    weight = module.weight.view(C, -1).T  # (C_out k, C_in)
    taps = torch.ops.mkldnn._linear_pointwise(x.transpose(1, 2).reshape(B * L, C), _packed(module, weight), None,
                                              "none", [], "")  # (B L, C_out k)
    taps = taps.view(B, L, -1).transpose(1, 2)  # (B, C_out k, L)
    full = (L - 1) * stride + k
    y = F.fold(taps, (1, full), (1, k), stride=(1, stride)).view(B, module.out_channels, full)
    y = y[..., pad:full - pad]
    return y + module.bias[:, None] if module.bias is not None else y
