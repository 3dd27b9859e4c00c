"""mpdiff.deploy.Controller on a simulated clock: MPD's setpoint stream is C1-continuous at every join, also when
a plan arrives late; the baselines' joins are measured; and a short real-time run with the planning thread."""

import time

import numpy as np
import pytest
import torch

import mpdiff
from mpdiff.agent import Agent
from mpdiff.data.normalize import Normalizer
from mpdiff.data.spec import DatasetSpec
from mpdiff.deploy import Controller

SCALE = np.array([0.5, 2.0])  # raw action = 0.5 / 2.0 x normalised + offset
OFFSET = np.array([1.0, -3.0])


def agent(name: str) -> Agent:
    torch.manual_seed(0)
    policy = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides={"t_act": 6})
    norm = Normalizer("minmax", {"pos": np.zeros(2), "action": OFFSET}, {"pos": np.ones(2), "action": SCALE})
    return Agent(policy, norm, DatasetSpec(dt=0.1, obs_keys=("pos",)))


def run(ctrl: Controller, seconds: float, latency_s, replan_every: int = 600) -> tuple[np.ndarray, np.ndarray]:  # noqa: ANN001
    """1 kHz setpoints, an observation every 100 ms, a plan every `replan_every` ms taking latency_s(i) s."""
    pos, vel, plans = [], [], 0
    for k in range(int(seconds * 1000)):
        t = k / 1000
        if k % 100 == 0:
            ctrl.observe({"pos": np.array([np.sin(t), np.cos(t)])}, t)
        if k % replan_every == 0:
            ctrl.replan(now=t, latency_s=latency_s(plans))
            plans += 1
        p, v = ctrl.setpoint(t)
        pos.append(p)
        vel.append(v)
    return np.array(pos), np.array(vel)


@pytest.mark.parametrize("name", ["mpd", "mpd_cm"])  # mpd_cm: the one-step MPD of mpdiff distill
def test_mpd_joins_are_c1_continuous_even_when_a_plan_is_late(name: str) -> None:
    latencies = [0.02, 0.02, 0.02, 0.05, 0.02, 0.02, 0.02]  # the 4th plan takes longer than the expected 20 ms
    ctrl = Controller(agent(name), start_pos=OFFSET, latency_s=0.02, clock=lambda: 0.0)
    pos, vel = run(ctrl, 4.0, lambda i: latencies[i])
    assert len(ctrl.joins) == 7 and ctrl.misses == 1 and [j.late for j in ctrl.joins].count(True) == 1
    for j in ctrl.joins:  # normalised units
        assert j.pos_jump / SCALE.min() < 1e-6 and j.vel_jump / SCALE.min() < 1e-4, j
    # the stream itself: 1 ms steps of the position agree with the commanded velocity everywhere, joins included
    step = np.diff(pos, axis=0) / 1e-3
    mid = 0.5 * (vel[1:] + vel[:-1])
    assert np.abs(step - mid).max() / SCALE.min() < 0.05
    assert np.abs(vel).max() > 0.1  # and it moves


def test_a_plan_slower_than_the_replanning_period_still_takes_over_before_the_next() -> None:
    """The first plan (no latency known yet) takes 0.8 s, longer than the 0.6 s between plans, so it is still
    waiting when the next is planned from its state: both must take over in turn, the first counted late (it was
    once dropped, and the stream jumped to the second)."""
    ctrl = Controller(agent("mpd"), start_pos=OFFSET, clock=lambda: 0.0)
    pos, vel = run(ctrl, 4.0, lambda i: 0.8 if i == 0 else 0.3)
    assert [round(j.t, 6) for j in ctrl.joins] == [0.8, 1.4, 2.0, 2.6, 3.2, 3.8]  # planned at 0, 0.6, .. + 0.8
    assert ctrl.misses == 1 and ctrl.joins[0].late
    assert all(j.pos_jump / SCALE.min() < 1e-6 and j.vel_jump / SCALE.min() < 1e-4 for j in ctrl.joins)
    assert np.abs(np.diff(pos, axis=0)).max() / SCALE.min() < 0.05  # no jump anywhere in the 1 kHz stream


@pytest.mark.parametrize("ensemble_m", [None, 0.01])
def test_a_baseline_plan_made_while_another_waits_starts_where_the_stream_will_be(ensemble_m) -> None:  # noqa: ANN001
    """As above for a baseline: the second plan starts from the state of the first as the stream will follow it,
    the average of the chunks with ensembling, not the waiting chunk alone (the stream once jumped there)."""
    ctrl = Controller(agent("dp_t"), start_pos=OFFSET, clock=lambda: 0.0, ensemble_m=ensemble_m)
    # plans every 0.3 s; the third takes 0.5 s and still waits (from 1.1 s) when the fourth is made at 0.9 s
    run(ctrl, 2.0, lambda i: 0.5 if i == 2 else 0.1, replan_every=300)
    assert [round(j.t, 6) for j in ctrl.joins][:4] == [0.1, 0.4, 1.1, 1.4]
    assert max(j.pos_jump for j in ctrl.joins) < 1e-9


@pytest.mark.parametrize("name", ["beso", "dp_t", "dp_c"])
def test_baseline_joins_are_measured(name: str) -> None:
    ctrl = Controller(agent(name), start_pos=OFFSET, latency_s=0.02, clock=lambda: 0.0)
    run(ctrl, 2.5, lambda i: 0.02)
    assert len(ctrl.joins) == 5 and ctrl.misses == 0
    assert max(j.pos_jump for j in ctrl.joins) < 1e-9  # linear from the commanded position: no position jump
    assert max(j.vel_jump for j in ctrl.joins) > 0  # but the velocity jumps, by this much


def test_the_planning_thread_never_blocks_the_1khz_stream() -> None:
    ctrl = Controller(agent("mpd"), start_pos=OFFSET, replan_every_s=0.3)
    plan = ctrl._plan
    ctrl._plan = lambda *a: (time.sleep(0.4), plan(*a))[1]  # a slow policy: 400 ms per chunk
    ctrl.observe({"pos": np.zeros(2)})
    ctrl.start()
    try:
        start, k, longest = time.monotonic(), 0, 0.0
        while time.monotonic() - start < 1.5 or (len(ctrl.joins) < 3 and time.monotonic() - start < 20):
            t = time.monotonic()
            if k % 100 == 0:
                ctrl.observe({"pos": np.zeros(2)}, t)
            pos, vel = ctrl.setpoint(t)
            assert np.isfinite(pos).all() and np.isfinite(vel).all()
            longest = max(longest, time.monotonic() - t)
            k += 1
            time.sleep(max(0.0, start + k * 1e-3 - time.monotonic()))
    finally:
        ctrl.stop()
    # A setpoint never waits for the 400 ms planner; half of it leaves room for a loaded machine's scheduler,
    # which stalled this loop for up to 0.11 s with four processes on 2 cores.
    assert longest < 0.2
    assert len(ctrl.joins) >= 3 and ctrl.misses >= 1  # the first plan is late (no latency known yet), counted
    assert all(j.pos_jump / SCALE.min() < 1e-6 and j.vel_jump / SCALE.min() < 1e-4 for j in ctrl.joins)


def btm_agent() -> Agent:
    """A tiny MPD agent for BTM's short test episodes: one 2-D observation, 4-D actions, t_act 3."""
    a = agent("mpd")
    a.spec = DatasetSpec(dt=0.1, obs_keys=("left_pd_state",))
    a.policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=4, preset="tiny", overrides={"t_act": 3}).eval()
    a.normalizer = Normalizer("minmax", {"left_pd_state": np.zeros(2), "action": np.zeros(4)},
                              {"left_pd_state": np.ones(2), "action": np.full(4, 20.0)})
    return a


def test_a_rollout_through_the_controller_executes_its_stream() -> None:
    """A rollout through the controller (`mpdiff eval --controller`) on a short BTM episode runs to its end,
    executes the controller's 50 Hz stream, and counts the first plan (no latency known yet) as late. The
    continuity of the stream is the controller's (the tests above)."""
    from envfactories import short_env

    from mpdiff.eval.rollout import RolloutConfig, rollout

    a = btm_agent()
    cfg = RolloutConfig(task="btm", episodes=1, workers=1, control_hz=50, controller=True)
    (ep,) = rollout(a, cfg, progress=False, make_env=short_env)
    assert ep.failure is None and ep.late_plans >= 1 and ep.chunks >= 2
    stream = np.concatenate(ep.stream)  # (steps x 5, 4) setpoints at 50 Hz
    assert stream.shape == (1 + ep.steps * 5, 4) and np.isfinite(stream).all()  # the start, then 5 per step
    # the metrics take the joins where the controller switched (not every t_act steps): MPD's are C1
    from mpdiff.eval.evaluate import episode_records
    from mpdiff.tasks import get_task

    (record,), _ = episode_records([ep], get_task("btm").view(), 3, 5, 50.0)
    assert len(ep.join_vel_changes) >= 1
    m = record["metrics"]
    assert m["hr_chunk_join_velocity_jump"] < 1e-6 and m["chunk_join_velocity_jump"] < 1e-6


@pytest.mark.parametrize("latency", [0.0, 0.2])
def test_a_rollout_through_the_controller_with_a_simulated_latency_switches_that_much_later(latency: float,
                                                                                          monkeypatch) -> None:  # noqa: ANN001
    """`mpdiff eval --controller --latency MS`: every plan takes the given time on the simulated clock, whatever
    the machine, so none is late and each takes over that long after the time it was planned at (0: at once)."""
    from envfactories import short_env

    import mpdiff.deploy
    from mpdiff.eval.rollout import RolloutConfig, rollout

    starts = []  # (planned at, took over at) per plan

    class Recording(mpdiff.deploy.Controller):
        def replan(self, now: float | None = None, latency_s: float | None = None) -> None:
            super().replan(now, latency_s)
            starts.append((now, self.recent[-1].t0))

    monkeypatch.setattr(mpdiff.deploy, "Controller", Recording)
    a = btm_agent()
    cfg = RolloutConfig(task="btm", episodes=1, workers=1, control_hz=50, controller=True, latency_s=latency)
    (ep,) = rollout(a, cfg, progress=False, make_env=short_env)
    assert ep.failure is None and ep.late_plans == 0 and len(starts) >= 2
    assert all(abs(t0 - now - latency) < 1e-9 for now, t0 in starts)
    with pytest.raises(mpdiff.errors.InputError, match="--latency"):
        RolloutConfig(task="btm", latency_s=0.2)  # without --controller


def test_a_rollout_through_the_controller_can_ensemble_the_baselines_chunks(monkeypatch) -> None:  # noqa: ANN001
    """`mpdiff eval --controller --ensemble-m M --t-act 1`: a baseline re-plans every step and executes the average of
    the chunks that cover each step (ACT), so from the second plan on the stream follows an EnsemblePlan of several
    chunks; the option needs the controller."""
    from envfactories import short_env

    import mpdiff.deploy
    from mpdiff.eval.rollout import RolloutConfig, rollout

    members = []  # how many chunks the stream averaged after each plan took over

    class Recording(mpdiff.deploy.Controller):
        def replan(self, now: float | None = None, latency_s: float | None = None) -> None:
            super().replan(now, latency_s)
            plan = self.stream.plan  # the one followed now (a new plan waits for its start)
            members.append(len(plan.plans) if isinstance(plan, mpdiff.deploy.EnsemblePlan) else 0)

    monkeypatch.setattr(mpdiff.deploy, "Controller", Recording)
    a = btm_agent()
    a.policy = mpdiff.make_policy("dp_t", obs_dim=2, action_dim=4, preset="tiny").eval()
    cfg = RolloutConfig(task="btm", episodes=1, workers=1, t_act=1, controller=True, latency_s=0.0, ensemble_m=0.01)
    (ep,) = rollout(a, cfg, progress=False, make_env=short_env)
    assert ep.failure is None and ep.chunks >= 3
    assert max(members) >= 3  # several overlapping chunks averaged (none: 0 throughout)
    with pytest.raises(mpdiff.errors.InputError, match="--ensemble-m"):
        RolloutConfig(task="btm", ensemble_m=0.01)  # without --controller


def test_temporal_ensembling_averages_the_chunks_that_cover_a_time() -> None:
    from mpdiff.deploy import EnsemblePlan, LinearPlan

    old = LinearPlan(np.array([[1.0], [2.0]]), t0=0.0, dt=0.1, pos=np.array([0.0]))  # 0 -> 1 -> 2 over 0.2 s
    new = LinearPlan(np.array([[5.0], [5.0]]), t0=0.1, dt=0.1, pos=np.array([1.0]))  # 1 -> 5 -> 5 from 0.1 s
    plan = EnsemblePlan([old, new], m=0.5)
    w = np.exp(-0.5)  # the oldest weighs 1, the next exp(-m)
    pos, vel = plan.at(0.15)
    assert pos[0] == pytest.approx((1.5 + w * 3.0) / (1 + w)) and vel[0] == pytest.approx((10 + w * 40) / (1 + w))
    assert plan.at(0.25)[0][0] == pytest.approx(5.0)  # after the old chunk's end only the new one is left
    # the baselines' joins with ensembling are measured, like those without
    ctrl = Controller(agent("dp_t"), start_pos=OFFSET, latency_s=0.02, clock=lambda: 0.0, ensemble_m=0.01)
    run(ctrl, 2.5, lambda i: 0.02)
    assert len(ctrl.joins) == 5 and all(np.isfinite([j.pos_jump, j.vel_jump]).all() for j in ctrl.joins)


def test_a_handed_over_mpd_plan_passes_through_the_commanded_state_and_keeps_its_timing() -> None:
    from mpdiff.deploy import ProDMPPlan

    a = agent("mpd")
    prodmp = a.policy.prodmp
    params = np.random.default_rng(0).normal(size=prodmp.num_params)
    plan = ProDMPPlan.start(prodmp, params, 1.0, OFFSET, np.array([0.3, -0.2]), OFFSET, SCALE)
    t = 1.0 + 0.25 * prodmp.tau  # handed over a quarter of tau after the observation it was planned from
    pos, vel = plan.at(t)
    target_pos, target_vel = pos + np.array([0.02, -0.05]), vel + np.array([-0.4, 0.1])
    handed = plan.handed_over(t, target_pos, target_vel)
    assert (handed.t0, handed.origin) == (t, 1.0)
    np.testing.assert_allclose(handed.at(t)[0], target_pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(handed.at(t)[1], target_vel, rtol=0, atol=1e-7)
    # the difference decays: a tau and a half later the handed-over plan is back on the original one
    gap = np.abs(np.array(handed.at(t + 1.5 * prodmp.tau)[0]) - plan.at(t + 1.5 * prodmp.tau)[0]) / SCALE
    assert gap.max() < 0.01 * 0.05 / SCALE.min()


@pytest.mark.parametrize("name", ["dp_t", "mpd"])
def test_a_slow_plan_keeps_the_time_of_its_observation(name: str) -> None:
    """With 0.22 s of inference (2.2 control steps), a baseline's action k is still commanded at t_o + (k + 1) dt,
    the actions already past are skipped, and MPD's ProDMP keeps t_o as its time zero."""
    ctrl = Controller(agent(name), start_pos=OFFSET, latency_s=0.22, clock=lambda: 0.0)
    for k in range(4):
        ctrl.observe({"pos": np.array([np.sin(k / 10), np.cos(k / 10)])}, k / 10)
    t_obs = 0.3
    ctrl.replan(now=t_obs, latency_s=0.22)
    plan = ctrl.recent[-1]
    assert not plan.late and plan.t0 == pytest.approx(t_obs + 0.22) and plan.origin == t_obs
    if name == "dp_t":
        assert len(plan.knots) == len(plan.chunk) - 2 + 1  # actions 0 and 1 were due before t_o + 0.22 + dt / 2
        for k in range(3, len(plan.chunk)):
            np.testing.assert_allclose(ctrl.setpoint(t_obs + (k + 1) * 0.1)[0], plan.chunk[k], rtol=0, atol=1e-12)
