"""Policies: shapes, argument checks, determinism, and that each one learns a bimodal task and samples both modes."""

import functools

import numpy as np
import pytest
import torch

import mpdiff
from mpdiff.data.toy import AMPLITUDE, bimodal_batch, mode_paths
from mpdiff.nets.conditions import batched_conditions
from mpdiff.policies.base import dense_times, interpolate_linear

POLICIES = ["mpd", "beso", "dp_t", "dp_c"]
# Test variants: name -> (policy, overrides). mpd_mlp and mpd_unet are MPD with the FiLM-MLP and the U-Net
# backbone, both also seeing their start.
VARIANTS = {name: (name, {}) for name in POLICIES}
VARIANTS["mpd_mlp"] = ("mpd", {"backbone": "mlp", "condition_on_init": True})
VARIANTS["mpd_unet"] = ("mpd", {"backbone": "unet", "condition_on_init": True})


def train(policy: mpdiff.policies.base.Policy, steps: int, seed: int = 0) -> list[float]:
    c = policy.config
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(policy.param_groups(), lr=c.optim.lr, betas=c.optim.betas, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        batch = bimodal_batch(c.optim.batch_size, c.t_obs, c.t_pred, c.dt, g)
        loss = policy.compute_loss(batch, generator=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses


# Training steps per variant: the fewest that pass every check below on training seeds 0, 1 and 2 with a margin
# (this file's `train`, seeds 0-2 in place of 0, 2026-12-17): MPD's 3 Euler steps leave 27-31 % of samples
# between the modes after 700 steps, hence 1000; DP-C's median error is 0.21-0.24 after 250 steps and 0.06-0.12
# after 400; after their steps here BESO's is 0.05, DP-T's 0.02, MPD's U-Net 0.06-0.07. The FiLM-MLP MPD, not a
# paper model and not a preset's default, is not trained here (the suite's time, issue 17): `python
# benchmarks/toy_bimodal.py mpd --steps 700 --seeds 3 --backbone=mlp --condition_on_init=true` gives nearest-mode
# errors 0.057, 0.073, 0.061 with 47-54 % of samples going right (2026-12-17); its structural tests below run
# untrained.
STEPS = {"mpd": 1000, "mpd_mlp": 0, "beso": 600, "dp_t": 500, "dp_c": 400, "mpd_unet": 250}
LEARNERS = [name for name in VARIANTS if STEPS[name] > 0]


@functools.cache
def trained(name: str) -> tuple[mpdiff.policies.base.Policy, list[float]]:
    """Variant `name` trained on the toy task (once per process) and its training losses."""
    policy_name, overrides = VARIANTS[name]
    torch.manual_seed(0)
    policy = mpdiff.make_policy(policy_name, obs_dim=2, action_dim=2, preset="tiny",
                                overrides={"t_obs": 2, **overrides})
    return policy, train(policy, steps=STEPS[name]) if STEPS[name] else []


def each(names) -> list:
    """`names` as parameters whose tests pytest-xdist keeps on one worker (the README's `-n auto`), so that each
    variant trains once."""
    return [pytest.param(name, marks=pytest.mark.xdist_group(f"toy-{name}")) for name in names]


@pytest.mark.long
@pytest.mark.parametrize("name", each(LEARNERS))
def test_learns_both_modes(name: str) -> None:
    policy, losses = trained(name)
    c = policy.config
    assert sum(losses[-50:]) / 50 < 0.7 * sum(losses[:5]) / 5, "training loss did not fall"
    n = 128
    batch = bimodal_batch(n, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(1))
    chunk = policy.predict(batch["obs"], batch["init_pos"], batch["init_vel"],
                           generator=torch.Generator().manual_seed(2))
    assert chunk.shape == (n, c.t_pred, 2)
    modes = mode_paths(c.t_pred, c.dt)
    rmse = ((chunk[:, None] - modes[None]) ** 2).mean(dim=(2, 3)).sqrt()  # (n, 2) to left and right
    nearest = rmse.argmin(dim=1)
    right_share = nearest.float().mean().item()
    assert 0.2 < right_share < 0.8, f"{name}: {right_share:.0%} of samples go right; both modes must appear"
    # Close to a mode path: the mean of the two modes (what a collapsed policy gives) is 0.42 RMSE away, the
    # sampler's unit noise at sigma_min 0.05 or a skipped last step would be further still (measured: STEPS).
    assert rmse.min(dim=1).values.median() < 0.2, f"{name}: samples are far from both modes"
    # Bidirectional attention (BESO, DP-T) and BESO's EDM target and noise levels (issue 15), measured with
    # benchmarks/toy_bimodal.py at 1000 steps (seeds 0, 1): DP-T 0.006 against 0.104 with causal attention, BESO
    # 0.032 against 0.139 with the MPD authors' causal attention, plain MSE of D and sigma density.
    bound = {"dp_t": 0.05, "beso": 0.07}.get(name)
    if bound is not None:
        assert rmse.min(dim=1).values.median() < bound, f"{name}: samples are further from the modes than measured"
    peak = chunk[:, c.t_pred // 2 - 1, 0].abs()  # lateral offset at the obstacle, A = 0.6 on either side
    through = (peak < AMPLITUDE / 2).float().mean().item()  # a collapsed (mode-averaging) policy: about 1
    assert through < 0.3, f"{name}: {through:.0%} of samples run into the obstacle instead of passing it"


@pytest.mark.parametrize("name", each(VARIANTS))
def test_predict_is_fixed_by_generator_and_dense_output_matches(name: str) -> None:
    policy, _ = trained(name)
    c = policy.config
    batch = bimodal_batch(4, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(3))
    args = batch["obs"], batch["init_pos"], batch["init_vel"]
    a = policy.predict(*args, generator=torch.Generator().manual_seed(5))
    b = policy.predict(*args, generator=torch.Generator().manual_seed(5))
    other = policy.predict(*args, generator=torch.Generator().manual_seed(6))
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.equal(a, other)
    dense = policy.predict(*args, dt_out=0.01, generator=torch.Generator().manual_seed(5))
    assert dense.shape == (4, round(c.t_pred * c.dt / 0.01), 2)
    # Every 10th dense sample is a control-rate instant: the same chunk.
    torch.testing.assert_close(dense[:, 9::10], a, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", each(["mpd", "mpd_mlp", "mpd_unet"]))
def test_mpd_chunks_start_at_the_initial_state(name: str) -> None:
    policy, _ = trained(name)
    c = policy.config
    batch = bimodal_batch(8, c.t_obs, c.t_pred, c.dt, torch.Generator().manual_seed(4))
    g = torch.Generator().manual_seed(7)
    init_pos = batch["init_pos"] + torch.randn(8, 2, generator=g) * 0.3
    init_vel = torch.randn(8, 2, generator=g)
    h = 1e-3
    p1, p2, p3 = policy.predict(batch["obs"], init_pos, init_vel, dt_out=h)[:, :3].double().unbind(1)
    # The quadratic through the samples at 1, 2 and 3 ms, at t = 0: the chunk starts at the given position with
    # the given velocity, whatever its acceleration (float32 rounding: about 1e-4 in the velocity).
    torch.testing.assert_close(3 * p1 - 3 * p2 + p3, init_pos.double(), rtol=0, atol=1e-5)
    torch.testing.assert_close((-5 * p1 + 8 * p2 - 3 * p3) / (2 * h), init_vel.double(), rtol=0, atol=5e-3)


def test_interpolate_linear_against_hand_values() -> None:
    chunk = torch.tensor([[[1.0], [3.0]]])  # values at 0.1 s and 0.2 s
    init = torch.tensor([[0.0]])
    times = dense_times(2, 0.1, 0.05)
    out = interpolate_linear(chunk, init, 0.1, times)
    torch.testing.assert_close(out[0, :, 0], torch.tensor([0.5, 1.0, 2.0, 3.0]))


@pytest.mark.parametrize("name", POLICIES)
def test_bad_shapes_raise_value_error_naming_the_argument(name: str) -> None:
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny")
    c = policy.config
    obs, pos, vel = torch.zeros(1, c.t_obs, 3), torch.zeros(1, 2), torch.zeros(1, 2)
    with pytest.raises(ValueError, match=r"obs must have shape \(B, t_obs=3, O=3\)"):
        policy.predict(torch.zeros(1, c.t_obs, 4), pos, vel)
    with pytest.raises(ValueError, match="init_pos"):
        policy.predict(obs, torch.zeros(2, 2), vel)
    with pytest.raises(ValueError, match="init_vel"):
        policy.predict(obs, pos, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="floating-point"):
        policy.predict(obs.long(), pos, vel)
    with pytest.raises(ValueError, match="dt_out"):
        policy.predict(obs, pos, vel, dt_out=0.0)
    with pytest.raises(ValueError, match="missing key"):
        policy.compute_loss({"obs": obs})
    with pytest.raises(ValueError, match=r"batch\['action'\]"):
        policy.compute_loss({"obs": obs, "init_pos": pos, "init_vel": vel, "action": torch.zeros(1, 3, 2)})


def test_make_policy_rejects_unknown_names_and_options() -> None:
    with pytest.raises(mpdiff.InputError, match="unknown policy"):
        mpdiff.make_policy("gpt", 2, 2)
    with pytest.raises(mpdiff.InputError, match="unknown preset"):
        mpdiff.make_policy("mpd", 2, 2, preset="huge")
    with pytest.raises(mpdiff.InputError, match="net.d_modl: unknown option"):
        mpdiff.make_policy("mpd", 2, 2, overrides={"net.d_modl": 3})
    with pytest.raises(mpdiff.InputError, match="t_act"):
        mpdiff.make_policy("mpd", 2, 2, overrides={"t_act": 13})


def test_paper_presets_have_the_reference_sizes() -> None:
    # reference-mpd.md §2.1: about 7.38 M parameters for MPD on OA (S = 2, D = 2); §4.3: DP-C about 60 M.
    mpd = mpdiff.make_policy("mpd", 2, 2, overrides={"prodmp.num_basis": 12, "dt": 1 / 30})
    assert abs(sum(p.numel() for p in mpd.parameters()) - 7.38e6) < 0.01e6
    assert mpd.prodmp.num_params == 26
    dpc = mpdiff.make_policy("dp_c", 2, 2)
    assert 55e6 < sum(p.numel() for p in dpc.parameters()) < 70e6
    beso = mpdiff.make_policy("beso", 2, 2)
    assert beso.config.diffusion.num_steps == 5 and beso.config.optim.ema_max_decay == 0.9999
    assert beso.net.memory_mask is not None and mpd.net.memory_mask is None


def test_last_token_readout_equals_full_computation() -> None:
    policy = mpdiff.make_policy("mpd", obs_dim=3, action_dim=2, preset="tiny").eval()
    net = policy.net
    x, c_noise, obs = torch.randn(4, 12, 2), torch.randn(4), torch.randn(4, 3, 3)
    fast = net(x, c_noise, obs)
    # The same network evaluated on every token of every layer, read out at the last token.
    sigma_token = net.sigma_emb(c_noise)[:, None]
    memory = net.cond_encoder(torch.cat([sigma_token, net.obs_emb(obs)], 1) + net.cond_pos)
    h = net.action_emb(x) + net.action_pos
    for block in net.blocks:
        h = block(h, block.cross_attn.memory_kv(memory), None)
    torch.testing.assert_close(fast, net.head(net.ln_f(h[:, -1])), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("causal", [True, False])
def test_causal_attention_hides_later_action_tokens_and_bidirectional_does_not(causal: bool) -> None:
    net = mpdiff.make_policy("dp_t", obs_dim=3, action_dim=2, preset="tiny", overrides={"net.causal": causal}).net
    net.eval()
    x, c_noise, obs = torch.randn(2, net.horizon, 2), torch.rand(2) * 99, torch.randn(2, 3, 3)
    changed = x.clone()
    changed[:, -1] += 1.0  # only the last action token
    first = net(x, c_noise, obs)[:, 0], net(changed, c_noise, obs)[:, 0]
    assert torch.equal(*first) == causal


def test_mpd_flat_readout_maps_every_action_token_linearly_to_the_parameters() -> None:
    # readout "flat": one linear map of all H final tokens (after LayerNorm), so every token has a direct path
    # to the ProDMP parameters; "last" reads only the final token.
    policy = mpdiff.make_policy("mpd", obs_dim=3, action_dim=2, preset="tiny", overrides={"readout": "flat"}).eval()
    net = policy.net
    assert net.head.in_features == 12 * net.ln_f.normalized_shape[0]  # t_pred tokens of width E
    x, c_noise, obs = torch.randn(2, 12, 2), torch.rand(2), torch.randn(2, 3, 3)
    features = {}
    net.ln_f.register_forward_hook(lambda _m, _i, out: features.setdefault("h", out))
    params = net(x, c_noise, obs)
    assert params.shape == (2, policy.prodmp.num_params)
    torch.testing.assert_close(params, features["h"].flatten(1) @ net.head.weight.T)
    with pytest.raises(ValueError, match="readout must be 'last' or 'flat'"):
        mpdiff.make_policy("mpd", obs_dim=3, action_dim=2, preset="tiny", overrides={"readout": "all"})


@pytest.mark.parametrize("num_basis", [3, 12])
def test_mpd_edm_preconditioning_skips_through_the_prodmp_fit_of_the_noisy_chunk(num_basis: int) -> None:
    # precond edm: D = b + c_skip P (x - b) + c_out H F, with b the zero-parameter motion from the start, H the
    # parameters' position basis and P its projection; checked with F = 0 (the bias-free head zeroed) against
    # numpy's least squares. With 12 basis functions on 12 steps P is the identity.
    policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny",
                                overrides={"precond": "edm", "prodmp": {"num_basis": num_basis}}).eval()
    torch.nn.init.zeros_(policy.net.head.weight)
    obs, x = torch.randn(3, 3, 2), torch.randn(3, 12, 2)
    pos, vel, sigma = torch.randn(3, 2), torch.randn(3, 2), torch.tensor([0.05, 0.5, 3.0])
    with torch.no_grad():
        denoised, params = policy.denoise(x, sigma, obs, pos, vel)
    prodmp, sd = policy.prodmp, policy.config.diffusion.sigma_data
    basis, _ = prodmp.basis(prodmp.default_times().numpy())  # (T, N + 3): parameters, then y0 and v0
    h, h_init = basis[:, : num_basis + 1], basis[:, num_basis + 1:]
    projection = h @ np.linalg.pinv(h)
    for i in range(3):
        b = h_init @ np.stack([pos[i].numpy(), vel[i].numpy()]).astype(np.float64)  # (T, D)
        c_skip = sd**2 / (sigma[i].item() ** 2 + sd**2)
        expected = b + c_skip * projection @ (x[i].numpy() - b)
        np.testing.assert_allclose(denoised[i].numpy(), expected, rtol=1e-4, atol=1e-4)
    assert torch.equal(prodmp.decode(params, pos, vel), denoised)
    if num_basis == 12:
        assert np.allclose(projection, np.eye(12), atol=1e-6)
    default = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny").eval()  # the authors': D = decode(F)
    torch.nn.init.zeros_(default.net.head.weight)
    with torch.no_grad():
        torch.testing.assert_close(default.denoise(x, sigma, obs, pos, vel)[0],
                                   default.prodmp.decode(torch.zeros(3, default.prodmp.num_params), pos, vel))
    with pytest.raises(ValueError, match="precond must be one of"):
        mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"precond": "karras"})


def test_beso_trajectory_preconditioning_drops_the_skip_of_the_noisy_chunk() -> None:
    # precond trajectory: D = F (c_skip 0, c_out 1), as MPD's; edm: D = c_skip x + c_out F. With the head zeroed
    # F = 0, so D is 0 and c_skip x, c_skip = sigma_data^2 / (sigma^2 + sigma_data^2).
    sigma = torch.tensor([0.05, 0.5, 2.0])
    for precond in ("edm", "trajectory"):
        policy = mpdiff.make_policy("beso", obs_dim=2, action_dim=2, preset="tiny", overrides={"precond": precond})
        policy.eval()
        torch.manual_seed(0)
        x, obs = torch.randn(3, policy.config.horizon, 2), torch.randn(3, policy.config.t_obs, 2)
        torch.nn.init.zeros_(policy.net.head.weight)
        torch.nn.init.zeros_(policy.net.head.bias)
        sd = policy.config.diffusion.sigma_data
        with torch.no_grad():
            denoised = policy.denoise(x, sigma, policy.encode(obs))
        c_skip = sd**2 / (sigma**2 + sd**2) if precond == "edm" else torch.zeros(3)
        torch.testing.assert_close(denoised, c_skip[:, None, None] * x)
    with pytest.raises(ValueError, match="precond must be one of"):
        mpdiff.make_policy("beso", obs_dim=2, action_dim=2, preset="tiny", overrides={"precond": "karras"})


@pytest.mark.parametrize("name", ["dp_t", "dp_c"])
def test_diffusion_policy_sample_prediction_regresses_and_samples_the_clean_chunk(
        name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # ddpm.prediction sample: the network's output is x0. A network that returns the clean chunk has zero loss, and
    # the DDPM sampler fed its x0 at every step (turned into noise by eps_from_x0) ends on exactly that chunk.
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny",
                                overrides={"ddpm": {"prediction": "sample", "num_steps": 5}}).eval()
    c = policy.config
    torch.manual_seed(0)
    batch = {"obs": torch.randn(4, 3, 3), "action": torch.rand(4, c.window, 2) * 1.8 - 0.9,  # within the clip
             "init_pos": torch.zeros(4, 2), "init_vel": torch.zeros(4, 2)}
    clean = batch["action"][:, -c.horizon:]
    monkeypatch.setattr(policy.net, "forward", lambda x, t, state, cond=None: clean[: len(x)])
    assert policy.compute_loss(batch).item() == 0.0
    chunk = policy.predict(batch["obs"], batch["init_pos"], batch["init_vel"],
                           generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(chunk, clean[:, -c.t_pred:], rtol=1e-5, atol=1e-5)
    epsilon = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny")
    monkeypatch.setattr(epsilon.net, "forward", lambda x, t, state, cond=None: clean[: len(x)])
    assert epsilon.compute_loss(batch).item() > 0.1  # the reference's target is the noise
    with pytest.raises(ValueError, match="ddpm.prediction must be one of"):
        mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny", overrides={"ddpm": {"prediction": "v"}})


def test_adaln_gates_start_closed_and_the_batched_conditions_carry_the_modulation() -> None:
    # net.adaln (DiT's adaLN-Zero): each block's self-attention and MLP branches are scaled by gates regressed from
    # the condition, zero at init, so only cross-attention acts until the modulation has learnt something.
    torch.manual_seed(0)
    policy = mpdiff.make_policy("mpd", obs_dim=3, action_dim=2, preset="tiny", overrides={"net": {"adaln": True}})
    net = policy.net.eval()
    x, c_noise, obs = torch.randn(5, 12, 2), torch.rand(5), torch.randn(5, 3, 3)
    before = net(x, c_noise, obs)
    with torch.no_grad():
        for block in net.blocks:
            block.self_attn.qkv.weight.normal_()
            block.mlp[0].weight.normal_()
    torch.testing.assert_close(net(x, c_noise, obs), before)  # closed gates: those branches do not matter
    with torch.no_grad():
        for layer in net.modulation:
            layer.weight.normal_(std=0.1)
    opened = net(x, c_noise, obs)
    assert (opened - before).abs().max() > 1e-3
    levels = torch.tensor([0.576, -0.087, -0.749])
    for i, cond in enumerate(batched_conditions(net, levels, obs)):
        assert cond[0][-1].shape == (5, 6 * net.ln_f.normalized_shape[0])  # the modulation rides with the memory
        torch.testing.assert_close(net(x, None, None, cond=cond), net(x, levels[i].expand(5), obs),
                                   rtol=1e-5, atol=1e-6)


def test_memory_norm_and_fan_in_embeddings_give_the_condition_unit_scale_at_init() -> None:
    # With the reference's N(0, 0.02) init a few-dimensional observation reaches the cross-attention memory at the
    # 1e-3 scale (three small linear maps, no norm); net.memory_norm and net.embed_init="fan_in" make it O(1).
    def memory_std(**net: object) -> float:
        torch.manual_seed(0)
        policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"net": net}).eval()
        obs = torch.randn(64, policy.config.t_obs, 2)
        kv = policy.net.condition(torch.rand(64), obs)[0]  # the first block's keys and values of the memory
        return float(kv[1].std())

    assert memory_std() < 0.01
    assert memory_std(memory_norm=True, embed_init="fan_in") > 10 * memory_std()
    with pytest.raises(ValueError, match="embed_init"):
        mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"net": {"embed_init": "xavier"}})


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t"])
def test_conditions_computed_for_all_levels_at_once_give_the_same_network_output(name: str) -> None:
    # In eval mode the batched conditions also take the absorbed inference form of the cross-attention.
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny").eval()
    obs = torch.randn(5, policy.config.t_obs, 3)
    x = torch.randn(5, policy.config.horizon, 2)
    levels = torch.tensor([0.576, -0.087, -0.749])  # MPD's c_noise values
    batched = batched_conditions(policy.net, levels, obs)
    assert len(batched[0][0]) == 3  # absorbed: score map, score bias, value map
    for i, level in enumerate(levels):
        plain = policy.net(x, level.expand(5), obs)
        torch.testing.assert_close(policy.net(x, None, None, cond=batched[i]), plain, rtol=1e-5, atol=1e-6)


def test_mpd_condition_on_init_lets_the_network_see_the_start() -> None:
    # Without condition_on_init the ProDMP parameters depend on the observation and noise only; with it, on the
    # start (init_pos, init_vel) too.
    obs, x, sigma = torch.randn(4, 3, 2), torch.randn(4, 12, 2), torch.full((4,), 0.3)
    pos, vel = torch.randn(4, 2), torch.randn(4, 2)
    for backbone in ("transformer", "mlp", "unet"):
        for on in (False, True):
            torch.manual_seed(0)
            policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny",
                                        overrides={"backbone": backbone, "condition_on_init": on}).eval()
            _, params = policy.denoise(x, sigma, obs, pos, vel)
            _, moved = policy.denoise(x, sigma, obs, pos + 0.1, vel - 0.5)
            assert torch.equal(params, moved) != on, (backbone, on)
    # init_vel_steps k: the network sees the start velocity k times larger, as if init_vel were k times larger
    policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"condition_on_init": True})
    scaled = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny",
                                overrides={"condition_on_init": True, "init_vel_steps": 12.0})
    state = torch.randn(4, 3, 8)
    torch.testing.assert_close(scaled._state(state, pos, vel), policy._state(state, pos, 12.0 * vel))


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t"])
def test_flat_obs_tokens_give_one_condition_token_of_the_whole_history(name: str) -> None:
    # obs_tokens "flat": the memory holds the noise token and one token of the history, oldest first (for MPD with
    # condition_on_init, then the start).
    pos, vel = torch.randn(4, 2), torch.randn(4, 2)
    obs = torch.randn(4, 3, 2)
    over = {"obs_tokens": "flat"} | ({"condition_on_init": True} if name == "mpd" else {})
    policy = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides=over).eval()
    state = policy.encode(obs)
    torch.testing.assert_close(state, obs.flatten(1)[:, None])
    if name == "mpd":
        state = policy._state(state, pos, vel)
        start = torch.cat([pos, vel * policy.config.dt], dim=-1)
        torch.testing.assert_close(state, torch.cat([obs.flatten(1), start], dim=-1)[:, None])
    assert policy.net.condition(torch.rand(4), state)[0][0].shape[2] == 2  # keys of 1 + 1 memory tokens
    steps = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny",
                               overrides={k: v for k, v in over.items() if k != "obs_tokens"}).eval()
    assert steps.net.condition(torch.rand(4), steps._state(steps.encode(obs), pos, vel) if name == "mpd"
                               else steps.encode(obs))[0][0].shape[2] == 4  # 1 + t_obs
    chunk = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    assert chunk.shape == (4, policy.config.t_pred, 2) and torch.isfinite(chunk).all()
    with pytest.raises(ValueError, match="obs_tokens"):
        mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides={"obs_tokens": "pooled"})


@pytest.mark.parametrize("backbone", ["transformer", "mlp", "unet"])
def test_mpd_conditions_per_level_give_the_same_chunks(backbone: str) -> None:
    # predict() precomputes the network's condition for every level; the denoiser without it must agree.
    policy = mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny",
                                overrides={"backbone": backbone, "condition_on_init": True}).eval()
    obs, pos, vel = torch.randn(3, 3, 2), torch.randn(3, 2), torch.randn(3, 2)
    chunk = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    d = policy.config.diffusion
    x = torch.randn((3, 12, 2), generator=torch.Generator().manual_seed(0)) * d.sigma_max
    sigmas = d.sigmas()
    with torch.no_grad():
        for i in range(len(sigmas) - 1):  # Euler, as the sampler
            s = sigmas[i].item()
            den, _ = policy.denoise(x, torch.full((3,), s), obs, pos, vel)
            x = x + (x - den) / s * (sigmas[i + 1].item() - s)
    torch.testing.assert_close(chunk, x, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t", "dp_c"])
def test_predict_then_train_on_a_fresh_policy(name: str) -> None:
    # caches filled under predict's inference mode (MPD's ProDMP basis) must not leak into training
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="tiny")
    batch = {"obs": torch.randn(4, 3, 3), "action": torch.randn(4, policy.config.window, 2),
             "init_pos": torch.zeros(4, 2), "init_vel": torch.zeros(4, 2)}
    policy.predict(batch["obs"], batch["init_pos"], batch["init_vel"])
    policy.compute_loss(batch).backward()
    assert all(p.grad is not None for p in policy.parameters() if p.requires_grad)


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t"])
def test_the_functional_inference_block_equals_the_module_block(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # DecoderBlock._infer (eval mode) skips dropout and module calls for speed; it must give exactly what the
    # modules give, for the same noise.
    from mpdiff.nets.transformer import DecoderBlock

    torch.manual_seed(0)
    policy = mpdiff.make_policy(name, obs_dim=3, action_dim=2, preset="cpu").eval()
    obs, pos, vel = torch.randn(2, policy.config.t_obs, 3), torch.randn(2, 2), torch.randn(2, 2)
    fast = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))

    def modules(self, x, residual, kv, mask, last_only):  # noqa: ANN001, ANN202 - the block's module path
        x = residual + self.drop(self.self_attn(self.ln_self(x), last_only))
        x = x + self.drop(self.cross_attn(self.ln_cross(x), kv, mask))
        return x + self.drop(self.mlp(self.ln_mlp(x)))

    monkeypatch.setattr(DecoderBlock, "_infer", modules)
    torch.testing.assert_close(policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1)), fast,
                               rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("form", ["training", "plain", "absorbed"])
@pytest.mark.parametrize("variant", [{}, {"adaln": True}, {"memory_mask": True}])
def test_a_memory_shared_by_several_draws_equals_the_memory_copied_for_each(form: str, variant: dict) -> None:
    # The one-step MPD's pick runs several draws of one observation in one call: their rows share the memory of
    # that observation in the cross-attention (and its adaLN modulation) instead of a copy for each draw.
    from mpdiff.nets.transformer import CausalTransformer, TransformerConfig

    torch.manual_seed(0)
    variant = dict(variant)
    mask = variant.pop("memory_mask", False)
    cfg = TransformerConfig(n_layers=2, n_heads=2, d_model=16, dropout_attn=0.0, **variant)
    net = CausalTransformer(cfg, 2, 3, 3, 5, 7, readout="all", memory_mask=mask).train(form == "training")
    if cfg.adaln:
        for layer in net.modulation:  # open the zero-initialised gates, so that the modulation matters
            torch.nn.init.normal_(layer.weight, std=0.1)
    draws, obs, c_noise = 3, torch.randn(2, 3, 3), torch.rand(2)
    x = torch.randn(2 * draws, 5, 2)
    shared = net.condition(c_noise, obs, absorbed=form == "absorbed")
    copied = [tuple(t.repeat_interleave(draws, dim=0) for t in layer) for layer in shared]
    out = net(x, None, None, cond=shared)
    assert out.shape == (2 * draws, 5, 7)
    torch.testing.assert_close(out, net(x, None, None, cond=copied), rtol=1e-5, atol=1e-6)
    # and each draw alone with its observation gives the same row
    torch.testing.assert_close(out[draws:2 * draws], net(x[draws:2 * draws], c_noise[1:].expand(draws),
                                                         obs[1:].expand(draws, -1, -1)), rtol=1e-5, atol=1e-6)


def test_predict_leaves_a_training_policy_training_and_samples_without_dropout() -> None:
    # predict switches a policy in training mode to eval mode for the call (no dropout) and back; one already in
    # eval mode it uses as it is (switching walks every submodule, 0.7 ms of the one-step MPD's predict).
    policy = mpdiff.make_policy("mpd", obs_dim=3, action_dim=2, preset="tiny", overrides={"net": {"dropout_attn": 0.5}})
    obs, pos, vel = torch.randn(2, 3, 3), torch.randn(2, 2), torch.randn(2, 2)
    training = policy.train().predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    assert policy.training and all(m.training for m in policy.modules())
    evaluated = policy.eval().predict(obs, pos, vel, generator=torch.Generator().manual_seed(0))
    assert not any(m.training for m in policy.modules())
    torch.testing.assert_close(training, evaluated, rtol=0, atol=0)


@pytest.mark.parametrize("name", ["beso", "dp_t", "dp_c"])
def test_relative_action_frames_move_the_chunk_with_the_current_action(name: str) -> None:
    # action_frame "relative": the network denoises (a - a_{t-1}) * relative_scale, so with the observations and
    # the noise fixed, shifting a_{t-1} shifts the whole chunk by as much; in the absolute frame it does not move.
    obs, vel = torch.randn(3, 3, 2), torch.zeros(3, 2)
    pos, shift = torch.randn(3, 2) * 0.1, torch.tensor([0.3, -0.2])
    over = {"action_frame": "relative", "relative_scale": 3.0} | ({"ddpm.clip_sample": None} if name != "beso" else {})
    for frame_over, moves in ((over, True), ({}, False)):
        torch.manual_seed(0)
        policy = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides=frame_over).eval()
        a = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
        b = policy.predict(obs, pos + shift, vel, generator=torch.Generator().manual_seed(1))
        expected = shift.expand_as(a) if moves else torch.zeros_like(a)
        torch.testing.assert_close(b - a, expected, atol=1e-5, rtol=0)
    # "velocity": the chunk carries on at v_{t-1}, so adding dv to it moves step k (at k dt) by dv k dt
    torch.manual_seed(0)
    policy = mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny",
                                overrides=over | {"action_frame": "velocity"}).eval()
    dv = torch.tensor([0.5, -1.0])
    a = policy.predict(obs, pos, vel, generator=torch.Generator().manual_seed(1))
    b = policy.predict(obs, pos, vel + dv, generator=torch.Generator().manual_seed(1))
    steps = torch.arange(1, a.shape[1] + 1, dtype=a.dtype)[None, :, None] * policy.config.dt
    torch.testing.assert_close(b - a, dv * steps.expand_as(a), atol=1e-5, rtol=0)
    # the training target: (a - a_{t-1}) * 3 exactly, so a batch whose actions all equal a_{t-1} has target 0;
    # with the velocity, a chunk on the line a_{t-1} + v t (past steps included) has target 0
    from mpdiff.policies.base import frame_origin, from_frame, to_frame
    action, p0, v0 = torch.randn(2, 5, 2), torch.randn(2, 2), torch.randn(2, 2)
    origin = frame_origin(p0, v0, "relative", 5, 3, 0.1)
    rel = to_frame(action, origin, "relative", 3.0)
    torch.testing.assert_close(rel, (action - p0[:, None]) * 3.0)
    torch.testing.assert_close(from_frame(rel, origin, "relative", 3.0), action)
    times = 0.1 * torch.tensor([-1.0, 0.0, 1.0, 2.0, 3.0])  # horizon 5 = 2 past steps + t_pred 3
    line = p0[:, None] + v0[:, None] * times[None, :, None]
    origin = frame_origin(p0, v0, "velocity", 5, 3, 0.1)
    torch.testing.assert_close(to_frame(line, origin, "velocity", 3.0), torch.zeros(2, 5, 2))
    torch.testing.assert_close(from_frame(to_frame(action, origin, "velocity", 3.0), origin, "velocity", 3.0), action)
    with pytest.raises(ValueError, match="action_frame"):
        mpdiff.make_policy(name, obs_dim=2, action_dim=2, preset="tiny", overrides={"action_frame": "ego"})
    with pytest.raises(ValueError, match="action_frame"):
        mpdiff.make_policy("mpd", obs_dim=2, action_dim=2, preset="tiny", overrides={"action_frame": "relative"})
