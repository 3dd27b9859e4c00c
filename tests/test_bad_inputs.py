"""Bad input to the command line: exit status 2, exactly one line on stderr naming the file or option at fault and
the problem, no traceback, and an existing run directory left byte for byte as it was.

Bad datasets are copies of a few real OA demonstrations (reference-mpd.md §6.4) broken in tmp_path. The CLI runs
in-process (`mpdiff.cli.main` with capsys); one subprocess test checks the real exit status.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from paths import OA, needs_oa

import mpdiff
from mpdiff.cli import main

DEMO = "trajectroy_01"  # the demonstration that gets broken

pytestmark = [needs_oa, pytest.mark.xdist_group("bad-inputs")]  # one worker: its module fixtures train once


def _copy_demos(root: Path, n: int = 3) -> Path:
    root.mkdir(parents=True)
    for folder in sorted(p for p in OA.iterdir() if p.is_dir())[:n]:
        shutil.copytree(folder, root / folder.name)
    return root


def _snapshot(root: Path) -> dict[str, bytes]:
    """Every file under root (hidden ones too) -> its bytes."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _arr(path: Path) -> np.ndarray:
    with np.load(path) as data:
        return data["arr_0"]


def _train_args(data: Path, out: Path, *extra: str, steps: int = 2) -> list[str]:
    return ["train", "--data", str(data), "--task", "oa", "--policy", "mpd", "--preset", "tiny", "--steps",
            str(steps), "--out", str(out), "--no-progress", *extra]


def _error_lines(capsys: pytest.CaptureFixture, argv: list[str], *needles: str) -> list[str]:
    """Run the CLI; check status 2, no traceback, and that the last stderr line is the error naming `needles`."""
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith("mpdiff: error: "), err
    for needle in needles:
        assert needle in lines[-1], (needle, lines[-1])
    return lines


def _one_error_line(capsys: pytest.CaptureFixture, argv: list[str], *needles: str) -> str:
    lines = _error_lines(capsys, argv, *needles)
    assert len(lines) == 1, f"{len(lines)} lines on stderr; the first: {lines[0]!r}"
    return lines[0]


# -- broken datasets ---------------------------------------------------------------------------------------------
# Each builder makes a broken copy under `root` and returns (data folder, strings the error must contain).


def _empty(root: Path) -> tuple[Path, list[str]]:
    root.mkdir()
    return root, [str(root), "no demonstration folders"]


def _no_demo_folders(root: Path) -> tuple[Path, list[str]]:
    root.mkdir()
    (root / "README.md").write_text("no demonstrations here\n")
    np.savez(root / "action.npz", np.zeros((20, 2), np.float32))  # a key file at the top level is not a demo
    (root / "notes").mkdir()  # a folder without .npz files is not a demo either
    return root, [str(root), "no demonstration folders"]


def _missing_key(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    (root / DEMO / "action.npz").unlink()
    return root, [str(root / DEMO), "missing key 'action'"]


def _different_lengths(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    action = _arr(root / DEMO / "action.npz")
    np.savez(root / DEMO / "action.npz", action[:-5])
    return root, [str(root / DEMO), "different lengths", f"action {len(action) - 5}", f"agent_pos {len(action)}"]


def _bad_value(value: float) -> Callable[[Path], tuple[Path, list[str]]]:
    def build(root: Path) -> tuple[Path, list[str]]:
        _copy_demos(root)
        action = _arr(root / DEMO / "action.npz").copy()
        action[7, 1] = value
        np.savez(root / DEMO / "action.npz", action)
        return root, [str(root / DEMO / "action.npz"), "NaN or inf", "step 7"]

    return build


def _strings(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    n = len(_arr(root / DEMO / "action.npz"))
    np.savez(root / DEMO / "action.npz", np.array([f"step {i}" for i in range(n)]))
    return root, [str(root / DEMO / "action.npz"), "numeric"]


def _truncated(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    path = root / DEMO / "action.npz"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return root, [str(path), "truncated or corrupt"]


def _not_a_zip(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    path = root / DEMO / "action.npz"
    path.write_text("x,y\n0.5,0.1\n0.5,0.2\n")
    return root, [str(path)]


def _npy_renamed(root: Path) -> tuple[Path, list[str]]:
    """An .npy file (not a zip) renamed to .npz: np.load returns a bare array."""
    _copy_demos(root)
    path = root / DEMO / "action.npz"
    action = _arr(path)
    with open(path, "wb") as f:
        np.save(f, action)
    return root, [str(path)]


def _two_arrays(root: Path) -> tuple[Path, list[str]]:
    _copy_demos(root)
    action = _arr(root / DEMO / "action.npz")
    np.savez(root / DEMO / "action.npz", action, action)
    return root, [str(root / DEMO / "action.npz"), "exactly one array", "found 2"]


def _different_width(root: Path) -> tuple[Path, list[str]]:
    """One demonstration's action has 4 columns where the others have 2."""
    _copy_demos(root)
    action = _arr(root / DEMO / "action.npz")
    np.savez(root / DEMO / "action.npz", np.concatenate([action, action], axis=1))
    return root, [str(root / DEMO / "action.npz"), "(4,) per step", "(2,)", "trajectroy_00"]


BROKEN = [
    pytest.param(_empty, id="empty-folder"),
    pytest.param(_different_width, id="different-width"),
    pytest.param(_no_demo_folders, id="no-demo-subfolders"),
    pytest.param(_missing_key, id="missing-key"),
    pytest.param(_different_lengths, id="different-lengths"),
    pytest.param(_bad_value(np.nan), id="nan"),
    pytest.param(_bad_value(np.inf), id="inf"),
    pytest.param(_strings, id="string-array"),
    pytest.param(_truncated, id="truncated-npz"),
    pytest.param(_not_a_zip, id="text-file-as-npz"),
    pytest.param(_npy_renamed, id="npy-renamed-npz"),
    pytest.param(_two_arrays, id="two-arrays"),
]


@pytest.mark.parametrize("build", BROKEN)
def test_train_on_broken_data_exits_2_naming_the_file(tmp_path: Path, capsys, build) -> None:
    data, needles = build(tmp_path / "data")
    before = _snapshot(data)
    out = tmp_path / "run"
    _one_error_line(capsys, _train_args(data, out), *needles)
    assert not out.exists(), "a failed start must not leave a run directory behind"
    assert _snapshot(data) == before


@pytest.mark.parametrize("build", BROKEN)
def test_info_on_broken_data_exits_2_naming_the_file(tmp_path: Path, capsys, build) -> None:
    data, needles = build(tmp_path / "data")
    _one_error_line(capsys, ["info", str(data), "--task", "oa"], *needles)


def test_info_on_a_run_directory_says_what_it_is(runs: dict[str, Path], capsys) -> None:
    line = _one_error_line(capsys, ["info", str(runs["mpd"])], str(runs["mpd"]), "a training run", "mpdiff eval")
    assert len(line.replace(str(runs["mpd"]), "RUN")) < 200  # short, whatever the length of the path


def test_missing_data_folder(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nowhere"
    _one_error_line(capsys, _train_args(missing, tmp_path / "run"), str(missing), "no such data folder")
    _one_error_line(capsys, ["info", str(missing)], str(missing), "no such data folder")


def _short_demo(root: Path) -> Path:
    _copy_demos(root)
    for path in (root / DEMO).glob("*.npz"):
        np.savez(path, _arr(path)[:10])
    return root


def test_demo_shorter_than_a_window_exits_2_naming_it(tmp_path: Path, capsys) -> None:
    data = _short_demo(tmp_path / "data")
    out = tmp_path / "run"
    _error_lines(capsys, _train_args(data, out), str(data / DEMO), "10 steps", "14")
    assert not out.exists()


# -- bad options -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def good_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _copy_demos(tmp_path_factory.mktemp("good") / "data")


def _with(args: list[str], old: str, new: str) -> list[str]:
    i = args.index(old)
    return [*args[:i], new, *args[i + 1:]]




@pytest.mark.parametrize("change, needles", [
    (lambda a: [*a, "--bogus"], ["--bogus"]),
    (lambda a: [*a, "--net.d_modl=3"], ["net.d_modl", "unknown option"]),
    (lambda a: [*a, "--net.d_model=wide"], ["net.d_model", "integer", "wide"]),
    pytest.param(lambda a: [*a, "--train.stepz=3"], ["train.stepz", "unknown option"]),
    pytest.param(lambda a: [*a, "--data.normalisation=minmax"], ["data.normalisation", "unknown option"]),
    (lambda a: _with(a, "tiny", "huge"), ["--preset", "huge"]),
    (lambda a: _with(a, "oa", "nope"), ["--task", "nope"]),
    (lambda a: _with(a, "mpd", "gpt"), ["--policy", "gpt"]),
    (lambda a: [*a, "--num-demos", "999"], ["--num-demos", "999", "3 demonstrations"]),
    (lambda a: [*a, "--num-demos", "0"], ["--num-demos"]),
    (lambda a: _with(a, "2", "two"), ["--steps", "two"]),
], ids=["unknown-option", "unknown-override-key", "bad-override-value", "unknown-train-key", "unknown-data-key",
        "unknown-preset",
        "unknown-task", "unknown-policy", "num-demos-999", "num-demos-0", "bad-steps"])
def test_bad_train_options_exit_2_naming_the_option(good_data: Path, tmp_path: Path, capsys, change,
                                                    needles: list[str]) -> None:
    out = tmp_path / "run"
    _one_error_line(capsys, change(_train_args(good_data, out)), *needles)
    assert not out.exists()


def test_bad_info_option_exits_2(good_data: Path, capsys) -> None:
    _one_error_line(capsys, ["info", str(good_data), "--task", "oa", "--bogus"], "--bogus")
    _one_error_line(capsys, ["info", str(good_data), "--t-obs", "0"], "--t-obs")


def test_info_unknown_task_exits_2(good_data: Path, capsys) -> None:
    _one_error_line(capsys, ["info", str(good_data), "--task", "nope"], "--task", "nope")


@pytest.mark.parametrize("yaml_text, needles", [
    ("obs_keys: [agent_pos]\nnormalisation: minmax\n", ["dataset.yaml", "normalisation", "unknown option"]),
    ("obs_keys: [agent_pos]\ndt: -1\n", ["dataset.yaml", "dt must be > 0"]),
    ("- agent_pos\n", ["dataset.yaml", "mapping"]),
    pytest.param("obs_keys: [agent_pos\n", ["dataset.yaml", "not valid YAML"]),
], ids=["unknown-field", "bad-dt", "not-a-mapping", "invalid-yaml"])
def test_bad_dataset_yaml_exits_2_naming_it(good_data: Path, tmp_path: Path, capsys, yaml_text: str,
                                            needles: list[str]) -> None:
    data = tmp_path / "data"
    shutil.copytree(good_data, data)
    (data / "dataset.yaml").write_text(yaml_text)
    args = [a for a in _train_args(data, tmp_path / "run") if a not in ("--task", "oa")]
    _one_error_line(capsys, args, *needles)


# -- runs and checkpoints ----------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A real tiny MPD run (4 steps, validation and checkpoints every 2) and a tiny BESO run, trained once."""
    base = tmp_path_factory.mktemp("runs")
    data = _copy_demos(base / "data")
    mpd, beso = base / "R", base / "R2"
    assert main(_train_args(data, mpd, "--train.val_every=2", "--checkpoint-every", "2", steps=4)) == 0
    assert main(_with(_train_args(data, beso), "mpd", "beso")) == 0
    assert (mpd / "checkpoints" / "last" / "weights.safetensors").exists()
    assert (beso / "checkpoints" / "last" / "weights.safetensors").exists()
    return {"data": data, "mpd": mpd, "beso": beso}


def _run_copy(runs: dict[str, Path], tmp_path: Path) -> Path:
    copy = tmp_path / "R"
    shutil.copytree(runs["mpd"], copy)
    return copy


def _resume(run: Path) -> list[str]:
    return ["train", "--resume", str(run), "--no-progress"]


def test_fixture_run_is_a_real_run(runs: dict[str, Path]) -> None:
    lines = (runs["mpd"] / "metrics.jsonl").read_text().splitlines()
    assert any('"kind": "val"' in line and '"step": 4' in line for line in lines)
    assert mpdiff.load(runs["mpd"]).t_obs == 3


def test_train_into_an_existing_run_exits_2_and_leaves_it_intact(runs: dict[str, Path], tmp_path: Path,
                                                                 capsys) -> None:
    run = _run_copy(runs, tmp_path)
    before = _snapshot(run)
    _one_error_line(capsys, _train_args(runs["data"], run), "--out", str(run), "already holds a run")
    assert _snapshot(run) == before


def _drop_weights(run: Path) -> list[str]:
    (run / "checkpoints" / "last" / "weights.safetensors").unlink()
    return [str(run / "checkpoints" / "last" / "weights.safetensors"), "missing"]


def _corrupt_weights(run: Path) -> list[str]:
    path = run / "checkpoints" / "last" / "weights.safetensors"
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))
    return [str(run / "checkpoints" / "last"), "corrupt"]


@pytest.mark.parametrize("breaker", [_drop_weights, _corrupt_weights], ids=["missing-weights", "corrupt-weights"])
def test_resume_with_a_broken_checkpoint_exits_2_and_leaves_the_run_intact(runs: dict[str, Path], tmp_path: Path,
                                                                           capsys, breaker) -> None:
    run = _run_copy(runs, tmp_path)
    needles = breaker(run)
    before = _snapshot(run)
    _error_lines(capsys, _resume(run), *needles)
    assert _snapshot(run) == before
    with pytest.raises(mpdiff.InputError, match="checkpoints/last"):
        mpdiff.load(run, checkpoint="last")
    assert _snapshot(run) == before


def test_corrupt_weights_message_names_the_file(runs: dict[str, Path], tmp_path: Path) -> None:
    run = _run_copy(runs, tmp_path)
    _corrupt_weights(run)
    with pytest.raises(mpdiff.InputError, match="weights.safetensors"):
        mpdiff.load(run, checkpoint="last")


def _beso_checkpoint_in_copy(runs: dict[str, Path], tmp_path: Path) -> Path:
    run = _run_copy(runs, tmp_path)
    shutil.rmtree(run / "checkpoints" / "last")
    shutil.copytree(runs["beso"] / "checkpoints" / "last", run / "checkpoints" / "last")
    return run


def test_load_refuses_a_checkpoint_of_another_policy(runs: dict[str, Path], tmp_path: Path) -> None:
    run = _beso_checkpoint_in_copy(runs, tmp_path)
    before = _snapshot(run)
    with pytest.raises(mpdiff.InputError, match=r"checkpoints/last: a checkpoint of policy 'beso'.*'mpd'"):
        mpdiff.load(run, checkpoint="last")
    assert _snapshot(run) == before


def test_resume_with_a_checkpoint_of_another_policy_exits_2(runs: dict[str, Path], tmp_path: Path, capsys) -> None:
    run = _beso_checkpoint_in_copy(runs, tmp_path)
    before = _snapshot(run)
    try:
        _one_error_line(capsys, _resume(run), str(run / "checkpoints" / "last"), "beso")
    finally:
        assert _snapshot(run) == before


def _short_demo_case(runs: dict[str, Path], tmp_path: Path) -> list[str]:
    return _train_args(_short_demo(tmp_path / "data"), tmp_path / "run")


def _missing_weights_case(runs: dict[str, Path], tmp_path: Path) -> list[str]:
    run = _run_copy(runs, tmp_path)
    _drop_weights(run)
    return _resume(run)


def _corrupt_weights_case(runs: dict[str, Path], tmp_path: Path) -> list[str]:
    run = _run_copy(runs, tmp_path)
    _corrupt_weights(run)
    return _resume(run)


@pytest.mark.parametrize("case", [_short_demo_case, _missing_weights_case, _corrupt_weights_case],
                         ids=["short-demo", "resume-missing-weights", "resume-corrupt-weights"])
def test_errors_found_inside_train_are_the_only_stderr_line(runs: dict[str, Path], tmp_path: Path, capsys,
                                                            case) -> None:
    _one_error_line(capsys, case(runs, tmp_path))


# -- the real process --------------------------------------------------------------------------------------------


def test_real_process_exits_2_with_one_line(tmp_path: Path) -> None:
    data, needles = _truncated(tmp_path / "data")
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    result = subprocess.run([sys.executable, "-m", "mpdiff.cli", *_train_args(data, tmp_path / "run")],
                            capture_output=True, text=True, timeout=120, cwd=tmp_path, env=env)
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpdiff: error: "), result.stderr
    assert all(n in lines[0] for n in needles) and result.stdout == ""
    assert not (tmp_path / "run").exists()
