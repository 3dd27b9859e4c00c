"""The command line: exit statuses, one-line errors, and the latency table."""

import json
import subprocess
import sys

import pytest

from mpdiff.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mpdiff.cli", *args], capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("args, needle", [
    (["latency", "--policy", "gpt"], "--policy: invalid choice"),
    (["latency", "--calls", "0"], "--calls"),
    (["latency", "--bogus"], "unrecognized arguments: --bogus"),
    (["latency", "--device", "tpu"], "--device"),
])
def test_bad_usage_exits_2_with_one_line(args: list[str], needle: str) -> None:
    result = run_cli(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in result.stderr


def test_help_explains_every_option() -> None:
    result = run_cli("latency", "--help")
    assert result.returncode == 0
    for option in ("--policy", "--preset", "--obs-dim", "--action-dim", "--calls", "--warmup", "--dt-out",
                   "--device", "--threads", "--json"):
        assert option in result.stdout
    assert "example:" in result.stdout


def test_latency_writes_a_table_and_json(tmp_path, capsys) -> None:
    out = tmp_path / "lat.json"
    assert main(["latency", "--policy", "mpd", "--preset", "tiny", "--calls", "5", "--warmup", "1",
                 "--obs-dim", "3", "--action-dim", "2", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "machine:" in table and "mpd predict" in table and "ProDMP dense decode (1200 samples)" in table
    data = json.loads(out.read_text())
    assert [r["what"] for r in data["rows"]][-1] == "mpd predict"
    assert all(r["median_ms"] > 0 and r["p95_ms"] >= r["median_ms"] for r in data["rows"])
    assert data["machine"]["cores"] >= 1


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
