"""Demonstrations, windows, normalisation and splits, checked against plain numpy on the real OA data.

Expected values are computed here from the .npz files with numpy (np.load, min/max, differences), not through
the mpdiff code path under test. Reference: reference-mpd.md §3.4 (window layout, initial values) and §6
(on-disk format, normalisation, the OA facts: 74 demos, lengths 60-105, 5303 steps, 4341 windows of 14).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from paths import OA, needs_oa

from mpdiff.cli import main
from mpdiff.data.demos import load_demo, load_demos
from mpdiff.data.info import dataset_summary
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec, load_spec
from mpdiff.data.windows import fit_normalizer, make_windows, split_demos
from mpdiff.errors import InputError

T_OBS, T_PRED = 3, 12
WINDOW = T_OBS + T_PRED - 1  # 14
KEYS = ("agent_pos", "action")

pytestmark = needs_oa


def _raw(folder: Path, key: str) -> np.ndarray:
    with np.load(folder / f"{key}.npz") as data:
        return np.asarray(data["arr_0"], dtype=np.float64)


@pytest.fixture(scope="module")
def raw() -> dict[str, dict[str, np.ndarray]]:
    """{folder name: {key: float64 array}} for every OA demonstration, read with numpy alone, in sorted order."""
    names = sorted(p.name for p in OA.iterdir() if p.is_dir() and any(q.suffix == ".npz" for q in p.iterdir()))
    return {name: {k: _raw(OA / name, k) for k in KEYS} for name in names}


@pytest.fixture(scope="module")
def spec() -> DatasetSpec:
    return load_spec(OA, "oa")


@pytest.fixture(scope="module")
def demos(spec: DatasetSpec) -> list:
    return load_demos(OA, spec.stored_keys)


def _minmax(parts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale) of min-max to [-1, 1], by numpy over the stacked rows."""
    data = np.concatenate(parts)
    lo, hi = data.min(0), data.max(0)
    return (hi + lo) / 2, (hi - lo) / 2


def _numpy_normalizer(raw: dict, names: list[str]) -> Normalizer:
    """A Normalizer whose statistics come from numpy (not from Normalizer.fit)."""
    offset, scale = {}, {}
    for key in KEYS:
        offset[key], scale[key] = _minmax([raw[n][key] for n in names])
    return Normalizer("minmax", offset, scale)


# -- OA facts, order, --num-demos --------------------------------------------------------------------------------


def test_oa_has_74_demos_and_4341_windows(raw: dict, spec: DatasetSpec, demos: list) -> None:
    lengths = np.array([len(r["action"]) for r in raw.values()])
    assert len(raw) == 74 and lengths.min() == 60 and lengths.max() == 105 and lengths.sum() == 5303
    expected = int((lengths - (WINDOW - 1)).sum())
    assert expected == 4341
    windows = make_windows(demos, spec, _numpy_normalizer(raw, list(raw)), T_OBS, T_PRED)
    assert len(windows) == expected == 4341
    assert windows.obs.shape == (5303, 2) and windows.action.shape == (5303, 2)


def test_demos_are_read_in_sorted_order(raw: dict, demos: list) -> None:
    names = [d.path.name for d in demos]
    assert names == list(raw) == sorted(names)
    assert names[0] == "trajectroy_00" and names[-1] == "trajectroy_96"
    for demo in demos[::10]:
        for key in KEYS:
            np.testing.assert_array_equal(demo.arrays[key], raw[demo.path.name][key])


def test_num_demos_takes_the_first_sorted_folders(raw: dict, spec: DatasetSpec) -> None:
    first = load_demos(OA, spec.stored_keys, num_demos=5)
    assert [d.path.name for d in first] == list(raw)[:5]
    for demo in first:
        np.testing.assert_array_equal(demo.arrays["action"], raw[demo.path.name]["action"])
        assert set(demo.arrays) == {"agent_pos", "action"}


# -- window layout and initial values ----------------------------------------------------------------------------


def _window_table(raw: dict, window: int) -> list[tuple[str, int]]:
    """(demo name, start) of every window, in the order windows are numbered."""
    return [(name, s) for name, r in raw.items() for s in range(len(r["action"]) - window + 1)]


def test_window_layout_matches_numpy(raw: dict, spec: DatasetSpec, demos: list) -> None:
    norm = _numpy_normalizer(raw, list(raw))
    windows = make_windows(demos, spec, norm, T_OBS, T_PRED)
    table = _window_table(raw, WINDOW)
    assert len(table) == len(windows)
    first_of_demo_1 = len(raw["trajectroy_00"]["action"]) - WINDOW + 1
    picks = [0, 1, 37, first_of_demo_1, first_of_demo_1 + 5, 2000, len(table) - 1]
    batch = windows.batch(torch.tensor(picks))
    assert batch["obs"].shape == (len(picks), T_OBS, 2) and batch["action"].shape == (len(picks), WINDOW, 2)
    for i, k in enumerate(picks):
        name, start = table[k]
        pos = (raw[name]["agent_pos"] - norm.offset["agent_pos"]) / norm.scale["agent_pos"]
        act = (raw[name]["action"] - norm.offset["action"]) / norm.scale["action"]
        np.testing.assert_allclose(batch["obs"][i].numpy(), pos[start:start + T_OBS], atol=1e-6)
        np.testing.assert_allclose(batch["action"][i].numpy(), act[start:start + WINDOW], atol=1e-6)
        # the previous commanded action a_{t-1} at window step t_obs - 2 = 1, and its backward difference
        np.testing.assert_allclose(batch["init_pos"][i].numpy(), act[start + T_OBS - 2], atol=1e-6)
        vel = (act[start + 1] - act[start]) / spec.dt
        np.testing.assert_allclose(batch["init_vel"][i].numpy(), vel, atol=1e-4)
    assert table[picks[3]] == ("trajectroy_01", 0)
    # the demos start at rest (first two actions equal), so a start-0 window begins with zero velocity
    np.testing.assert_array_equal(batch["init_vel"][[0, 3]].numpy(), 0.0)


def test_velocity_is_zero_at_each_demos_first_row(raw: dict, spec: DatasetSpec, demos: list) -> None:
    """v[0] = 0 per demonstration: with t_obs 2 the initial state of a start-0 window is row 0 itself, and its
    velocity must not be the difference to the previous demonstration's last row."""
    norm = _numpy_normalizer(raw, list(raw))
    windows = make_windows(demos, spec, norm, 2, T_PRED)
    table = _window_table(raw, 2 + T_PRED - 1)
    starts0 = [k for k, (_, s) in enumerate(table) if s == 0]
    assert len(starts0) == 74
    batch = windows.batch(torch.tensor(starts0))
    np.testing.assert_array_equal(batch["init_vel"].numpy(), 0.0)
    names = list(raw)
    for i in (1, 2, 40):  # the cross-demo difference would not be zero
        act = (raw[names[i]]["action"] - norm.offset["action"]) / norm.scale["action"]
        prev = (raw[names[i - 1]]["action"] - norm.offset["action"]) / norm.scale["action"]
        assert np.abs(act[0] - prev[-1]).max() > 1e-3
        np.testing.assert_allclose(batch["init_pos"][i].numpy(), act[0], atol=1e-6)
    # and the stored velocity at every demonstration's first frame is zero, elsewhere the backward difference
    offsets = np.cumsum([0] + [len(r["action"]) for r in raw.values()])[:-1]
    np.testing.assert_array_equal(windows.action_vel[torch.from_numpy(offsets)].numpy(), 0.0)
    act = (raw[names[3]]["action"] - norm.offset["action"]) / norm.scale["action"]
    np.testing.assert_allclose(windows.action_vel[offsets[3] + 1: offsets[3] + 20].numpy(),
                               np.diff(act[:20], axis=0) / spec.dt, atol=1e-4)


def test_pad_start_adds_windows_that_repeat_the_first_frame(raw: dict, spec: DatasetSpec, demos: list) -> None:
    norm = _numpy_normalizer(raw, list(raw))
    padded = make_windows(demos, dataclasses.replace(spec, pad_start=2), norm, T_OBS, T_PRED)
    plain = make_windows(demos, spec, norm, T_OBS, T_PRED)
    assert len(padded) == 4341 + 2 * 74 == len(plain) + 2 * len(demos)
    table = [(name, s) for name, r in raw.items() for s in range(len(r["action"]) + 2 - WINDOW + 1)]
    picks = [k for k, (_, s) in enumerate(table) if s == 0][:3]
    batch = padded.batch(torch.tensor(picks))
    for i, k in enumerate(picks):
        name = table[k][0]
        pos0 = (raw[name]["agent_pos"][0] - norm.offset["agent_pos"]) / norm.scale["agent_pos"]
        act = (raw[name]["action"] - norm.offset["action"]) / norm.scale["action"]
        np.testing.assert_allclose(batch["obs"][i].numpy(), np.repeat(pos0[None], T_OBS, 0), atol=1e-6)
        np.testing.assert_allclose(batch["action"][i, :3].numpy(), np.repeat(act[:1], 3, 0), atol=1e-6)
        np.testing.assert_allclose(batch["action"][i, 2:].numpy(), act[: WINDOW - 2], atol=1e-6)
        np.testing.assert_array_equal(batch["init_vel"][i].numpy(), 0.0)
    # window 2 of a padded demo is window 0 of the unpadded one
    same = plain.batch(torch.tensor([0]))
    shifted = padded.batch(torch.tensor([2]))
    for key in same:
        torch.testing.assert_close(shifted[key], same[key])


def test_pad_end_makes_the_last_steps_current_states_whose_targets_hold_still(raw: dict, spec: DatasetSpec,
                                                                                demos: list) -> None:
    norm = _numpy_normalizer(raw, list(raw))
    padded = make_windows(demos, dataclasses.replace(spec, pad_end=T_PRED - 1), norm, T_OBS, T_PRED)
    assert len(padded) == 4341 + (T_PRED - 1) * 74
    # The last window of the first demonstration: its current state is the demonstration's last frame.
    name, first = next(iter(raw.items()))
    last = len(first["action"]) + T_PRED - 1 - WINDOW  # start of its last window
    batch = padded.batch(torch.tensor([last]))
    pos = (first["agent_pos"] - norm.offset["agent_pos"]) / norm.scale["agent_pos"]
    act = (first["action"] - norm.offset["action"]) / norm.scale["action"]
    np.testing.assert_allclose(batch["obs"][0, -1].numpy(), pos[-1], atol=1e-6)
    np.testing.assert_allclose(batch["action"][0, T_OBS - 1:].numpy(), np.repeat(act[-1:], T_PRED, 0), atol=1e-6)
    np.testing.assert_allclose(batch["init_pos"][0].numpy(), act[-2], atol=1e-6)  # a_{t-1}: a real frame
    after = padded.batch(torch.tensor([last + 1]))  # past the end: nothing of the next demonstration leaks in
    np.testing.assert_allclose(after["obs"][0, 0].numpy(), (raw[list(raw)[1]]["agent_pos"][0] - norm.offset[
        "agent_pos"]) / norm.scale["agent_pos"], atol=1e-6)
    # A demonstration shorter than one window trains once padded (mpdiff demos records BTM episodes of 13 steps).
    short = dataclasses.replace(demos[0], arrays={k: v[:WINDOW - 1] for k, v in demos[0].arrays.items()})
    with pytest.raises(InputError, match="shorter than one window"):
        make_windows([short], spec, norm, T_OBS, T_PRED)
    assert len(make_windows([short], dataclasses.replace(spec, pad_end=T_PRED - 1), norm, T_OBS, T_PRED)) == T_PRED - 1


# -- normaliser --------------------------------------------------------------------------------------------------


def test_minmax_on_the_training_split_maps_training_actions_onto_minus_one_one(raw: dict, spec: DatasetSpec,
                                                                               demos: list) -> None:
    all_offset, all_scale = _minmax([r["action"] for r in raw.values()])
    for seed in range(50):  # a split whose validation demos hold an extreme action, so that a leak would show
        train, val = split_demos(demos, spec.val_fraction, seed=seed)
        train_names = [d.path.name for d in train]
        offset, scale = _minmax([raw[n]["action"] for n in train_names])
        if not (np.allclose(offset, all_offset) and np.allclose(scale, all_scale)):
            break
    else:
        pytest.fail("no split in 50 seeds moves the action range")
    norm = fit_normalizer(train, spec)
    for key in KEYS:
        offset, scale = _minmax([raw[n][key] for n in train_names])
        np.testing.assert_allclose(norm.offset[key], offset, rtol=0, atol=1e-12)
        np.testing.assert_allclose(norm.scale[key], scale, rtol=0, atol=1e-12)
        mapped = norm.normalize(key, np.concatenate([raw[n][key] for n in train_names]))
        np.testing.assert_allclose(mapped.min(0), -1.0, atol=1e-6)
        np.testing.assert_allclose(mapped.max(0), 1.0, atol=1e-6)
    # the validation demos fall partly outside [-1, 1]
    val_actions = norm.normalize("action", np.concatenate([raw[d.path.name]["action"] for d in val]))
    assert np.abs(val_actions).max() > 1.0


def test_training_writes_a_normalizer_fitted_without_validation_demos(tmp_path: Path, capsys) -> None:
    """End to end: the validation demo of the split is made extreme; normalizer.json must not see it."""
    names = sorted(p.name for p in OA.iterdir() if p.is_dir())[:10]
    data = tmp_path / "data"
    for name in names:
        shutil.copytree(OA / name, data / name)
    _, val = split_demos(list(range(10)), 0.1, seed=0)  # the split depends only on the count and the seed
    assert len(val) == 1
    val_name = names[val[0]]
    for key in KEYS:
        np.savez(data / val_name / f"{key}.npz", (_raw(data / val_name, key) * 10 + 5).astype(np.float32))
    assert main(["train", "--data", str(data), "--task", "oa", "--policy", "mpd", "--preset", "tiny",
                 "--steps", "1", "--seed", "0", "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    capsys.readouterr()
    saved = json.loads((tmp_path / "run" / "normalizer.json").read_text())
    assert saved["mode"] == "minmax"
    train_names = [n for n in names if n != val_name]
    for key in KEYS:
        offset, scale = _minmax([_raw(data / n, key) for n in train_names])
        np.testing.assert_allclose(saved["offset"][key], offset, atol=1e-12)
        np.testing.assert_allclose(saved["scale"][key], scale, atol=1e-12)


def test_standard_mode_gives_zero_mean_unit_std(raw: dict, spec: DatasetSpec, demos: list) -> None:
    std_spec = dataclasses.replace(spec, normalization="standard")
    norm = fit_normalizer(demos, std_spec)
    for key in KEYS:
        data = np.concatenate([r[key] for r in raw.values()])
        np.testing.assert_allclose(norm.offset[key], data.mean(0), atol=1e-12)
        np.testing.assert_allclose(norm.scale[key], data.std(0), atol=1e-12)
        mapped = norm.normalize(key, data).astype(np.float64)
        np.testing.assert_allclose(mapped.mean(0), 0.0, atol=1e-5)
        np.testing.assert_allclose(mapped.std(0), 1.0, atol=1e-5)


def test_normalizer_json_round_trip(spec: DatasetSpec, demos: list, raw: dict) -> None:
    for mode in ("minmax", "standard"):
        norm = fit_normalizer(demos[:20], dataclasses.replace(spec, normalization=mode))
        again = Normalizer.from_json(json.loads(json.dumps(norm.to_json())))
        assert again.mode == mode and set(again.offset) == set(norm.offset) == set(KEYS)
        x = raw["trajectroy_00"]["action"]
        for key in KEYS:
            np.testing.assert_array_equal(again.offset[key], norm.offset[key])
            np.testing.assert_array_equal(again.scale[key], norm.scale[key])
        np.testing.assert_array_equal(again.normalize("action", x), norm.normalize("action", x))
        np.testing.assert_allclose(again.denormalize("action", again.normalize("action", x)), x, atol=1e-6)


@pytest.mark.parametrize("mode", ["minmax", "standard"])
def test_constant_feature_maps_to_zero(mode: str) -> None:
    goal = _raw(OA / "trajectroy_00", "goal_pos")  # (T, 3), constant (0.4, 0.35, 0) in every step
    assert np.ptp(goal, axis=0).max() == 0
    mixed = np.stack([np.linspace(-2, 3, 7), np.full(7, 4.5)], axis=1)
    with warnings.catch_warnings(), np.errstate(all="raise"):
        warnings.simplefilter("error")
        norm = Normalizer.fit({"goal": [goal], "mixed": [mixed[:3], mixed[3:]]}, mode)
        np.testing.assert_allclose(norm.normalize("goal", goal), 0.0, atol=1e-12)  # the mean may round
        out = norm.normalize("mixed", mixed)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[:, 1], 0.0, atol=1e-12)
    if mode == "minmax":
        assert out[0, 0] == -1.0 and out[-1, 0] == 1.0


# -- split -------------------------------------------------------------------------------------------------------


def test_split_is_by_demo_and_fixed_by_seed(demos: list) -> None:
    train, val = split_demos(demos, 0.1, seed=0)
    train_names, val_names = [d.path.name for d in train], [d.path.name for d in val]
    assert len(val) == 7 and len(train) == 67
    assert not set(train_names) & set(val_names)
    assert sorted(train_names + val_names) == sorted(d.path.name for d in demos)
    again_train, again_val = split_demos(demos, 0.1, seed=0)
    assert [d.path.name for d in again_val] == val_names and [d.path.name for d in again_train] == train_names
    _, other_val = split_demos(demos, 0.1, seed=1)
    assert [d.path.name for d in other_val] != val_names and len(other_val) == 7
    assert len(split_demos(demos[:5], 0.1, seed=0)[1]) == 1  # round(0.5) = 0, yet one validation demo
    assert split_demos(demos, 0.0, seed=0) == (list(demos), [])


# -- image keys --------------------------------------------------------------------------------------------------


def _demo_with_arrays(folder: Path, steps: int) -> None:
    folder.mkdir(parents=True)
    np.savez(folder / "action.npz", np.arange(steps * 2, dtype=np.float32).reshape(steps, 2))
    np.savez(folder / "agent_pos.npz", np.ones((steps, 2), np.float32))


def test_png_folder_is_read_lazily_in_numeric_order(tmp_path: Path) -> None:
    from PIL import Image

    demo_dir = tmp_path / "demo_0"
    _demo_with_arrays(demo_dir, 3)
    (demo_dir / "rgb").mkdir()
    for number in (2, 10, 1):  # written out of order; lexicographic order would be 1, 10, 2
        pixels = np.full((4, 5, 3), number * 20, np.uint8)
        pixels[0, 0] = (number, 0, 255)
        Image.fromarray(pixels).save(demo_dir / "rgb" / f"frame_{number}.png")
    demo = load_demo(demo_dir, ["action", "agent_pos"], image_keys=("rgb",))
    frames = demo.images["rgb"]
    assert len(frames) == len(demo) == 3
    assert [p.name for p in frames.files] == ["frame_1.png", "frame_2.png", "frame_10.png"]
    # lazily: a frame rewritten after loading is seen when indexed
    Image.fromarray(np.full((4, 5, 3), 7, np.uint8)).save(demo_dir / "rgb" / "frame_10.png")
    for index, number in enumerate((1, 2)):
        frame = frames[index]
        assert frame.shape == (4, 5, 3) and frame.dtype == np.uint8
        assert tuple(frame[0, 0]) == (number, 0, 255) and frame[1, 1, 0] == number * 20
    np.testing.assert_array_equal(frames[2], 7)


@pytest.mark.parametrize("channels_first", [True, False])
def test_npz_frames_come_back_as_hwc(tmp_path: Path, channels_first: bool) -> None:
    demo_dir = tmp_path / "demo_0"
    _demo_with_arrays(demo_dir, 4)
    hwc = np.random.default_rng(0).integers(0, 256, (4, 6, 5, 3), dtype=np.uint8)  # (T, H, W, 3)
    np.savez(demo_dir / "cam.npz", np.moveaxis(hwc, -1, 1) if channels_first else hwc)
    demo = load_demo(demo_dir, ["action", "agent_pos"], image_keys=("cam",))
    assert len(demo.images["cam"]) == 4
    for t in range(4):
        frame = demo.images["cam"][t]
        assert frame.shape == (6, 5, 3) and frame.dtype == np.uint8
        np.testing.assert_array_equal(frame, hwc[t])


# -- mpdiff info -------------------------------------------------------------------------------------------------


def test_dataset_summary_reports_the_oa_facts(raw: dict) -> None:
    summary = dataset_summary(OA, "oa", T_OBS, T_PRED)
    lengths = np.array([len(r["action"]) for r in raw.values()])
    assert summary["demos"] == 74 == len(raw)
    assert summary["steps"] == 5303 == int(lengths.sum())
    assert summary["windows"] == 4341 and summary["window"] == WINDOW and summary["too_short"] == []
    assert summary["length"] == {"min": 60, "mean": pytest.approx(lengths.mean()), "max": 105}
    assert summary["keys"]["action"]["shape"] == [2] and summary["keys"]["action"]["dtype"] == "float32"
    actions = np.concatenate([r["action"] for r in raw.values()])
    np.testing.assert_allclose(summary["keys"]["action"]["min"], actions.min(0))
    np.testing.assert_allclose(summary["keys"]["action"]["max"], actions.max(0))
    assert len(summary["keys"]) == 17
    assert summary["spec"]["obs_keys"] == ["agent_pos"] and summary["spec"]["normalization"] == "minmax"
