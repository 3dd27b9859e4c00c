"""Rope Threading: the gymnasium contract, reproducible resets, the far-side success rule, bad actions."""

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpdiff.envs
from mpdiff.envs.kinematics import tool_tip
from mpdiff.envs.rt import EYE_BASE, EYE_NOISE, RCM, WORKSPACE, RopeThreadingEnv, rope_passed


@pytest.fixture(scope="module")
def env() -> RopeThreadingEnv:
    return RopeThreadingEnv()


def test_check_env_and_registration() -> None:
    check_env(mpdiff.envs.make("rt").unwrapped, skip_render_check=True)
    assert mpdiff.envs.make("rt").spec.max_episode_steps == 250


def test_same_seed_same_observations(env: RopeThreadingEnv) -> None:
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=11)
        trace = [obs] + [env.step(obs["gripper_tpsd_state"] + [1.0, 0, 0, 1.0])[0] for _ in range(3)]
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_reset_holds_the_rope_and_samples_the_eyelet(env: RopeThreadingEnv) -> None:
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        points = obs["rope_tracking_points"].reshape(16, 3)
        # the grasped point (15) hangs 15 mm below the jaw joint along the shaft, the tip is 30 mm of rope away
        assert np.linalg.norm(points[15] - obs["gripper_tip"]) == pytest.approx(15.0, abs=1.0)
        assert np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)) == pytest.approx(30.0, abs=1.0)
        yaw = obs["eyelet_center_pose"][3]
        assert abs(yaw - EYE_BASE[3]) <= EYE_NOISE[3]


def test_success_rule_on_constructed_points() -> None:
    centre, normal = np.zeros(3), np.array([-1.0, 0.0, 0.0])  # the far side is -x
    s = np.arange(16) * 2.0
    # tip 12 mm past the centre, rope along +x: points 0..3 are beyond the 4 mm sphere on the far side
    through = np.stack([-12.0 + s, np.zeros(16), np.zeros(16)], 1)
    assert rope_passed(through, centre, normal)
    assert not rope_passed(through + [2.0, 0, 0], centre, normal)  # 10 mm past: point 3 still in the sphere
    assert not rope_passed(through + [20.0, 0, 0], centre, normal)  # tip 8 mm short: all on the near side
    assert not rope_passed(through - [0, 0, 10.0], centre, normal)  # passes 10 mm below the ring
    assert not rope_passed(through[::-1], centre, normal)  # the grasped end through, the tip not
    yaw = math.radians(125.0)  # the rule follows the ring's normal
    n = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    assert rope_passed(centre + np.outer(12.0 - s, n), centre, n)  # tip 12 mm along +n: the far side
    assert not rope_passed(centre + np.outer(s - 12.0, n), centre, n)


def test_bad_actions_are_clipped_or_rejected(env: RopeThreadingEnv) -> None:
    obs, _ = env.reset(seed=0)
    start = obs["gripper_tpsd_state"]
    obs, _, _, truncated, info = env.step(np.array([np.nan, 0.0, 500.0, start[3]]))
    assert obs["gripper_tpsd_state"][0] == start[0] and obs["gripper_tpsd_state"][2] == 270.0
    obs, _, _, _, info = env.step(np.array([0.0, 0.0, 180.0, 100.0]))  # depth 100: the tip at z = 0, allowed
    before = obs["gripper_tpsd_state"].copy()
    outside = next(a for a in (np.array([0.0, 80.0, 180.0, 100.0]), np.array([0.0, -80.0, 180.0, 100.0]))
                   if tool_tip(RCM, a)[1] < WORKSPACE[0, 1])  # tilt swings the tip past y = -20 mm
    obs, _, _, _, info = env.step(outside)
    assert info["limit_flags"]["workspace"] and not info["diverged"]
    np.testing.assert_array_equal(obs["gripper_tpsd_state"], before)  # the whole move was rejected
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        env.step(np.zeros(5))


def test_a_diverging_simulation_truncates_with_a_flag() -> None:
    env = RopeThreadingEnv()
    obs, _ = env.reset(seed=0)
    env.data.qvel[:] = 1e300  # blow the state up: the next step overflows
    obs, _, terminated, truncated, info = env.step(obs["gripper_tpsd_state"])
    assert truncated is True and info["diverged"] and not info["is_success"] and terminated is False
