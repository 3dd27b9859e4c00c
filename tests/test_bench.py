"""`mpdiff bench` grids and `mpdiff report` of a sweep: Table I, data efficiency and latency from run records
with known results."""

import csv
import json
import statistics
from pathlib import Path

import pytest

from mpdiff.bench import DATA_EFFICIENCY_DEMOS, grids, resolve_data
from mpdiff.cli import main
from mpdiff.errors import InputError
from mpdiff.eval.metrics import success_interval
from mpdiff.sweep import load_grid


def fake_run(root: Path, task: str, policy: str, n: int | None, seed: int, results: dict[str, int],
             episodes: int = 10, latency: float = 10.0, cpu: str = "Test CPU") -> None:
    """A complete sweep run with `results` = {checkpoint: successes} and a relative path length of 1 + seed."""
    run = root / task / policy / f"n{'all' if n is None else n}" / f"seed{seed}"
    (run / "eval").mkdir(parents=True)
    record = {"spec": {"task": task, "policy": policy, "num_demos": n, "seed": seed, "run_dir": str(run)},
              "results": {}, "wall_s": 1800.0, "machine": {"cpu": cpu, "cores": 2, "gpu": None}}
    for checkpoint, successes in results.items():
        name = f"eval/sweep-{checkpoint}-5000-{episodes}.json"
        (run / name).write_text(json.dumps({
            "successes": successes, "episodes": episodes, "reset_seed": 5000, "t_act": 6, "control_hz": None,
            "relative_to_demos": {"path_length": 1.0 + seed, "instrument_energy": 1.0 + seed},
            "machine": {"cpu": cpu, "torch_threads": 1},
            "latency_ms": {"median_ms": latency + seed, "p95_ms": 2 * latency}}))
        record["results"][checkpoint] = {"file": name}
    (run / "sweep.json").write_text(json.dumps(record))


def test_a_sweep_report_pools_seeds_ranks_policies_and_plots_data_efficiency(tmp_path: Path) -> None:
    root = tmp_path / "bench"
    for seed, (a, b) in enumerate([(9, 6), (6, 4)]):  # mpd 90 %, 60 %; dp_c 60 %, 40 %
        fake_run(root / "table", "btm", "mpd", None, seed, {"best": a, "last": a - 1})
        fake_run(root / "table", "btm", "dp_c", None, seed, {"best": b, "last": b})
    fake_run(root / "table", "btm", "beso", None, 0, {"best": 2, "last": 2})
    fake_run(root / "table", "rt", "mpd", None, 0, {"best": 10, "last": 10}, latency=20.0)
    for n, s in [(30, 3), (60, 7)]:
        fake_run(root / "data_efficiency", "btm", "mpd", n, 0, {"best": s, "last": s})
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\n<!-- results:begin -->\nold\n<!-- results:end -->\n\nafter\n")
    assert main(["report", str(root), "--readme", str(readme)]) == 0
    out = root / "report"
    text = readme.read_text()
    assert "old" not in text and text.endswith("<!-- results:end -->\n\nafter\n") and "| mpd | **75.0" in text
    # MPD 15/20 [53-89 %] against DP-C 10/20 [30-70 %]: the intervals overlap, a tie; RT has no baseline
    assert "btm: mpd ties against dp_c (+25.0 points)" in text and "rt: mpd" not in text
    assert "(bench/report/table1_best.md)" in text
    # the motion line: relative energy 1 + seed, so MPD's mean over seeds 0-1 is 1.5x, DP-C's 1.5x, BESO's 1x
    assert "btm: mpd 1.50x, the others 1.00-1.50x" in text and "rt: mpd" not in text
    rows = {(r["task"], r["policy"]): r for r in csv.DictReader((out / "table1_best.csv").open())}
    mpd = rows["btm", "mpd"]  # the nall runs only: the data-efficiency runs are not Table I's
    assert int(mpd["seeds"]) == 2 and int(mpd["successes"]) == 15 and int(mpd["episodes"]) == 20
    assert float(mpd["mean_success"]) == pytest.approx(0.75, abs=1e-4)
    assert float(mpd["std_success"]) == pytest.approx(statistics.stdev([0.9, 0.6]), abs=1e-4)
    _, low, high = success_interval(15, 20)
    assert (float(mpd["ci95_low"]), float(mpd["ci95_high"])) == pytest.approx((low, high), abs=1e-4)
    assert rows["btm", "beso"]["std_success"] == ""  # one seed: no standard deviation
    table = (out / "table1_best.md").read_text().splitlines()
    assert table[0] == "| policy | btm | rt |"
    assert [line.split(" |")[0] for line in table[2:]] == ["| mpd", "| beso", "| dp_c"]  # the registry's order
    assert "**75.0 ± 21.2**" in table[2] and "<u>50.0 ± 14.1</u>" in table[4]  # best bold, second underlined
    assert "| 20.0 [" in table[3]  # third: plain
    last = {(r["task"], r["policy"]): r for r in csv.DictReader((out / "table1_last.csv").open())}
    assert int(last["btm", "mpd"]["successes"]) == 13
    curve = list(csv.DictReader((out / "data_efficiency.csv").open()))
    assert [(r["task"], r["num_demos"], r["mean_success"]) for r in curve] == [("btm", "30", "0.3000"),
                                                                                ("btm", "60", "0.7000")]
    motion = {(r["task"], r["policy"]): r for r in csv.DictReader((out / "motion.csv").open())}
    assert float(motion["btm", "mpd"]["path_length (mm, ratio)"]) == pytest.approx(1.5)  # mean of 1 and 2
    lat = {(r["task"], r["policy"]): r for r in csv.DictReader((out / "latency.csv").open())}
    assert float(lat["rt", "mpd"]["median_ms"]) == 20.0 and float(lat["rt", "mpd"]["chunk_rate_hz"]) == 50.0
    assert float(lat["btm", "mpd"]["needed_hz"]) == pytest.approx(10 / 6)  # BTM at 10 Hz, 6 actions per chunk
    page = (out / "index.html").read_text()
    assert "8 runs on Test CPU (2 cores, GPU None); 4.0 run-hours" in page
    for png in ("data_efficiency.png", "latency.png", "motion_btm.png", "motion_rt.png"):
        assert (out / png).stat().st_size > 5_000


def test_latency_from_two_machines_is_reported_per_machine_not_pooled(tmp_path: Path) -> None:
    from mpdiff.eval.sweep_report import collect, latency_rows

    fake_run(tmp_path, "btm", "mpd", None, 0, {"last": 5}, latency=10.0, cpu="Slow CPU")
    fake_run(tmp_path, "btm", "mpd", None, 1, {"last": 5}, latency=4.0, cpu="Fast CPU")  # median 5 ms (+ seed)
    fake_run(tmp_path, "btm", "mpd", None, 2, {"last": 5}, latency=4.0, cpu="Fast CPU")  # 6 ms
    lat = {r["machine"].split(",")[0]: r for r in latency_rows(collect(tmp_path))}
    assert set(lat) == {"Slow CPU", "Fast CPU"}
    assert (lat["Slow CPU"]["runs"], lat["Slow CPU"]["median_ms"]) == (1, 10.0)
    assert (lat["Fast CPU"]["runs"], lat["Fast CPU"]["median_ms"]) == (2, 5.5)


def test_a_report_of_an_empty_or_broken_sweep_exits_2_naming_the_file(tmp_path: Path, capsys) -> None:
    fake_run(tmp_path / "s", "btm", "mpd", None, 0, {"best": 1})
    (tmp_path / "s" / "btm" / "mpd" / "nall" / "seed0" / "eval" / "sweep-best-5000-10.json").write_text("{")
    assert main(["report", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sweep.json" in err[0] and "unreadable" in err[0], err


def test_bench_grids_follow_the_papers_protocol(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    made = grids("cpu", ["btm", "rt", "oa"], ["mpd", "dp_c"], 3, {"oa": "/data/oa"}, ["btm", "rt"])
    table, data = made["table"], made["data_efficiency"]
    assert table["num_demos"] == [None] and table["seeds"] == [0, 1, 2] and table["data"] == {"oa": "/data/oa"}
    assert table["overrides"] == {"train.eval_every": 1000, "train.eval_episodes": 48}
    assert table["eval"]["episodes"] == 100 and table["eval"]["checkpoints"] == ["best", "last"]
    assert data["tasks"] == ["btm", "rt"] and data["num_demos"] == list(DATA_EFFICIENCY_DEMOS)
    assert data["record"] == {"btm": 200, "rt": 200}
    import yaml

    for name, grid in made.items():  # what bench writes, the sweep reads back
        path = tmp_path / f"{name}.yaml"
        path.write_text(yaml.safe_dump(grid, sort_keys=False))
        loaded = load_grid(path)
        assert loaded.presets == ("cpu",) and loaded.eval.episodes == 100
    monkeypatch.delenv("MPDIFF_OA_DATA", raising=False)
    with pytest.raises(InputError, match="--data oa=DIR or \\$MPDIFF_OA_DATA"):
        resolve_data(["btm", "oa"], {})


def test_bench_usage_errors_exit_2(capsys) -> None:
    assert main(["bench", "--data", "oa"]) == 2
    assert "--data: expected TASK=DIR" in capsys.readouterr().err
    assert main(["bench", "--profile", "huge"]) == 2


def test_verdicts_say_where_mpd_wins_ties_or_loses(tmp_path: Path) -> None:
    from mpdiff.eval.sweep_report import collect, table_cells, verdicts

    for task, mpd, others in [("btm", 95, {"dp_c": 60, "beso": 10}), ("rt", 40, {"dp_c": 90}),
                              ("glt", 70, {"dp_t": 75})]:
        fake_run(tmp_path, task, "mpd", None, 0, {"best": mpd}, episodes=100)
        for policy, successes in others.items():
            fake_run(tmp_path, task, policy, None, 0, {"best": successes}, episodes=100)
    said = verdicts(table_cells(collect(tmp_path), "best"), ["btm", "rt", "glt"])
    assert said == {"btm": "btm: mpd wins against dp_c (+35.0 points)",  # against the best other, not BESO
                    "rt": "rt: mpd loses against dp_c (-50.0 points)",
                    "glt": "glt: mpd ties against dp_t (-5.0 points)"}
