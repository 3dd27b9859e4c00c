"""mpdiff's own layout (dataset-formats.md §4.5): one folder per demonstration, one `<key>.npz` per key, the
dataset description in `dataset.yaml`. Reading is `mpdiff.data.demos`; this module adds writing and the
description of a folder without a dataset.yaml."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from mpdiff.data.demos import demo_folders, load_demos
from mpdiff.data.formats.base import Dataset, stack_frames
from mpdiff.errors import InputError

CAMERA_KEY = "rgb"  # what `mpdiff demos --images` records


def description(root: Path, task: str | None) -> tuple[dict, bool]:
    """dataset.yaml's fields (stored) or, without one, the task's; ({}, False) when there is neither."""
    from mpdiff.config import to_dict
    from mpdiff.data.spec import load_spec

    if (Path(root) / "dataset.yaml").exists() or task is not None:
        return to_dict(load_spec(Path(root), task)), (Path(root) / "dataset.yaml").exists()
    return {}, False


def read(root: Path, task: str | None = None, num_demos: int | None = None) -> Dataset:
    """Every key of every demonstration folder under `root`; cameras are the description's image keys, else the
    `rgb` frames of `mpdiff demos --images` when the first folder has them."""
    root = Path(root)
    spec, stored = description(root, task)
    cameras = tuple(spec.get("image_keys") or ())
    first = demo_folders(root)[0]
    if not cameras and ((first / f"{CAMERA_KEY}.npz").exists() or (first / CAMERA_KEY).is_dir()):
        cameras = (CAMERA_KEY,)
    demos = load_demos(root, image_keys=cameras, num_demos=num_demos)
    if not spec:
        spec = {"action_key": "action" if "action" in demos[0].arrays else None, "obs_keys": [],
                "image_keys": list(cameras)}
    return Dataset(root, "npz", demos, spec, stored)


def write(data: Dataset, out: Path, progress: bool = True) -> None:
    """One folder per demonstration (its name kept when the names sort in order, else episode_<i>), one
    compressed `<key>.npz` per key (camera frames as one (T, H, W, 3) array) and, when the description names
    observations, a dataset.yaml; written in a temporary folder and renamed into place."""
    names = [d.path.name for d in data.demos]
    if names != sorted(names) or len(set(names)) != len(names):  # the folder order is the demonstration order
        names = [f"episode_{i:06d}" for i in range(len(names))]
    for key in [*data.demos[0].arrays, *data.demos[0].images]:
        if "/" in key or key.startswith("."):
            raise InputError(f"--to npz: key {key!r} cannot be a file name")
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        for name, demo in zip(tqdm(names, desc="write npz", unit="demo", disable=not progress), data.demos,
                              strict=True):
            folder = tmp / name
            folder.mkdir()
            for key, array in demo.arrays.items():
                np.savez_compressed(folder / f"{key}.npz", array)
            for key, images in demo.images.items():
                np.savez_compressed(folder / f"{key}.npz", stack_frames(images, demo.path, key))
        spec = data.description
        if spec.get("obs_keys") or spec.get("image_keys"):
            (tmp / "dataset.yaml").write_text(yaml.safe_dump(_plain(spec), sort_keys=False))
        tmp.chmod(0o755)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _plain(spec: dict) -> dict:
    """YAML-safe values (tuples as lists), None fields left out."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in spec.items() if v is not None}
