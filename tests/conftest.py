"""Under pytest-xdist (the README's `python -m pytest -q -n auto`) each worker trains with one torch thread: two
workers with two threads each on 2 cores run many times slower than one each (docs/experiments/threads.md)."""

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)


def pytest_collection_modifyitems(items: list) -> None:
    """Under pytest-xdist the tests marked `long` (and the groups they belong to) start first, so that the two
    workers finish together instead of one running the longest test alone at the end. Serial runs keep the file
    order, in which each module's shared fixture is built once."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        items.sort(key=lambda item: item.get_closest_marker("long") is None)
