"""LeRobot v3.0 written without LeRobot (dataset-formats.md §4.1): frame rows in parquet with one row group per
episode, cameras as H.264 mp4 with the episodes back to back, episode rows, tasks, statistics and info.json as
LeRobot's own writer lays them out (`mpdiff.data.formats.lerobot` reads them back).

Names follow LeRobot's conventions so that its policies find their inputs: the action key becomes `action`, a
single observation key `observation.state` (several: `observation.<key>`), cameras `observation.images.<key>`;
other keys keep their names. mpdiff's dataset description (dt, normalisation, ...) travels in `meta/mpdiff.yaml`,
a file LeRobot does not read.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import yaml
from tqdm import tqdm

from mpdiff.data.formats.base import Dataset, need, stack_frames
from mpdiff.data.formats.lerobot import CHUNKS_SIZE, DATA_PATH, RESERVED, VIDEO_PATH
from mpdiff.data.formats.video import PIX_FMT, VideoWriter, probe
from mpdiff.errors import InputError

DATA_FILE_MB, VIDEO_FILE_MB = 100, 200  # a new file is started past these sizes (LeRobot's defaults)
EPISODES_PATH = "meta/episodes/chunk-000/file-000.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # LeRobot's DEFAULT_QUANTILES, stored as q01 .. q99


def names_for(description: dict, keys: list[str], cameras: list[str]) -> dict[str, str]:
    """mpdiff key -> LeRobot feature name (module docstring). Raises InputError on a clash."""
    velocities = description.get("velocities") or {}
    obs = [k for k in description.get("obs_keys") or () if k not in velocities and k in keys]
    names = {k: k for k in keys + cameras}
    if description.get("action_key") in keys:
        names[description["action_key"]] = "action"
    for k in obs:
        names[k] = k if k.startswith("observation.") else "observation.state" if len(obs) == 1 else f"observation.{k}"
    for k in cameras:
        names[k] = k if k.startswith("observation.image") else f"observation.images.{k}"
    taken: dict[str, str] = {}
    for key, name in names.items():
        if name in RESERVED:
            raise InputError(f"--to lerobot: key {key!r} would be LeRobot's own column {name!r}; rename it")
        if name in taken:
            raise InputError(f"--to lerobot: keys {taken[name]!r} and {key!r} would both be {name!r}")
        taken[name] = key
    return names


def fps_of(dt: float) -> int:
    """LeRobot's integer frame rate for a control period `dt` s. Raises InputError when 1 / dt is not whole."""
    fps = round(1.0 / dt)
    if fps < 1 or abs(fps * dt - 1.0) > 1e-6:
        raise InputError(f"--to lerobot: LeRobot stores a whole number of frames per second; dt = {dt} s is "
                         f"{1.0 / dt:.4g} per second")
    return fps


def write(data: Dataset, out: Path, progress: bool = True) -> None:
    """`data` as a LeRobot v3.0 dataset at `out`, written in a temporary folder and renamed into place."""
    description = data.description
    if not description.get("action_key") or not (description.get("obs_keys") or description.get("image_keys")):
        raise InputError(f"--to lerobot: {data.path} has no dataset description saying which keys are observations "
                         "and actions; pass --task or --map obs=KEY --map action=KEY")
    fps = fps_of(float(description.get("dt", 0.1)))
    first = data.demos[0]
    names = names_for(description, list(first.arrays), list(first.images))
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}."))
    try:
        episodes, stats = _write_frames(data, tmp, names, fps, progress)
        features = _features(first, names, fps, tmp)
        _write_meta(tmp, data, description, names, features, episodes, stats, fps)
        tmp.chmod(0o755)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _write_frames(data: Dataset, root: Path, names: dict[str, str], fps: int, progress: bool) -> tuple[list, dict]:
    pa = need("pyarrow", "LeRobot")
    pq = need("pyarrow.parquet", "LeRobot")
    episodes, per_key, index = [], {}, 0
    data_file, writer, videos = [0, 0], None, {}
    try:
        for e, demo in enumerate(tqdm(data.demos, desc="write lerobot", unit="episode", disable=not progress)):
            n = len(demo)
            if writer is not None and (root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
                                       ).stat().st_size > DATA_FILE_MB * 2**20:
                writer.close()
                writer, data_file = None, _next_file(data_file)
            columns = {names[k]: _to_arrow(a, pa) for k, a in demo.arrays.items()}
            columns |= {"timestamp": pa.array((np.arange(n) / fps).astype(np.float32)),
                        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
                        "episode_index": pa.array(np.full(n, e, np.int64)),
                        "index": pa.array(np.arange(index, index + n, dtype=np.int64)),
                        "task_index": pa.array(np.zeros(n, np.int64))}
            table = pa.table(columns)
            if writer is None:
                path = root / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema)
            writer.write_table(table, row_group_size=n)  # one row group per episode, as LeRobot writes
            row = {"episode_index": e, "tasks": [_task(data)], "length": n, "dataset_from_index": index,
                   "dataset_to_index": index + n, "data/chunk_index": data_file[0], "data/file_index": data_file[1]}
            ep_stats = {names[k]: _stats(a.reshape(n, -1) if a.ndim == 1 else a) for k, a in demo.arrays.items()}
            for key, images in demo.images.items():
                frames = stack_frames(images, demo.path, key)
                row |= _append_video(videos, root, names[key], frames, fps)
                ep_stats[names[key]] = _image_stats(frames)
            row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            row |= {f"stats/{k}/{s}": v.tolist() for k, st in ep_stats.items() for s, v in st.items()}
            episodes.append(row)
            for k, st in ep_stats.items():
                per_key.setdefault(k, []).append(st)
            index += n
        for video in videos.values():
            video[0].close()
    except BaseException:
        for video in videos.values():
            video[0].abort()
        raise
    finally:
        if writer is not None:
            writer.close()
    return episodes, {k: _aggregate(v) for k, v in per_key.items()}


def _next_file(chunk_file: list[int]) -> list[int]:
    chunk, file = chunk_file
    return [chunk + 1, 0] if file + 1 >= CHUNKS_SIZE else [chunk, file + 1]


def _append_video(videos: dict, root: Path, name: str, frames: np.ndarray, fps: int) -> dict:
    """Append one episode's frames to the camera's current mp4 (a new file past VIDEO_FILE_MB); its episode columns."""
    if name in videos and videos[name][0].size_mb() > VIDEO_FILE_MB:
        videos[name][0].close()
        videos[name] = (None, _next_file(videos[name][1]))
    writer, chunk_file = videos.get(name, (None, [0, 0]))
    if writer is None:
        path = root / VIDEO_PATH.format(video_key=name, chunk_index=chunk_file[0], file_index=chunk_file[1])
        writer = VideoWriter(path, fps, frames.shape[1], frames.shape[2])
        videos[name] = (writer, chunk_file)
    start = writer.append(frames)
    return {f"videos/{name}/chunk_index": chunk_file[0], f"videos/{name}/file_index": chunk_file[1],
            f"videos/{name}/from_timestamp": start, f"videos/{name}/to_timestamp": start + len(frames) / fps}


def _to_arrow(array: np.ndarray, pa: object) -> object:
    """(T,) -> a scalar column (LeRobot's shape (1,)); (T, ...) -> fixed-size lists nested per axis."""
    if array.ndim == 1:
        return pa.array(array)
    column = pa.array(np.ascontiguousarray(array).reshape(-1))
    for size in reversed(array.shape[1:]):
        column = pa.FixedSizeListArray.from_arrays(column, size)
    return column


def _stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """min, max, mean, std, count and quantiles over the frames (axis 0), as LeRobot's compute_stats."""
    x64 = x.astype(np.float64)
    out = {"min": x64.min(0), "max": x64.max(0), "mean": x64.mean(0), "std": x64.std(0), "count": np.array([len(x)])}
    return out | {f"q{round(q * 100):02d}": np.quantile(x64, q, axis=0) for q in QUANTILES}


def _image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of frames in [0, 1], shaped (3, 1, 1) as LeRobot keeps image statistics; at most
    100 frames per episode (LeRobot also samples)."""
    sample = frames[:: max(1, len(frames) // 100)].astype(np.float64) / 255.0  # (t, H, W, 3)
    flat = sample.reshape(-1, 3)
    return {k: v.reshape(3, 1, 1) if k != "count" else np.array([len(sample)]) for k, v in _stats(flat).items()}


def _aggregate(stats: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Episode statistics pooled: exact min, max, mean and std; quantiles count-weighted (as LeRobot aggregates)."""
    count = np.array([s["count"][0] for s in stats], np.float64)
    w = (count / count.sum()).reshape(-1, *[1] * stats[0]["mean"].ndim)
    mean = (w * np.stack([s["mean"] for s in stats])).sum(0)
    second = (w * np.stack([s["std"] ** 2 + s["mean"] ** 2 for s in stats])).sum(0)
    out = {"min": np.min([s["min"] for s in stats], 0), "max": np.max([s["max"] for s in stats], 0), "mean": mean,
           "std": np.sqrt(np.maximum(second - mean**2, 0.0)), "count": np.array([int(count.sum())])}
    return out | {q: (w * np.stack([s[q] for s in stats])).sum(0) for q in stats[0] if q.startswith("q")}


def _features(demo: object, names: dict[str, str], fps: int, root: Path) -> dict:
    features = {}
    for key, array in demo.arrays.items():
        features[names[key]] = {"dtype": str(array.dtype), "shape": list(array.shape[1:]) or [1], "names": None}
    for key in demo.images:
        name = names[key]
        video = next(root.glob(f"videos/{name}/chunk-*/file-*.mp4"))
        height, width, codec, _ = probe(video)
        features[name] = {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
                          "info": {"video.height": height, "video.width": width, "video.codec": codec,
                                   "video.pix_fmt": PIX_FMT, "video.is_depth_map": False, "video.fps": fps,
                                   "video.channels": 3, "has_audio": False}}
    for name in RESERVED:
        features[name] = {"dtype": "float32" if name == "timestamp" else "int64", "shape": [1], "names": None}
    return features


def _task(data: Dataset) -> str:
    return data.path.name or "demonstration"


def _write_meta(root: Path, data: Dataset, description: dict, names: dict[str, str], features: dict,
                episodes: list[dict], stats: dict, fps: int) -> None:
    pa = need("pyarrow", "LeRobot")
    pq = need("pyarrow.parquet", "LeRobot")
    meta = root / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), root / EPISODES_PATH)
    # pandas' index metadata: LeRobot reads tasks.parquet with pandas and looks tasks up by this index
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}],
        "pandas_version": "2.2.3"}
    tasks = pa.table({"task_index": pa.array([0], pa.int64()), "task": pa.array([_task(data)])})
    pq.write_table(tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}), meta / "tasks.parquet")
    (meta / "stats.json").write_text(json.dumps({k: {s: v.tolist() for s, v in st.items()}
                                                 for k, st in stats.items()}, indent=2) + "\n")
    has_video = any(ft["dtype"] == "video" for ft in features.values())
    info = {"codebase_version": "v3.0", "robot_type": None, "fps": fps, "total_episodes": len(episodes),
            "total_frames": sum(e["length"] for e in episodes), "total_tasks": 1, "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if has_video else None, "features": features,
            "splits": {"train": f"0:{len(episodes)}"}}
    (meta / "info.json").write_text(json.dumps(info, indent=4) + "\n")
    renamed = dict(description)
    for field in ("obs_keys", "image_keys"):
        renamed[field] = [names.get(k, k) for k in description.get(field) or ()]
    renamed["action_key"] = names.get(description["action_key"], description["action_key"])
    renamed["velocities"] = {d: names.get(s, s) for d, s in (description.get("velocities") or {}).items()}
    (meta / "mpdiff.yaml").write_text(yaml.safe_dump(renamed, sort_keys=False))

