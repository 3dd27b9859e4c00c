"""Under pytest-xdist (the README's `python -m pytest -q -n auto`) each worker trains with one torch thread: two
workers with two threads each on 2 cores run many times slower than one each (docs/experiments/threads.md)."""

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
