"""Demonstrations in the formats of the ecosystem: LeRobot, Diffusion Policy zarr, robomimic HDF5, Minari, and mpdiff's
own npz folders (`mpdiff convert`, `mpdiff train --format`, `mpdiff info`). Layouts: dataset-formats.md.

Design. Every reader turns a source into the same in-memory record, a `Dataset`: a list of `mpdiff.data.demos.Demo`
(arrays keyed by the format's own names, camera frames as lazily decoded `Frames`) plus a *dataset description*,
the DatasetSpec fields (dt, obs_keys, action_key, image_keys, ...) in those names. Writers take that record, so
any format converts to any writable one through it, and training reads it as it reads npz folders. Nothing is
renamed on the way in; only the LeRobot writer renames, to the feature names LeRobot's policies look for.

The description comes, first match wins, from what mpdiff stored in the source (dataset.yaml, LeRobot's
meta/mpdiff.yaml, the zarr root's attributes), from `--task`, or from the format's metadata (LeRobot:
`observation.*` features, `action`, its cameras and fps; DP zarr: `action` and the rest; robomimic: obs/* and
`actions`; Minari: `observations*` and `actions`). `--map obs=K1,K2 --map action=K --map images=CAM` then
overrides the roles. The initial state needs no key: it is the previous commanded action (`mpdiff.data.windows`).

The readers use pyarrow, PyAV, zarr (v2 format) and h5py, imported when a format is used (`pip install
"mpdiff[formats]"`), never the peer libraries. Readers check what they read (missing keys, shapes, NaN,
truncated files, empty episodes) and raise `InputError` naming the file; writers write under a temporary
name and rename, so a failed conversion leaves nothing behind.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from mpdiff.data.demos import Demo
from mpdiff.data.formats.base import Dataset, Frames
from mpdiff.errors import InputError

if TYPE_CHECKING:
    from mpdiff.data.spec import DatasetSpec

FORMATS = ("npz", "lerobot", "zarr", "robomimic", "minari")  # what `read` accepts
WRITABLE = ("npz", "lerobot", "zarr")  # what `write` produces
ROLES = {"obs": "obs_keys", "action": "action_key", "images": "image_keys"}  # --map ROLE -> DatasetSpec field

__all__ = ["FORMATS", "WRITABLE", "Dataset", "Frames", "KeyMap", "convert", "detect_format", "parse_map", "read",
           "select", "training_demos", "training_spec", "write"]


@dataclass(frozen=True)
class KeyMap:
    """Which of a source's keys play which role; None keeps the description's choice."""

    obs: tuple[str, ...] | None = None  # observation keys, concatenated in this order
    action: str | None = None  # the commanded actions (the initial state is the previous one)
    images: tuple[str, ...] | None = None  # cameras

    def apply(self, description: dict) -> dict:
        """The description with these roles replaced."""
        out = dict(description)
        for role, field in ROLES.items():
            if getattr(self, role) is not None:
                out[field] = list(getattr(self, role)) if role != "action" else self.action
        return out

    def __bool__(self) -> bool:
        return any(getattr(self, role) is not None for role in ROLES)


def parse_map(texts: list[str] | None) -> KeyMap:
    """`["obs=observation.state", "action=action"]` -> KeyMap. Raises InputError naming --map."""
    values: dict = {}
    for text in texts or ():
        role, sep, keys = text.partition("=")
        if not sep or role not in ROLES:
            raise InputError(f"--map: expected ROLE=KEY[,KEY...] with ROLE one of {', '.join(ROLES)}, got {text!r}")
        names = tuple(k.strip() for k in keys.split(",") if k.strip())
        if role == "action" and len(names) != 1:
            raise InputError(f"--map: action takes exactly one key, got {text!r}")
        if role == "obs" and not names:
            raise InputError(f"--map: obs needs at least one key, got {text!r}")
        values[role] = names[0] if role == "action" else names
    return KeyMap(**values)


def detect_format(path: str | Path) -> str:
    """The format of `path` from its layout: LeRobot (meta/info.json), DP zarr (*.zarr, *.zarr.zip or a zarr
    group with meta/episode_ends), Minari (data/main_data.hdf5 beside metadata.json), robomimic (*.hdf5, *.h5),
    else mpdiff's npz folders (whose reader reports a folder that is none of these)."""
    from mpdiff.data.formats import lerobot, minari, zarr_dp

    path = Path(path)
    if lerobot.is_lerobot(path):
        return "lerobot"
    if path.name.endswith((".zarr", ".zarr.zip")) or zarr_dp.is_zarr(path):
        return "zarr"
    if minari.is_minari(path):
        return "minari"
    if path.suffix in (".hdf5", ".h5"):
        return "robomimic"
    return "npz"


def read(path: str | Path, fmt: str | None = None, mapping: KeyMap | None = None, *, task: str | None = None,
         num_demos: int | None = None, mask: str | None = None, dt: float | None = None) -> Dataset:
    """The demonstrations at `path` in format `fmt` (detected when None) with their dataset description (module
    docstring: stored, else `task`'s, else inferred; then `mapping` and `dt`, s).

    `mask` selects a robomimic filter key or a LeRobot split. Raises InputError naming the file or option."""
    from mpdiff.data.formats import lerobot, minari, npz, robomimic, zarr_dp

    path = Path(path)
    fmt = detect_format(path) if fmt is None else fmt
    if fmt not in FORMATS:
        raise InputError(f"--format: unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    if mask is not None and fmt not in ("robomimic", "lerobot"):
        raise InputError(f"--filter: {fmt} has no filter keys (robomimic masks and LeRobot splits do)")
    if fmt != "npz" and not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if fmt == "npz":
        data = npz.read(path, task, num_demos)
    elif fmt == "robomimic":
        data = robomimic.read(path, num_demos, mask)
    else:
        data = {"lerobot": lerobot.read, "zarr": zarr_dp.read, "minari": minari.read}[fmt](path, num_demos)
    if mask is not None and fmt == "lerobot":
        data.demos = _in_mask(data, mask)
    if not data.stored and task is not None and fmt != "npz":
        from mpdiff.tasks import TASKS

        if task not in TASKS:
            raise InputError(f"--task: unknown task {task!r}; known: {', '.join(TASKS)}")
        data.description = dict(TASKS[task].dataset_spec())
    if mapping:
        data.description = mapping.apply(data.description)
    if dt is not None:
        if not dt > 0:
            raise InputError(f"--dt: must be > 0, got {dt}")
        data.description["dt"] = dt
        data.notes = [n for n in data.notes if not n.startswith("dt:")]
    _check_roles(data, mapping)
    return data


def _in_mask(data: Dataset, mask: str) -> list[Demo]:
    if mask not in data.masks:
        raise InputError(f"--filter: {data.path} has no split {mask!r}; it has: {', '.join(data.masks) or 'none'}")
    names = set(data.masks[mask])
    return [d for d in data.demos if d.path.name in names]


def _check_roles(data: Dataset, mapping: KeyMap | None) -> None:
    """Every key the description names exists (derived velocities excepted)."""
    first = data.demos[0]
    d = data.description
    derived = set(d.get("velocities") or {})
    named = [k for k in d.get("obs_keys") or () if k not in derived] + ([d["action_key"]] if d.get("action_key")
                                                                        else [])
    where = "--map" if mapping else f"{data.path}: the dataset description"
    for key in named:
        if key not in first.arrays:
            raise InputError(f"{where}: no array {key!r} in {first.path}; its keys: {', '.join(first.arrays)}")
    for key in d.get("image_keys") or ():
        if key not in first.images:
            raise InputError(f"{where}: no camera {key!r} in {first.path}; its cameras: "
                             f"{', '.join(first.images) or 'none'}")


def select(demos: list[Demo], keys: list[str], image_keys: tuple[str, ...]) -> list[Demo]:
    """The demonstrations with only `keys` and `image_keys` (what training reads). Raises InputError naming the
    episode that lacks one."""
    out = []
    for demo in demos:
        for key in keys:
            if key not in demo.arrays:
                raise InputError(f"{demo.path}: missing key {key!r}; present: {', '.join(sorted(demo.arrays))}")
        for key in image_keys:
            if key not in demo.images:
                raise InputError(f"{demo.path}: missing camera {key!r}; present: {', '.join(demo.images) or 'none'}")
        out.append(Demo(demo.path, {k: demo.arrays[k] for k in keys}, {k: demo.images[k] for k in image_keys}))
    return out


def default_target(dst: str | Path) -> str:
    """The format `mpdiff convert` writes when --to is not given: zarr for *.zarr and *.zarr.zip, else npz."""
    return "zarr" if str(dst).rstrip("/").endswith((".zarr", ".zarr.zip")) else "npz"


def write(data: Dataset, out: str | Path, fmt: str, progress: bool = True) -> None:
    """`data` written at `out` (which must not exist) in format `fmt`. Raises InputError naming --to or the key."""
    from mpdiff.data.formats import lerobot_write, npz, zarr_dp

    out = Path(out)
    if fmt not in WRITABLE:
        raise InputError(f"--to: cannot write {fmt!r}; writable: {', '.join(WRITABLE)}")
    if out.exists():
        raise InputError(f"{out}: already exists; choose a new path")
    if fmt == "zarr" and out.suffix == ".zip" and not out.name.endswith(".zarr.zip"):
        raise InputError(f"{out}: a zipped ReplayBuffer is named *.zarr.zip")
    out.parent.mkdir(parents=True, exist_ok=True)
    {"npz": npz.write, "lerobot": lerobot_write.write, "zarr": zarr_dp.write}[fmt](data, out, progress)


def convert(src: str | Path, dst: str | Path, src_fmt: str | None = None, dst_fmt: str | None = None,
            mapping: KeyMap | None = None, *, task: str | None = None, mask: str | None = None,
            dt: float | None = None, progress: bool = True) -> Dataset:
    """Read `src` and write it at `dst` (`mpdiff convert`); returns what was read, for the summary."""
    dst_fmt = dst_fmt or default_target(dst)
    if dst_fmt not in WRITABLE:  # before reading: a long read should not end in a usage error
        raise InputError(f"--to: cannot write {dst_fmt!r}; writable: {', '.join(WRITABLE)}")
    if Path(dst).exists():
        raise InputError(f"{dst}: already exists; choose a new path")
    data = read(src, src_fmt, mapping, task=task, mask=mask, dt=dt)
    write(data, dst, dst_fmt, progress)
    return data


def training_spec(data: str | Path, fmt: str, task: str | None, mapping: KeyMap | None = None,
                  mask: str | None = None, num_demos: int | None = None) -> tuple[DatasetSpec, Dataset | None]:
    """The DatasetSpec that `mpdiff train` starts from, and the source when reading it meant reading the data.
    mpdiff's npz folders without --map or --filter take the path of `load_spec` unchanged."""
    from mpdiff.config import from_dict
    from mpdiff.data.spec import DatasetSpec, load_spec

    if fmt == "npz" and not mapping and mask is None:
        return load_spec(Path(data), task), None
    source = read(data, fmt, mapping, task=task, num_demos=num_demos, mask=mask)
    fields = {k: v for k, v in source.description.items() if v is not None}
    try:
        return from_dict(DatasetSpec, fields, prefix="data."), source
    except InputError as e:
        keys = ", ".join([*source.demos[0].arrays, *source.demos[0].images])
        raise InputError(f"{data}: {e}; name the keys with --map obs=KEY --map action=KEY (keys: {keys})") from e


def training_demos(data: str | Path, fmt: str, spec: DatasetSpec, num_demos: int | None = None,
                   mask: str | None = None, source: Dataset | None = None) -> list[Demo]:
    """The demonstrations `mpdiff train` learns from, with the keys of `spec` only (`source` when already read)."""
    from mpdiff.data.demos import load_demos

    if fmt == "npz" and source is None and mask is None:
        return load_demos(Path(data), spec.stored_keys, spec.image_keys, num_demos)
    source = source or read(data, fmt, num_demos=num_demos, mask=mask)
    return select(source.demos, spec.stored_keys, spec.image_keys)
