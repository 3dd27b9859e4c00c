"""LeRobotDataset on disk (dataset-formats.md §4.1): v3.0 and v2.x read with pyarrow and PyAV (v3.0 writing:
`lerobot_write`).

v3.0 packs many episodes per file: frame rows in `data/chunk-*/file-*.parquet`, one row per episode in
`meta/episodes/*/*.parquet` (which data file, which mp4 and where in it), camera frames back to back in
`videos/<key>/chunk-*/file-*.mp4`. v2.x keeps one parquet and one mp4 per episode and lists episodes in
`meta/episodes.jsonl`. `meta/info.json` names the features (dtype, shape) and the frame rate in both.
A `meta/mpdiff.yaml` (written by `mpdiff.data.formats.lerobot_write`) holds mpdiff's dataset description.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mpdiff.data.formats.base import Dataset, Frames, check_widths, first_demos, make_demo, need, read_json
from mpdiff.data.formats.video import decode, probe
from mpdiff.errors import InputError

RESERVED = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # columns of every frame row
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's DEFAULT_CHUNK_SIZE), v2.x's episode chunks
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def is_lerobot(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


# -- reading ---------------------------------------------------------------------------------------------------------


def read(path: Path, num_demos: int | None = None) -> Dataset:
    """All episodes of the LeRobot dataset at `path` (v3.0 or v2.x), arrays keyed by feature name; camera frames
    are decoded from the mp4 files when iterated. Raises InputError naming the file at fault."""
    info = read_json(path / "meta" / "info.json")
    features = info.get("features")
    if not isinstance(features, dict) or "fps" not in info:
        raise InputError(f"{path / 'meta' / 'info.json'}: no features or fps; not a LeRobot info.json")
    fps = float(info["fps"])
    version = str(info.get("codebase_version", ""))
    episodes = _episodes_v3(path, info) if version.startswith("v3") else _episodes_v2(path, info)
    episodes = first_demos(episodes, num_demos, path)
    numeric = {k: tuple(ft.get("shape") or (1,)) for k, ft in features.items()
               if ft.get("dtype") not in ("video", "image", "string") and k not in RESERVED}
    cameras = [k for k, ft in features.items() if ft.get("dtype") in ("video", "image")]
    demos, table, table_path = [], None, None
    for ep in episodes:
        if ep["data"] != table_path:  # episodes come file by file: one data file in memory at a time
            table_path = ep["data"]
            table = _read_table(table_path, [*numeric, *[k for k in cameras if features[k]["dtype"] == "image"]])
        demos.append(_episode(ep, table, table_path, numeric, cameras, features, fps))
    check_widths(demos)
    description, stored = _description(path, features, numeric, cameras, fps)
    splits = {name: _split(path, name, text, episodes) for name, text in (info.get("splits") or {}).items()}
    return Dataset(path, "lerobot", demos, description, stored, masks=splits)


def _episode(ep: dict, table: object, table_path: Path, numeric: dict, cameras: list[str], features: dict,
             fps: float) -> object:
    pc = need("pyarrow.compute", "LeRobot")
    where = table_path / f"episode_{ep['index']:06d}"
    rows = table.filter(pc.equal(table["episode_index"], ep["index"]))
    if rows.num_rows != ep["length"]:
        raise InputError(f"{where}: {rows.num_rows} frame rows, the episode metadata says {ep['length']}")
    order = np.argsort(rows["frame_index"].to_numpy(), kind="stable")
    if np.any(order != np.arange(len(order))):
        rows = rows.take(order)
    arrays = {k: _column(rows[k], shape, where, k) for k, shape in numeric.items()}
    times = rows["timestamp"].to_numpy().astype(np.float64)
    images = {}
    for key in cameras:
        if features[key]["dtype"] == "video":
            video, start = ep["videos"][key]
            images[key] = Frames(len(times), lambda v=video, t=start + times: decode(v, t, fps), video)
        else:
            images[key] = Frames(len(times), lambda c=rows[key], w=where, k=key: _pngs(c, w, k), where)
    return make_demo(where, arrays, images)


def _episodes_v3(path: Path, info: dict) -> list[dict]:
    """One dict per episode: index, length, its data file and, per video key, (mp4 file, start time s)."""
    files = sorted((path / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise InputError(f"{path / 'meta' / 'episodes'}: no episode parquet files (a v3.0 dataset has them)")
    video_keys = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    episodes = []
    for file in files:
        columns = [c for c in _schema_names(file) if not c.startswith("stats/")]
        table = _read_table(file, columns, frames=False)
        for row in table.to_pylist():
            try:
                ep = {"index": int(row["episode_index"]), "length": int(row["length"]),
                      "data": path / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                                              file_index=row["data/file_index"]), "videos": {}}
                for key in video_keys:
                    video = path / info["video_path"].format(
                        video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                        file_index=row[f"videos/{key}/file_index"])
                    ep["videos"][key] = (video, float(row[f"videos/{key}/from_timestamp"]))
            except (KeyError, TypeError) as e:
                raise InputError(f"{file}: episode rows lack column {e}") from e
            episodes.append(ep)
    return _checked_episodes(sorted(episodes, key=lambda e: e["index"]), path)


def _episodes_v2(path: Path, info: dict) -> list[dict]:
    jsonl = path / "meta" / "episodes.jsonl"
    try:
        rows = [json.loads(line) for line in jsonl.read_text().splitlines() if line.strip()]
    except FileNotFoundError as e:
        raise InputError(f"{jsonl}: missing (a v2.x dataset lists its episodes there)") from e
    except json.JSONDecodeError as e:
        raise InputError(f"{jsonl}: not JSON lines ({e})") from e
    chunks = int(info.get("chunks_size", CHUNKS_SIZE))
    video_keys = [k for k, ft in info["features"].items() if ft.get("dtype") == "video"]
    episodes = []
    for row in rows:
        index = int(row["episode_index"])
        fields = {"episode_chunk": index // chunks, "episode_index": index}
        episodes.append({"index": index, "length": int(row["length"]),
                         "data": path / info["data_path"].format(**fields),
                         "videos": {k: (path / info["video_path"].format(video_key=k, **fields), 0.0)
                                    for k in video_keys}})
    return _checked_episodes(sorted(episodes, key=lambda e: e["index"]), path)


def _checked_episodes(episodes: list[dict], path: Path) -> list[dict]:
    for ep in episodes:
        if ep["length"] < 1:
            raise InputError(f"{path}: episode {ep['index']} has no frames")
        if not ep["data"].is_file():
            raise InputError(f"{ep['data']}: missing data file of episode {ep['index']}")
        for video, _ in ep["videos"].values():
            probe(video)  # a truncated or missing mp4 is reported now, not in the middle of training
    return episodes


def _description(path: Path, features: dict, numeric: dict, cameras: list[str], fps: float) -> tuple[dict, bool]:
    sidecar = path / "meta" / "mpdiff.yaml"
    if sidecar.is_file():
        from mpdiff.io import read_yaml_mapping

        return read_yaml_mapping(sidecar, "DatasetSpec fields"), True
    obs = [k for k in numeric if k.startswith("observation.")]
    return {"dt": 1.0 / fps, "obs_keys": obs, "action_key": "action" if "action" in features else None,
            "image_keys": cameras}, False


def _split(path: Path, name: str, text: str, episodes: list[dict]) -> list[str]:
    try:
        lo, hi = (int(x) for x in str(text).split(":"))
    except ValueError as e:
        raise InputError(f"{path / 'meta' / 'info.json'}: split {name!r} is {text!r}; expected 'FIRST:END'") from e
    return [f"episode_{ep['index']:06d}" for ep in episodes if lo <= ep["index"] < hi]


def _schema_names(path: Path) -> list[str]:
    pq = need("pyarrow.parquet", "LeRobot")
    pa = need("pyarrow", "LeRobot")
    try:
        return pq.read_schema(path).names
    except (pa.ArrowException, OSError) as e:
        raise InputError(f"{path}: cannot read the parquet file (truncated or corrupt?): {e}") from e


def _read_table(path: Path, columns: list[str], frames: bool = True) -> object:
    """The parquet file's `columns` (and, for frame rows, episode_index, frame_index, timestamp)."""
    pa = need("pyarrow", "LeRobot")
    pq = need("pyarrow.parquet", "LeRobot")
    names = _schema_names(path)
    wanted = columns + [c for c in ("episode_index", "frame_index", "timestamp") if frames and c not in columns]
    missing = [c for c in wanted if c not in names]
    if missing:
        raise InputError(f"{path}: no column {missing[0]!r} (meta/info.json lists it); columns: {', '.join(names)}")
    try:
        return pq.read_table(path, columns=wanted)
    except (pa.ArrowException, OSError) as e:
        raise InputError(f"{path}: cannot read the parquet file (truncated or corrupt?): {e}") from e


def _column(column: object, shape: tuple[int, ...], where: Path, key: str) -> np.ndarray:
    """A (possibly nested) list column as (T, *shape); a scalar column of shape (1,) as (T,)."""
    pa = need("pyarrow", "LeRobot")
    array, nested = column.combine_chunks(), False
    n = len(array)
    while pa.types.is_list(array.type) or pa.types.is_large_list(array.type) or pa.types.is_fixed_size_list(array.type):
        array, nested = array.flatten(), True
    if array.null_count:
        raise InputError(f"{where}: {key} has missing (null) values")
    values = array.to_numpy(zero_copy_only=False)
    size = int(np.prod(shape))
    if values.size != n * size:
        raise InputError(f"{where}: {key} has {values.size // max(n, 1)} values per frame, meta/info.json says shape "
                         f"{list(shape)}")
    return values.reshape(n, *shape) if nested or shape != (1,) else values


def _pngs(column: object, where: Path, key: str) -> np.ndarray:
    """An HF Image column (structs of PNG bytes) decoded as (T, H, W, 3) uint8."""
    import io

    from PIL import Image

    out = []
    for item in column.to_pylist():
        try:
            with Image.open(io.BytesIO(item["bytes"])) as image:
                out.append(np.asarray(image.convert("RGB")))
        except (OSError, TypeError, KeyError) as e:
            raise InputError(f"{where}: camera {key}: cannot decode an image ({e})") from e
    return np.stack(out)
