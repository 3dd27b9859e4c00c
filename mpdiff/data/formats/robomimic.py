"""robomimic's HDF5 (dataset-formats.md §4.3), read with h5py.

    data            attrs: total, env_args (JSON: env_name, env_type, env_kwargs)
      demo_<i>      actions (N, A), rewards (N,), dones (N,), states (N, S), obs/<key> (N, ...), next_obs/<key>
    mask/<filter>   demonstration names (bytes), e.g. train, valid, 20_percent

Demonstrations are taken in numeric order (demo_2 before demo_10). Keys: each `obs/<key>` by its own name, and
`actions`, `rewards`, `dones`, `states` where they have one row per step; `next_obs` repeats obs shifted by one and
is left out. uint8 (N, H, W, 3) observations are cameras, read per demonstration when iterated. The control
period is 1 / env_kwargs.control_freq (robosuite's 20 Hz when absent).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mpdiff.data.formats.base import Dataset, Frames, check_widths, first_demos, is_image, last_integer, make_demo, need
from mpdiff.errors import InputError

EXTRA_KEYS = ("actions", "rewards", "dones", "states")
ROBOSUITE_HZ = 20.0  # robosuite's default control_freq


def _open(path: Path) -> object:
    h5py = need("h5py", "robomimic HDF5")
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise InputError(f"{path}: cannot open the HDF5 file (truncated or corrupt?): {e}") from e


def read(path: Path, num_demos: int | None = None, mask: str | None = None) -> Dataset:
    """The demonstrations of a robomimic file (those listed in mask/`mask` when given), in numeric order."""
    with _open(path) as f:
        if "data" not in f:
            raise InputError(f"{path}: no 'data' group; not a robomimic file")
        names = sorted((k for k in f["data"] if k.startswith("demo")), key=last_integer)
        groups = f.get("mask", {})  # h5py groups are mappings
        masks = {k: sorted((n.decode() if isinstance(n, bytes) else str(n) for n in groups[k][:]), key=last_integer)
                 for k in groups}
        if mask is not None:
            if mask not in masks:
                raise InputError(f"--filter: {path} has no filter key {mask!r}; it has: {', '.join(masks) or 'none'}")
            missing = sorted(set(masks[mask]) - set(names))
            if missing:
                raise InputError(f"{path}/mask/{mask}: lists {missing[0]!r}, which is not under data/")
            names = masks[mask]
        names = first_demos(names, num_demos, path)
        demos = [_demo(path, f["data"][name], f"data/{name}") for name in names]
        env_args = f["data"].attrs.get("env_args")
    check_widths(demos)
    first = demos[0]
    freq, notes = ROBOSUITE_HZ, []
    try:
        freq = float(json.loads(env_args)["env_kwargs"]["control_freq"])
    except (TypeError, KeyError, ValueError):
        notes.append(f"dt: no env_kwargs.control_freq in data.attrs['env_args']; robosuite's {ROBOSUITE_HZ:g} Hz "
                     "assumed (--dt to set)")
    description = {"dt": 1.0 / freq, "obs_keys": [k for k in first.arrays if k not in EXTRA_KEYS],
                   "action_key": "actions" if "actions" in first.arrays else None, "image_keys": list(first.images)}
    return Dataset(path, "robomimic", demos, description, notes=notes, masks=masks)


def _demo(path: Path, group: object, name: str) -> object:
    where = path / name
    if "actions" not in group:
        raise InputError(f"{where}: no 'actions' dataset")
    try:
        steps = len(group["actions"])
        arrays, images = {}, {}
        for key, item in (group["obs"].items() if "obs" in group else ()):
            if not hasattr(item, "shape"):
                raise InputError(f"{where}/obs/{key}: a group; expected one array per observation key")
            if is_image(item.shape, item.dtype):
                images[key] = Frames(item.shape[0], lambda k=key: _frames(path, f"{name}/obs/{k}"), where / "obs" / key)
            else:
                arrays[key] = np.asarray(item[()])
        for key in EXTRA_KEYS:
            if key in group and (key == "actions" or group[key].shape[:1] == (steps,)):
                arrays[key] = np.asarray(group[key][()])  # states may be stored empty
    except OSError as e:
        raise InputError(f"{where}: cannot read the demonstration (truncated or corrupt?): {e}") from e
    return make_demo(where, arrays, images)


def _frames(path: Path, name: str) -> np.ndarray:
    with _open(path) as f:
        try:
            return np.asarray(f[name][()])
        except (OSError, KeyError) as e:
            raise InputError(f"{path}/{name}: cannot read the frames (truncated or corrupt?): {e}") from e
