"""Demonstrations on disk in the authors' layout (reference-mpd.md §6.1): one folder per demonstration, one
`<key>.npz` per key holding exactly one array with a leading time axis; image keys may instead be a `<key>/`
folder of PNGs (sorted by the last integer in the file name) or an `.npz` of frames, both read lazily.

Every problem with the data raises `InputError` whose message starts with the file or folder at fault.
"""

from __future__ import annotations

import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mpdiff.errors import InputError


@dataclass
class Demo:
    """One demonstration: arrays keyed by name, all of the same length (time steps)."""

    path: Path
    arrays: dict[str, np.ndarray]
    images: dict[str, ImageSequence] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(next(iter(self.arrays.values())))


class ImageSequence:
    """Frames of one image key, read when indexed: a folder of PNGs or an .npz of (T, H, W, 3) / (T, 3, H, W)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        if path.is_dir():
            files = [p for p in path.iterdir() if p.suffix.lower() == ".png"]
            self.files = sorted(files, key=_last_integer)
            self._length = len(self.files)
        else:
            self.files = []
            with np.load(path, mmap_mode="r") as data:
                self._length = len(data[data.files[0]])

    def __len__(self) -> int:
        return self._length

    def source(self, index: int) -> Path:
        """The file that holds frame `index`."""
        return self.files[index] if self.files else self.path

    def __getitem__(self, index: int) -> np.ndarray:
        """Frame `index` as (H, W, C), C = 3 for RGB (PNGs: RGB, RGBA or palette images become RGB)."""
        if self.files:
            return _read_png(self.files[index])
        with np.load(self.path) as data:
            return _channels_last(np.asarray(data[data.files[0]][index]))

    def __iter__(self):  # noqa: ANN204
        """Every frame in order; an .npz is read once."""
        if self.files:
            yield from (_read_png(p) for p in self.files)
            return
        for frame in _read_npz(self.path):
            yield _channels_last(frame)


def _read_png(path: Path) -> np.ndarray:
    from PIL import Image  # matplotlib's dependency; imported here so state-only use never needs it

    with Image.open(path) as image:
        if image.mode not in ("RGB", "RGBA", "P"):
            raise InputError(f"{path}: a {image.mode} image; expected RGB frames")
        return np.asarray(image.convert("RGB"))


def _channels_last(frame: np.ndarray) -> np.ndarray:
    channels_first = frame.ndim == 3 and frame.shape[0] == 3 and frame.shape[-1] != 3
    return np.moveaxis(frame, 0, -1) if channels_first else frame


def _last_integer(path: Path) -> tuple[int, str]:
    numbers = re.findall(r"\d+", path.stem)
    return (int(numbers[-1]) if numbers else -1, path.name)


def _read_npz(path: Path) -> np.ndarray:
    try:
        data = np.load(path, allow_pickle=False)
        if not isinstance(data, np.lib.npyio.NpzFile):
            raise InputError(f"{path}: not an .npz archive (a bare .npy array?); expected one array in an .npz")
        with data:
            if len(data.files) != 1:
                raise InputError(f"{path}: expected exactly one array, found {len(data.files)} ({data.files})")
            array = data[data.files[0]]
    except InputError:
        raise
    except ValueError as e:  # object arrays need pickle, which we never load
        raise InputError(f"{path}: not a numeric array ({e})") from e
    except (OSError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise InputError(f"{path}: cannot read the file (truncated or corrupt?): {e}") from e
    if array.dtype.kind not in "biuf":
        raise InputError(f"{path}: expected a numeric array, got dtype {array.dtype}")
    if array.ndim == 0:
        raise InputError(f"{path}: expected an array with a leading time axis, got a scalar")
    return array


def load_demo(folder: Path, keys: list[str] | None = None, image_keys: tuple[str, ...] = ()) -> Demo:
    """Read one demonstration folder; `keys` limits which arrays are read (all when None).

    Raises InputError for a missing key, an unreadable or non-numeric file, NaN or inf values, or keys of
    different lengths."""
    folder = Path(folder)
    available = {p.stem: p for p in folder.iterdir() if p.suffix == ".npz" or p.is_dir()}
    wanted = sorted(k for k in available if k not in image_keys and available[k].suffix == ".npz") \
        if keys is None else list(keys)
    arrays: dict[str, np.ndarray] = {}
    for key in wanted:
        if key not in available or available[key].is_dir():
            raise InputError(f"{folder}: missing key {key!r} (no {key}.npz); present: {', '.join(sorted(available))}")
        array = _read_npz(available[key])
        if array.dtype.kind == "f" and not np.all(np.isfinite(array)):
            bad = int(np.argwhere(~np.isfinite(array.reshape(len(array), -1)))[0, 0])
            raise InputError(f"{available[key]}: NaN or inf values (first at step {bad})")
        arrays[key] = array
    images = {}
    for key in image_keys:
        if key not in available:
            raise InputError(f"{folder}: missing image key {key!r} (no {key}/ folder or {key}.npz)")
        images[key] = ImageSequence(available[key])
    lengths = {k: len(a) for k, a in arrays.items()} | {k: len(s) for k, s in images.items()}
    if not lengths:
        raise InputError(f"{folder}: no .npz arrays in this demonstration folder")
    if len(set(lengths.values())) > 1:
        raise InputError(f"{folder}: keys have different lengths: "
                         + ", ".join(f"{k} {n}" for k, n in sorted(lengths.items())))
    return Demo(folder, arrays, images)


def demo_folders(root: Path) -> list[Path]:
    """The demonstration folders under `root`, sorted by name (the reference's order depends on the file
    system, §6.1). Raises InputError when there are none."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: no such data folder")
    if (root / "config.json").is_file() and (root / "checkpoints").is_dir():
        raise InputError(f"{root}: a training run, not a folder of demonstrations; its data folder is in its "
                         f"config.json, and `mpdiff eval {root} --task TASK` or `mpdiff report {root}` read the run")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    folders = [p for p in folders if any(q.suffix == ".npz" for q in p.iterdir())]
    if not folders:
        raise InputError(f"{root}: no demonstration folders (expected one folder of .npz files per demonstration)")
    return folders


def load_demos(root: Path, keys: list[str] | None = None, image_keys: tuple[str, ...] = (),
               num_demos: int | None = None) -> list[Demo]:
    """The first `num_demos` (all when None) demonstrations under `root`, in sorted order."""
    folders = demo_folders(root)
    if num_demos is not None:
        if num_demos < 1:
            raise InputError(f"--num-demos: must be >= 1, got {num_demos}")
        if num_demos > len(folders):
            raise InputError(f"--num-demos: {root} holds {len(folders)} demonstrations, asked for {num_demos}")
        folders = folders[:num_demos]
    demos = [load_demo(f, keys, image_keys) for f in folders]
    first = demos[0]
    for demo in demos[1:]:  # one width per key: a policy's layers are sized by the first demonstration
        for key, array in demo.arrays.items():
            if key in first.arrays and array.shape[1:] != first.arrays[key].shape[1:]:
                raise InputError(f"{demo.path / key}.npz: {key} has shape {_per_step(array)} per step, but "
                                 f"{_per_step(first.arrays[key])} in {first.path.name}")
    return demos


def _per_step(array: np.ndarray) -> str:
    return "(" + ", ".join(map(str, array.shape[1:])) + (",)" if array.ndim == 2 else ")")
