"""Ligating Loop: the gymnasium contract, reproducible and solvable resets, the success rule, the snare's retraction,
the tube's vertex velocities, bad actions, divergence, and the scripted demonstrator."""

import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from test_tasks import _documented_action_box, _documented_observations

import mpdiff.envs
from mpdiff.envs import ll
from mpdiff.envs.experts.ll import LLExpert
from mpdiff.envs.kinematics import tool_pose
from mpdiff.envs.ll import CONTACT_MM, MAX_CLOSURE_STEP, START_NOISE, LigatingLoopEnv, band_overlap, is_success
from mpdiff.envs.ll_scene import (
    BAND_Z_MM,
    LINK_MM,
    LOOP_LINKS,
    RCM,
    START_PTSD,
    retraction,
    segment_distance,
    tube_points,
)


@pytest.fixture(scope="module")
def env() -> LigatingLoopEnv:
    return LigatingLoopEnv()


def ring(z_mm: float, radius_mm: float, n: int = 24) -> np.ndarray:
    """(n, 2, 3) segments of a closed polygon around the tube axis at height z."""
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    p = np.stack([radius_mm * np.cos(a), radius_mm * np.sin(a), np.full(n + 1, z_mm)], axis=1)
    return np.stack([p[:-1], p[1:]], axis=1)


# -- the gymnasium contract --------------------------------------------------------------------------------------


def test_check_env_and_registration() -> None:
    check_env(mpdiff.envs.make("ll").unwrapped, skip_render_check=True)
    env = mpdiff.envs.make("ll")
    assert env.spec.id == "mpdiff/LigatingLoop-v0" and env.spec.max_episode_steps == 300


def test_docstring_tables_match_the_spaces(env: LigatingLoopEnv) -> None:
    documented = _documented_observations(ll.__doc__)
    assert documented == {k: s.shape for k, s in env.observation_space.spaces.items()}
    assert sum(n for (n,) in documented.values()) == 64  # the reference's observation (§5.3)
    low, high = _documented_action_box(ll.__doc__)
    np.testing.assert_array_equal(low, env.action_space.low)
    np.testing.assert_array_equal(high, env.action_space.high)


def test_same_seed_same_observations(env: LigatingLoopEnv) -> None:
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=5)
        trace = [obs] + [env.step(obs["loop_tpsdc_state"] + [1.0, -1.0, 0.0, 1.0, -0.05])[0] for _ in range(3)]
        runs.append(trace)
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    other, _ = env.reset(seed=6)
    assert not np.array_equal(other["loop_tpsdc_state"], runs[0][0]["loop_tpsdc_state"])


def test_resets_are_noisy_around_the_start_and_leave_the_loop_clear_of_the_tube(env: LigatingLoopEnv) -> None:
    closures = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        state = obs["loop_tpsdc_state"]
        assert np.all(np.abs(state[:4] - START_PTSD) <= START_NOISE) and 0.0 <= state[4] <= 1.0
        np.testing.assert_array_equal(obs["loop_tpsdc_velocity"], np.zeros(5))
        outer = env.tube_vertices()[env._outer]
        assert segment_distance(outer, env.free_segments()).min() > CONTACT_MM  # the unsolvable starts are redrawn
        closures.append(state[4])
    assert np.ptp(closures) > 0.3  # the initial closure is drawn too


# -- the success rule ------------------------------------------------------------------------------------------


def test_success_needs_a_closed_loop_on_the_band() -> None:
    band = LigatingLoopEnv()._band @ tube_points()  # the band's points on the tube at rest
    assert np.all((band[:, 2] > BAND_Z_MM[0]) & (band[:, 2] < BAND_Z_MM[1]))
    np.testing.assert_allclose(np.linalg.norm(band[:, :2], axis=1), 10.0, atol=0.35)  # on the outer surface
    tight = 10.0 + 1.5  # the wire's axis when it lies on the tube (wire radius 1, tube collision radius 0.5 mm)
    on_band = band_overlap(band, ring(39.0, tight))
    assert 0.1 < on_band < 1.0  # a 2 mm wire covers a few of the 8 rows
    assert is_success(0.6, on_band)
    assert not is_success(0.45, on_band)  # touching, but open
    assert band_overlap(band, ring(47.0, tight)) == 0.0 and not is_success(0.9, 0.0)  # closed beside the band
    assert band_overlap(band, ring(39.0, 20.0)) == 0.0  # around the band but not touching it
    assert band_overlap(band, np.zeros((0, 2, 3))) == 0.0  # everything retracted
    assert not is_success(0.9, 0.1)  # the overlap must exceed 10 %


def test_segment_distance_against_a_dense_sampling() -> None:
    rng = np.random.default_rng(0)
    points, segments = rng.normal(size=(20, 3)), rng.normal(size=(5, 2, 3))
    s = np.linspace(0.0, 1.0, 20001)
    samples = segments[:, :1] + s[None, :, None] * (segments[:, 1:] - segments[:, :1])  # (5, 20001, 3)
    brute = np.linalg.norm(points[:, None, None] - samples[None], axis=-1).min(axis=(1, 2))
    np.testing.assert_allclose(segment_distance(points, segments), brute, atol=1e-3)  # sampling step ~3e-4


# -- the snare -------------------------------------------------------------------------------------------------


def test_retraction_pulls_points_from_the_end_one_link_apart() -> None:
    open_, closed = retraction(0.0), retraction(1.0)
    np.testing.assert_allclose(open_[-2:], [0.0, LINK_MM])  # the end link rests in the shaft
    assert np.isnan(open_[:-2]).all()
    inside = closed[~np.isnan(closed)]
    assert len(inside) == 29 and inside[0] == 0.0
    np.testing.assert_allclose(np.diff(inside), LINK_MM)
    assert np.isnan(closed).sum() == 2  # closure 1 leaves points 0 .. 3, links 0 .. 2, of loop


def test_closing_draws_the_wire_onto_the_shaft_axis() -> None:
    env = LigatingLoopEnv()
    obs, _ = env.reset(seed=3)
    q = obs["loop_tpsdc_state"].copy()
    q[4] = 1.0
    for _ in range(15):  # the closure moves 0.1 per step
        obs, *_ = env.step(q)
    assert obs["loop_tpsdc_state"][4] == 1.0
    pose = tool_pose(RCM, obs["loop_tpsdc_state"][:4])
    local = (np.linalg.inv(pose) @ np.c_[env.wire_points(), np.ones(LOOP_LINKS + 2)].T)[:3].T  # tool frame, mm
    inside = local[4:]  # points 4 .. 31 are a link deep or more; the loop's tension pulls the first one aside
    assert np.abs(inside[0, :2]).max() < 2.0 and np.abs(inside[1:, :2]).max() < 0.5
    np.testing.assert_allclose(np.diff(inside[:, 2]), -LINK_MM, atol=0.5)
    assert len(env.free_segments()) == 3  # links 0 .. 2: the rest is in the shaft, without collisions


def test_the_closure_moves_at_most_its_rate_per_step(env: LigatingLoopEnv) -> None:
    obs, _ = env.reset(seed=0)
    start = obs["loop_tpsdc_state"][4]
    target = 0.0 if start > 0.5 else 1.0
    obs, *_ = env.step(np.append(obs["loop_tpsdc_state"][:4], target))
    assert abs(obs["loop_tpsdc_state"][4] - start) == pytest.approx(MAX_CLOSURE_STEP)


# -- metrics and robustness ------------------------------------------------------------------------------------


def test_tube_vertex_velocities_match_their_displacement() -> None:
    import mujoco  # after mpdiff.envs, which picks the headless rendering backend

    env = LigatingLoopEnv()
    env.reset(seed=1)
    env.data.qvel[env._node_dofs] = np.random.default_rng(0).normal(0.0, 0.01, env._node_dofs.shape)  # m/s

    def vertices() -> np.ndarray:  # of the current qpos (mj_step leaves those of the previous one)
        mujoco.mj_kinematics(env.model, env.data)
        mujoco.mj_flex(env.model, env.data)
        return env.tube_vertices().copy()

    before = vertices()
    mujoco.mj_step(env.model, env.data)
    # the discrete integrator moves positions by timestep x the new velocities; vertices are linear in the nodes
    displacement = (vertices() - before) / env.model.opt.timestep
    velocities = env.node_velocities()
    assert velocities.shape == (env._tube_count, 3) and np.abs(velocities).max() > 1.0  # mm/s
    np.testing.assert_allclose(velocities, displacement, atol=1e-6 * np.abs(displacement).max())


def test_nan_and_out_of_range_actions_keep_or_clip_and_bad_shapes_raise(env: LigatingLoopEnv) -> None:
    obs, _ = env.reset(seed=2)
    start = obs["loop_tpsdc_state"].copy()
    obs, reward, terminated, truncated, info = env.step(np.full(5, np.nan))
    np.testing.assert_array_equal(obs["loop_tpsdc_state"], start)
    assert np.isfinite(reward) and not truncated and not info["diverged"]
    obs, *_ = env.step(np.array([np.nan, 0.0, 500.0, start[3], np.nan]))
    assert obs["loop_tpsdc_state"][0] == start[0] and obs["loop_tpsdc_state"][2] == 360.0
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        env.step(np.zeros(4))


def test_a_diverging_simulation_truncates_with_a_reason() -> None:
    env = LigatingLoopEnv()
    obs, _ = env.reset(seed=0)
    env.data.qvel[:] = 1e300  # blow the state up: the next step overflows
    obs, reward, terminated, truncated, info = env.step(obs["loop_tpsdc_state"])
    assert truncated is True and terminated is False and info["diverged"] and info["diverged_reason"]
    assert not info["is_success"] and np.isfinite(reward)
    assert all(np.isfinite(v).all() for v in obs.values())


def test_render_gives_a_frame() -> None:
    env = LigatingLoopEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    env.close()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 10


def test_the_expert_ligates_on_a_fixed_seed() -> None:
    env = LigatingLoopEnv()
    obs, _ = env.reset(seed=0)
    expert = LLExpert(env, np.random.default_rng(0))
    for _ in range(300):
        obs, _, terminated, truncated, info = env.step(expert.act(obs))
        if terminated or truncated:
            break
    assert info["is_success"] and info["closure"] > 0.5 and info["overlap"] > 0.1
