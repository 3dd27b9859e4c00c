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
