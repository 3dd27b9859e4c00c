"""Training end to end on the authors' obstacle-avoidance demonstrations: the run directory, the agent in raw
units, exact resume after SIGKILL, data-parallel training with two processes, and choosing `best` by closed-loop
success."""

import functools
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from paths import OA, needs_oa

import mpdiff
from mpdiff.cli import main
from mpdiff.data.demos import load_demo
from mpdiff.eval.select import selection_score
from mpdiff.train import ema_decay, lr_factor, resolve_config, train

TRAIN = [sys.executable, "-m", "mpdiff.cli", "train", "--data", str(OA), "--task", "oa", "--num-demos", "8",
         "--preset", "tiny", "--no-progress"]


def records(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r.get("kind") == kind]


def test_schedules_match_the_reference() -> None:
    # reference-mpd.md §3.3: EMA decay 0.9944 at 1k steps, 0.999 from about 10k; cosine with linear warm-up
    assert ema_decay(0, 0.999, 0.75) == 0.0
    assert abs(ema_decay(1000, 0.9999, 0.75) - 0.9944) < 1e-4
    assert ema_decay(20000, 0.999, 0.75) == 0.999
    assert lr_factor(0, 500, 10_000) == 0 and lr_factor(250, 500, 10_000) == 0.5
    assert lr_factor(500, 500, 10_000) == 1 and abs(lr_factor(5250, 500, 10_000) - 0.5) < 1e-12
    assert lr_factor(10_000, 500, 10_000) == 0


# The tests that read `run` stay on one pytest-xdist worker, so that it trains once.
shares_run = pytest.mark.xdist_group("train-run")


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "oa-mpd"
    assert main([*TRAIN[3:], "--policy", "mpd", "--steps", "200", "--out", str(out)]) == 0
    return out


@pytest.mark.long
@shares_run
@needs_oa
def test_run_directory_holds_config_metrics_plot_and_checkpoints(run: Path) -> None:
    for name in ("config.json", "normalizer.json", "metrics.jsonl", "loss.png"):
        assert (run / name).stat().st_size > 0
    for ckpt in ("last", "best"):
        for name in ("weights.safetensors", "training.safetensors", "state.json"):
            assert (run / "checkpoints" / ckpt / name).exists()
    train = records(run, "train")
    assert train[-1]["step"] == 200 and train[-1]["loss"] < 0.5 * train[0]["loss"]
    val = records(run, "val")
    assert [r["step"] for r in val] == [100, 200] and all(np.isfinite(r["loss"]) for r in val)
    config = json.loads((run / "config.json").read_text())
    assert config["policy"]["prodmp"]["num_basis"] == 12 and abs(config["policy"]["dt"] - 1 / 30) < 1e-12


@shares_run
@needs_oa
def test_loaded_agent_acts_in_raw_units_within_the_demonstrations(run: Path) -> None:
    agent = mpdiff.load(run)
    demo = load_demo(OA / "trajectroy_00")
    window = {k: v[20:23] for k, v in demo.arrays.items()}  # t_obs = 3 rows cut from a demonstration
    chunk = agent.act(window, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (12, 2)
    lo, hi = demo.arrays["action"].min(0), demo.arrays["action"].max(0)
    span = hi - lo
    assert np.all(chunk > lo - 0.2 * span) and np.all(chunk < hi + 0.2 * span)
    # the chunk continues from the previous commanded action (row 21): the first step is a small move
    assert np.linalg.norm(chunk[0] - window["action"][1]) < 0.05  # metres; the arm moves < 1 cm per step here


@pytest.mark.long
@needs_oa
def test_sigkill_then_resume_reproduces_the_uninterrupted_losses(tmp_path: Path) -> None:
    args = ["--policy", "mpd", "--steps", "160", "--checkpoint-every", "25", "--train.log_every=7",
            "--train.val_every=50"]
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    proc = subprocess.Popen([*TRAIN, *args, "--out", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline:  # kill once it is past a checkpoint and between two others
        done = records(killed, "train")[-1]["step"] if (killed / "metrics.jsonl").exists() and \
            records(killed, "train") else 0
        if done >= 70:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    last = json.loads((killed / "checkpoints" / "last" / "state.json").read_text())["step"]
    assert 50 <= last < 160, last
    resumed = subprocess.run([*TRAIN[:4], "--resume", str(killed), "--no-progress"], capture_output=True,
                             text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert main([*TRAIN[3:], *args, "--out", str(straight)]) == 0  # in this process: one start-up less
    keys = ("step", "loss", "grad_norm", "grad_norm_max")
    a = [tuple(r[k] for k in keys) for r in records(straight, "train")]
    b = [tuple(r[k] for k in keys) for r in records(killed, "train")]
    assert a == b  # bit for bit: same batches, noise, dropout and optimiser state
    assert all(r[3] > 0 and r[2] <= r[3] * (1 + 1e-9) for r in a)  # a window's mean norm is at most its largest
    assert [r["loss"] for r in records(straight, "val")] == [r["loss"] for r in records(killed, "val")]


@needs_oa
def test_a_run_from_before_the_camera_settings_resumes(tmp_path: Path) -> None:
    """Runs trained before the policies had an `images` section (issue 20) keep resuming: their config.json
    lacks it, and the defaults fill it in."""
    out = tmp_path / "old"
    assert main([*TRAIN[3:], "--policy", "mpd", "--steps", "30", "--checkpoint-every", "10", "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    del config["policy"]["images"]
    config["train"]["steps"] = 40
    (out / "config.json").write_text(json.dumps(config))
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    assert records(out, "train")[-1]["step"] == 40


@pytest.mark.long
@needs_oa
def test_two_process_data_parallel_training(tmp_path: Path) -> None:
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "mpdiff.cli", *TRAIN[3:], "--policy", "mpd", "--steps", "20", "--out", str(out), "--device", "cpu"],
        capture_output=True, text=True, timeout=600, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    final = records(out, "final")
    assert final and final[0]["replicas_in_sync"] and final[0]["world_size"] == 2
    assert records(out, "train")[-1]["step"] == 20
    mpdiff.load(out)  # rank 0 wrote a complete run


@needs_oa
def test_an_eval_hook_chooses_the_best_checkpoint_instead_of_the_validation_loss(tmp_path: Path) -> None:
    cfg, demos = resolve_config(str(OA), "mpd", "tiny", "oa", 8, {"train.eval_every": 50, "train.val_every": 25},
                                steps=150)
    scores = {50: 0.2, 100: 0.7, 150: 0.4}  # the middle evaluation is the best; validation would pick the end
    calls = []

    def hook(policy, normalizer, step: int) -> dict:  # noqa: ANN001
        calls.append(step)
        return {"score": scores[step], "successes": step}

    result = train(cfg, tmp_path / "run", demos=demos, eval_hook=hook, progress=False)
    assert calls == [50, 100, 150]
    assert result["best"] == {"score": 0.7, "step": 100}
    assert json.loads((tmp_path / "run" / "checkpoints" / "best" / "state.json").read_text())["step"] == 100
    assert [r["successes"] for r in records(tmp_path / "run", "eval")] == [50, 100, 150]
    assert len(records(tmp_path / "run", "val")) == 6  # validation still runs and is logged


@needs_oa
def test_a_tie_in_the_selection_score_goes_to_the_later_checkpoint(tmp_path: Path) -> None:
    # as the authors' loop: once 48/48 is reached at every evaluation, `best` must be the longest-trained one
    cfg, demos = resolve_config(str(OA), "mpd", "tiny", "oa", 8, {"train.eval_every": 50, "train.val_every": 0},
                                steps=150)
    scores = {50: 0.5, 100: 1.0, 150: 1.0}
    result = train(cfg, tmp_path / "run", demos=demos, eval_hook=lambda p, n, step: {"score": scores[step]},
                   progress=False)
    assert result["best"] == {"score": 1.0, "step": 150}
    assert json.loads((tmp_path / "run" / "checkpoints" / "best" / "state.json").read_text())["step"] == 150


def test_the_selection_score_needs_success_and_modes() -> None:
    # measured selection rollouts: 48/48 in one mode (seed 1, all demonstrations, step 8000) must lose to 38/48
    # at entropy 0.78 (the same run's step 16000); above 0.7 more successes win (seed 0: 46/48 at 0.77, step
    # 19000, against 43/48 at 0.83, step 17000), and equal success goes to the higher entropy
    score = functools.partial(selection_score, min_entropy=0.7)  # the default of train.eval_min_entropy
    assert score(48, 48, 0.0) == 0.0 < score(38, 48, 0.78)
    assert score(46, 48, 0.77) > score(43, 48, 0.83) > score(43, 48, 0.76)
    assert score(24, 48, 0.35) == pytest.approx(0.5 * 0.35 / 0.7 + 0.00035)
    assert selection_score(43, 48, 0.83, 1.0) > selection_score(46, 48, 0.77, 1.0)  # the product
    assert score(12, 48, None) == 0.25  # no modes (BTM, RT): the success rate


@pytest.mark.long
@needs_oa
def test_train_with_a_task_selects_by_closed_loop_success(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    assert main([*TRAIN[3:], "--policy", "mpd", "--steps", "100", "--train.eval_every=100",
                 "--train.eval_episodes=2", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    (ev,) = records(out, "eval")
    assert ev["step"] == 100 and ev["episodes"] == 2 and ev["successes"] in (0, 1, 2)
    assert ev["score"] == pytest.approx(ev["successes"] / 2 * min(1, ev["mode_entropy"] / 0.7)
                                        + 1e-3 * ev["mode_entropy"])
    assert 0 <= ev["mode_entropy"] <= 1 and ev["wall_s"] > 0
    assert f"best = step 100, {ev['successes']}/2 successes, mode entropy {ev['mode_entropy']:.2f}" in stdout
    assert json.loads((out / "checkpoints" / "best" / "state.json").read_text())["best"]["step"] == 100


def test_selection_rollouts_reset_on_seeds_that_evaluation_does_not_use(monkeypatch: pytest.MonkeyPatch) -> None:
    # `best` must be chosen on other episodes than `mpdiff eval` measures (reset seeds 1000 + i by default) and
    # than the demonstrations were recorded on (0, 1, ...).
    import mpdiff
    import mpdiff.eval.select as select
    from mpdiff.data.spec import DatasetSpec
    from mpdiff.eval.rollout import RESET_SEED

    seen = []

    def fake_rollout(agent, cfg, progress):  # noqa: ANN001, ANN202
        seen.append(cfg)
        return []

    monkeypatch.setattr(select, "rollout", fake_rollout)
    hook = select.rollout_hook("btm", DatasetSpec(dt=0.1, obs_keys=("x",), action_key="a"), episodes=48, workers=1,
                               seed=3, min_entropy=0.7)
    policy = mpdiff.make_policy("mpd", 2, 2, preset="tiny")
    hook(policy, None, 100)  # the fake rollout never uses the agent's normaliser
    (cfg,) = seen
    assert cfg.reset_seed == select.SELECT_RESET_SEED and cfg.seed == select.SELECT_SEED + 3
    selection = range(cfg.reset_seed, cfg.reset_seed + cfg.episodes)
    assert not set(selection) & set(range(RESET_SEED, RESET_SEED + 10_000)) and min(selection) > 10_000


@needs_oa
def test_obs_noise_shifts_each_windows_history_by_one_offset(tmp_path: Path) -> None:
    # train.obs_noise: a random offset per window on the normalised observations, the same on all t_obs steps, so
    # the history's differences (its velocities) stay exact; the actions and the ProDMP start are untouched.
    from mpdiff.train import Trainer

    batches = {}
    for noise in (0.0, 0.05):
        cfg, demos = resolve_config(str(OA), "mpd", "tiny", task="oa", num_demos=4,
                                    overrides={"train.obs_noise": noise})
        trainer = Trainer(cfg, tmp_path / str(noise), demos=demos, device=torch.device("cpu"), eval_hook=None)
        batches[noise] = trainer.next_batch()
    clean, noisy = batches[0.0], batches[0.05]
    shift = noisy["obs"] - clean["obs"]  # (B, t_obs, O)
    torch.testing.assert_close(shift, shift[:, :1].expand_as(shift))
    assert 0.02 < float(shift[:, 0].std()) < 0.08
    for key in ("action", "init_pos", "init_vel"):
        torch.testing.assert_close(noisy[key], clean[key], rtol=0, atol=0)


@needs_oa
@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t", "dp_c"])
def test_bf16_precision_autocasts_the_networks_in_training_only(tmp_path: Path, name: str) -> None:
    # train.precision "bf16": the networks' products run in bf16 in training mode, so the loss moves by rounding
    # only; the weights, their gradients and everything in eval mode (validation, selection, predict) stay fp32.
    from mpdiff.train import Trainer

    cfg, demos = resolve_config(str(OA), name, "tiny", task="oa", num_demos=4, overrides={"train.precision": "bf16"})
    trainer = Trainer(cfg, tmp_path / "run", demos=demos, device=torch.device("cpu"), eval_hook=None)
    policy, batch = trainer.policy, trainer.next_batch()
    assert policy.train_dtype == torch.bfloat16

    def loss(dtype: torch.dtype, training: bool) -> torch.Tensor:
        policy.train_dtype = dtype
        policy.train(training)
        torch.manual_seed(0)  # the same dropout masks, should the preset have dropout
        return policy.compute_loss(batch, generator=torch.Generator().manual_seed(3)).detach()

    fp32, bf16 = loss(torch.float32, True), loss(torch.bfloat16, True)
    assert bf16.dtype == torch.float32 and float(bf16) != float(fp32)
    assert abs(float(bf16) / float(fp32) - 1) < 0.05
    assert float(loss(torch.bfloat16, False)) == float(loss(torch.float32, False))
    policy.train()
    trainer.optimise(batch)
    assert all(p.dtype == torch.float32 and p.grad.dtype == torch.float32
               for p in policy.parameters() if p.grad is not None)
    with pytest.raises(ValueError, match="train.precision"):
        resolve_config(str(OA), name, "tiny", task="oa", num_demos=4, overrides={"train.precision": "fp16"})
