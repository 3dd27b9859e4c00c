"""Inference through torch.compile's inductor, for batch-1 latency on a CPU (issue 21).

`compile_network(net)` replaces a denoising network's `condition` and `forward` (every network here has both,
nets/conditions.py) by graphs that inductor compiles on their first call with

- max-autotune: each matrix product is timed against inductor's own C++ GEMM template, which at a dozen rows
  won by 2-3x in its timings here (10 x 512 -> 128: 0.021 against MKL's 0.064 ms; docs/experiments/latency.md);
- a C++ wrapper: the graph's kernels are called from generated C++, not from Python;
- frozen weights: the parameters become constants, folded and pre-packed once.

Same maths, other rounding (about 1e-6 on a chunk; `tests/test_compiled.py`). Measured at batch 1 on 2 cores,
interleaved with the eager network: paper MPD, BESO and DP-T 1.9-2.3x faster (latency.md). The price is the
first call of each shape: 20-100 s to compile (inductor keeps its kernels in its cache directory, so a second
process compiles faster), and inductor needs a C++ compiler and the Python headers. Networks with convolutions
(the U-Nets) stay eager: inductor's convolutions measured 1.9x slower than packed.py's (DP-C paper 497 against
257 ms per chunk).

The compiled graph holds the weights as they were at its first call, so it serves only inference: in training
mode, with autograd on, or once a parameter has been changed in place (`load_state_dict`, an optimiser step), the
network runs eagerly again.
"""

from __future__ import annotations

import contextlib
import functools
import shutil
import sysconfig
import threading
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.utils._pytree as pytree
from torch import nn

from mpdiff.errors import InputError

INDUCTOR_OPTIONS = {"max_autotune": True, "cpp_wrapper": True, "freezing": True}
METHODS = ("condition", "forward")
_LOCK = threading.RLock()


def compiler_missing() -> str | None:
    """Why inductor could not build its C++ here (no compiler, no Python headers), or None."""
    if not any(shutil.which(cc) for cc in ("g++", "c++", "clang++")):
        return "no C++ compiler (g++, c++ or clang++) on PATH"
    include = sysconfig.get_paths().get("include")
    if not include or not (Path(include) / "Python.h").exists():
        return f"no Python headers (Python.h in {include})"
    return None


def compile_network(net: nn.Module) -> bool:
    """Compile `net.condition` and `net.forward` for inference, in place. Returns False, leaving net as it is,
    for a network with convolutions. Raises InputError where inductor cannot build here."""
    if any(isinstance(m, nn.Conv1d) for m in net.modules()):
        return False
    why = compiler_missing()
    if why:
        raise InputError(f"--compile: torch.compile's inductor needs a C++ compiler and the Python headers: {why}")
    for name in METHODS:
        setattr(net, name, _compiled(net, _own_code(getattr(net, name))))
    return True


def _own_code(method: Callable[..., Any]) -> Callable[..., Any]:
    """The bound method with a private copy of its code: dynamo keeps its compiled graphs (and its limit of 8
    recompiles) per code object, and each network's graph holds its own frozen weights, so two networks of one
    class in a process must not share one cache."""
    func = method.__func__
    copy = types.FunctionType(func.__code__.replace(), func.__globals__, func.__name__, func.__defaults__,
                              func.__closure__)
    copy.__kwdefaults__, copy.__doc__ = func.__kwdefaults__, func.__doc__
    return types.MethodType(copy, method.__self__)


def _compiled(net: nn.Module, eager: Callable[..., Any]) -> Callable[..., Any]:
    import torch._inductor.config as inductor_config

    graph = torch.compile(eager, dynamic=False)
    params = list(net.parameters())
    versions: list[int] = []  # the parameters' versions at the first compiled call
    seen: set[tuple] = set()  # the inputs (shapes, modes) compiled for

    @functools.wraps(eager)
    def call(*args: Any, **kwargs: Any) -> Any:
        if net.training or torch.is_grad_enabled():
            return eager(*args, **kwargs)
        now = [p._version for p in params]
        if not versions:
            versions.extend(now)
        elif now != versions:  # the frozen constants are stale
            return eager(*args, **kwargs)
        inputs = (torch.is_inference_mode_enabled(), torch.is_autocast_enabled("cpu"),
                  *((t.shape, t.dtype, t.device, t.is_inference()) if isinstance(t, torch.Tensor) else t
                    for t in pytree.tree_leaves((args, kwargs))))
        # The stance and the config patch are global (set_stance takes effect when called), hence the lock:
        # mpdiff serve plans for each client in its own thread.
        with _LOCK:
            # Dynamo's guards cost 0.2 ms a call here (paper MPD). While this network has one graph and the inputs
            # are those it was compiled for, that graph is the one to run: no guards. With several graphs dynamo
            # picks by its guards (skipping some of them proved wrong across threads).
            stance = (torch.compiler.set_stance(skip_guard_eval_unsafe=True) if seen == {inputs}
                      else contextlib.nullcontext())
            with inductor_config.patch(INDUCTOR_OPTIONS), stance:
                try:
                    out = graph(*args, **kwargs)
                except Exception as e:  # inductor's build errors are long; the first line says what failed
                    if _is_build_error(e):
                        raise InputError(f"--compile: inductor could not build the network: "
                                         f"{str(e).strip().splitlines()[0][:300]}") from e
                    raise
            seen.add(inputs)
        return out

    call.eager = eager  # type: ignore[attr-defined]
    return call


def _is_build_error(e: Exception) -> bool:
    name = type(e).__name__
    return name in ("BackendCompilerFailed", "CppCompileError", "InductorError") or isinstance(e, OSError)


@contextlib.contextmanager
def eager(net: nn.Module):  # noqa: ANN201 - a context manager
    """Within the block, a compiled `net` runs its eager methods (to compare both on one network)."""
    compiled = {name: vars(net)[name] for name in METHODS if name in vars(net)}
    for name, call in compiled.items():
        setattr(net, name, call.eager)
    try:
        yield net
    finally:
        for name, call in compiled.items():
            setattr(net, name, call)
