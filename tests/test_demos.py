"""Scripted demonstrations: the experts succeed, `mpdiff demos` writes what `mpdiff info`, `train` and `eval` read."""

import json

import numpy as np
import pytest
from envfactories import SHORT, short_env

from mpdiff.cli import main
from mpdiff.envs.btm import TARGET_RADIUS_MM, BimanualTissueManipulationEnv
from mpdiff.envs.experts.btm import V_MAX, BTMExpert
from mpdiff.envs.record import record_episode
from mpdiff.envs.rt import rope_passed
from mpdiff.eval.evaluate import evaluate
from mpdiff.eval.rollout import RolloutConfig
from mpdiff.tasks import TASKS


def test_expert_succeeds_within_human_velocity_limits() -> None:
    env = BimanualTissueManipulationEnv()
    for seed in range(5):  # the 50-episode rate is in benchmarks/experts.py
        obs, _ = env.reset(seed=seed)
        expert = BTMExpert(env, np.random.default_rng(seed))
        states = [np.concatenate([obs["left_pd_state"], obs["right_pd_state"]])]
        for _ in range(150):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            states.append(np.concatenate([obs["left_pd_state"], obs["right_pd_state"]]))
            if terminated or truncated:
                break
        assert info["is_success"], f"seed {seed}: {info['distances_mm']}"
        speed = np.abs(np.diff(states, axis=0)) / 0.1
        assert speed.max() <= V_MAX + 1e-9  # deg/s and mm/s


def test_demos_command_writes_a_dataset_that_info_and_train_accept(tmp_path, capsys) -> None:
    out = tmp_path / "btm"
    assert main(["demos", "--task", "btm", "--num", "2", "--out", str(out), "--no-progress"]) == 0
    assert "2 demonstrations" in capsys.readouterr().out
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(folders) == 2 and (out / "dataset.yaml").exists()
    action = np.load(folders[0] / "action.npz")["arr_0"]
    state = np.load(folders[0] / "left_pd_state.npz")["arr_0"]
    # the action commanded at step k is the commanded state observed at step k + 1
    np.testing.assert_allclose(action[:-1, :2], state[1:])
    velocities = np.load(folders[0] / "tissue_velocities.npz")["arr_0"]
    assert velocities.ndim == 3 and velocities.shape[0] == len(action) and velocities.shape[2] == 3
    assert main(["info", str(out)]) == 0
    assert "2 demonstrations" in capsys.readouterr().out
    run = tmp_path / "run"
    assert main(["train", "--data", str(out), "--policy", "mpd", "--preset", "tiny", "--steps", "3",
                 "--out", str(run), "--no-progress", "--data.val_fraction=0"]) == 0
    assert (run / "checkpoints" / "last" / "weights.safetensors").exists()
    assert main(["demos", "--task", "btm", "--num", "1", "--out", str(out), "--no-progress"]) == 2  # not empty
    # The expert goes on for its settle_steps after the first success: the last rows lie inside the 3 mm test, not on
    # its edge, and the dataset description pads the windows at both ends.
    markers = np.load(folders[0] / "marker_positions.npz")["arr_0"]
    targets = np.load(folders[0] / "target_positions.npz")["arr_0"]
    distance = np.maximum(np.linalg.norm(markers[:, :2] - targets[:, :2], axis=1),
                          np.linalg.norm(markers[:, 2:] - targets[:, 2:], axis=1))
    inside = np.flatnonzero(distance < TARGET_RADIUS_MM)
    assert inside[0] == len(distance) - TASKS["btm"].settle_steps and distance[-1] < 0.8 * TARGET_RADIUS_MM
    spec = (out / "dataset.yaml").read_text()
    assert "pad_start: 2" in spec and "pad_end: 11" in spec



def test_rt_demos_thread_the_rope_and_train(tmp_path, capsys) -> None:
    out = tmp_path / "rt"
    assert main(["demos", "--task", "rt", "--num", "2", "--out", str(out), "--no-progress"]) == 0
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    points = np.load(folders[0] / "rope_tracking_points.npz")["arr_0"]
    assert points.shape[1] == 48  # 16 rope points, tip first
    # The expert keeps pushing for its settle_steps after the rope first passes, and it stays through the ring: a
    # demonstration that ended at the first passing step taught the policy to stall at the ring.
    for folder in folders:
        points = np.load(folder / "rope_tracking_points.npz")["arr_0"].reshape(-1, 16, 3)
        eye = np.load(folder / "eyelet_center_pose.npz")["arr_0"]
        yaw = np.radians(eye[0, 3])
        normal = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
        passed = np.array([rope_passed(p, e[:3], normal) for p, e in zip(points, eye, strict=True)])
        settle = TASKS["rt"].settle_steps
        assert np.flatnonzero(passed)[0] == len(passed) - settle and passed[-settle:].all()
    # Reset seed 2 passes at step 51; an expert that took the drooping tip past the ring for a miss backed out and
    # lost the pass within the settle steps, so its episode did not count.
    arrays, summary = record_episode("rt", 2)
    assert arrays is not None and summary["steps"] == 57
    assert main(["train", "--data", str(out), "--policy", "beso", "--preset", "tiny", "--steps", "2",
                 "--out", str(tmp_path / "run"), "--no-progress", "--data.val_fraction=0"]) == 0


@pytest.mark.parametrize("task", ["glt", "ll"])
def test_glt_and_ll_demos_train_and_evaluate_through_the_registry(tmp_path, task: str) -> None:
    data, run = tmp_path / "data", tmp_path / "run"
    assert main(["demos", "--task", task, "--num", "1", "--out", str(data), "--workers", "1", "--no-progress"]) == 0
    assert main(["info", str(data)]) == 0
    assert main(["train", "--data", str(data), "--task", task, "--policy", "mpd", "--preset", "tiny", "--steps", "2",
                 "--out", str(run), "--no-progress", "--data.val_fraction=0"]) == 0
    result = evaluate(run, RolloutConfig(task=task, episodes=1, workers=1), tmp_path / "eval.json", checkpoint="last",
                      progress=False, latency_calls=2, make_env=short_env)
    assert result["task"] == task and result["episodes"] == 1 and result["failed_episodes"] == [], result
    episode = json.loads((tmp_path / "eval.episodes.jsonl").read_text())
    assert 1 <= episode["steps"] <= SHORT and episode["failure"] is None, episode
    assert {"glt": "max_phase", "ll": "max_overlap"}[task] in episode and episode["metrics"], episode
    assert result["metrics"], result  # the paper's motion metrics over the episodes


def test_an_index_whose_every_attempt_fails_is_replaced_so_the_folder_holds_num_demos(tmp_path, monkeypatch) -> None:
    # Reset seeds 2 and 3 and all their retries fail: indices 2 and 3 are replaced by the next unused ones (4, 5;
    # index 4 fails too, so 5 and 6), and the folder holds the 4 demonstrations asked for.
    from mpdiff.envs import record

    bad = {2, 3, 4}

    def fake(task: str, seed: int, images: bool = False) -> tuple[dict | None, dict]:
        ok = seed % record.RETRY_SEED_OFFSET not in bad
        return ({"action": np.zeros((3, 2))} if ok else None), {"seed": seed, "steps": 3, "success": ok,
                                                                 "strategy": "s"}

    monkeypatch.setattr(record, "record_episode", fake)
    summary = record.record_demos("btm", 4, tmp_path / "d", workers=1, progress=False)
    names = sorted(p.name for p in (tmp_path / "d").iterdir() if p.is_dir())
    assert names == ["demo_0000", "demo_0001", "demo_0005", "demo_0006"]
    assert summary["demos"] == 4 and summary["replaced"] == {2: 5, 3: 6} and summary["missing"] == []
    assert summary["failed_attempts"] == 3 * record.MAX_ATTEMPTS


def test_an_expert_that_always_fails_leaves_the_indices_missing(tmp_path, monkeypatch) -> None:
    from mpdiff.envs import record

    monkeypatch.setattr(record, "record_episode",
                        lambda task, seed, images=False: (None, {"seed": seed, "steps": 1, "success": False,
                                                                 "strategy": "s"}))
    summary = record.record_demos("btm", 2, tmp_path / "d", workers=1, progress=False)
    assert summary["demos"] == 0 and summary["missing"] == [0, 1] and summary["replaced"] == {}
