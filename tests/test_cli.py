"""The command line: exit statuses, one-line errors, and the latency table."""

import json
import re
import subprocess
import sys

import pytest
from paths import needs_oa

from mpdiff.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mpdiff.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args, needle", [
    (["latency", "--policy", "gpt"], "--policy: invalid choice"),
    (["latency", "--calls", "0"], "--calls"),
    (["latency", "--bogus"], "unrecognized arguments: --bogus"),
    (["latency", "--device", "tpu"], "--device"),
])
def test_bad_usage_exits_2_with_one_line(args: list[str], needle: str, capsys) -> None:
    # in this process (the real process's exit code: test_bad_inputs.py::test_real_process_exits_2_with_one_line)
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in lines[0]


def test_a_real_process_with_bad_usage_exits_2_with_one_line() -> None:
    result = run_cli("latency", "--bogus")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "unrecognized arguments: --bogus" in lines[0], result.stderr


def test_usage_errors_name_the_command_once_and_no_internal_names(capsys) -> None:
    assert main(["train", "--steps", "x"]) == 2
    line = capsys.readouterr().err.strip()
    assert line == "mpdiff: error: train: argument --steps: expected a whole number >= 1, got 'x'"
    assert main(["quickstart", "--task", "oa", "--out", "unused"]) == 2  # no expert: it needs --data
    assert "--data" in capsys.readouterr().err


def test_version_and_the_top_level_help_point_the_way(capsys) -> None:
    from mpdiff import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"mpdiff {__version__}"
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert "mpdiff quickstart" in text and "examples:" in text and "COMMAND --help" in text


def test_no_help_text_cites_a_document_outside_the_repository(capsys) -> None:
    from mpdiff.cli import COMMANDS

    for command in COMMANDS:
        assert main([command, "--help"]) == 0
        text = capsys.readouterr().out
        assert "design.md" not in text and "reference-" not in text and not re.search(r"\bissue", text, re.I), command
        assert max(len(line) for line in text.splitlines()) <= 100, command  # wrapped to the terminal


def test_help_explains_every_option(capsys) -> None:
    assert main(["latency", "--help"]) == 0
    text = capsys.readouterr().out
    for option in ("--policy", "--preset", "--obs-dim", "--action-dim", "--calls", "--warmup", "--dt-out",
                   "--device", "--threads", "--json"):
        assert option in text
    assert "example:" in text


def test_latency_writes_a_table_and_json(tmp_path, capsys) -> None:
    out = tmp_path / "lat.json"
    assert main(["latency", "--policy", "mpd", "--preset", "tiny", "--calls", "5", "--warmup", "1",
                 "--obs-dim", "3", "--action-dim", "2", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "machine:" in table and "mpd predict" in table and "ProDMP dense decode (1200 samples)" in table
    data = json.loads(out.read_text())
    assert [r["what"] for r in data["rows"]][-1] == "mpd predict"
    assert all(0 < r["min_ms"] <= r["median_ms"] <= r["p95_ms"] <= r["max_ms"] for r in data["rows"])
    assert data["machine"]["cores"] >= 1


@needs_oa
def test_train_overrides_top_level_policy_fields(tmp_path, capsys) -> None:
    from paths import OA

    base = ["train", "--data", str(OA), "--task", "oa", "--policy", "mpd", "--preset", "tiny", "--steps", "2",
            "--no-progress", "--device", "cpu"]
    assert main([*base, "--t_pred=8", "--t_act=4", "--out", str(tmp_path / "run")]) == 0
    policy = json.loads((tmp_path / "run" / "config.json").read_text())["policy"]
    assert (policy["t_pred"], policy["t_act"]) == (8, 4)
    capsys.readouterr()
    assert main([*base, "--t_bogus=3", "--out", str(tmp_path / "bad")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "t_bogus: unknown option" in err[0]
    assert main([*base, "--t_pred", "--out", str(tmp_path / "bad")]) == 2  # no value


@needs_oa
def test_an_interrupted_training_exits_130_saying_how_to_resume(tmp_path) -> None:
    import signal
    import time

    from paths import OA

    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "mpdiff.cli", "train", "--data", str(OA), "--task", "oa",
                             "--policy", "mpd", "--preset", "tiny", "--steps", "100000", "--checkpoint-every", "5",
                             "--no-progress", "--device", "cpu", "--out", str(run)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            # Ctrl-C reaches it even when pytest itself was started in the background (`cmd &`
                            # ignores SIGINT, and an ignored signal stays ignored in every child)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 240
    while time.time() < deadline and not (run / "checkpoints" / "last").is_dir():
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.splitlines()[-1] == f"mpdiff: interrupted; `mpdiff train --resume {run}` goes on from its last " \
                                   "checkpoint", err
    assert (run / "checkpoints" / "last").is_dir()


def test_every_computing_command_takes_threads_and_sets_them_before_torch(monkeypatch) -> None:
    import os

    import torch

    from mpdiff.cli import _build_parser
    from mpdiff.runtime import DEFAULT_THREADS, machine_info, set_threads

    sub = next(a for a in _build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    for command in ("train", "eval", "demos", "quickstart", "latency"):
        threads = next(a for a in sub.choices[command]._actions if "--threads" in a.option_strings)
        assert threads.default == DEFAULT_THREADS == 1, command
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    before = torch.get_num_threads()
    try:
        assert set_threads(2) == 2 and torch.get_num_threads() == 2
        assert os.environ["OMP_NUM_THREADS"] == "2" and os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
        info = machine_info()
        assert info["torch_threads"] == 2 and info["load_average"] is not None and info["omp_wait_policy"] == "PASSIVE"
        # latency and serve time batch-1 inference on cores of their own: OpenMP's default (spin, then sleep),
        # or what the user set
        monkeypatch.delenv("OMP_WAIT_POLICY")
        set_threads(2, spin=True)
        assert "OMP_WAIT_POLICY" not in os.environ and machine_info()["omp_wait_policy"] is None
        monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
        set_threads(2, spin=True)
        assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
    finally:
        torch.set_num_threads(before)
    from mpdiff.cli import SPINNING_COMMANDS

    assert set(SPINNING_COMMANDS) == {"latency", "serve"}
