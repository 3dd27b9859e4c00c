"""What every format module shares: the `Dataset` a reader returns, lazily decoded camera frames, the checks that
turn a bad episode into one `InputError` line, and the lazy import of an optional extra."""

from __future__ import annotations

import importlib
import json
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

import numpy as np

from mpdiff.data.demos import Demo
from mpdiff.errors import InputError

EXTRA = 'pip install "mpdiff[formats]"'


class MissingExtra(InputError, ImportError):
    """An optional dependency is not installed: an ImportError for Python callers, one line (status 2) on the
    command line."""


def need(module: str, fmt: str) -> ModuleType:
    """Import `module` (pyarrow, zarr, h5py, av) on first use. Raises MissingExtra naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise MissingExtra(f"{fmt} needs {module.split('.')[0]}, which is not installed: {EXTRA}") from e


@dataclass
class Dataset:
    """Demonstrations read from one source, keyed by the format's own names (`observation.state`, `actions`).

    `description` holds DatasetSpec fields (dt, obs_keys, action_key, image_keys, ...) in those names: stored in
    the source by mpdiff (`stored`), or inferred from the format's metadata; it may lack observation keys."""

    path: Path
    format: str
    demos: list[Demo]
    description: dict
    stored: bool = False  # the description was written by mpdiff (dataset.yaml, meta/mpdiff.yaml, zarr attrs)
    notes: list[str] = field(default_factory=list)  # what was assumed, for the user (dt unknown, rows dropped)
    masks: dict[str, list[str]] = field(default_factory=dict)  # robomimic filter key -> demonstration names


class Frames:
    """The frames of one camera in one episode, decoded when iterated: uint8 (H, W, 3) each.

    `load()` returns all of them, (T, H, W, 3); nothing is kept between calls, so a dataset of many episodes never
    holds more than one episode's frames. Same interface as `mpdiff.data.demos.ImageSequence`."""

    def __init__(self, length: int, load: Callable[[], np.ndarray], source: Path) -> None:
        self._length, self._load, self.path = length, load, source

    def __len__(self) -> int:
        return self._length

    def source(self, index: int) -> Path:
        """The file that holds frame `index`."""
        return self.path

    def load(self) -> np.ndarray:
        """All frames, (T, H, W, 3) uint8. Raises InputError naming the file when they cannot be decoded."""
        frames = self._load()
        if len(frames) != self._length:
            raise InputError(f"{self.path}: {len(frames)} frames where the episode has {self._length} steps")
        return frames

    def __getitem__(self, index: int) -> np.ndarray:
        return self.load()[index]

    def __iter__(self) -> Iterator[np.ndarray]:
        yield from self.load()


def read_json(path: Path, missing: str = "") -> dict:
    """The JSON object in `path`; InputError naming it when it is missing (`missing` says why it must be there)
    or not valid JSON."""
    try:
        return json.loads(path.read_text())
    except FileNotFoundError as e:
        raise InputError(f"{path}: missing" + (f" ({missing})" if missing else "")) from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from e


def last_integer(name: str) -> tuple[int, str]:
    """Sort key: demo_2 before demo_10 (names that sort as strings would not)."""
    numbers = re.findall(r"\d+", name)
    return (int(numbers[-1]) if numbers else -1, name)


def is_image(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """(T, H, W, 3) uint8: camera frames, channel-last (robomimic, DP zarr, Minari)."""
    return len(shape) == 4 and shape[-1] == 3 and np.dtype(dtype) == np.uint8


def make_demo(where: Path, arrays: dict[str, np.ndarray], images: dict[str, Frames] | None = None) -> Demo:
    """One episode after the checks every format shares: numeric arrays with a time axis, all keys of one length
    (at least one step), no NaN or inf. `where` names the file and the episode in it (`x.hdf5/data/demo_3`)."""
    images = images or {}
    for key, array in arrays.items():
        if array.dtype.kind not in "biuf" or array.ndim == 0:
            raise InputError(f"{where}: {key} is {array.dtype} {array.shape}; expected numbers with a time axis")
        if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
            bad = int(np.argwhere(~np.isfinite(array.reshape(len(array), -1)))[0, 0])
            raise InputError(f"{where}: {key} has NaN or inf values (first at step {bad})")
    lengths = {k: len(a) for k, a in arrays.items()} | {k: len(f) for k, f in images.items()}
    if not lengths:
        raise InputError(f"{where}: an episode without arrays")
    if len(set(lengths.values())) > 1:
        raise InputError(f"{where}: keys have different lengths: "
                         + ", ".join(f"{k} {n}" for k, n in sorted(lengths.items())))
    if next(iter(lengths.values())) == 0:
        raise InputError(f"{where}: an episode with no steps")
    return Demo(where, arrays, images)


def check_widths(demos: list[Demo]) -> None:
    """Every key has one shape per step across the episodes (a policy's layers are sized by the first)."""
    first = demos[0]
    for demo in demos[1:]:
        for key, array in demo.arrays.items():
            if key in first.arrays and array.shape[1:] != first.arrays[key].shape[1:]:
                raise InputError(f"{demo.path}: {key} has shape {tuple(array.shape[1:])} per step, but "
                                 f"{tuple(first.arrays[key].shape[1:])} in {first.path.name}")
        missing = sorted(set(first.arrays) - set(demo.arrays))
        if missing:
            raise InputError(f"{demo.path}: missing key {missing[0]!r} that {first.path.name} has")


def first_demos(names: list, num_demos: int | None, path: Path) -> list:
    """The first `num_demos` of `names` (all when None), with the messages of `mpdiff.data.demos.load_demos`."""
    if not names:
        raise InputError(f"{path}: no episodes")
    if num_demos is None:
        return names
    if num_demos < 1:
        raise InputError(f"--num-demos: must be >= 1, got {num_demos}")
    if num_demos > len(names):
        raise InputError(f"--num-demos: {path} holds {len(names)} demonstrations, asked for {num_demos}")
    return names[:num_demos]


def stack_frames(sequence: object, where: Path, key: str) -> np.ndarray:
    """All frames of an ImageSequence or Frames as (T, H, W, 3) uint8, checked."""
    frames = sequence.load() if isinstance(sequence, Frames) else np.stack(list(sequence))
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
        raise InputError(f"{where}: camera {key} has frames {frames.dtype} {frames.shape[1:]}; expected uint8 RGB")
    return frames
