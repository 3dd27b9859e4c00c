"""One-step MPD (policies/consistency.py, mpdiff distill): the boundary condition, the start from the teacher, the
EMA target, the consistency loss, one network call per chunk, and the command from a teacher run to a student
run that loads, resumes and predicts like any run."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import mpdiff
from mpdiff.cli import main
from mpdiff.distill import initialise_from_teacher


def _write_demos(folder: Path, num: int = 6, steps: int = 40) -> Path:
    """Smooth 2-D reaching demonstrations: the observation is the position, the action the next position."""
    rng = np.random.default_rng(0)
    for i in range(num):
        goal = rng.uniform(-1, 1, 2)
        t = np.linspace(0, 1, steps + 1)[:, None]
        path = (goal * (3 * t**2 - 2 * t**3)).astype(np.float32)
        demo = folder / f"demo_{i:03d}"
        demo.mkdir(parents=True)
        np.savez(demo / "obs.npz", path[:-1])
        np.savez(demo / "action.npz", path[1:])
    (folder / "dataset.yaml").write_text("dt: 0.1\nobs_keys: [obs]\naction_key: action\n")
    return folder


def _adam_losses(student: torch.nn.Module, batch: dict, steps: int) -> list[float]:
    """The loss of the same batch and draws over `steps` Adam steps (lr 1e-3) of the student's network."""
    optimiser = torch.optim.Adam(student.net.parameters(), lr=1e-3)
    losses = []
    for _ in range(steps):
        loss = student.compute_loss(batch, generator=torch.Generator().manual_seed(1))
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return losses


@pytest.fixture(scope="module")
def teacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("distill")
    data = _write_demos(base / "data")
    run = base / "teacher"
    assert main(["train", "--data", str(data), "--policy", "mpd", "--preset", "tiny", "--steps", "30",
                 "--out", str(run), "--no-progress", "--train.val_every=10"]) == 0
    return run


def test_at_sigma_min_the_student_is_the_prodmp_nearest_its_input_whatever_the_network() -> None:
    torch.manual_seed(0)
    student = mpdiff.make_policy("mpd_cm", obs_dim=3, action_dim=2, preset="tiny").eval()
    x, state = torch.randn(4, 12, 2), torch.randn(4, student.config.t_obs, 3)
    pos, vel = torch.randn(4, 2), torch.randn(4, 2)
    sigma_min = torch.full((4,), student.config.diffusion.sigma_min)
    nearest = student.prodmp.decode(student.prodmp.fit(x, pos, vel), pos, vel)
    with torch.no_grad():
        before, _ = student.consistency(x, sigma_min, state, pos, vel)
        for p in student.net.parameters():
            p.normal_()
        after, _ = student.consistency(x, sigma_min, state, pos, vel)
        far, _ = student.consistency(x, sigma_min * 40, state, pos, vel)
    torch.testing.assert_close(before, nearest, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(after, nearest, rtol=1e-5, atol=1e-5)
    assert (far - nearest).abs().max() > 1e-2  # away from sigma_min the network speaks


def test_the_target_network_is_an_ema_of_the_student() -> None:
    student = mpdiff.make_policy("mpd_cm", obs_dim=3, action_dim=2, preset="tiny",
                                 overrides={"consistency.target_decay": 0.9})
    with torch.no_grad():
        for p in student.net.parameters():
            p.add_(1.0)
    old = [p.clone() for p in student.target.parameters()]
    student.update_target()
    for t, o, p in zip(student.target.parameters(), old, student.net.parameters(), strict=True):
        torch.testing.assert_close(t, 0.9 * o + 0.1 * p)
    assert not any(p.requires_grad for p in student.target.parameters())
    assert all(p.requires_grad for p in student.net.parameters())


def test_student_starts_from_the_teacher_and_samples_with_one_network_call(teacher: Path) -> None:
    from mpdiff.distill import distill_config

    cfg = distill_config(teacher)
    assert cfg.policy_name == "mpd_cm" and cfg.policy["consistency"]["teacher"] == str(teacher.resolve())
    student = mpdiff.policies.registry.build_policy("mpd_cm", mpdiff.policies.registry.from_dict(
        mpdiff.policies.registry.POLICIES["mpd_cm"][0], cfg.policy))
    initialise_from_teacher(student)
    t = student.teacher()
    for name, value in t.net.state_dict().items():
        assert torch.equal(student.net.state_dict()[name], value)
        assert torch.equal(student.target.state_dict()[name], value)
    calls = []
    student.net.register_forward_hook(lambda *_: calls.append(1))
    obs, pos, vel = torch.randn(2, student.config.t_obs, 2), torch.randn(2, 2), torch.zeros(2, 2)
    chunk = student.predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (2, 12, 2) and len(calls) == 1
    params = student.predict_params(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(student.prodmp.decode(params, pos, vel), chunk)


def test_the_consistency_loss_trains_and_validation_leaves_the_target_alone(teacher: Path) -> None:
    from mpdiff.config import from_dict
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.distill import distill_config
    from mpdiff.policies.registry import POLICIES, build_policy

    cfg = distill_config(teacher, overrides={"consistency.method": "distillation"})
    student = build_policy("mpd_cm", from_dict(POLICIES["mpd_cm"][0], cfg.policy))
    initialise_from_teacher(student)
    c = student.config
    g = torch.Generator().manual_seed(0)
    batch = bimodal_batch(32, c.t_obs, c.t_pred, c.dt, g)
    target = [p.clone() for p in student.target.parameters()]
    with torch.no_grad():
        student.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    assert all(torch.equal(a, b) for a, b in zip(target, student.target.parameters(), strict=True))
    # a small gradient step lowers the loss of the same batch, levels and noise (a descent direction)
    losses = []
    for _ in range(2):
        loss = student.compute_loss(batch, generator=torch.Generator().manual_seed(1))
        student.zero_grad()
        loss.backward()
        with torch.no_grad():
            for p in student.net.parameters():
                p.sub_(1e-2 * p.grad)
        losses.append(loss.item())
    assert np.isfinite(losses).all() and 0 < losses[1] < losses[0]
    assert all(p.grad is None for p in student.target.parameters())  # no gradient through the target


def test_distill_command_writes_a_run_that_loads_resumes_and_predicts(teacher: Path, tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "student"
    args = ["distill", str(teacher), "--out", str(out), "--steps", "4", "--no-progress", "--train.checkpoint_every=2",
            "--train.val_every=2"]
    assert main(args) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["policy_name"] == "mpd_cm" and config["train"]["steps"] == 4
    # the same split and normaliser as the teacher's
    assert (out / "normalizer.json").read_text() == (teacher / "normalizer.json").read_text()
    agent = mpdiff.load(out, checkpoint="last")
    assert type(agent.policy).__name__ == "MPDConsistencyPolicy"
    obs = torch.randn(1, agent.policy.config.t_obs, 2)
    assert agent.policy.predict(obs, torch.zeros(1, 2), torch.zeros(1, 2)).shape == (1, 12, 2)
    # again with more steps: resumes from `last`
    assert main([*args[:5], "6", *args[6:]]) == 0
    assert "(resumed)" in capsys.readouterr().out
    assert json.loads((out / "checkpoints" / "last" / "state.json").read_text())["step"] == 6
    # an MPD run only
    student_of_student = main(["distill", str(out), "--out", str(tmp_path / "s2"), "--no-progress"])
    assert student_of_student == 2


def test_the_boundary_skip_has_its_width() -> None:
    d = {}
    for w in (0.0, 0.05):
        student = mpdiff.make_policy("mpd_cm", obs_dim=3, action_dim=2, preset="tiny",
                                     overrides={"consistency.boundary_sigma": w})
        sigma = torch.tensor([0.05, 0.1, 1.0, 10.0])
        d[w] = student.boundary_skip(sigma)
        width = w or student.config.diffusion.sigma_data
        torch.testing.assert_close(d[w], width**2 / ((sigma - 0.05) ** 2 + width**2))
    assert d[0.0][0] == d[0.05][0] == 1.0 and d[0.05][2] < 0.01 < d[0.0][2]  # the narrow one lets F speak at 1


def test_consistency_training_regresses_onto_the_target_network_at_the_noised_demonstration() -> None:
    """consistency.method=training (no teacher): the aim is f_target(target + sigma_n eps) with the eps of
    x_{n+1} = target + sigma_{n+1} eps, an independent computation of the same draws; and a few gradient steps
    lower the loss."""
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.diffusion.karras import append_dims

    torch.manual_seed(0)
    student = mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                                 overrides={"consistency.method": "training"}).train()
    c = student.config
    batch = bimodal_batch(32, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(0))
    with torch.no_grad():
        loss = student.compute_loss(batch, generator=torch.Generator().manual_seed(1))  # no teacher needed
        g = torch.Generator().manual_seed(1)  # the same draws, in the loss's order
        target, pos, vel = batch["action"][:, -c.t_pred:], batch["init_pos"], batch["init_vel"]
        n = torch.randint(0, len(student.levels) - 1, (32,), generator=g)
        sigma, sigma_up = student.levels[n].float(), student.levels[n + 1].float()
        eps = torch.randn(target.shape, generator=g)
        state = student.encode(batch["obs"])
        aim, _ = student.consistency(target + append_dims(sigma, 3) * eps, sigma, state, pos, vel, net=student.target)
        out, _ = student.consistency(target + append_dims(sigma_up, 3) * eps, sigma_up, state, pos, vel)
    assert loss.item() == pytest.approx((out - aim).pow(2).mean().item(), rel=1e-5)
    losses = _adam_losses(student, batch, 30)
    assert np.isfinite(losses).all() and losses[-1] < losses[0]
    with pytest.raises(mpdiff.errors.InputError, match="no teacher"):  # a distillation still needs its teacher
        mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny").compute_loss(batch)


def test_train_command_trains_a_consistency_model_from_scratch(tmp_path: Path) -> None:
    data = _write_demos(tmp_path / "data")
    run = tmp_path / "ct"
    assert main(["train", "--data", str(data), "--policy", "mpd_cm", "--preset", "tiny", "--steps", "4",
                 "--out", str(run), "--no-progress", "--consistency.method=training"]) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["policy_name"] == "mpd_cm" and config["policy"]["consistency"]["method"] == "training"
    agent = mpdiff.load(run, checkpoint="last")
    assert agent.policy.config.consistency.sample_steps == 1


def test_a_tasks_refinements_of_mpd_apply_to_its_one_step_form(tmp_path: Path) -> None:
    from mpdiff.train import resolve_config

    data = _write_demos(tmp_path / "data")
    mpd, _ = resolve_config(str(data), "mpd", "cpu", task="btm")
    cm, _ = resolve_config(str(data), "mpd_cm", "cpu", task="btm")
    assert mpd.policy["t_act"] == cm.policy["t_act"] == 6  # presets/tasks.yaml: btm, cpu, mpd


def test_direct_distillation_regresses_one_call_onto_the_teachers_whole_sampler_from_the_same_noise(
        teacher: Path) -> None:
    """consistency.method=direct: the loss is the distance between the student's and the teacher's `predict` for
    the same generator (each draws its unit noise first), computed here through the public calls; a few
    gradient steps lower it, and only one-step sampling is allowed."""
    from mpdiff.config import from_dict
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.distill import distill_config
    from mpdiff.policies.registry import POLICIES, build_policy

    cfg = distill_config(teacher)  # direct is mpdiff distill's default, sampling the steadiest of 4 draws
    assert cfg.policy["consistency"]["method"] == "direct" and cfg.policy["consistency"]["pick"] == 4
    cfg = distill_config(teacher, overrides={"consistency.pick": 1})  # predict: the one call the loss trains
    student = build_policy("mpd_cm", from_dict(POLICIES["mpd_cm"][0], cfg.policy))
    initialise_from_teacher(student)
    c = student.config
    batch = bimodal_batch(16, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(0))
    obs, pos, vel = batch["obs"], batch["init_pos"], batch["init_vel"]
    with torch.no_grad():
        loss = student.compute_loss(batch, generator=torch.Generator().manual_seed(1))
    aim = student.teacher().predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    out = student.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    assert loss.item() > 1e-6  # the teacher's 3 steps are not its first call
    assert loss.item() == pytest.approx((out - aim).pow(2).mean().item(), rel=1e-4)
    losses = _adam_losses(student, batch, 20)
    assert np.isfinite(losses).all() and losses[-1] < 0.5 * losses[0]
    with pytest.raises(ValueError, match="at most diffusion.num_steps"):
        mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                           overrides={"consistency.method": "direct", "consistency.sample_steps": 4})
    with pytest.raises(ValueError, match="at most diffusion.num_steps"):
        mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                           overrides={"consistency.method": "direct", "consistency.sample_steps": 2,
                                      "consistency.level_stride": 3})


@pytest.mark.parametrize("stride", [1, 2])
def test_a_two_call_direct_student_regresses_each_call_onto_the_teachers_sampler_from_its_input(
        teacher: Path, stride: int) -> None:
    """consistency.sample_steps=2 with method direct: half the batch trains the call from sigma_max as above; the
    other half samples the student's first call, re-noises it to the teacher's level `stride` and regresses the
    student's call there onto the teacher's Euler steps from that very chunk, written out here step by step. The
    student's `predict` from the same draws is that second call's chunk."""
    from mpdiff.config import from_dict
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.distill import distill_config
    from mpdiff.policies.registry import POLICIES, build_policy

    cfg = distill_config(teacher, overrides={"consistency.sample_steps": 2, "consistency.level_stride": stride})
    student = build_policy("mpd_cm", from_dict(POLICIES["mpd_cm"][0], cfg.policy)).eval()
    initialise_from_teacher(student)
    c, teach = student.config, student.teacher()
    sigmas = c.diffusion.sigmas().tolist()  # the teacher's levels, sigma_max .. sigma_min, 0
    assert student.sample_levels.tolist() == [sigmas[0], sigmas[stride]] and c.diffusion.sampler == "euler"
    batch = bimodal_batch(16, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(0))
    obs, pos, vel = batch["obs"], batch["init_pos"], batch["init_vel"]
    with torch.no_grad():
        loss = student.compute_loss(batch, generator=torch.Generator().manual_seed(1))
        g = torch.Generator().manual_seed(1)
        shape = (8, c.t_pred, c.action_dim)
        first, second = slice(0, 8), slice(8, 16)
        state = student.encode(obs)
        noise = torch.randn(shape, generator=g)
        out0, _ = student.consistency(noise * sigmas[0], torch.full((8,), sigmas[0]), state[first], pos[first],
                                      vel[first])
        aim0 = teach.predict(obs[first], pos[first], vel[first], generator=torch.Generator().manual_seed(1))
        after_part0 = g.get_state()
        noise, eps = torch.randn(shape, generator=g), torch.randn(shape, generator=g)
        chunk, _ = student.consistency(noise * sigmas[0], torch.full((8,), sigmas[0]), state[second], pos[second],
                                       vel[second])
        x = chunk + eps * (sigmas[stride] ** 2 - c.diffusion.sigma_min**2) ** 0.5
        out1, _ = student.consistency(x, torch.full((8,), sigmas[stride]), state[second], pos[second], vel[second])
        aim1 = x
        for sigma, sigma_next in zip(sigmas[stride:-1], sigmas[stride + 1:], strict=True):  # the teacher's Euler
            denoised, _ = teach.denoise(aim1, torch.full((8,), sigma), state[second], pos[second], vel[second])
            aim1 = aim1 + (sigma_next - sigma) * (aim1 - denoised) / sigma
        g.set_state(after_part0)
        sampled = student.predict(obs[second], pos[second], vel[second], generator=g)
    expected = 0.5 * (out0 - aim0).pow(2).mean() + 0.5 * (out1 - aim1).pow(2).mean()
    assert (out1 - aim1).pow(2).mean() > 1e-8  # the second part is not trivially zero
    assert loss.item() == pytest.approx(expected.item(), rel=1e-4)
    torch.testing.assert_close(sampled, out1, atol=1e-4, rtol=1e-4)  # its condition is batched: other rounding
    student.train()
    losses = _adam_losses(student, batch, 20)
    assert np.isfinite(losses).all() and losses[-1] < 0.5 * losses[0]


def test_the_velocity_term_adds_the_distance_of_the_chunks_velocities(teacher: Path) -> None:
    """consistency.velocity_weight = lambda: the direct loss grows by lambda times the mean squared difference of
    the two chunks' velocities times dt, here by central differences of their positions (an independent
    computation of the velocity)."""
    from mpdiff.config import from_dict
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.distill import distill_config
    from mpdiff.policies.registry import POLICIES, build_policy

    def student(weight: float) -> torch.nn.Module:
        cfg = distill_config(teacher, overrides={"consistency.velocity_weight": weight, "consistency.pick": 1})
        policy = build_policy("mpd_cm", from_dict(POLICIES["mpd_cm"][0], cfg.policy))
        initialise_from_teacher(policy)
        return policy

    plain, weighted = student(0.0), student(2.0)
    c = plain.config
    batch = bimodal_batch(8, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(0))
    obs, pos, vel = batch["obs"], batch["init_pos"], batch["init_vel"]
    with torch.no_grad():
        base = plain.compute_loss(batch, generator=torch.Generator().manual_seed(1)).item()
        total = weighted.compute_loss(batch, generator=torch.Generator().manual_seed(1)).item()
        out = plain.predict_params(obs, pos, vel, generator=torch.Generator().manual_seed(1))
        aim = plain.teacher().predict_params(obs, pos, vel, generator=torch.Generator().manual_seed(1))
        times, h = plain.prodmp.default_times().float(), 1e-3

        def velocity(params: torch.Tensor) -> torch.Tensor:
            up = plain.prodmp.decode(params, pos, vel, times=times + h)
            down = plain.prodmp.decode(params, pos, vel, times=times - h)
            return (up - down) / (2 * h)

        extra = ((velocity(out) - velocity(aim)) * c.dt).pow(2).mean().item()
    assert extra > 1e-6
    assert total - base == pytest.approx(2.0 * extra, rel=2e-3)
    with pytest.raises(ValueError, match="velocity_weight"):
        mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                           overrides={"consistency.velocity_weight": -1.0})


def test_a_deeper_student_starts_as_its_teacher_and_trains_its_extra_layers(teacher: Path) -> None:
    """--net.n_layers above the teacher's: the teacher's layers come first, the extra ones start as the identity,
    so the student's first call equals a same-size student's; a training step moves the extra layers; below it, the
    student keeps the teacher's first layers; a student of another width is refused with a clear error."""
    from mpdiff.config import from_dict
    from mpdiff.data.toy import bimodal_batch
    from mpdiff.distill import distill_config
    from mpdiff.errors import InputError
    from mpdiff.policies.registry import POLICIES, build_policy

    def student(**overrides: object) -> torch.nn.Module:
        cfg = distill_config(teacher, overrides=overrides)
        return build_policy("mpd_cm", from_dict(POLICIES["mpd_cm"][0], cfg.policy))

    same = student()
    layers = same.config.net.n_layers
    deep = student(**{"net.n_layers": layers + 2})
    initialise_from_teacher(same)
    initialise_from_teacher(deep)
    assert len(deep.net.blocks) == layers + 2 and len(deep.target.blocks) == layers + 2
    obs, pos, vel = torch.randn(3, same.config.t_obs, 2), torch.randn(3, 2), torch.zeros(3, 2)
    for policy in (same, deep):
        policy.eval()
    a = same.predict_params(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    b = deep.predict_params(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    extra = deep.net.blocks[layers].mlp[3].weight
    assert torch.count_nonzero(extra) == 0
    deep.train()
    c = deep.config
    batch = bimodal_batch(8, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(0))
    _adam_losses(deep, batch, 2)
    assert torch.count_nonzero(extra) > 0
    # below the teacher's: its first layers and the readout after its last
    shallow = student(**{"net.n_layers": layers - 1})
    initialise_from_teacher(shallow)
    state, taught = shallow.net.state_dict(), same.teacher().net.state_dict()
    assert len(shallow.net.blocks) == layers - 1 and all(torch.equal(state[k], taught[k]) for k in state)
    with pytest.raises(InputError, match="only net.n_layers"):
        initialise_from_teacher(student(**{"net.d_model": 2 * same.config.net.d_model}))


def test_steadiest_is_the_draw_whose_chunk_moved_least() -> None:
    from mpdiff.policies.consistency import steadiest

    rng = np.random.default_rng(0)
    chunks, twins = rng.normal(size=(5, 4, 12, 2)), rng.normal(size=(5, 4, 12, 2))
    twins[:, 2] = chunks[:, 2] + 1e-3  # the third draw hardly moves
    twins[3, 1] = chunks[3, 1]  # ... but in sample 3 the second does not move at all
    expected = [int(np.argmin([np.sum((c - t) ** 2) for c, t in zip(cs, ts, strict=True)]))
                for cs, ts in zip(chunks, twins, strict=True)]
    assert expected == [2, 2, 2, 1, 2]
    assert steadiest(torch.from_numpy(chunks), torch.from_numpy(twins)).tolist() == expected


def test_pick_samples_the_steadiest_of_its_draws_in_one_network_call(teacher: Path, tmp_path: Path) -> None:
    """consistency.pick = 4: predict draws 4 unit noises and 4 nudges from the generator, calls the network once,
    and returns the draw whose chunk moves least when its noise is nudged, recomputed here draw by draw through
    the one-step sampler from each noise; `mpdiff eval --pick` is refused for a multi-step MPD run."""
    policy = mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                                overrides={"consistency.method": "direct", "consistency.pick": 4}).eval()
    c = policy.config
    obs, pos, vel = torch.randn(3, c.t_obs, 2), torch.randn(3, 2), torch.randn(3, 2)
    calls = []
    hook = policy.net.register_forward_hook(lambda *_: calls.append(1))
    chunk = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (3, c.t_pred, 2) and len(calls) == 1
    hook.remove()
    g = torch.Generator().manual_seed(0)
    eps, u = torch.randn(3, 4, c.t_pred, 2, generator=g), torch.randn(3, 4, c.t_pred, 2, generator=g)
    with torch.no_grad():
        state = policy.encode(obs)
        for b in range(3):
            one = [policy._sample_params(state[b:b + 1].expand(4, -1, -1), pos[b:b + 1].expand(4, -1),
                                         vel[b:b + 1].expand(4, -1), None, noise)[0] for noise in
                   (eps[b], eps[b] + c.consistency.pick_delta * u[b])]
            moved = (one[0] - one[1]).pow(2).flatten(1).sum(1)
            assert moved.unique().numel() == 4  # no ties: the pick is well defined
            torch.testing.assert_close(chunk[b], one[0][moved.argmin()], atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match="sample_steps must be 1"):
        mpdiff.make_policy("mpd_cm", obs_dim=2, action_dim=2, preset="tiny",
                           overrides={"consistency.pick": 4, "consistency.sample_steps": 2})
    assert main(["eval", str(teacher), "--task", "btm", "--episodes", "1", "--pick", "4",
                 "--out", str(tmp_path / "r.json"), "--no-progress"]) == 2
