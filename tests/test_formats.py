"""Datasets of the ecosystem (mpdiff.data.formats, dataset-formats.md): the authors' 74 obstacle-avoidance
demonstrations written to each format and read back array for array; a tiny training on each converted copy logs
the same losses as on the original; `mpdiff info` and `mpdiff train --format` take every format; bad or truncated
files exit 2 with one line naming the file.

robomimic and Minari files, which mpdiff only reads, are written here with h5py to their published layouts, and a
LeRobot v2.1 copy is re-packed from a v3.0 one (one parquet and one mp4 per episode), so that the readers are checked
against code other than the writers'. Camera frames are smooth synthetic images on a few demonstrations.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from paths import OA, needs_oa

from mpdiff.cli import main
from mpdiff.data import formats
from mpdiff.data.formats.lerobot_write import names_for
from mpdiff.data.formats.video import VideoWriter, probe

h5py = pytest.importorskip("h5py")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("zarr")

pytestmark = [needs_oa, pytest.mark.xdist_group("formats")]  # one worker builds the module's copies once

TRAIN = ["--task", "oa", "--preset", "tiny", "--steps", "4", "--num-demos", "8", "--train.log_every=1",
         "--train.val_every=0", "--no-progress", "--threads", "1"]
SHORT = ["--preset", "tiny", "--steps", "2", "--train.val_every=0", "--no-progress", "--threads", "1"]
# yuv420p stores colour at half resolution in limited range and crf 18 quantises: smooth frames come back within a
# few grey levels on average (1.7 measured), every pixel but the rarest within 16
CODEC_MEAN, CODEC_P99 = 3.0, 16.0


# -- independent writers of the read-only layouts -------------------------------------------------------------------


def write_robomimic(demos: list, path: Path, mask: dict[str, list[str]] | None = None) -> None:
    """robomimic's layout (§4.3): data/demo_<i>/{actions, obs/<key>}, attrs, mask/<key> of byte names."""
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["total"] = sum(len(d) for d in demos)
        data.attrs["env_args"] = json.dumps({"env_name": "ObstacleAvoidance", "env_type": 1,
                                             "env_kwargs": {"control_freq": 30}})
        for i, demo in enumerate(demos):
            g = data.create_group(f"demo_{i}")  # created in string order of names below: demo_10 before demo_2
            g.attrs["num_samples"] = len(demo)
            g["actions"] = demo.arrays["action"]
            for key, array in demo.arrays.items():
                if key != "action":
                    g[f"obs/{key}"] = array
            for key, images in demo.images.items():
                g[f"obs/{key}"] = np.stack(list(images))
        for name, names in (mask or {}).items():
            f[f"mask/{name}"] = np.array([n.encode() for n in names])


def write_minari(demos: list, root: Path) -> None:
    """Minari's hdf5 layout (§4.4): episode_<i>/ observations (T + 1, dict space as a group), actions (T, ...)."""
    (root / "data").mkdir(parents=True)
    (root / "data" / "metadata.json").write_text(json.dumps({
        "dataset_id": "mpdiff/oa-v0", "data_format": "hdf5", "minari_version": "0.5.3",
        "total_episodes": len(demos), "total_steps": sum(len(d) for d in demos)}))
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, demo in enumerate(demos):
            g = f.create_group(f"episode_{i}")
            g.attrs["id"], g.attrs["total_steps"] = i, len(demo)
            g["actions"] = demo.arrays["action"]
            for key, array in demo.arrays.items():
                if key != "action":  # the observation after the last action: one row more than the actions
                    g[f"observations/{key}"] = np.concatenate([array, array[-1:] + 1])
            for key, images in demo.images.items():
                frames = np.stack(list(images))
                g[f"observations/{key}"] = np.concatenate([frames, frames[-1:]])
            g["rewards"] = np.zeros(len(demo))
            g["terminations"] = np.zeros(len(demo), bool)
            g["truncations"] = np.zeros(len(demo), bool)


def repack_v21(v3: Path, v2: Path) -> None:
    """A LeRobot v3.0 dataset as v2.1 (§4.1): one parquet and one mp4 per episode, meta/episodes.jsonl."""
    info = json.loads((v3 / "meta" / "info.json").read_text())
    table = pa.concat_tables([pq.read_table(p) for p in sorted((v3 / "data").glob("*/*.parquet"))])
    episodes = pq.read_table(sorted((v3 / "meta" / "episodes").glob("*/*.parquet"))[0]).to_pylist()
    videos = [k for k, ft in info["features"].items() if ft["dtype"] == "video"]
    lines = []
    for ep in episodes:
        e = ep["episode_index"]
        rows = table.slice(ep["dataset_from_index"], ep["length"])
        out = v2 / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        out.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(rows, out)
        for key in videos:
            frames = formats.read(v3).demos[e].images[key].load()
            writer = VideoWriter(v2 / "videos" / "chunk-000" / key / f"episode_{e:06d}.mp4", info["fps"],
                                 *frames.shape[1:3])
            writer.append(frames)
            writer.close()
        lines.append(json.dumps({"episode_index": e, "tasks": ep["tasks"], "length": ep["length"]}))
    (v2 / "meta").mkdir()
    (v2 / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    info |= {"codebase_version": "v2.1", "total_chunks": 1, "total_videos": len(videos) * len(episodes),
             "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
             "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
             if videos else None}
    (v2 / "meta" / "info.json").write_text(json.dumps(info))


# -- the copies ------------------------------------------------------------------------------------------------------


def smooth_frames(length: int, seed: int) -> np.ndarray:
    """(T, 64, 64, 3) uint8: colour ramps and a moving blob, what a camera sees rather than noise."""
    yy, xx = np.mgrid[0:64, 0:64] / 64.0
    rng = np.random.default_rng(seed)
    cy = rng.uniform(0.3, 0.7)
    out = []
    for t in range(length):
        blob = np.exp(-((xx - 0.2 - 0.6 * t / length) ** 2 + (yy - cy) ** 2) / 0.02)
        out.append(np.stack([0.2 + 0.6 * xx, 0.3 + 0.5 * blob, 0.8 - 0.5 * yy], -1))
    return (np.stack(out) * 255).round().astype(np.uint8)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("formats")


@pytest.fixture(scope="module")
def oa() -> formats.Dataset:
    return formats.read(OA, task="oa")


@pytest.fixture(scope="module")
def copies(root: Path, oa: formats.Dataset) -> dict[str, Path]:
    """The 74 demonstrations in every format; the writable ones through `mpdiff convert`."""
    out = {"npz": root / "oa_npz", "zarr": root / "oa.zarr", "zarr.zip": root / "oa.zarr.zip",
           "lerobot": root / "oa_lerobot", "lerobot-v2.1": root / "oa_lerobot_v21", "robomimic": root / "oa.hdf5",
           "minari": root / "oa_minari"}
    for name, to in (("npz", "npz"), ("zarr", "zarr"), ("zarr.zip", "zarr"), ("lerobot", "lerobot")):
        assert main(["convert", str(OA), str(out[name]), "--task", "oa", "--to", to, "--no-progress"]) == 0
    repack_v21(out["lerobot"], out["lerobot-v2.1"])
    write_robomimic(oa.demos, out["robomimic"])
    write_minari(oa.demos, out["minari"])
    return out


def renamed(name: str, oa: formats.Dataset) -> dict[str, str]:
    """mpdiff key -> the key that format `name` reads it back as."""
    keys = list(oa.demos[0].arrays)
    if name.startswith("lerobot"):
        return names_for(oa.description, keys, [])
    if name == "robomimic":
        return {k: "actions" if k == "action" else k for k in keys}
    if name == "minari":
        return {k: "actions" if k == "action" else f"observations.{k}" for k in keys}
    return {k: k for k in keys}


FORMATS = ["npz", "zarr", "zarr.zip", "lerobot", "lerobot-v2.1", "robomimic", "minari"]
FORMAT_OF = {"zarr.zip": "zarr", "lerobot-v2.1": "lerobot"}
MAPS = {"lerobot-v2.1": ["--map", "obs=observation.state"],  # a real v2.1 copy has no meta/mpdiff.yaml
        "robomimic": ["--map", "action=actions"],
        "minari": ["--map", "obs=observations.agent_pos", "--map", "action=actions"]}


@pytest.mark.parametrize("name", FORMATS)
def test_every_array_comes_back_exactly(name: str, copies: dict[str, Path], oa: formats.Dataset) -> None:
    path = copies[name]
    assert formats.detect_format(path) == FORMAT_OF.get(name, name)
    back = formats.read(path)
    assert len(back.demos) == len(oa.demos) == 74
    names = renamed(name, oa)
    for original, read in zip(oa.demos, back.demos, strict=True):
        assert set(read.arrays) >= set(names.values())
        for key, array in original.arrays.items():
            got = read.arrays[names[key]]
            assert got.dtype == array.dtype and got.shape == array.shape, (name, key, got.dtype, got.shape)
            np.testing.assert_array_equal(got, array, err_msg=f"{name}: {key} of {original.path.name}")


def test_the_description_travels_or_is_inferred(copies: dict[str, Path], oa: formats.Dataset) -> None:
    assert formats.read(copies["zarr.zip"]).description["obs_keys"] == ["agent_pos"]
    lerobot = formats.read(copies["lerobot"])
    assert lerobot.stored and lerobot.description["obs_keys"] == ["observation.state"]
    assert lerobot.description["dt"] == oa.description["dt"] == 1 / 30
    info = json.loads((copies["lerobot"] / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 30 and info["total_episodes"] == 74
    assert info["features"]["action"] == {"dtype": "float32", "shape": [2], "names": None}
    assert info["features"]["reward"]["shape"] == [1]  # a per-step scalar, stored as LeRobot's (1,)
    robomimic = formats.read(copies["robomimic"])
    assert robomimic.description["action_key"] == "actions" and "agent_pos" in robomimic.description["obs_keys"]
    assert robomimic.description["dt"] == 1 / 30  # from env_args' control_freq
    minari = formats.read(copies["minari"])
    assert minari.description["action_key"] == "actions" and any("dropped" in n for n in minari.notes)


def test_robomimic_demos_in_numeric_order_and_filter_masks(root: Path, oa: formats.Dataset) -> None:
    path = root / "masked.hdf5"
    write_robomimic(oa.demos[:12], path, {"train": ["demo_10", "demo_2", "demo_3"], "valid": ["demo_0"]})
    data = formats.read(path)
    assert [d.path.name for d in data.demos] == [f"demo_{i}" for i in range(12)]  # demo_2 before demo_10
    np.testing.assert_array_equal(data.demos[10].arrays["actions"], oa.demos[10].arrays["action"])
    train = formats.read(path, mask="train")
    assert [d.path.name for d in train.demos] == ["demo_2", "demo_3", "demo_10"]
    assert train.masks == {"train": ["demo_2", "demo_3", "demo_10"], "valid": ["demo_0"]}


# -- cameras: real mp4 ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def with_camera(root: Path) -> Path:
    """Three OA demonstrations with an `rgb` camera, in mpdiff's layout."""
    data = root / "camera_source"
    for i, folder in enumerate(sorted(p for p in OA.iterdir() if p.is_dir())[:3]):
        shutil.copytree(folder, data / folder.name)
        n = len(np.load(folder / "action.npz")["arr_0"])
        np.savez_compressed(data / folder.name / "rgb.npz", smooth_frames(n, i))
    (data / "dataset.yaml").write_text("dt: 0.0333333333333333333\nobs_keys: [agent_pos]\naction_key: action\n"
                                       "image_keys: [rgb]\n")
    return data


@pytest.mark.parametrize("to", ["lerobot", "lerobot-v2.1", "zarr", "npz"])
def test_camera_frames_round_trip(to: str, root: Path, with_camera: Path) -> None:
    original = formats.read(with_camera)
    out = root / f"camera_{to}"
    if to == "lerobot-v2.1":
        v3 = root / "camera_v3_for_v21"
        formats.write(original, v3, "lerobot", progress=False)
        repack_v21(v3, out)
    else:
        formats.write(original, out, to, progress=False)
    back = formats.read(out)
    key = "observation.images.rgb" if to.startswith("lerobot") else "rgb"
    assert back.description["image_keys"] == [key]
    for a, b in zip(original.demos, back.demos, strict=True):
        x, y = np.stack(list(a.images["rgb"])), np.stack(list(b.images[key]))
        assert y.dtype == np.uint8 and y.shape == x.shape
        if to.startswith("lerobot"):
            error = np.abs(x.astype(int) - y.astype(int))
            assert error.mean() <= CODEC_MEAN and np.percentile(error, 99) <= CODEC_P99, (error.mean(), error.max())
        else:
            np.testing.assert_array_equal(y, x)
    if to == "lerobot":
        video = out / "videos" / key / "chunk-000" / "file-000.mp4"
        height, width, codec, duration = probe(video)  # one real H.264 file for all three episodes
        assert (height, width, codec) == (64, 64, "h264")
        assert duration == pytest.approx(sum(len(d) for d in original.demos) / 30, abs=0.05)


def test_train_on_lerobot_camera_frames(root: Path, with_camera: Path, capsys: pytest.CaptureFixture) -> None:
    out = root / "camera_train_lerobot"
    assert main(["convert", str(with_camera), str(out), "--to", "lerobot", "--no-progress"]) == 0
    run = root / "run_camera"
    argv = ["train", "--data", str(out), "--format", "lerobot", "--obs", "rgb", "--preset", "tiny", "--steps", "2",
            "--train.val_every=0", "--out", str(run), "--no-progress", "--threads", "1"]
    assert main(argv) == 0, capsys.readouterr().err
    config = json.loads((run / "config.json").read_text())
    assert config["data_format"] == "lerobot" and config["dataset"]["image_keys"] == ["observation.images.rgb"]


# -- training and the command line ---------------------------------------------------------------------------------


def losses(run: Path) -> list[float]:
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [r["loss"] for r in records if r.get("kind") == "train"]


@pytest.fixture(scope="module")
def baseline(root: Path) -> list[float]:
    run = root / "run_npz_original"
    assert main(["train", "--data", str(OA), "--out", str(run), *TRAIN]) == 0
    return losses(run)


@pytest.mark.parametrize("name", FORMATS)
def test_training_on_a_converted_copy_logs_the_same_losses(name: str, copies: dict[str, Path], baseline: list,
                                                           root: Path, capsys: pytest.CaptureFixture) -> None:
    run = root / f"run_{name}"
    argv = ["train", "--data", str(copies[name]), "--format", FORMAT_OF.get(name, name), *MAPS.get(name, []),
            "--out", str(run), *TRAIN]
    assert main(argv) == 0, capsys.readouterr().err
    assert len(baseline) == 4
    assert losses(run) == baseline
    config = json.loads((run / "config.json").read_text())
    assert config["data_format"] == (None if name == "npz" else FORMAT_OF.get(name, name))


def test_resume_reads_the_format_again(copies: dict[str, Path], root: Path) -> None:
    run = root / "run_resume_zarr"
    assert main(["train", "--data", str(copies["zarr.zip"]), "--out", str(run), *TRAIN[:4], "--steps", "2",
                 *TRAIN[6:]]) == 0
    config = json.loads((run / "config.json").read_text())
    config["train"]["steps"] = 4
    (run / "config.json").write_text(json.dumps(config))
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert len(losses(run)) == 4


@pytest.mark.parametrize("name", FORMATS)
def test_info_reads_every_format(name: str, copies: dict[str, Path], capsys: pytest.CaptureFixture) -> None:
    assert main(["info", str(copies[name]), *MAPS.get(name, [])]) == 0
    out = capsys.readouterr().out
    assert "74 demonstrations" in out and "windows of" in out
    assert name == "npz" or f"format {FORMAT_OF.get(name, name)}" in out


def test_convert_help_explains_every_option(capsys: pytest.CaptureFixture) -> None:
    assert main(["convert", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--from", "--to", "--map", "--filter", "--task", "--dt", "--no-progress", "--threads", "example"):
        assert option in text


def test_convert_from_robomimic_with_a_filter_key(root: Path, oa: formats.Dataset,
                                                  capsys: pytest.CaptureFixture) -> None:
    src = root / "filter.hdf5"
    write_robomimic(oa.demos[:5], src, {"train": ["demo_1", "demo_4"]})
    out = root / "filter_npz"
    assert main(["convert", str(src), str(out), "--filter", "train", "--map", "obs=agent_pos", "--no-progress"]) == 0
    assert "2 demonstrations" in capsys.readouterr().out
    back = formats.read(out)
    np.testing.assert_array_equal(back.demos[1].arrays["actions"], oa.demos[4].arrays["action"])
    assert back.description["obs_keys"] == ["agent_pos"] and back.description["dt"] == 1 / 30


# -- bad input: exit 2, one line naming the file ---------------------------------------------------------------------


def one_error_line(capsys: pytest.CaptureFixture, argv: list[str], *needles: str) -> str:
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpdiff: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def small(root: Path, oa: formats.Dataset, with_camera: Path) -> dict[str, Path]:
    """Three demonstrations per format (LeRobot with its camera), to be broken copy by copy."""
    three = formats.Dataset(oa.path, "npz", oa.demos[:3], oa.description)
    out = {"zarr": root / "small.zarr", "zip": root / "small.zarr.zip", "lerobot": root / "small_lerobot",
           "robomimic": root / "small.hdf5", "minari": root / "small_minari"}
    formats.write(three, out["zarr"], "zarr", progress=False)
    formats.write(three, out["zip"], "zarr", progress=False)
    formats.write(formats.read(with_camera), out["lerobot"], "lerobot", progress=False)
    write_robomimic(three.demos, out["robomimic"])
    write_minari(three.demos, out["minari"])
    return out


def _copy(src: Path, dst: Path) -> Path:
    (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    return dst


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _zarr_nan(p: Path) -> tuple[Path, list[str]]:
    import zarr

    a = zarr.open(str(p / "data" / "action"), mode="r+")
    a[40, 1] = np.nan
    return p, [str(p / "trajectroy_00"), "action", "NaN", "step 40"]


def _zarr_ends(p: Path) -> tuple[Path, list[str]]:
    import zarr

    ends = zarr.open(str(p / "meta" / "episode_ends"), mode="r+")
    ends[-1] = ends[-1] + 5
    return p, [str(p / "data"), "rows", "episode_ends"]


def _zarr_empty_episode(p: Path) -> tuple[Path, list[str]]:
    import zarr

    ends = zarr.open(str(p / "meta" / "episode_ends"), mode="r+")
    ends[1] = ends[0]
    return p, [str(p / "meta" / "episode_ends"), "episode 1 has no steps"]


def _zarr_missing_action(p: Path) -> tuple[Path, list[str]]:
    shutil.rmtree(p / "data" / "action")
    return p, [str(p), "'action'"]


def _zip_truncated(p: Path) -> tuple[Path, list[str]]:
    _truncate(p)
    return p, [str(p), "truncated or corrupt"]


def _lerobot_missing_column(p: Path) -> tuple[Path, list[str]]:
    file = p / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(file)
    pq.write_table(table.drop_columns(["action"]), file)
    return p, [str(file), "no column 'action'"]


def _lerobot_truncated_parquet(p: Path) -> tuple[Path, list[str]]:
    file = p / "data" / "chunk-000" / "file-000.parquet"
    _truncate(file)
    return p, [str(file), "truncated or corrupt"]


def _lerobot_truncated_video(p: Path) -> tuple[Path, list[str]]:
    file = p / "videos" / "observation.images.rgb" / "chunk-000" / "file-000.mp4"
    _truncate(file)
    return p, [str(file), "truncated or corrupt"]


def _lerobot_wrong_shape(p: Path) -> tuple[Path, list[str]]:
    info = json.loads((p / "meta" / "info.json").read_text())
    info["features"]["action"]["shape"] = [3]
    (p / "meta" / "info.json").write_text(json.dumps(info))
    return p, [str(p / "data" / "chunk-000" / "file-000.parquet"), "action", "shape [3]"]


def _lerobot_nan(p: Path) -> tuple[Path, list[str]]:
    file = p / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(file)
    state = np.array(table["observation.state"].to_pylist(), np.float32)
    state[5, 0] = np.inf
    column = pa.FixedSizeListArray.from_arrays(pa.array(state.reshape(-1)), 2)
    pq.write_table(table.set_column(table.schema.get_field_index("observation.state"), "observation.state", column),
                   file)
    return p, [str(file / "episode_000000"), "observation.state", "NaN or inf", "step 5"]


def _lerobot_bad_info(p: Path) -> tuple[Path, list[str]]:
    (p / "meta" / "info.json").write_text('{"fps": 30, "features": ')
    return p, [str(p / "meta" / "info.json"), "not valid JSON"]


def _robomimic_truncated(p: Path) -> tuple[Path, list[str]]:
    _truncate(p)
    return p, [str(p), "truncated or corrupt"]


def _robomimic_no_actions(p: Path) -> tuple[Path, list[str]]:
    with h5py.File(p, "r+") as f:
        del f["data/demo_1/actions"]
    return p, [str(p / "data" / "demo_1"), "no 'actions'"]


def _robomimic_lengths(p: Path) -> tuple[Path, list[str]]:
    with h5py.File(p, "r+") as f:
        pos = f["data/demo_2/obs/agent_pos"][()]
        del f["data/demo_2/obs/agent_pos"]
        f["data/demo_2/obs/agent_pos"] = pos[:-3]
    return p, [str(p / "data" / "demo_2"), "different lengths", "agent_pos"]


def _robomimic_nan(p: Path) -> tuple[Path, list[str]]:
    with h5py.File(p, "r+") as f:
        f["data/demo_0/actions"][3, 0] = np.nan
    return p, [str(p / "data" / "demo_0"), "actions", "NaN", "step 3"]


def _minari_rows(p: Path) -> tuple[Path, list[str]]:
    with h5py.File(p / "data" / "main_data.hdf5", "r+") as f:
        pos = f["episode_1/observations/agent_pos"][()]
        del f["episode_1/observations/agent_pos"]
        f["episode_1/observations/agent_pos"] = pos[:-1]  # T rows where Minari stores T + 1
    return p, [str(p / "data" / "main_data.hdf5" / "episode_1"), "T + 1"]


def _minari_truncated(p: Path) -> tuple[Path, list[str]]:
    _truncate(p / "data" / "main_data.hdf5")
    return p, [str(p / "data" / "main_data.hdf5"), "truncated or corrupt"]


def _minari_arrow(p: Path) -> tuple[Path, list[str]]:
    meta = p / "data" / "metadata.json"
    meta.write_text(json.dumps(json.loads(meta.read_text()) | {"data_format": "arrow"}))
    return p, [str(meta), "arrow"]


BROKEN = {
    "zarr-nan": ("zarr", _zarr_nan), "zarr-episode-ends": ("zarr", _zarr_ends),
    "zarr-empty-episode": ("zarr", _zarr_empty_episode), "zarr-missing-key": ("zarr", _zarr_missing_action),
    "zarr-zip-truncated": ("zip", _zip_truncated),
    "lerobot-missing-column": ("lerobot", _lerobot_missing_column),
    "lerobot-truncated-parquet": ("lerobot", _lerobot_truncated_parquet),
    "lerobot-truncated-mp4": ("lerobot", _lerobot_truncated_video),
    "lerobot-wrong-shape": ("lerobot", _lerobot_wrong_shape), "lerobot-nan": ("lerobot", _lerobot_nan),
    "lerobot-bad-info": ("lerobot", _lerobot_bad_info),
    "robomimic-truncated": ("robomimic", _robomimic_truncated), "robomimic-no-actions": ("robomimic",
                                                                                          _robomimic_no_actions),
    "robomimic-lengths": ("robomimic", _robomimic_lengths), "robomimic-nan": ("robomimic", _robomimic_nan),
    "minari-rows": ("minari", _minari_rows), "minari-truncated": ("minari", _minari_truncated),
    "minari-arrow": ("minari", _minari_arrow),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_bad_files_exit_2_with_one_line_naming_the_file(case: str, small: dict[str, Path], tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    kind, build = BROKEN[case]
    path, needles = build(_copy(small[kind], tmp_path / small[kind].name))
    one_error_line(capsys, ["info", str(path)], *needles)
    run = tmp_path / "run"
    one_error_line(capsys, ["train", "--data", str(path), "--out", str(run), *SHORT], needles[0])
    assert not run.exists()


@pytest.mark.parametrize("kind", ["zarr", "lerobot"])
def test_an_episode_shorter_than_a_window_is_named(kind: str, root: Path, oa: formats.Dataset, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    demos = [oa.demos[0], formats.base.make_demo(oa.demos[1].path, {k: a[:5] for k, a in oa.demos[1].arrays.items()})]
    path = tmp_path / ("short.zarr" if kind == "zarr" else "short_lerobot")
    formats.write(formats.Dataset(oa.path, "npz", demos, oa.description), path, kind, progress=False)
    episode = "trajectroy_01" if kind == "zarr" else "data/chunk-000/file-000.parquet/episode_000001"
    one_error_line(capsys, ["train", "--data", str(path), "--out", str(tmp_path / "run"), *SHORT],
                   str(path / episode), "5 steps, shorter than one window")


def test_bad_mappings_and_options(copies: dict[str, Path], root: Path, capsys: pytest.CaptureFixture) -> None:
    zarr_path = str(copies["zarr"])
    one_error_line(capsys, ["info", zarr_path, "--map", "state=agent_pos"], "--map", "ROLE=KEY")
    one_error_line(capsys, ["info", zarr_path, "--map", "obs=nowhere"], "--map", "'nowhere'", "agent_pos")
    one_error_line(capsys, ["info", zarr_path, "--filter", "train"], "--filter", "zarr")
    one_error_line(capsys, ["info", str(copies["robomimic"]), "--filter", "train"], "--filter", "no filter key")
    one_error_line(capsys, ["convert", zarr_path, str(copies["npz"])], str(copies["npz"]), "already exists")
    one_error_line(capsys, ["convert", zarr_path, str(root / "x"), "--to", "robomimic"], "--to")
    one_error_line(capsys, ["train", "--data", str(copies["minari"]), "--out", str(root / "run_x"), *TRAIN],
                   str(copies["minari"]), "no array 'agent_pos'")
    lerobot_dt = ["convert", str(copies["robomimic"]), str(root / "bad_fps"), "--to", "lerobot", "--dt", "0.07",
                  "--map", "obs=agent_pos", "--no-progress"]
    one_error_line(capsys, lerobot_dt, "--to lerobot", "whole number of frames per second")
    assert not (root / "bad_fps").exists()


def test_a_missing_extra_names_the_install_command(monkeypatch: pytest.MonkeyPatch, copies: dict[str, Path],
                                                   capsys: pytest.CaptureFixture) -> None:
    monkeypatch.setitem(sys.modules, "zarr", None)  # `import zarr` now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "mpdiff\[formats\]"'):
        formats.read(copies["zarr"])
    one_error_line(capsys, ["info", str(copies["zarr"])], "needs zarr", 'pip install "mpdiff[formats]"')


def test_eval_finds_the_training_demos_of_a_run_trained_on_another_format(copies: dict[str, Path],
                                                                           root: Path) -> None:
    # mpdiff eval measures the motion metrics relative to the run's own training demonstrations
    import mpdiff
    from mpdiff.eval.evaluate import demo_metrics
    from mpdiff.tasks import task_view

    run = root / "run_eval_zarr"
    assert main(["train", "--data", str(copies["zarr"]), "--format", "zarr", "--out", str(run), *TRAIN]) == 0
    agent = mpdiff.load(run, checkpoint="last")
    out, paths = demo_metrics(agent, json.loads((run / "config.json").read_text()), task_view("oa"), 6, None, run)
    assert "error" not in out, out
    assert out["used"] == 7 and out["metrics"]["path_length"] > 0 and len(paths) >= 7  # 8 demos, 1 validation
