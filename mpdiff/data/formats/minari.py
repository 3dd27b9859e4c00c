"""Minari datasets (dataset-formats.md §4.4), read from their HDF5 files with h5py (no minari, no gymnasium spaces).

    <dataset>/data/metadata.json    dataset_id, data_format ("hdf5"; "arrow" from minari 0.5 is not read), ...
    <dataset>/data/main_data.hdf5   episode_<i>/ observations (T + 1, ...), actions (T, ...), rewards (T,),
                                    terminations (T,), truncations (T,), infos/

A dict observation space is a group: its leaves become keys `observations.<name>` (nested names joined with
dots). Minari stores the observation after the last action too; mpdiff pairs the observation of step k with the
action of step k, so that final row is dropped. `infos` are left out. Minari stores no control period.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpdiff.data.formats.base import (
    Dataset,
    Frames,
    check_widths,
    first_demos,
    is_image,
    last_integer,
    make_demo,
    need,
    read_json,
)
from mpdiff.errors import InputError

STEP_KEYS = ("actions", "rewards", "terminations", "truncations")


def data_file(path: Path) -> Path | None:
    """main_data.hdf5 of a Minari dataset given as the dataset folder, its data/ folder or the file itself."""
    for candidate in (path / "data" / "main_data.hdf5", path / "main_data.hdf5", path):
        if candidate.name == "main_data.hdf5" and candidate.is_file():
            return candidate
    return None


def is_minari(path: Path) -> bool:
    file = data_file(path)
    return file is not None and (file.parent / "metadata.json").is_file()


def read(path: Path, num_demos: int | None = None) -> Dataset:
    """The episodes of a Minari dataset, observations without their final row."""
    h5py = need("h5py", "Minari")
    file = data_file(path)
    if file is None:
        raise InputError(f"{path}: no data/main_data.hdf5; not a Minari dataset")
    metadata = read_json(file.parent / "metadata.json", "every Minari dataset has one")
    if metadata.get("data_format", "hdf5") != "hdf5":
        raise InputError(f"{file.parent / 'metadata.json'}: data_format {metadata['data_format']!r}; mpdiff reads "
                         "Minari's hdf5 format only")
    try:
        with h5py.File(file, "r") as f:
            names = first_demos(sorted((k for k in f if k.startswith("episode_")), key=last_integer), num_demos, file)
            demos = [_episode(file, f[name], name) for name in names]
    except OSError as e:
        raise InputError(f"{file}: cannot read the HDF5 file (truncated or corrupt?): {e}") from e
    check_widths(demos)
    first = demos[0]
    description = {"obs_keys": [k for k in first.arrays if k.startswith("observations")],
                   "action_key": "actions" if "actions" in first.arrays else None, "image_keys": list(first.images)}
    notes = ["dt: Minari stores no control period; 0.1 s assumed (--dt to set)",
             "observations: the final observation of each episode (after its last action) is dropped"]
    return Dataset(path, "minari", demos, description, notes=notes)


def _leaves(item: object, name: str) -> dict[str, object]:
    """name -> dataset for every array under `item` (a dict space's nested groups joined with dots)."""
    if hasattr(item, "shape"):
        return {name: item}
    out = {}
    for key in item:
        out |= _leaves(item[key], f"{name}.{key}")
    return out


def _episode(file: Path, group: object, name: str) -> object:
    where = file / name
    if "actions" not in group or "observations" not in group:
        raise InputError(f"{where}: needs 'observations' and 'actions'; it has {', '.join(group)}")
    actions = _leaves(group["actions"], "actions")
    steps = next(iter(actions.values())).shape[0]
    arrays, images = {}, {}
    for key, item in _leaves(group["observations"], "observations").items():
        if item.shape[0] != steps + 1:
            raise InputError(f"{where}: {key} has {item.shape[0]} rows for {steps} actions; Minari stores T + 1")
        if is_image(item.shape, item.dtype):
            images[key] = Frames(steps, lambda k=key: _frames(file, name, k, steps), where / key)
        else:
            arrays[key] = np.asarray(item[()])[:steps]
    for key in STEP_KEYS:
        if key in group:
            arrays |= {k: np.asarray(v[()]) for k, v in _leaves(group[key], key).items()}
    return make_demo(where, arrays, images)


def _frames(file: Path, name: str, key: str, steps: int) -> np.ndarray:
    h5py = need("h5py", "Minari")
    path = f"{name}/" + key.replace(".", "/")
    try:
        with h5py.File(file, "r") as f:
            return np.asarray(f[path][:steps])
    except (OSError, KeyError) as e:
        raise InputError(f"{file}/{path}: cannot read the frames (truncated or corrupt?): {e}") from e
