"""Rope Threading: the gymnasium contract, reproducible resets, the far-side success rule, bad actions, the ring's
aperture and the expert on it."""

import math

import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import mpdiff.envs
from mpdiff.envs.experts.rt import V_MAX, RTExpert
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


def _free_aperture_mm(env: RopeThreadingEnv, rays: int = 1440) -> tuple[float, float]:
    """Shortest and longest distance x 2 (mm) from the ring centre to the eyelet's geoms along rays in the ring's
    plane, cast by MuJoCo (mj_ray) into the compiled model; the shortest is the free aperture."""
    eye = env.model.body("eye").id
    centre = env.data.site("ring_center").xpos.copy()
    axes = env.data.xmat[eye].reshape(3, 3)  # the ring lies in the eye's local x-z plane
    hits = []
    for angle in np.linspace(0.0, 2 * np.pi, rays, endpoint=False):
        direction = math.cos(angle) * axes[:, 0] + math.sin(angle) * axes[:, 2]
        geom = np.array([-1], np.int32)
        distance = mujoco.mj_ray(env.model, env.data, centre, direction, None, 1, -1, geom)
        assert env.model.geom_bodyid[geom[0]] == eye, f"the ray at {np.degrees(angle):.2f} deg left the ring"
        hits.append(distance * 1000.0)
    return 2 * min(hits), 2 * max(hits)


def test_the_default_ring_has_the_references_aperture_and_the_wide_one_7_7_mm() -> None:
    # 1440 rays hit the middles of the 16 capsules' chords, where the ring is narrowest; between them the polygon
    # bulges out by 4.85 mm x (1 / cos(11.25 deg) - 1) = 0.095 mm, so the widest ray is at most 0.2 mm longer
    for env, aperture in ((RopeThreadingEnv(), 5.7), (RopeThreadingEnv(aperture_mm=7.7), 7.7),
                          (mpdiff.envs.make("rt_wide").unwrapped, 7.7)):
        env.reset(seed=3)  # a yawed, shifted eyelet
        narrowest, widest = _free_aperture_mm(env)
        assert narrowest == pytest.approx(aperture, abs=1e-6)  # ray-capsule intersection is exact in float64
        assert widest < aperture + 0.2
        env.close()


def test_an_aperture_the_rope_cannot_pass_or_the_ring_cannot_hold_is_rejected() -> None:
    for aperture in (2.0, 8.8, float("nan")):
        with pytest.raises(ValueError, match="aperture_mm must be in"):
            RopeThreadingEnv(aperture_mm=aperture)


def test_the_expert_threads_the_references_ring_on_fixed_seeds() -> None:
    env = RopeThreadingEnv()
    assert env.aperture_mm == 5.7
    for seed in range(3):  # the 50-episode rate is in benchmarks/experts.py
        obs, _ = env.reset(seed=seed)
        expert = RTExpert(env, np.random.default_rng(seed))
        states = [obs["gripper_tpsd_state"]]
        for _ in range(250):
            obs, _, terminated, truncated, info = env.step(expert.act(obs))
            states.append(obs["gripper_tpsd_state"])
            if terminated or truncated:
                break
        assert info["is_success"] and not info["diverged"], f"seed {seed}: tip {info['tip_distance_mm']:.1f} mm"
        assert np.all(np.abs(np.diff(states, axis=0)) / 0.1 <= V_MAX + 1e-9)  # the gamepad's deg/s and mm/s
    env.close()
