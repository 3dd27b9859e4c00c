"""Evaluation end to end on BTM: rollouts record what the demonstrator records, metrics on rollouts and
demonstrations come from the same code, a killed or hanging worker fails only its episode, the same seed gives
the same result, high-rate execution, the report and the quickstart."""

import json
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from envfactories import SHORT, hangs_on_second_episode, short_env
from paths import needs_oa

from mpdiff.cli import main
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.envs.record import record_demos, record_episode
from mpdiff.errors import InputError
from mpdiff.eval.evaluate import evaluate, evaluate_demos
from mpdiff.eval.measure import episode_metrics, linear_stream, relative_to, stream_metrics, summarise
from mpdiff.eval.report import write_report
from mpdiff.eval.rollout import RESET_SEED, RolloutConfig, densest, most_coherent, rollout
from mpdiff.policies.base import PolicyConfig
from mpdiff.tasks import task_view


class ReplayAgent:
    """Plays back recorded actions through the rollout loop, as an Agent would send them."""

    def __init__(self, actions: np.ndarray, spec: DatasetSpec) -> None:
        self.actions, self.spec, self.calls = actions, spec, 0
        self.policy = type("P", (), {"config": PolicyConfig(obs_dim=1, action_dim=4, t_obs=2, t_pred=5, t_act=5)})()
        self.t_obs, self.device = 2, torch.device("cpu")

    def act_batch(self, histories: list, dt_out: float | None = None, generator: object = None) -> np.ndarray:
        start = 5 * self.calls
        self.calls += 1
        chunk = self.actions[start:start + 5]
        chunk = np.concatenate([chunk, np.repeat(chunk[-1:], 5 - len(chunk), axis=0)]) if len(chunk) < 5 else chunk
        return np.stack([chunk] * len(histories))


# The tests that read `run` stay on one pytest-xdist worker, so that it trains once.
shares_run = pytest.mark.xdist_group("eval-run")


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny MPD run trained briefly on 4 scripted BTM demonstrations."""
    root = tmp_path_factory.mktemp("eval")
    record_demos("btm", 4, root / "data", seed=0, workers=1, progress=False)
    code = main(["train", "--data", str(root / "data"), "--policy", "mpd", "--preset", "tiny", "--steps", "20",
                 "--out", str(root / "run"), "--no-progress", "--device", "cpu"])
    assert code == 0
    return root / "run"


def test_a_rollout_records_exactly_what_the_demonstrator_records() -> None:
    # The expert's episode from reset seed 1000, replayed through the workers as episode 0 (seed 1000), gives
    # the same rows, so rollouts and demonstrations are measured identically: every ratio is exactly 1. (Recorded
    # without the settle steps that `mpdiff demos` adds after the environment's episode has ended.)
    demo, summary = record_episode("btm", RESET_SEED, settle=0)
    assert summary["success"]
    spec = DatasetSpec(dt=0.1, obs_keys=("left_pd_state", "right_pd_state"), action_key="action")
    episodes = rollout(ReplayAgent(demo["action"], spec), RolloutConfig(task="btm", episodes=1, workers=1),
                       progress=False)
    ep = episodes[0]
    assert ep.success and ep.failure is None and ep.steps == summary["steps"]
    arrays = ep.arrays()
    for key in ("left_pd_state", "right_pd_state", "left_tip", "right_tip", "marker_positions", "action",
                "tissue_velocities"):
        np.testing.assert_array_equal(arrays[key], demo[key], err_msg=key)
    view = task_view("btm")
    mine, theirs = episode_metrics(arrays, view, 5), episode_metrics(demo, view, 5)
    assert mine == theirs
    ratios = relative_to(summarise([mine]), summarise([theirs]))
    assert all(r == 1.0 for k, r in ratios.items() if not k.startswith("hr_")), ratios


def test_most_coherent_weighs_the_overlap_by_its_decay() -> None:
    rng = np.random.default_rng(0)
    previous = rng.normal(size=(6, 2))  # planned 2 steps ago: its rows 2..5 are the candidates' rows 0..3
    candidates = rng.normal(size=(5, 6, 2))
    candidates[3, :4] = previous[2:]  # continues the previous plan exactly
    assert most_coherent(candidates, previous, 2, 0.5) == 3

    def brute(cands: np.ndarray, decay: float) -> int:  # the distance written out step by step
        dists = []
        for c in cands:
            w = [decay**k for k in range(4)]
            dists.append(sum(wk * np.sqrt(((c[k] - previous[2 + k]) ** 2).sum()) for k, wk in enumerate(w)) / sum(w))
        return int(np.argmin(dists))

    # A agrees at the first overlapping step and drifts after it, B is off at the first and agrees after it
    a, b = previous[2:].copy(), previous[2:].copy()
    a[1:] += [1.0, 0.0]
    b[0] += [0.6, 0.0]
    pair = np.stack([np.concatenate([a, np.zeros((2, 2))]), np.concatenate([b, np.zeros((2, 2))])])
    for decay, expected in ((0.1, 0), (0.5, 1), (1.0, 1)):
        assert most_coherent(pair, previous, 2, decay) == brute(pair, decay) == expected, decay
    for _ in range(20):
        cands = rng.normal(size=(7, 6, 2))
        assert most_coherent(cands, previous, 2, 0.7) == brute(cands, 0.7)


class CandidatesAgent:
    """Draws, for every history, constant chunks of random values, one per copy of the history in the batch; the
    rollout with coherence N must execute the copy nearest to the previously executed one."""

    def __init__(self, spec: DatasetSpec) -> None:
        self.spec, self.rng, self.drawn = spec, np.random.default_rng(0), []
        self.policy = type("P", (), {"config": PolicyConfig(obs_dim=1, action_dim=4, t_obs=2, t_pred=5, t_act=3)})()
        self.t_obs, self.device = 2, torch.device("cpu")
        self.normalizer = Normalizer("minmax", {"action": np.zeros(4)}, {"action": np.full(4, 0.1)})

    def act_batch(self, histories: list, dt_out: float | None = None, generator: object = None) -> np.ndarray:
        values = self.rng.uniform(-0.05, 0.05, size=(len(histories), 1, 4))
        self.drawn.append(values[:, 0])
        return np.repeat(values, 5, axis=1)


def _candidates_rollout(**selection: int) -> tuple[CandidatesAgent, np.ndarray]:
    """One short BTM episode of a CandidatesAgent with `selection` (coherence=N or densest=N): the agent and the
    executed action of each plan (each executes 3 constant actions)."""
    spec = DatasetSpec(dt=0.1, obs_keys=("left_pd_state", "right_pd_state"), action_key="action")
    agent = CandidatesAgent(spec)
    ep = rollout(agent, RolloutConfig(task="btm", episodes=1, workers=1, **selection), progress=False,
                 make_env=short_env)[0]
    return agent, ep.arrays()["action"][::3]


def test_a_rollout_with_coherence_executes_the_chunk_nearest_to_its_previous_plan() -> None:
    agent, executed = _candidates_rollout(coherence=4)
    assert len(agent.drawn) == len(executed) == 10 and all(d.shape == (4, 4) for d in agent.drawn)
    np.testing.assert_array_equal(executed[0], agent.drawn[0][0])  # the first plan of an episode: its first draw
    for prev, drawn, chosen in zip(executed[:-1], agent.drawn[1:], executed[1:], strict=True):
        nearest = drawn[np.argmin(np.linalg.norm(drawn - prev, axis=1))]
        np.testing.assert_array_equal(chosen, nearest)
    plain, _ = _candidates_rollout()
    assert all(d.shape == (1, 4) for d in plain.drawn)
    for bad in ({"coherence": 0}, {"coherence": 2, "controller": True}, {"coherence": 2, "coherence_decay": 0.0}):
        with pytest.raises(InputError, match="--coherence"):
            RolloutConfig(task="btm", **bad)
    with pytest.raises(InputError, match="leaves no overlap"):
        rollout(agent, RolloutConfig(task="btm", episodes=1, workers=1, coherence=2, t_act=5), progress=False)


def _densest_brute(cands: np.ndarray) -> int:
    """densest written out: for each candidate the distances to the others, sorted, the m-th smallest."""
    m, scores = max(1, len(cands) // 4), []
    for i, c in enumerate(cands):
        others = sorted(float(np.sqrt(((c - o) ** 2).sum())) for j, o in enumerate(cands) if j != i)
        scores.append(others[m - 1])
    return int(np.argmin(scores))


def test_densest_executes_a_draw_of_a_way_not_one_between_two() -> None:
    rng = np.random.default_rng(0)
    left, right = np.full((5, 2), -1.0), np.full((5, 2), 1.0)
    ways = [left + 0.05 * rng.normal(size=(5, 2)) for _ in range(3)] + [right + 0.05 * rng.normal(size=(5, 2))
                                                                        for _ in range(3)]
    between, outlier = np.zeros((5, 2)), np.full((5, 2), 4.0)
    for order in (rng.permutation(8) for _ in range(5)):
        cands = np.stack(ways + [between, outlier])[order]
        chosen = densest(cands)
        assert order[chosen] < 6 and chosen == _densest_brute(cands)  # one of a way's draws, never the 6 or 7
    assert densest(np.stack([between])) == 0 and densest(np.stack([between, outlier])) in (0, 1)
    for _ in range(20):
        cands = rng.normal(size=(int(rng.integers(2, 17)), 6, 2))
        assert densest(cands) == _densest_brute(cands)


def test_a_rollout_with_densest_executes_the_densest_of_its_draws() -> None:
    agent, executed = _candidates_rollout(densest=8)
    assert len(agent.drawn) == len(executed) == 10 and all(d.shape == (8, 4) for d in agent.drawn)
    for drawn, chosen in zip(agent.drawn, executed, strict=True):
        np.testing.assert_array_equal(chosen, drawn[_densest_brute(drawn[:, None])])
    for bad in ({"densest": 0}, {"densest": 2, "controller": True}, {"densest": 2, "coherence": 2}):
        with pytest.raises(InputError, match="--densest"):
            RolloutConfig(task="btm", **bad)


def _shrunk(src: Path, dst: Path, positions: tuple[str, ...], velocities: tuple[str, ...] = ()) -> Path:
    """A copy of the demonstrations in `src` whose motion is half as large: each position key moved halfway back
    to the demonstration's first row of `positions[0]`, each velocity key halved. Every motion metric of the copy
    is then exactly half the original's (they are all homogeneous of degree 1 in the motion), the length alike."""
    for folder in sorted(p for p in src.iterdir() if p.is_dir()):
        (dst / folder.name).mkdir(parents=True)
        arrays = {f.stem: np.load(f)["arr_0"] for f in folder.glob("*.npz")}
        for key in positions:
            origin = arrays[key][:1] if key != "action" else arrays[positions[0]][:1]
            arrays[key] = origin + 0.5 * (arrays[key] - origin)
        for key in velocities:
            arrays[key] = 0.5 * arrays[key]
        for key, value in arrays.items():
            np.savez(dst / folder.name / f"{key}.npz", value)
    return dst


def test_demonstrations_against_a_reference_half_as_large_give_ratios_of_two(tmp_path: Path) -> None:
    record_demos("btm", 2, tmp_path / "d", seed=3, workers=1, progress=False)
    ref = _shrunk(tmp_path / "d", tmp_path / "ref", ("left_pd_state", "right_pd_state", "left_tip", "right_tip"),
                  ("tissue_velocities",))
    result = evaluate_demos(tmp_path / "d", "btm", ref, t_act=5, control_hz=50)
    assert result["demos"] == 2
    ratios = {k: v for k, v in result["relative_to_reference"].items() if v is not None}
    assert ratios.pop("episode_length") == 1.0 and len(ratios) == 12  # path, 4 motion, tissue, join, 5 hr_*
    assert all(v == pytest.approx(2.0, rel=1e-9) for v in ratios.values()), ratios
    assert result["metrics"]["tissue_acceleration"] > 0 and result["metrics"]["hr_true_jerk"] > 0


def test_linear_stream_and_its_metrics() -> None:
    view = task_view("btm")
    states = np.linspace(view.low, view.high, 4)  # constant velocity: no acceleration anywhere
    stream = linear_stream(states, 5)
    assert stream.shape == (16, 4)
    np.testing.assert_allclose(stream[::5], states)
    m = stream_metrics(stream, view, 50.0, join_every=5)
    # from rest (the state before the first step repeated) to a constant velocity: one acceleration at sample 1,
    # of |step| / dt^2 with a normalised step of 2 / 15 per DoF, then none; no velocity jump at the joins
    assert m["hr_instrument_energy"] == pytest.approx(np.sqrt(4 * (2 / 15) ** 2) / 0.02**2)
    assert m["hr_chunk_join_velocity_jump"] < 1e-9
    # the path length of a straight tool-tip path is its length
    ep = {"left_pd_state": states[:, :2], "right_pd_state": states[:, 2:],
          "left_tip": np.array([[0.0, 0, 0], [3, 4, 0], [6, 8, 0], [9, 12, 0]]), "right_tip": np.zeros((4, 3))}
    assert episode_metrics(ep, view)["path_length"] == pytest.approx(15.0)


@shares_run
def test_same_seed_same_result_and_high_rate_metrics(run: Path, tmp_path: Path) -> None:
    cfg = RolloutConfig(task="btm", episodes=2, workers=2, seed=5, control_hz=50)
    a = evaluate(run, cfg, tmp_path / "a.json", checkpoint="last", progress=False, latency_calls=5,
                 make_env=short_env)
    b = evaluate(run, cfg, tmp_path / "b.json", checkpoint="last", progress=False, latency_calls=5,
                 make_env=short_env)
    for key in ("metrics", "success_rate", "relative_to_demos", "failed_episodes"):
        assert a[key] == b[key], key
    assert (tmp_path / "a.episodes.jsonl").read_text() == (tmp_path / "b.episodes.jsonl").read_text()
    other = evaluate(run, RolloutConfig(task="btm", episodes=2, workers=2, seed=6, control_hz=50), tmp_path / "c.json",
                     checkpoint="last", progress=False, latency_calls=5, make_env=short_env)
    assert other["metrics"] != a["metrics"]  # the seed matters
    assert a["episodes"] == 2 and a["metrics"]["episode_length"] == SHORT
    assert a["metrics"]["hr_true_jerk"] > 0 and a["relative_to_demos"]["hr_true_jerk"] > 0
    assert a["demos"]["used"] == 3 and a["training_steps"] == 20 and a["latency_ms"]["calls"] == 5
    saved = json.loads((tmp_path / "a.json").read_text())
    assert saved["task"] == "btm" and saved["policy"] == "mpd" and saved["machine"]["cores"] >= 1
    assert set(np.load(tmp_path / "a.paths.npz").files) >= {"ep_0000", "ep_0001", "demo_0000"}


@shares_run
def test_a_killed_worker_fails_only_its_episode(run: Path, tmp_path: Path) -> None:
    killed = []

    def kill_once(workers: list) -> None:
        if not killed:
            killed.append(workers[1].process.pid)
            os.kill(workers[1].process.pid, signal.SIGKILL)

    result = evaluate(run, RolloutConfig(task="btm", episodes=4, workers=2), tmp_path / "k.json", checkpoint="last",
                      progress=False, latency_calls=5, make_env=short_env, on_chunk=kill_once)
    assert result["episodes"] == 4
    assert [f["index"] for f in result["failed_episodes"]] == [1]
    assert "worker crashed" in result["failed_episodes"][0]["reason"]
    lines = [json.loads(x) for x in (tmp_path / "k.episodes.jsonl").read_text().splitlines()]
    assert [e["index"] for e in lines] == [0, 1, 2, 3]
    assert lines[1]["success"] is False and lines[1]["failure"]
    assert all(e["steps"] == SHORT for i, e in enumerate(lines) if i != 1)  # the restarted worker ran on


@shares_run
def test_a_hanging_worker_times_out_and_is_replaced(run: Path, tmp_path: Path) -> None:
    start = time.perf_counter()
    result = evaluate(run, RolloutConfig(task="btm", episodes=3, workers=2, timeout_s=4), tmp_path / "h.json",
                      checkpoint="last", progress=False, latency_calls=5, make_env=hangs_on_second_episode)
    assert time.perf_counter() - start < 90
    assert [f["index"] for f in result["failed_episodes"]] == [1]
    assert "timed out" in result["failed_episodes"][0]["reason"]


@pytest.mark.long
@shares_run
def test_eval_cli_videos_and_report_in_a_browser(run: Path, tmp_path: Path) -> None:
    out = tmp_path / "r" / "btm.json"
    shutil.copytree(run, tmp_path / "run")
    run = tmp_path / "run"
    code = main(["eval", str(run), "--task", "btm", "--episodes", "2", "--workers", "2", "--video", "1",
                 "--checkpoint", "last", "--reset-seed", "7000", "--no-progress"])
    assert code == 0
    result = json.loads((run / "eval" / "btm.json").read_text())
    episodes = [json.loads(line) for line in (run / "eval" / "btm.episodes.jsonl").read_text().splitlines()]
    assert result["reset_seed"] == 7000 and [e["seed"] for e in episodes] == [7000, 7001]
    videos = sorted((run / "eval" / "btm.videos").glob("*.mp4"))
    assert result["episodes"] == 2 and len(videos) == 1 and videos[0].stat().st_size > 10_000
    page = write_report(run)
    text = page.read_text()
    assert "<table>" in text and "relative.png" in text and "paths_0.png" in text and "threshold.png" in text
    # videos copied beside the page, every link relative to it; units, the checkpoint and the rate named
    assert "src='videos/0_" in text and "src='/" not in text and "src='../" not in text
    assert (page.parent / "videos").is_dir() and any((page.parent / "videos").glob("*.mp4"))
    assert "path length (mm)" in text and "training demos" in text and "Checkpoint <code>" in text
    assert "executed at the task's control rate; 2 workers" in text
    for png in ("relative.png", "paths_0.png", "threshold.png", "loss.png"):
        assert (page.parent / png).stat().st_size > 10_000
    assert main(["eval", str(run), "--task", "btm", "--control-hz", "33", "--out", str(out)]) == 2
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium here to screenshot the report")
    shot = tmp_path / "shot.png"
    subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'chrome'}", "--window-size=1280,2000", f"--screenshot={shot}",
                    page.as_uri()], check=True, capture_output=True, timeout=120)
    import matplotlib.image

    pixels = matplotlib.image.imread(shot)
    assert pixels.shape[:2] == (2000, 1280) and pixels.std() > 0.05  # a page with content, not a blank one


@pytest.mark.long
def test_quickstart_smoke(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    # The README's first command with a tiny budget; `mpdiff quickstart` itself is measured in the notes.
    assert main(["quickstart", "--out", str(tmp_path), "--demos", "3", "--steps", "10", "--preset", "tiny",
                 "--episodes", "2", "--device", "cpu"]) == 0
    assert re.search(r"success [012]/2", capsys.readouterr().out)
    assert (tmp_path / "run-btm-mpd" / "report" / "index.html").exists()


@shares_run
def test_eval_samples_with_other_sampler_steps_and_records_them(run: Path, tmp_path: Path) -> None:
    import mpdiff

    agent = mpdiff.load(run, "last", sampler_steps=7)
    levels, _ = agent.policy.diffusion.levels(torch.float64)
    assert agent.policy.config.diffusion.num_steps == 7 and len(levels) == 7, levels
    with pytest.raises(mpdiff.InputError, match=r"sampler steps 0 for .*: diffusion.num_steps must be >= 1"):
        mpdiff.load(run, "last", sampler_steps=0)
    own = json.loads((run / "config.json").read_text())["policy"]["diffusion"]["num_steps"]
    for extra, steps in (["--sampler-steps", "2"], 2), ([], own):
        out = tmp_path / f"btm{steps}.json"
        assert main(["eval", str(run), "--task", "btm", "--episodes", "1", "--workers", "1", "--checkpoint", "last",
                     *extra, "--latency-calls", "2", "--out", str(out), "--no-progress"]) == 0
        result = json.loads(out.read_text())
        assert (result["sampler_steps"], result["sampler_steps_override"]) == (steps, bool(extra)), result


@shares_run
def test_bad_eval_inputs_exit_2_with_one_line(run: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from paths import OA

    cases = [["eval", str(tmp_path / "none"), "--task", "btm"],
             ["eval", str(run), "--task", "btm", "--out", str(tmp_path / "result.txt")],
             ["eval", str(run), "--task", "btm", "--episodes", "0"],
             ["eval", str(run), "--task", "oa"],  # trained at 10 Hz, the task steps at 30 Hz
             ["report", str(tmp_path / "none")],
             ["eval-demos", str(OA), "--task", "btm"],  # the OA demonstrations lack BTM's keys
             ["eval-demos", str(OA), "--task", "oa", "--control-hz", "100"]]  # not a multiple of 30 Hz
    for argv in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("mpdiff: error:"), (argv, err)
    # a BTM run on RT (both at 10 Hz): RT does not observe what the policy reads
    assert main(["eval", str(run), "--task", "rt", "--episodes", "1", "--workers", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "task rt does not observe left_pd_state" in err[0], err
    assert not (run / "eval").exists()


@needs_oa
def test_the_human_demonstrations_measured_against_themselves(tmp_path: Path) -> None:
    from paths import OA

    ref = _shrunk(OA, tmp_path / "ref", ("agent_pos", "action"))  # shrunk towards the start: inside the workspace
    assert main(["eval-demos", str(OA), "--task", "oa", "--t-act", "12", "--relative-to", str(ref), "--out",
                 str(tmp_path / "oa.json")]) == 0
    result = json.loads((tmp_path / "oa.json").read_text())
    assert result["demos"] == 74
    ratios = {k: v for k, v in result["relative_to_reference"].items() if v is not None}
    assert ratios.pop("episode_length") == 1.0 and len(ratios) == 6  # no tissue metric on oa
    assert ratios.pop("path_length") == pytest.approx(2.0, rel=1e-6)  # float32 data
    # the commanded state is the action clipped to the workspace, which some human actions leave and their
    # shrunk copies less so: the motion ratios are 2 to within 0.4 % (measured 2.001-2.0035)
    assert all(v == pytest.approx(2.0, rel=4e-3) for v in ratios.values()), ratios


def test_an_older_runs_relative_data_path_is_found_from_another_folder(tmp_path: Path, monkeypatch) -> None:
    # quickstart runs recorded `quickstart/data-btm`, relative to the folder they were started in
    from mpdiff.eval.evaluate import run_data

    (tmp_path / "quickstart" / "data-btm").mkdir(parents=True)
    run = tmp_path / "quickstart" / "run-btm-mpd"
    run.mkdir()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    found, tried = run_data(run, "quickstart/data-btm")
    assert found == tmp_path / "quickstart" / "data-btm" and tried[0] == "quickstart/data-btm"
    missing, tried = run_data(run, "gone/data")
    assert missing == Path("gone/data") and str(run / "gone/data") in tried and len(tried) > 3


@shares_run
def test_eval_does_not_replace_an_earlier_result_without_force(run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "r.json"
    argv = ["eval", str(run), "--task", "btm", "--episodes", "1", "--workers", "1", "--no-progress", "--out", str(out)]
    assert main(argv) == 0
    first = out.read_bytes()
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "--force" in err[0], err
    assert out.read_bytes() == first
    assert main([*argv, "--force"]) == 0
