"""Obstacle Avoidance: the gymnasium contract, clipping, contact and success, the 24 modes (with the level-3 fix),
the recorded demonstrations' modes and their open-loop replay, rendering, determinism."""

import re

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from paths import OA, needs_oa

import mpdiff.envs
from mpdiff.data.demos import load_demo
from mpdiff.envs import oa
from mpdiff.envs.oa import (
    EEF_RADIUS,
    FINISH_Y,
    OBSTACLES,
    START,
    WORKSPACE_LOW,
    ObstacleAvoidanceEnv,
    classify_mode,
    mode_codes,
    mode_index,
)

# Five demonstrations with five different recorded modes (benchmarks/oa_replay.py replays all 74).
REPLAYED = ("trajectroy_00", "trajectroy_13", "trajectroy_29", "trajectroy_57", "trajectroy_88")
# benchmarks/oa_replay.py over all 74 demos: per-demo agent_pos RMSE 2.08 mm on average, 2.96 mm at most (these five:
# 1.6 to 2.1 mm). The bound leaves 1 mm above the worst demo, so a change of the gains or the physics that
# degrades tracking fails here, while the float32 data and platform rounding cannot.
REPLAY_RMSE_BOUND_MM = 4.0


@pytest.fixture(scope="module")
def env() -> ObstacleAvoidanceEnv:
    return ObstacleAvoidanceEnv()


def drive(env: ObstacleAvoidanceEnv, waypoints: list[tuple[float, float]], step_m: float = 0.01,
          hold: int = 40) -> tuple[list[np.ndarray], dict, bool]:
    """From reset, move the target along the polyline START -> waypoints at step_m per control step, then hold the
    last waypoint; stop at termination. Returns the positions (m), the last info and whether it terminated."""
    obs, _ = env.reset(seed=0)
    nodes = np.vstack([START, waypoints])
    targets = [START]
    for a, b in zip(nodes[:-1], nodes[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
        targets += [a + (b - a) * k / n for k in range(1, n + 1)]
    targets += [nodes[-1]] * hold
    positions, info = [obs["agent_pos"]], {}
    for target in targets[1:]:
        obs, _, terminated, truncated, info = env.step(np.asarray(target))
        positions.append(obs["agent_pos"])
        if terminated or truncated:
            return positions, info, terminated
    return positions, info, False


# -- the gymnasium contract --------------------------------------------------------------------------------------


def test_check_env_and_registration() -> None:
    check_env(mpdiff.envs.make("oa").unwrapped, skip_render_check=True)
    env = mpdiff.envs.make("oa")
    assert env.spec.id == "mpdiff/ObstacleAvoidance-v0" and env.spec.max_episode_steps == 150


def test_docstring_tables_match_the_spaces(env: ObstacleAvoidanceEnv) -> None:
    doc = oa.__doc__
    obs_rows = re.findall(r"^\| (\w+) \| \((\d+),\) \|", doc.split("## Observation Space")[1].split("##")[0], re.M)
    assert {k: (int(n),) for k, n in obs_rows} == {k: s.shape for k, s in env.observation_space.spaces.items()}
    act_rows = re.findall(r"^\| (\d) \| [^|]+ \| \[([-\d.]+), ([-\d.]+)\] \| m \|", doc, re.M)
    assert [int(i) for i, _, _ in act_rows] == [0, 1]
    np.testing.assert_array_equal([float(lo) for _, lo, _ in act_rows], env.action_space.low)
    np.testing.assert_array_equal([float(hi) for _, _, hi in act_rows], env.action_space.high)
    np.testing.assert_array_equal(env.action_space.low, WORKSPACE_LOW)


def test_reset_starts_at_rest_at_the_start(env: ObstacleAvoidanceEnv) -> None:
    obs, info = env.reset(seed=3)
    np.testing.assert_array_equal(obs["agent_pos"], START)
    np.testing.assert_array_equal(obs["eef_pos"], [*START, 0.12])
    assert not obs["agent_vel"].any() and info == {"is_success": False}
    _, _, terminated, _, info = env.step(START)  # holding still: nothing happens
    assert not terminated and not info["contact"] and info["mode"] == -1 and not info["mode_code"].any()


def test_same_actions_same_observations_and_state_round_trip() -> None:
    actions = [START + [0.004 * k, 0.008 * k] for k in range(1, 25)]
    runs = []
    for _ in range(2):
        env = ObstacleAvoidanceEnv()
        env.reset(seed=123)
        runs.append([env.step(a)[0] for a in actions])
    for a, b in zip(*runs, strict=True):
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])
    env.reset(seed=0)  # a snapshot continues exactly as the run it was taken from
    for a in actions[:10]:
        env.step(a)
    snapshot = env.get_state()
    continued = [env.step(a)[0]["agent_pos"] for a in actions[10:]]
    env.reset(seed=1)
    env.set_state(snapshot)
    np.testing.assert_array_equal([env.step(a)[0]["agent_pos"] for a in actions[10:]], continued)


def test_actions_are_clipped_nan_keeps_the_previous_target_and_bad_shapes_raise(env: ObstacleAvoidanceEnv) -> None:
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.1, -1.0]))  # both below the workspace: clipped
    np.testing.assert_array_equal(info["target"], [0.293, -0.3])
    _, _, _, _, info = env.step(np.array([np.nan, -0.25]))
    np.testing.assert_array_equal(info["target"], [0.293, -0.25])
    _, _, _, _, info = env.step(np.array([1.0, np.inf]))
    np.testing.assert_array_equal(info["target"], [0.707, -0.25])
    for _ in range(30):
        obs = env.step(np.array([1.0, np.nan]))[0]
    np.testing.assert_allclose(obs["agent_pos"], [0.707, -0.25], atol=1e-4)  # the servo settles on the target
    assert all(np.all(np.isfinite(v)) for v in obs.values())
    for bad in (np.zeros(3), np.zeros((1, 2)), np.zeros(())):
        with pytest.raises(ValueError, match=r"shape \(2,\)"):
            env.step(bad)


def test_set_path_of_a_linear_ramp_equals_interpolation() -> None:
    interpolating, jumping = ObstacleAvoidanceEnv(interpolate=True), ObstacleAvoidanceEnv()
    interpolating.reset(seed=0)
    jumping.reset(seed=0)
    target = START + [0.02, 0.03]
    ramp = START + np.linspace(1 / 6, 1.0, 6)[:, None] * (target - START)  # (6, 2) setpoints due at k / 6
    jumping.set_path(ramp)
    a, b = interpolating.step(target)[0], jumping.step(target)[0]
    np.testing.assert_allclose(a["agent_pos"], b["agent_pos"], atol=1e-12)
    np.testing.assert_allclose(a["agent_vel"], b["agent_vel"], atol=1e-10)
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        jumping.set_path(np.zeros((4, 3)))


# -- contact and success ---------------------------------------------------------------------------------------------


def test_driving_into_the_first_obstacle_terminates_with_contact(env: ObstacleAvoidanceEnv) -> None:
    # straight up from the start, x = 0.525: the row-1 cylinder (x 0.5, r 0.03) is 5 mm closer than the EEF radius
    positions, info, terminated = drive(env, [(0.525, 0.0)])
    x, y, r = OBSTACLES["l1_mid"]
    gap = np.linalg.norm(positions[-1] - [x, y]) - r - EEF_RADIUS
    assert terminated and info["contact"] and not info["is_success"]
    # touching: a MuJoCo contact needs penetration, and the soft contact lets the EEF (at 0.3 m/s) in by 1.6 mm
    assert -5e-3 < gap < 0, gap
    before = [np.linalg.norm(p - [x, y]) - r - EEF_RADIUS for p in positions[:-1]]
    assert min(before) > 0  # and no earlier contact was missed, nor one reported too early


@pytest.mark.parametrize(("waypoints", "mode"), [
    ([(0.3, -0.25), (0.3, 0.4)], 0),  # left of every obstacle: bins 0, 0, 0
    ([(0.7, -0.25), (0.7, 0.4)], 23),  # right of every obstacle: bins 1, 2, 3
    # through the middle gaps: left of row 1, between the row-2 pair, between l3_mid and l3_bot
    ([(0.44, -0.2), (0.44, 0.0), (0.5, 0.08), (0.5, 0.14), (0.575, 0.22), (0.575, 0.4)], 0 * 12 + 1 * 4 + 2),
])
def test_driving_through_gaps_succeeds_in_the_right_mode(env: ObstacleAvoidanceEnv, waypoints: list,
                                                         mode: int) -> None:
    positions, info, terminated = drive(env, waypoints)
    assert terminated and info["is_success"] and not info["contact"]
    assert positions[-1][1] > FINISH_Y >= positions[-2][1]  # ends on the first step past the line
    assert info["mode"] == mode == classify_mode(np.array(positions))


# -- modes -------------------------------------------------------------------------------------------------------


def vertical_path(x1: float, x2: float, x3: float) -> np.ndarray:
    """(K, 2) samples every 10 mm in y from the start to the finish, at x = x1 below y = -0.01, x2 below 0.17 and
    x3 above (one sample per control step)."""
    y = np.arange(-0.28, 0.36, 0.01)
    return np.stack([np.where(y < -0.01, x1, np.where(y < 0.17, x2, x3)), y], axis=1)


@pytest.mark.parametrize(("xs", "bins"), [
    ((0.3, 0.3, 0.3), (0, 0, 0)),
    ((0.7, 0.7, 0.7), (1, 2, 3)),
    ((0.45, 0.5, 0.4), (0, 1, 1)),
    ((0.55, 0.6, 0.6), (1, 2, 2)),
    ((0.55, 0.4, 0.3), (1, 0, 0)),
    # exactly on an obstacle's x: each row's half-open bins give exactly one bin. The reference gave level 3 the
    # bit "beyond the last obstacle" (x > 0.35, tested against the first obstacle's x) for x = 0.5 and 0.35, and
    # no bit at all for x = 0.5 in row 1 or x = 0.425 in row 2.
    ((0.6, 0.6, 0.5), (1, 2, 2)),
    ((0.6, 0.6, 0.35), (1, 2, 1)),
    ((0.5, 0.425, 0.65), (1, 1, 3)),
])
def test_classify_mode_on_hand_built_paths(xs: tuple, bins: tuple) -> None:
    path = vertical_path(*xs)
    assert classify_mode(path) == bins[0] * 12 + bins[1] * 4 + bins[2]
    codes = mode_codes(path)
    assert codes.shape == (len(path), 9) and not codes[path[:, 1] < -0.13].any()  # nothing before row 1's band
    expected = np.zeros(9)
    expected[[bins[0], 2 + bins[1], 5 + bins[2]]] = 1
    np.testing.assert_array_equal(codes[-1], expected)


def test_a_row_is_recorded_once_at_the_first_sample_in_its_band() -> None:
    # row 1 band |y + 0.1| <= 0.03: first sample at y = -0.125 (x 0.45), later ones at x 0.55 do not count
    path = np.array([[0.45, -0.2], [0.45, -0.125], [0.55, -0.1], [0.55, 0.0]])
    np.testing.assert_array_equal(mode_codes(path)[:, :2], [[0, 0], [1, 0], [1, 0], [1, 0]])
    # a jump over the whole band is recorded where the segment crosses y = -0.1 (x = 0.3 + 0.4 * 0.5 = 0.5: right)
    jump = np.array([[0.3, -0.2], [0.7, 0.0]])
    np.testing.assert_array_equal(mode_codes(jump)[:, :2], [[0, 0], [0, 1]])
    assert classify_mode(np.array([[0.3, -0.2], [0.3, 0.2]])) == -1  # row 3 not reached
    assert classify_mode(np.zeros((0, 2))) == -1


def test_mode_index_of_dataset_codes() -> None:
    assert mode_index(np.array([0, 1, 0, 1, 0, 0, 0, 0, 1.0])) == 12 + 4 + 3
    assert mode_index(np.array([1, 0, 0, 0, 1, 1, 0, 0, 0.0])) == 8
    assert mode_index(np.array([1, 0, 1, 0, 0, 0, 0, 0, 0.0])) == -1  # row 3 unrecorded
    with pytest.raises(ValueError, match="one entry per row"):
        mode_index(np.array([1, 1, 1, 0, 0, 1, 0, 0, 0.0]))
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        mode_index(np.zeros(8))
    codes = [np.r_[np.eye(2)[a], np.eye(3)[b], np.eye(4)[c]] for a in range(2) for b in range(3) for c in range(4)]
    assert [mode_index(c) for c in codes] == list(range(24))  # one index per code, in the documented order


@needs_oa
def test_recorded_mode_codes_are_reproduced_from_the_recorded_positions() -> None:
    folders = sorted(p for p in OA.iterdir() if p.name.startswith("trajectroy_"))
    assert len(folders) == 74
    finals = set()
    for folder in folders:
        demo = load_demo(folder, keys=["agent_pos", "mode"]).arrays
        np.testing.assert_array_equal(mode_codes(demo["agent_pos"]), demo["mode"], err_msg=folder.name)
        finals.add(mode_index(demo["mode"][-1]))
    assert finals == set(range(24))  # reference-mpd.md §6.4: the demos cover all 24 modes


@needs_oa
@pytest.mark.parametrize("name", REPLAYED)
def test_replaying_a_demonstration_reproduces_it(env: ObstacleAvoidanceEnv, name: str) -> None:
    demo = load_demo(OA / name, keys=["action", "agent_pos", "mode"]).arrays
    actions, recorded = demo["action"].astype(np.float64), demo["agent_pos"].astype(np.float64)
    env.reset(seed=0)
    positions, info = [], {}
    for k in range(len(actions) + 10):  # action[k] leads agent_pos[k + 1]; then hold the last one
        obs, _, terminated, _, info = env.step(actions[min(k, len(actions) - 2)])
        positions.append(obs["agent_pos"])
        if terminated:
            break
    assert info["is_success"] and not info["contact"]
    assert info["mode"] == mode_index(demo["mode"][-1])
    n = min(len(positions), len(recorded) - 1)
    assert abs(len(positions) - (len(recorded) - 1)) <= 1  # ends within a step of the recorded success step
    rmse_mm = 1000 * np.sqrt(np.mean(np.sum((np.array(positions[:n]) - recorded[1:n + 1]) ** 2, axis=1)))
    assert rmse_mm < REPLAY_RMSE_BOUND_MM, rmse_mm


# -- rendering -----------------------------------------------------------------------------------------------------


def test_render_shows_obstacles_finish_line_and_end_effector() -> None:
    env = ObstacleAvoidanceEnv(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    for _ in range(10):
        env.step(np.array([0.4, -0.2]))
    moved = env.render()
    env.close()
    assert frame.shape == (256, 256, 3) and frame.dtype == np.uint8 and frame.std() > 10
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    assert ((r > 150) & (g < 90) & (b < 90)).sum() > 6 * 50  # six red obstacles
    assert ((g > 150) & (r < 90) & (b < 90)).sum() > 256 * 2  # the green finish line across the view
    assert ((b > 150) & (r < 90)).sum() > 10  # the blue end effector
    assert not np.array_equal(frame, moved)
    assert ObstacleAvoidanceEnv().render() is None
