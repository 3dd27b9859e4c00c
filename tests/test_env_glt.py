"""Grasp Lift Touch: the gymnasium contract, reproducible resets, the phase logic on constructed states and in the
scene (grasp, lift, touch, release), bad actions, divergence and tearing, and the expert."""

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from test_tasks import _documented_action_box, _documented_observations

import mpdiff.envs
from mpdiff.envs import glt, glt_scene
from mpdiff.envs.experts.glt import GLTExpert
from mpdiff.envs.glt import DONE, GRASP, LIFT, TOUCH, GraspLiftTouchEnv, phase_of
from mpdiff.envs.glt_scene import TARGET_MM, farthest_points, inside_liver, segments_hit_triangles, target_visible

SEED = 3  # the expert succeeds from this reset seed in 58 steps (benchmarks/experts.py --task glt)


@pytest.fixture(scope="module")
def env() -> GraspLiftTouchEnv:
    return GraspLiftTouchEnv()


def run_expert(env: GraspLiftTouchEnv, seed: int, until_phase: int) -> tuple[dict, float, dict, np.ndarray]:
    """The expert from reset seed `seed` until the env's phase reaches until_phase (or the episode ends): the last
    observation, reward, info and action."""
    obs, _ = env.reset(seed=seed)
    expert = GLTExpert(env, np.random.default_rng(seed))
    reward, info = 0.0, {}
    for _ in range(300):
        action = expert.act(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        if info["phase"] >= until_phase or terminated or truncated:
            break
    return obs, reward, info, action


# -- the gymnasium contract --------------------------------------------------------------------------------------


def test_check_env_and_registration() -> None:
    check_env(mpdiff.envs.make("glt").unwrapped, skip_render_check=True)
    env = mpdiff.envs.make("glt")
    assert env.spec.id == "mpdiff/GraspLiftTouch-v0" and env.spec.max_episode_steps == 500


def test_docstring_tables_match_the_spaces(env: GraspLiftTouchEnv) -> None:
    assert _documented_observations(glt.__doc__) == {k: s.shape for k, s in env.observation_space.spaces.items()}
    low, high = _documented_action_box(glt.__doc__)
    np.testing.assert_array_equal(low, env.action_space.low)
    np.testing.assert_array_equal(high, env.action_space.high)
    reference = ("phase", "gallbladder_state_normalized", "gripper_tpsda_state", "gripper_tpsda_velocity",
                 "cauter_tpsd_state", "cauter_tpsd_velocity")  # reference §4.4: 49 values per step
    assert sum(env.observation_space[k].shape[0] for k in reference) == 49
    assert list(mpdiff.envs.TASKS["glt"].dataset["obs_keys"]) == list(reference)


def test_same_seed_same_observations(env: GraspLiftTouchEnv) -> None:
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        trace = [obs]
        for k in range(3):
            action = np.concatenate([obs["gripper_tpsda_state"], obs["cauter_tpsd_state"]]) + 0.5 * k
            trace.append(env.step(action)[0])
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    other, _ = env.reset(seed=6)
    assert not np.array_equal(other["gripper_tpsda_state"], runs[0][0]["gripper_tpsda_state"])


def test_reset_starts_in_grasp_with_the_target_hidden_and_the_reference_noise(env: GraspLiftTouchEnv) -> None:
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        assert obs["phase"][0] == GRASP and not env.visible() and env.overlap() == 0.0
        assert np.all(np.abs(obs["gripper_tpsda_state"][:4] - glt.GRIPPER_START[:4]) <= glt.PTSD_NOISE)
        assert np.all(np.abs(obs["cauter_tpsd_state"] - glt.CAUTER_START) <= glt.PTSD_NOISE)
        assert np.all(np.abs(obs["gallbladder_state_normalized"]) <= 1.0)
    # without the gallbladder in the way the same camera sees the target
    assert target_visible(glt_scene.CAMERA_MM, TARGET_MM, np.zeros((0, 3, 3)))


# -- phases and tests on constructed states ---------------------------------------------------------------------


def test_phase_logic_on_constructed_states() -> None:
    assert phase_of(grasped=False, visible=True, overlap=0.0, hook_distance_mm=0.0) == GRASP
    assert phase_of(grasped=True, visible=False, overlap=0.0, hook_distance_mm=0.0) == LIFT
    assert phase_of(grasped=True, visible=True, overlap=0.11, hook_distance_mm=0.0) == LIFT  # pushed into the liver
    assert phase_of(grasped=True, visible=True, overlap=0.1, hook_distance_mm=5.01) == TOUCH
    assert phase_of(grasped=True, visible=True, overlap=-0.2, hook_distance_mm=5.0) == DONE


def test_visibility_and_ray_tests_on_constructed_triangles() -> None:
    camera, target = np.array([0.0, 0.0, 100.0]), np.zeros(3)
    big = np.array([[[-20.0, -20.0, 10.0], [20.0, -20.0, 10.0], [0.0, 30.0, 10.0]]])  # covers the whole target
    assert not target_visible(camera, target, big)
    assert target_visible(camera, target, big + [100.0, 0.0, 0.0])  # moved aside
    assert target_visible(camera, target, big + [0.0, 0.0, 120.0])  # behind the camera
    # a small triangle over the centre hides the centre but not the rim points (0.7 x 4.5 mm off the axis)
    small = np.array([[[-1.0, -1.0, 10.0], [1.0, -1.0, 10.0], [0.0, 1.0, 10.0]]])
    assert target_visible(camera, target, small)
    ends = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, 50.0]])
    np.testing.assert_array_equal(segments_hit_triangles(camera, ends, small), [True, False, False])


def test_overlap_and_tracked_points_helpers() -> None:
    assert inside_liver(np.array([glt_scene.LIVER_CENTRE_MM])).all()
    assert inside_liver(np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])).tolist() == [True, False]  # top at z = 0
    line = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [10.0, 0, 0]])
    np.testing.assert_array_equal(farthest_points(line, 3), [0, 3, 2])


def test_grasp_lift_touch_and_release_in_the_scene(env: GraspLiftTouchEnv) -> None:
    obs, _, info, action = run_expert(env, SEED, until_phase=LIFT)
    assert info["phase"] == LIFT and info["grasped"] and not env.visible()  # grasped, not lifted yet
    assert len(env.grasped) >= glt.MIN_INFUNDIBULUM_VERTS
    obs, _, info, action = run_expert(env, SEED, until_phase=TOUCH)
    assert info["phase"] == TOUCH and env.visible() and not info["is_success"]
    lifted = env.infundibulum_centre()
    opened = action.copy()
    opened[4] = 45.0  # open the jaw: the grasp is released and the phase goes back
    obs, _, terminated, truncated, info = env.step(opened)
    assert info["phase"] == GRASP and obs["phase"][0] == GRASP and env.grasped == [] and not terminated
    for _ in range(10):
        obs, _, _, _, info = env.step(opened)
    assert env.infundibulum_centre()[2] < lifted[2] - 5.0  # the elastic gallbladder springs back down


def test_touching_the_target_succeeds(env: GraspLiftTouchEnv) -> None:
    obs, reward, info, _ = run_expert(env, SEED, until_phase=DONE)
    assert info["is_success"] and info["phase"] == DONE and info["target_distance_mm"] <= glt.GOAL_TOLERANCE_MM
    assert set(mpdiff.envs.TASKS["glt"].info_keys) <= set(info)
    assert info["reward_terms"]["successful_task"] == 200.0 and reward == sum(info["reward_terms"].values())


# -- bad actions, divergence, tearing -----------------------------------------------------------------------------


def test_bad_actions_are_clipped_ignored_or_rejected(env: GraspLiftTouchEnv) -> None:
    obs, _ = env.reset(seed=0)
    start = np.concatenate([obs["gripper_tpsda_state"], obs["cauter_tpsd_state"]])
    obs, reward, _, truncated, info = env.step(np.full(9, np.nan))  # NaN keeps every previous value
    np.testing.assert_array_equal(np.concatenate([obs["gripper_tpsda_state"], obs["cauter_tpsd_state"]]), start)
    assert np.isfinite(reward) and not truncated and all(np.all(np.isfinite(v)) for v in obs.values())
    action = start.copy()
    action[4] = 80.0  # inside the action box, outside the jaw's [0, 60]: ignored
    obs, _, _, _, info = env.step(action)
    assert obs["gripper_tpsda_state"][4] == start[4] and info["limit_flags"]["gripper"]["state_limits"]
    action = start.copy()
    action[5], action[8] = 40.0, start[8] + 1.0  # the cauter's tip would pass x = 130 mm: the whole move is rejected
    obs, _, _, _, info = env.step(action)
    assert info["limit_flags"]["cauter"]["workspace"]
    np.testing.assert_array_equal(obs["cauter_tpsd_state"], start[5:])
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        env.step(np.zeros(4))


def test_a_diverging_simulation_truncates_with_a_reason() -> None:
    env = GraspLiftTouchEnv()
    obs, _ = env.reset(seed=0)
    env.data.qvel[:] = 1e300  # blow the state up: the next step overflows
    obs, reward, terminated, truncated, info = env.step(np.concatenate([env.gripper, env.cauter]))
    assert truncated is True and info["diverged"] and info["truncation_reason"] == "diverged"
    assert terminated is False and not info["is_success"] and np.isfinite(reward)
    assert all(np.all(np.isfinite(v)) for v in obs.values())


def test_tearing_the_gallbladder_truncates_with_a_reason(env: GraspLiftTouchEnv) -> None:
    obs, _, info, action = run_expert(env, SEED, until_phase=LIFT)
    assert info["grasped"]
    for _ in range(20):  # pull the grasped infundibulum straight out of the trocar by 8 mm per step
        action[3] -= 8.0
        obs, _, terminated, truncated, info = env.step(action)
        if truncated:
            break
    assert truncated and info["torn"] and info["truncation_reason"] == "torn" and not info["diverged"]
    assert env.max_strain() > glt.TEAR_STRAIN and not terminated


def test_render_gives_a_frame() -> None:
    env = GraspLiftTouchEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 10
