"""`mpdiff sweep`: grid files, run directories, and a small grid through the local and the Ray backend, killed
in the middle and restarted."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from paths import OA, needs_oa

from mpdiff.cli import main
from mpdiff.errors import InputError
from mpdiff.sweep import _check_same_settings, _child_record, expand, grid_yaml, load_grid, merge_grids

GRID = """name: small
tasks: [oa]
policies: [mpd, dp_t]
seeds: [0, 1]
num_demos: [8]
preset: tiny
overrides: {{train.steps: 20, train.checkpoint_every: 10, train.val_every: 10, train.eval_every: 0}}
eval: {{episodes: 1, latency_calls: 2, checkpoints: [last]}}
data: {{oa: {oa}}}
"""
# What differs between two runs of the same grid: timings, the machine and where the files are.
VOLATILE = {"wall_s", "latency_ms", "machine", "run", "git_commit", "git_dirty", "demos", "files"}


def write_grid(path: Path, **replace: str) -> Path:
    text = GRID.format(oa=OA)
    for key, value in replace.items():
        text = "\n".join(f"{key}: {value}" if line.startswith(f"{key}:") else line for line in text.splitlines())
    path.write_text(text + "\n")
    return path


def outcome(out: Path) -> dict:
    """Per run: its evaluation without the volatile fields, and its training losses."""
    runs = {}
    for done in sorted(out.glob("*/*/*/*/sweep.json")):
        run = done.parent
        result = json.loads((run / "eval" / "sweep-last-5000-1.json").read_text())
        losses = [(r["step"], r["loss"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())
                  if r.get("kind") in ("train", "val")]
        runs[str(run.relative_to(out))] = ({k: v for k, v in result.items() if k not in VOLATILE}, losses)
    return runs


def assert_same(a, b, where: str) -> None:
    """Equal structure and values; floats to 1e-5 relative (two processes can round a float32 reduction
    differently: a validation loss differed in its 8th digit between a Ray worker and the sweep's process)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (where, a, b)
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), (where, a, b)
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and not isinstance(b, bool):
        assert b == pytest.approx(a, rel=1e-5, abs=1e-9, nan_ok=True), (where, a, b)
    else:
        assert a == b, (where, a, b)


def test_grid_errors_exit_2_naming_the_file(tmp_path: Path, capsys) -> None:
    cases = {"unknown key": ("bogus: 1\nname: x\ntasks: [btm]\npolicies: [mpd]\n", "bogus"),
             "unknown task": ("name: x\ntasks: [nope]\npolicies: [mpd]\n", "nope"),
             "missing policies": ("name: x\ntasks: [btm]\n", "policies"),
             "bad checkpoint": ("name: x\ntasks: [btm]\npolicies: [mpd]\neval: {checkpoints: [first]}\n", "eval"),
             "not yaml": ("name: [x\n", "YAML")}
    for name, (text, needle) in cases.items():
        grid = tmp_path / f"{name.replace(' ', '_')}.yaml"
        grid.write_text(text)
        capsys.readouterr()
        assert main(["sweep", str(grid), "--out", str(tmp_path / "out")]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(grid) in err[0] and needle in err[0], (name, err)
    assert main(["sweep", str(tmp_path / "none.yaml")]) == 2
    assert "no such grid file" in capsys.readouterr().err
    # a folder that holds a sweep with other settings (here: overrides) takes no runs of this grid
    out = tmp_path / "used"
    out.mkdir()
    write_grid(out / "grid.yaml")
    grid = write_grid(tmp_path / "other.yaml", overrides="{train.steps: 99}", seeds="[0, 1, 2]")
    assert main(["sweep", str(grid), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds a sweep with other overrides" in err[0], err
    assert sorted(p.name for p in out.iterdir()) == ["grid.yaml"]


def test_runs_expand_into_fixed_directories(tmp_path: Path) -> None:
    grid = load_grid(write_grid(tmp_path / "g.yaml", num_demos="[8, null]"))
    specs = expand(grid, tmp_path, {"oa": OA}, threads=1)
    names = [str(Path(s.run_dir).relative_to(tmp_path)) for s in specs]
    assert names == [f"oa/{p}/{n}/seed{s}" for p in ("mpd", "dp_t") for n in ("n8", "nall") for s in (0, 1)]
    (tmp_path / "p.yaml").write_text((tmp_path / "g.yaml").read_text().replace("preset: tiny", "presets: [tiny, cpu]"))
    specs = expand(load_grid(tmp_path / "p.yaml"), tmp_path, {"oa": OA}, threads=1)
    assert {Path(s.run_dir).parts[-3] for s in specs} == {"mpd-tiny", "mpd-cpu", "dp_t-tiny", "dp_t-cpu"}


SERIAL = ["--max-parallel", "1", "--threads", "1", "--no-progress"]
shares_reference = pytest.mark.xdist_group("sweep-reference")  # on one pytest-xdist worker: one reference sweep


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """The small grid swept without interruption on the local backend, and its outcome."""
    root = tmp_path_factory.mktemp("sweep")
    grid = write_grid(root / "small.yaml")
    assert main(["sweep", str(grid), "--out", str(root / "uninterrupted"), *SERIAL]) == 0
    runs = outcome(root / "uninterrupted")
    assert len(runs) == 4
    return grid, runs


@pytest.mark.long
@needs_oa
@shares_reference
def test_a_sweep_killed_and_restarted_gives_the_uninterrupted_results(reference, tmp_path: Path) -> None:
    grid, expected = reference
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mpdiff.cli", "sweep", str(grid), "--out", str(out), *SERIAL]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    second = out / "oa" / "mpd" / "n8" / "seed1"
    deadline = time.time() + 300
    while time.time() < deadline and not (second / "checkpoints" / "last" / "state.json").exists():
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the sweep and its environment workers, in the middle of run 2
    proc.wait()
    assert (out / "oa" / "mpd" / "n8" / "seed0" / "sweep.json").exists() and not (second / "sweep.json").exists()
    first = (out / "oa" / "mpd" / "n8" / "seed0" / "sweep.json").stat().st_mtime_ns
    assert main(["sweep", str(grid), "--out", str(out), *SERIAL]) == 0
    assert (out / "oa" / "mpd" / "n8" / "seed0" / "sweep.json").stat().st_mtime_ns == first  # kept, not redone
    assert json.loads((second / "sweep.json").read_text())["training"] == "resumed"
    assert_same(outcome(out), expected, "killed and restarted against uninterrupted")


@needs_oa
@pytest.mark.parametrize("how", ["kill", "ctrl-c"])
def test_a_stopped_sweep_stops_its_parallel_runs(how: str, tmp_path: Path) -> None:
    """`kill` of a sweep with a pool of two, or Ctrl-C in its terminal: its workers end with it, none goes on to
    train alone, and it says in one line how to go on."""
    grid = write_grid(tmp_path / "grid.yaml", overrides="{train.steps: 2000, train.checkpoint_every: 10, "
                      "train.val_every: 0, train.eval_every: 0}")
    out = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "mpdiff.cli", "sweep", str(grid), "--out", str(out), "--max-parallel", "2",
           "--threads", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            # Ctrl-C reaches it even when pytest was started in the background (`cmd &` ignores
                            # SIGINT, and an ignored signal stays ignored in every child)
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 300
    while time.time() < deadline and len(list(out.glob("*/*/*/*/checkpoints/last/state.json"))) < 2:
        time.sleep(0.05)
    assert len(list(out.glob("*/*/*/*/checkpoints/last/state.json"))) >= 2  # two runs training side by side
    if how == "kill":
        proc.send_signal(signal.SIGTERM)  # the sweep's process alone, as `kill PID` does
    else:
        os.killpg(proc.pid, signal.SIGINT)  # the whole foreground group, as a terminal's Ctrl-C does
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.splitlines()[-1] == "mpdiff: interrupted; the same command goes on from the last checkpoints", err
    assert "Traceback" not in err
    deadline = time.time() + 30
    try:
        while time.time() < deadline:
            os.killpg(proc.pid, 0)  # raises once no process of the sweep's group is left
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGKILL)
        pytest.fail("processes of the sweep outlived it")
    except ProcessLookupError:
        pass


@needs_oa
@shares_reference
def test_runs_side_by_side_give_the_serial_results(reference, tmp_path: Path) -> None:
    """Two runs at a time, each evaluated in environment worker processes of its own (a run's process must be
    allowed children: a multiprocessing Pool's daemonic workers failed here on their first evaluation)."""
    grid, expected = reference
    out = tmp_path / "parallel"
    assert main(["sweep", str(grid), "--out", str(out), "--max-parallel", "2", "--threads", "1", "--no-progress"]) == 0
    assert not list(out.glob("*/*/*/*/sweep-error.json"))
    assert_same(outcome(out), expected, "two runs at a time against one at a time")


@needs_oa
@shares_reference
def test_the_ray_backend_gives_the_local_results(reference, tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'mpdiff[ray]')")
    grid, expected = reference
    out = tmp_path / "ray"
    assert main(["sweep", str(grid), "--out", str(out), "--backend", "ray", "--max-parallel", "2", "--threads", "1",
                 "--no-progress"]) == 0
    assert_same(outcome(out), expected, "a local Ray instance against the local backend")


@needs_oa
def test_a_failing_run_is_recorded_and_the_others_go_on(tmp_path: Path, capsys) -> None:
    grid = write_grid(tmp_path / "g.yaml", overrides="{net.bogus: 1}", seeds="[0]")  # every run fails to configure
    capsys.readouterr()
    assert main(["sweep", str(grid), "--out", str(tmp_path / "out"), *SERIAL]) == 1
    lines = capsys.readouterr().out.splitlines()
    assert sum("FAILED (InputError" in line and "bogus" in line for line in lines) == 2, lines
    assert lines[-1] == "0 runs complete, 2 failed (started again on a restart)"
    for policy in ("mpd", "dp_t"):
        run = tmp_path / "out" / "oa" / policy / "n8" / "seed0"
        assert "bogus" in json.loads((run / "sweep-error.json").read_text())["error"]
        assert not (run / "sweep.json").exists()


def test_a_run_whose_process_was_killed_is_recorded_as_failed(tmp_path: Path) -> None:
    # a run's process killed before it wrote a record (out of memory, say) must still leave one: the sweep's
    # summary reads every run's sweep.json or sweep-error.json
    spec = expand(load_grid(write_grid(tmp_path / "g.yaml")), tmp_path / "out", {"oa": OA}, threads=1)[0]
    record = _child_record(spec, -9)
    assert "exit code -9" in record["error"]
    assert json.loads((Path(spec.run_dir) / "sweep-error.json").read_text()) == json.loads(json.dumps(record))
    (Path(spec.run_dir) / "sweep.json").write_text(json.dumps({"done": True}))
    assert _child_record(spec, 0) == {"done": True}  # a complete run's own record wins


def test_a_sweep_runs_from_a_thread_other_than_the_main_one(tmp_path: Path, capsys) -> None:
    # Python lets only the main thread install signal handlers: a sweep started from a notebook's or a service's
    # worker thread must not fail on its SIGTERM handler
    grid = write_grid(tmp_path / "g.yaml", overrides="{net.bogus: 1}", seeds="[0]")  # fails fast, recorded
    outcome: dict = {}

    def sweep() -> None:
        try:
            outcome["rc"] = main(["sweep", str(grid), "--out", str(tmp_path / "out"), *SERIAL])
        except BaseException as e:  # noqa: BLE001 (reported by the assertion below)
            outcome["error"] = repr(e)

    before = signal.getsignal(signal.SIGTERM)
    worker = threading.Thread(target=sweep, daemon=True)
    worker.start()
    worker.join(120)
    assert not worker.is_alive() and outcome == {"rc": 1}, outcome
    assert capsys.readouterr().out.splitlines()[-1] == "0 runs complete, 2 failed (started again on a restart)"
    assert signal.getsignal(signal.SIGTERM) is before


def test_missing_backends_say_what_to_install(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "submitit", None)  # importing it raises ImportError
    grid = write_grid(tmp_path / "g.yaml", tasks="[btm]", policies="[mpd]", seeds="[0]", num_demos="[1]")
    (tmp_path / "out" / "data" / "btm").mkdir(parents=True)
    (tmp_path / "out" / "data" / "btm" / "dataset.yaml").write_text("{}")  # skip the recording
    capsys.readouterr()
    assert main(["sweep", str(grid), "--out", str(tmp_path / "out"), "--backend", "slurm"]) == 2
    assert "pip install 'mpdiff[slurm]'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "ray", None)
    assert main(["sweep", str(grid), "--out", str(tmp_path / "out"), "--backend", "ray"]) == 2
    assert "pip install 'mpdiff[ray]'" in capsys.readouterr().err


@needs_oa
@shares_reference
def test_the_report_of_a_sweep_gives_its_runs_results(reference, tmp_path: Path) -> None:
    grid, expected = reference
    root = grid.parent / "uninterrupted"
    assert main(["report", str(root), "--out", str(tmp_path / "report")]) == 0
    rows = {(r["task"], r["policy"]): r for r in csv.DictReader((tmp_path / "report" / "table1_last.csv").open())}
    assert set(rows) == {("oa", "mpd"), ("oa", "dp_t")}
    for (_, policy), row in rows.items():
        runs = {k: v for k, v in expected.items() if k.startswith(f"oa/{policy}/")}
        assert int(row["seeds"]) == 2 and int(row["episodes"]) == 2
        assert int(row["successes"]) == sum(result["successes"] for result, _ in runs.values())
        assert sorted(row["runs"].split()) == sorted(runs)
    page = (tmp_path / "report" / "index.html").read_text()
    assert "Table I" in page and "5000 to 5000" in page  # the evaluation's reset seeds, named
    for link in re.findall(r"href='([^']+)/'", page):  # every number links to an existing run directory
        assert (tmp_path / "report" / link / "sweep.json").exists(), link
    assert (tmp_path / "report" / "latency.csv").exists() and (tmp_path / "report" / "motion_oa.png").exists()


def test_a_sweep_folder_takes_more_tasks_but_not_another_tasks_demonstrations(tmp_path: Path) -> None:
    # the bench adds a task by growing `tasks` and the per-task `data` and `record`; that is the same sweep
    old = tmp_path / "grid.yaml"
    old.write_text("name: b\ntasks: [btm]\npolicies: [mpd]\nrecord: {btm: 150}\n")
    more = tmp_path / "more.yaml"
    more.write_text(f"name: b\ntasks: [btm, oa]\npolicies: [mpd]\nrecord: {{btm: 150}}\ndata: {{oa: {OA}}}\n")
    _check_same_settings(load_grid(more), old)
    other = tmp_path / "other.yaml"
    other.write_text("name: b\ntasks: [btm]\npolicies: [mpd]\nrecord: {btm: 30}\n")
    with pytest.raises(InputError, match="other record"):
        _check_same_settings(load_grid(other), old)


def test_a_folder_grown_by_two_commands_keeps_the_union_of_their_grids(tmp_path: Path) -> None:
    # the bench grows a folder command by command (mpd dp_c --seeds 2, then mpd dp_t --seeds 3): grid.yaml must
    # name every policy and seed that runs there were asked with, grids.jsonl each command's own grid
    first = load_grid(write_grid(tmp_path / "a.yaml", policies="[mpd, dp_c]", seeds="[0, 1]"))
    second = load_grid(write_grid(tmp_path / "b.yaml", policies="[mpd, dp_t]", seeds="[0, 1, 2]"))
    merged = merge_grids(first, second)
    assert merged.policies == ("mpd", "dp_c", "dp_t") and merged.seeds == (0, 1, 2)
    (tmp_path / "m.yaml").write_bytes(grid_yaml(merged))
    assert load_grid(tmp_path / "m.yaml") == merged
    assert merge_grids(merged, first) == merged  # an earlier command again changes nothing


@needs_oa
def test_best_saved_at_the_last_step_reuses_the_evaluation_of_the_same_weights(tmp_path: Path) -> None:
    # 1-episode selection rollouts of a 20-step model all score 0: the tie goes to the last step, so `best` and
    # `last` hold the same weights and the sweep evaluates them once; a fresh evaluation gives the same result
    from mpdiff.eval.evaluate import evaluate
    from mpdiff.eval.rollout import RolloutConfig

    grid = write_grid(tmp_path / "g.yaml", policies="[mpd]", seeds="[0]",
                      overrides="{train.steps: 20, train.checkpoint_every: 10, train.val_every: 10, "
                                "train.eval_every: 10, train.eval_episodes: 1}",
                      eval="{episodes: 1, latency_calls: 2, checkpoints: [best, last]}")
    assert main(["sweep", str(grid), "--out", str(tmp_path / "s"), *SERIAL]) == 0
    run = tmp_path / "s" / "oa" / "mpd" / "n8" / "seed0"
    best, last = (json.loads((run / "eval" / f"sweep-{c}-5000-1.json").read_text()) for c in ("best", "last"))
    assert best["training_steps"] == last["training_steps"] == 20 and "same_weights_as" not in best
    assert last["same_weights_as"] == "best" and last["checkpoint"] == "last"
    assert last["files"]["episodes"] == "sweep-last-5000-1.episodes.jsonl"
    assert (run / "eval" / "sweep-last-5000-1.episodes.jsonl").exists()
    again = evaluate(run, RolloutConfig(task="oa", episodes=1, reset_seed=5000), tmp_path / "again.json",
                     checkpoint="last", progress=False, latency_calls=2)
    assert again["metrics"] == last["metrics"] and again["successes"] == last["successes"]
    assert main(["report", str(run)]) == 0  # the copied result reads like any other
