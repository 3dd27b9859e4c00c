"""Bimanual Tissue Manipulation: the gymnasium contract, reproducible resets, the success test, bad actions."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpdiff.envs
from mpdiff.envs.btm import (
    LEFT_TARGET_BOX,
    RIGHT_TARGET_BOX,
    BimanualTissueManipulationEnv,
    markers_at_targets,
    project_to_image,
)


@pytest.fixture(scope="module")
def env() -> BimanualTissueManipulationEnv:
    return BimanualTissueManipulationEnv()


def test_check_env_passes() -> None:
    check_env(mpdiff.envs.make("btm").unwrapped, skip_render_check=True)


def test_registration_sets_the_time_limit() -> None:
    env = mpdiff.envs.make("btm")
    assert env.spec.id == "mpdiff/BimanualTissueManipulation-v0" and env.spec.max_episode_steps == 150


def test_same_seed_same_observations(env: BimanualTissueManipulationEnv) -> None:
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        trace = [obs]
        for k in range(3):
            trace.append(env.step(np.array([2.0 * k, -128.0, -2.0 * k, -128.0]))[0])
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    other, _ = env.reset(seed=8)
    assert not np.array_equal(other["target_positions"], runs[0][0]["target_positions"])


def test_reset_starts_on_the_corners_and_samples_targets_in_the_boxes(env: BimanualTissueManipulationEnv) -> None:
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        t = obs["target_positions"].reshape(2, 2)
        assert np.all(t[0] >= LEFT_TARGET_BOX[0]) and np.all(t[0] <= LEFT_TARGET_BOX[1])
        assert np.all(t[1] >= RIGHT_TARGET_BOX[0]) and np.all(t[1] <= RIGHT_TARGET_BOX[1])
    np.testing.assert_allclose(obs["left_tip"], [-40, 30, 0], atol=1e-9)
    np.testing.assert_allclose(obs["marker_positions"], [-20, 0, 20, 0], atol=0.5)  # after 50 settle steps
    obs, _ = env.reset(options={"target_positions": [[-30.0, 20.0], [30.0, 25.0]]})
    np.testing.assert_array_equal(obs["target_positions"], [-30, 20, 30, 25])


def test_success_test_on_constructed_states() -> None:
    targets = np.array([[-30.0, 20.0], [30.0, 20.0]])
    assert markers_at_targets(targets + [[2.9, 0.0], [0.0, -2.9]], targets).all()
    assert markers_at_targets(targets + [[2.1, 2.1], [0.0, 0.0]], targets).tolist() == [True, True]
    assert markers_at_targets(targets + [[2.2, 2.2], [0.0, 0.0]], targets).tolist() == [False, True]  # 3.11 mm
    assert not markers_at_targets(targets + [[0.0, 0.0], [3.01, 0.0]], targets).all()


def test_env_reports_success_when_the_markers_reach_the_targets(env: BimanualTissueManipulationEnv) -> None:
    # Targets placed on the markers' rest positions: the first step (tools held still) succeeds.
    obs, _ = env.reset(options={"target_positions": [[-20.0, 0.0], [20.0, 0.0]]})
    _, reward, terminated, truncated, info = env.step(np.array([0.0, -130.0, 0.0, -130.0]))
    assert terminated and info["is_success"] and not truncated
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    env.reset(seed=0)
    _, _, terminated, _, info = env.step(np.array([0.0, -130.0, 0.0, -130.0]))
    assert not terminated and not info["is_success"]


def test_moving_the_corners_up_and_out_moves_the_markers_up_and_out(env: BimanualTissueManipulationEnv) -> None:
    env.reset(seed=0)
    for k in range(1, 11):
        obs = env.step(np.array([0.8 * k, -130 + 1.5 * k, -0.8 * k, -130 + 1.5 * k]))[0]
    m = obs["marker_positions"]
    assert m[0] < -21 and m[2] > 21 and m[1] > 0.5 and m[3] > 0.5, m


def test_bad_actions_are_clipped_or_rejected_and_never_crash(env: BimanualTissueManipulationEnv) -> None:
    env.reset(seed=0)
    obs = env.step(np.array([90.0, 20.0, -90.0, -500.0]))[0]  # clipped to the box
    np.testing.assert_array_equal(obs["left_pd_state"], [45.0, 0.0])
    np.testing.assert_array_equal(obs["right_pd_state"], [-45.0, -156.0])
    obs, _, _, truncated, info = env.step(np.array([np.nan, -140.0, np.inf, -150.0]))
    np.testing.assert_array_equal(obs["left_pd_state"], [45.0, -140.0])  # NaN: previous pan kept
    np.testing.assert_array_equal(obs["right_pd_state"], [-45.0, -150.0])
    assert all(np.all(np.isfinite(v)) for v in obs.values()) and not info["diverged"]
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(3))


def test_image_projection_matches_the_camera() -> None:
    # the camera at (0, 50, 180) mm looks down -z: the point below it is the image centre
    np.testing.assert_allclose(project_to_image(np.array([0.0, 50.0, 0.0])), [0.5, 0.5])
    u, v = project_to_image(np.array([[-20.0, 0.0, 0.0], [20.0, 0.0, 0.0]])).T
    assert u[0] < 0.5 < u[1] and v[0] == v[1] > 0.5  # below the centre in the image (v grows downwards)


def test_render_gives_a_frame() -> None:
    env = BimanualTissueManipulationEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 10


def test_a_diverging_simulation_truncates_with_a_flag() -> None:
    env = BimanualTissueManipulationEnv()
    obs, _ = env.reset(seed=0)
    env.data.qvel[:] = 1e300  # blow the state up: the next step overflows
    obs, _, terminated, truncated, info = env.step(np.array([0.0, -130.0, 0.0, -130.0]))
    assert truncated is True and info["diverged"] and not info["is_success"] and terminated is False
