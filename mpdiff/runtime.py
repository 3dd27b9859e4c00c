"""Where code runs: device resolution, torch threads, and a description of the machine for every reported number.

Light to import (torch loads on first use), so that the command line can set the threads before torch starts."""

from __future__ import annotations

import os
import platform
from typing import TYPE_CHECKING

from mpdiff.errors import InputError

if TYPE_CHECKING:
    import torch

DEVICES = ("auto", "cpu", "cuda")
# torch threads per process unless --threads says otherwise: a 2-thread job beside another busy process on 2 cores
# ran 2.5x slower than with one thread when idle OpenMP threads spin, 1.2x when they sleep (benchmarks/threads.py,
# docs/experiments/threads.md).
DEFAULT_THREADS = 1


def set_threads(threads: int | None, spin: bool = False) -> int:
    """Use `threads` torch intra-op threads in this process (None: DEFAULT_THREADS) and hand the same to the
    processes it starts (OMP_NUM_THREADS). Idle OpenMP threads sleep at once (OMP_WAIT_POLICY=PASSIVE) unless the
    user set the variable or `spin` keeps the OpenMP runtime's default, which spins a while before sleeping: for the
    batch-1 latency of `mpdiff latency` and `mpdiff serve` on cores of their own, where waking a sleeping thread for
    each of a chunk's few hundred small operations made paper MPD 1.8-2.7x slower at 2 threads
    (docs/experiments/latency.md). The variable is read when torch first loads, so it applies to child processes and
    to this one only if torch is not loaded yet. Returns the number of threads."""
    threads = DEFAULT_THREADS if threads is None else int(threads)
    if threads < 1:
        raise InputError(f"--threads: must be >= 1, got {threads}")
    os.environ["OMP_NUM_THREADS"] = str(threads)
    if not spin:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    import torch

    torch.set_num_threads(threads)
    return threads


def load_average() -> float | None:
    """The 1-minute load average (runnable processes), None where the platform has none."""
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def resolve_device(name: str) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is an InputError."""
    import torch

    if name not in DEVICES and not name.startswith("cuda:"):
        raise InputError(f"--device: expected one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise InputError(f"--device: {name} asked for, but torch sees no CUDA device")
    return torch.device(name)


def cpu_model() -> str:
    """The CPU's marketing name from /proc/cpuinfo, or platform.processor()."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info(device: torch.device | None = None) -> dict:
    """CPU model, cores, torch threads and OpenMP's wait policy, the load average, torch's version, and the GPU's
    name when the device is
    CUDA: what every reported timing is read beside."""
    import torch

    info = {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),  # None: the OpenMP runtime's default
        "load_average": load_average(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "device": str(device or "cpu"),
        "gpu": None,
    }
    if device is not None and device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info
