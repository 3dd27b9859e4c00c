"""Diffusion Policy's zarr ReplayBuffer (dataset-formats.md §4.2), read and written with zarr in the v2 format.

    <name>.zarr/ or <name>.zarr.zip
    ├── data/<key>          every episode concatenated on axis 0, e.g. action (N, 2), img (N, 96, 96, 3) uint8
    └── meta/episode_ends   (n_episodes,) int64, the exclusive end of each episode

Episode i is data[key][ends[i-1]:ends[i]]. Written arrays are chunked along time (about 2 MB per chunk, as DP's
`get_optimal_chunks`) and compressed with DP's default Blosc (lz4, level 5, no shuffle). mpdiff's dataset
description and demonstration names sit in the root group's attributes under "mpdiff", which DP ignores.
"""

from __future__ import annotations

import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np
from tqdm import tqdm

from mpdiff.data.formats.base import Dataset, Frames, first_demos, is_image, make_demo, need, stack_frames
from mpdiff.errors import InputError

CHUNK_BYTES = 2_000_000  # target chunk size (DP's ReplayBuffer aims at 2 MB)
READ_ERRORS = (OSError, ValueError, KeyError, RuntimeError, EOFError, zipfile.BadZipFile)  # zarr, numcodecs, zip


def is_zarr(path: Path) -> bool:
    if path.is_dir():
        return (path / ".zgroup").is_file() and (path / "meta" / "episode_ends" / ".zarray").is_file()
    if not (path.is_file() and path.name.endswith(".zip") and zipfile.is_zipfile(path)):
        return False
    with zipfile.ZipFile(path) as z:
        return "meta/episode_ends/.zarray" in z.namelist()


class _Open:
    """The root group of a zarr directory or zip, closed (for a zip) on exit."""

    def __init__(self, path: Path, mode: str = "r") -> None:
        self.path, self.mode, self.store = path, mode, None

    def __enter__(self) -> object:
        zarr = need("zarr", "Diffusion Policy zarr")
        try:
            if self.path.suffix == ".zip":
                self.store = zarr.ZipStore(str(self.path), mode=self.mode)
                return zarr.open_group(store=self.store, mode=self.mode)
            return zarr.open_group(str(self.path), mode=self.mode)
        except READ_ERRORS as e:
            self.__exit__()
            raise InputError(f"{self.path}: cannot open the zarr store (truncated or corrupt?): {e}") from e

    def __exit__(self, *exc: object) -> None:
        if self.store is not None:
            self.store.close()


def read(path: Path, num_demos: int | None = None) -> Dataset:
    """The episodes of a ReplayBuffer: low-dimensional arrays in memory, uint8 (N, H, W, 3) arrays as camera frames
    read per episode when iterated. Raises InputError naming the store and the array at fault."""
    with _Open(path) as root:
        try:
            if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
                raise InputError(f"{path}: not a ReplayBuffer (expected data/<key> arrays and meta/episode_ends)")
            ends = np.asarray(root["meta/episode_ends"][:])
            attrs = dict(root.attrs.get("mpdiff", {}))
            shapes = {k: (a.shape, a.dtype) for k, a in root["data"].arrays()}
            low = {k: np.asarray(root["data"][k][:]) for k, (s, d) in shapes.items() if not is_image(s, d)}
        except READ_ERRORS as e:
            raise InputError(f"{path}: cannot read the zarr arrays (truncated or corrupt?): {e}") from e
    if not shapes:
        raise InputError(f"{path}/data: no arrays")
    starts = _check_ends(path, ends, shapes)
    names = attrs.get("names") or [f"episode_{i:06d}" for i in range(len(ends))]
    if len(names) != len(ends):
        raise InputError(f"{path}: {len(names)} names in the mpdiff attributes for {len(ends)} episodes")
    demos = []
    for i in range(len(first_demos(names, num_demos, path))):
        s, e = int(starts[i]), int(ends[i])
        images = {k: Frames(e - s, lambda k=k, s=s, e=e: _slice(path, k, s, e), path / "data" / k)
                  for k, (shape, dtype) in shapes.items() if is_image(shape, dtype)}
        demos.append(make_demo(path / names[i], {k: a[s:e] for k, a in low.items()}, images))
    if "description" in attrs:
        return Dataset(path, "zarr", demos, dict(attrs["description"]), stored=True)
    cameras = [k for k, (s, d) in shapes.items() if is_image(s, d)]
    description = {"obs_keys": [k for k in low if k != "action"], "action_key": "action" if "action" in low else None,
                   "image_keys": cameras}
    return Dataset(path, "zarr", demos, description,
                   notes=["dt: DP's zarr does not store the control period; 0.1 s assumed (PushT's; --dt to set)"])


def _check_ends(path: Path, ends: np.ndarray, shapes: dict) -> np.ndarray:
    """The start of each episode; InputError when episode_ends is not increasing or does not fit the arrays."""
    if ends.ndim != 1 or ends.dtype.kind not in "iu" or len(ends) == 0:
        raise InputError(f"{path}/meta/episode_ends: expected a non-empty 1-D integer array, got {ends.dtype} "
                         f"{ends.shape}")
    starts = np.concatenate([[0], ends[:-1]])
    if np.any(ends <= starts):
        i = int(np.argmax(ends <= starts))
        raise InputError(f"{path}/meta/episode_ends: episode {i} has no steps (ends {starts[i]} -> {ends[i]})")
    for key, (shape, _) in shapes.items():
        if shape[0] != ends[-1]:
            raise InputError(f"{path}/data/{key}: {shape[0]} rows, but meta/episode_ends ends at {ends[-1]}")
    return starts


def _slice(path: Path, key: str, start: int, end: int) -> np.ndarray:
    with _Open(path) as root:
        try:
            return np.asarray(root["data"][key][start:end])
        except READ_ERRORS as e:
            raise InputError(f"{path}/data/{key}: cannot read frames {start}..{end} (corrupt?): {e}") from e


def write(data: Dataset, out: Path, progress: bool = True) -> None:
    """`data` as a ReplayBuffer at `out` (a .zip path: a ZipStore), written under a temporary name and renamed."""
    numcodecs = need("numcodecs", "Diffusion Policy zarr")
    first = data.demos[0]
    keys, cameras = list(first.arrays), list(first.images)
    for key in keys + cameras:
        if "/" in key:
            raise InputError(f"--to zarr: key {key!r} holds '/', which would make it a zarr group")
    ends = np.cumsum([len(d) for d in data.demos]).astype(np.int64)
    compressor = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)  # DP's default
    folder = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    tmp = folder / "replay.zarr"  # a directory first: a zip entry cannot be rewritten, a chunk may be written twice
    try:
        with _Open(tmp, "w") as root:
            root.attrs["mpdiff"] = {"description": data.description, "names": [d.path.name for d in data.demos]}
            root.create_dataset("meta/episode_ends", data=ends, chunks=(len(ends),), compressor=None)
            for key in tqdm(keys, desc="write zarr", unit="key", disable=not progress):
                a = np.concatenate([d.arrays[key] for d in data.demos])  # one write per key: chunks written once
                _create(root, key, a.shape, a.dtype, compressor)[:] = a
            for key in cameras:
                _write_frames(root, key, data.demos, int(ends[-1]), compressor, progress)
        if out.suffix == ".zip":  # stored, not deflated, as zarr's ZipStore writes
            with zipfile.ZipFile(folder / out.name, "w", zipfile.ZIP_STORED) as z:
                for file in sorted(p for p in tmp.rglob("*") if p.is_file()):
                    z.write(file, file.relative_to(tmp).as_posix())
            tmp = folder / out.name
        tmp.rename(out)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _write_frames(root: object, key: str, demos: list, total: int, compressor: object, progress: bool) -> None:
    """One camera's frames, episode by episode, written in whole chunks (a chunk is compressed once)."""
    array, buffer, done = None, [], 0
    for demo in tqdm(demos, desc=f"write zarr {key}", unit="episode", disable=not progress):
        buffer.append(stack_frames(demo.images[key], demo.path, key))
        if array is None:
            array = _create(root, key, (total, *buffer[0].shape[1:]), np.uint8, compressor)
        pending = np.concatenate(buffer)
        whole = len(pending) - len(pending) % array.chunks[0] if done + len(pending) < total else len(pending)
        array[done:done + whole] = pending[:whole]
        buffer, done = [pending[whole:]], done + whole


def _create(root: object, key: str, shape: tuple[int, ...], dtype: np.dtype, compressor: object) -> object:
    row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * np.dtype(dtype).itemsize
    rows = max(1, min(shape[0], CHUNK_BYTES // max(row_bytes, 1)))
    return root.create_dataset(f"data/{key}", shape=shape, dtype=dtype, chunks=(rows, *shape[1:]),
                               compressor=compressor)
