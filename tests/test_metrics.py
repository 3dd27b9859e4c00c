"""Metrics against closed forms and plain loops (design.md §4)."""

import math

import numpy as np
import pytest
from scipy.stats import binomtest

from mpdiff.eval.metrics import (
    chunk_join_velocity_jump,
    instrument_acceleration,
    instrument_energy,
    instrument_jerk,
    mode_entropy,
    path_length,
    rope_acceleration,
    success_interval,
    tissue_acceleration,
    true_jerk,
)

DT = 0.1


def test_resting_state_has_no_acceleration_energy_or_jerk() -> None:
    q = np.full((20, 4), 0.3)
    assert instrument_energy(q, DT) == 0 and instrument_jerk(q, DT) == 0 and true_jerk(q, DT) == 0


def test_constant_velocity_has_zero_acceleration_after_the_start() -> None:
    q = np.outer(np.arange(20), [0.01, -0.02])  # constant velocity from step 0
    a = instrument_acceleration(q, DT)
    np.testing.assert_allclose(a[2:], 0, atol=1e-9)
    np.testing.assert_allclose(a[1], [0.01 / DT**2, -0.02 / DT**2])  # the start from rest: q(-1) = q(0)


def test_quadratic_state_has_the_known_acceleration() -> None:
    c = np.array([0.003, -0.004])  # |c| = 0.005
    k = np.arange(30)[:, None]
    q = c * k**2
    norms = np.linalg.norm(instrument_acceleration(q, DT), axis=1)
    np.testing.assert_allclose(norms[2:], 2 * 0.005 / DT**2)  # away from the start
    # energy: the plain sum of those norms, written as a loop
    padded = np.concatenate([q[:1], q[:1], q])
    loop = sum(np.linalg.norm(padded[i + 2] - 2 * padded[i + 1] + padded[i]) / DT**2 for i in range(len(q)))
    assert instrument_energy(q, DT) == pytest.approx(loop)


def test_jerk_of_the_norm_and_of_the_vector_against_loops() -> None:
    rng = np.random.default_rng(0)
    q = np.cumsum(rng.normal(size=(25, 3)), axis=0) * 0.01
    a = instrument_acceleration(q, DT)
    norm_jerk = np.mean([abs(np.linalg.norm(a[k]) - np.linalg.norm(a[k - 1])) / DT for k in range(1, len(a))])
    vector_jerk = np.mean([np.linalg.norm(a[k] - a[k - 1]) / DT for k in range(1, len(a))])
    assert instrument_jerk(q, DT) == pytest.approx(norm_jerk)
    assert true_jerk(q, DT) == pytest.approx(vector_jerk)
    assert true_jerk(q, DT) >= instrument_jerk(q, DT)  # the triangle inequality


def test_path_length_of_a_straight_monotone_path_is_its_chord() -> None:
    t = np.sort(np.random.default_rng(1).uniform(0, 1, 40))
    x = np.array([10.0, -5.0, 2.0]) + np.outer(t, [3.0, 4.0, 12.0])
    assert path_length(x) == pytest.approx(13.0 * (t[-1] - t[0]))
    assert path_length(np.array([[0.0, 0, 0], [10.0, 0, 0], [0.0, 0, 0]])) == 20.0  # a step there and back


def test_tissue_and_rope_acceleration() -> None:
    v = np.zeros((10, 5, 3))
    v[5:, :, 0] = 2.0  # every node jumps by 2 mm/s once
    assert tissue_acceleration(v, DT) == pytest.approx(2.0 / DT / 9)
    p = np.zeros((10, 4, 3))
    p[:, :, 2] = 0.5 * 3.0 * (np.arange(10) * DT)[:, None] ** 2  # uniform acceleration 3 mm/s^2
    # the first two steps start from rest (positions repeated); afterwards exactly 3 mm/s^2
    padded_expected = np.r_[0.0, 0.5 * 3.0 * DT**2 / DT**2, [3.0] * 8]
    assert rope_acceleration(p, DT) == pytest.approx(padded_expected.mean())


def test_chunk_join_velocity_jump() -> None:
    q = np.zeros((24, 1))
    q[:12, 0] = np.arange(12) * 0.1  # chunk 1 at 1 unit/s
    q[12:, 0] = q[11, 0] + np.arange(1, 13) * 0.3  # chunk 2 at 3 units/s
    assert chunk_join_velocity_jump(q, DT, t_act=12) == pytest.approx(2.0)
    smooth = np.arange(24)[:, None] * 0.1
    assert chunk_join_velocity_jump(smooth, DT, t_act=12) == pytest.approx(0.0, abs=1e-9)


def test_wilson_interval_and_mode_entropy() -> None:
    rate, low, high = success_interval(45, 50)
    ci = binomtest(45, 50).proportion_ci(method="wilson")
    assert rate == 0.9 and low == pytest.approx(ci.low) and high == pytest.approx(ci.high)
    assert mode_entropy(list(range(24))) == pytest.approx(1.0)  # every mode once
    assert mode_entropy([3] * 10) == 0.0 and mode_entropy([]) == 0.0
    assert mode_entropy([0, 1]) == pytest.approx(math.log(2) / math.log(24))



def test_join_velocity_jump_of_a_controllers_joins() -> None:
    from mpdiff.eval.metrics import join_velocity_jump
    from mpdiff.tasks import get_task

    changes = np.array([[3.0, 4.0], [0.0, 1.0]])
    assert join_velocity_jump(changes) == pytest.approx(3.0) and join_velocity_jump(np.zeros((0, 2))) == 0.0
    view = get_task("oa").view()
    x, dv = np.array([0.45, 0.1]), np.array([0.2, -0.05])
    np.testing.assert_allclose(view.normalise_velocity(dv), view.normalise(x + dv) - view.normalise(x), atol=1e-12)
