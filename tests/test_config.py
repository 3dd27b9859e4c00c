"""Typed configs: JSON round trip, unknown keys rejected by name, dotted overrides parsed by type."""

import json

import pytest
from paths import needs_oa

from mpdiff.config import apply_overrides, from_dict, parse_override, to_dict
from mpdiff.errors import InputError
from mpdiff.policies.dp import DPCConfig
from mpdiff.policies.mpd import MPDConfig


def test_round_trip_through_json() -> None:
    cfg = MPDConfig(obs_dim=3, action_dim=2)
    again = from_dict(MPDConfig, json.loads(json.dumps(to_dict(cfg))))
    assert again == cfg


def test_dotted_overrides_are_typed_and_validated() -> None:
    cfg = MPDConfig(obs_dim=3, action_dim=2)
    key, value = parse_override("--net.d_model=128")
    changed = apply_overrides(cfg, {key: value, "optim.betas": [0.9, 0.95], "dt": 1})
    assert changed.net.d_model == 128 and changed.optim.betas == (0.9, 0.95) and changed.dt == 1.0
    assert cfg.net.d_model == 256  # the original is untouched
    with pytest.raises(InputError, match="net.d_model: expected an integer"):
        apply_overrides(cfg, {"net.d_model": "wide"})
    with pytest.raises(InputError, match="divisible by n_heads"):
        apply_overrides(cfg, {"net.n_heads": 5})  # 256 is not divisible by 5
    with pytest.raises(InputError, match="prodmp.num_basis_x: unknown option"):
        apply_overrides(cfg, {"prodmp.num_basis_x": 3})
    dpc = apply_overrides(DPCConfig(obs_dim=3, action_dim=2), {"net.down_dims": [16, 32], "ddpm.clip_sample": None})
    assert dpc.net.down_dims == (16, 32) and dpc.ddpm.clip_sample is None


def test_override_needs_key_and_value() -> None:
    with pytest.raises(InputError, match="--section.key=value"):
        parse_override("--net.d_model")


@needs_oa
def test_the_run_config_records_the_data_folder_as_an_absolute_path(tmp_path, monkeypatch) -> None:
    # `mpdiff train --resume RUN` from another folder must find the demonstrations again
    import os

    from paths import OA

    from mpdiff.train import resolve_config

    monkeypatch.chdir(tmp_path)
    cfg, _ = resolve_config(os.path.relpath(OA, tmp_path), "mpd", "tiny", task="oa", num_demos=2)
    assert cfg.data == str(OA.resolve())


@needs_oa
@pytest.mark.parametrize("preset", ["paper", "cpu", "tiny"])
@pytest.mark.parametrize("policy", ["mpd", "beso", "dp_t", "dp_c"])
def test_obstacle_avoidance_presets_follow_the_authors(policy: str, preset: str) -> None:
    # reference-mpd.md §1.9 and §3.3: dt 1/30 s, t_obs 3, t_pred 12, and N 12 ProDMP basis functions for MPD
    from paths import OA

    from mpdiff.train import resolve_config

    cfg, demos = resolve_config(str(OA), policy, preset, task="oa", num_demos=2)
    p = cfg.policy
    assert cfg.dataset.dt == pytest.approx(1 / 30) and p["dt"] == pytest.approx(1 / 30)
    assert (p["t_obs"], p["t_pred"], p["obs_dim"], p["action_dim"]) == (3, 12, 2, 2)
    if policy == "mpd":
        assert p["prodmp"]["num_basis"] == 12
    # The cpu MPD's own recipe for this task (tasks.yaml), the paper's transformer in every profile; the paper
    # profile keeps the authors' settings.
    if policy == "mpd":
        assert p["backbone"] == "transformer" and not p["condition_on_init"]
    if policy == "mpd" and preset == "cpu":
        assert (p["obs_tokens"], p["net"]["memory_norm"], p["net"]["dropout_attn"]) == ("flat", True, 0.0)
        assert (p["optim"]["lr"], tuple(p["optim"]["betas"])) == (5e-4, (0.9, 0.95))
        assert (p["diffusion"]["sigma_min"], p["diffusion"]["sigma_max"], p["diffusion"]["num_steps"]) == (0.01, 2.0, 5)
        assert (cfg.dataset.pad_start, cfg.dataset.pad_end, cfg.train.grad_clip) == (2, 11, 1.0)
    elif policy == "mpd":
        assert p["obs_tokens"] == "steps" and p["diffusion"]["sigma_max"] == 10.0
    if policy == "dp_t":  # 50 DDPM steps on OA's two-way decisions at cpu (learning.md 1.6g), the paper's 5 elsewhere
        assert p["ddpm"]["num_steps"] == (50 if preset == "cpu" else 5)
        assert p["ddpm"]["prediction"] == ("sample" if preset == "cpu" else "epsilon")  # the clean chunk (1.6h)
    if policy == "beso":  # the clean chunk as the target at cpu (learning.md 1.6h), EDM's preconditioning elsewhere
        assert p["precond"] == ("trajectory" if preset == "cpu" else "edm")
    if policy == "dp_t" and preset == "cpu":  # padded windows: it stopped short of the line without (1.6h)
        assert (cfg.dataset.pad_start, cfg.dataset.pad_end, cfg.train.grad_clip) == (2, 11, 0.0)
    elif not (policy == "mpd" and preset == "cpu"):  # the dataset and the loop as the authors' for the others
        assert (cfg.dataset.pad_start, cfg.dataset.pad_end, cfg.train.grad_clip) == (0, 0, 0.0)
    assert cfg.train.steps == {"paper": 50000, "cpu": 40000, "tiny": 200}[preset]
    assert p["t_act"] == (6 if preset == "cpu" else 12)
    # cpu: `best` by closed-loop success every 2000 steps (48 episodes); elsewhere by validation loss
    assert (cfg.train.eval_every, cfg.train.eval_episodes) == ((2000, 48) if preset == "cpu" else (0, 48))
    assert cfg.dataset.obs_keys == ("agent_pos",) and len(demos) == 2


@needs_oa
def test_a_task_preset_may_refine_one_policys_dataset_and_training_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    # tasks.yaml: `data:` and `train:` inside a policy's refinement reach only that policy, after the task's
    # `train:` and before the user's data.* and train.*.
    from paths import OA

    import mpdiff.train
    from mpdiff.config import load_preset

    presets = {"tasks.yaml": {"oa": {
        "policy_by_profile": {"tiny": {"mpd": {"data": {"pad_start": 2, "pad_end": 11},
                                               "train": {"grad_clip": 1.0, "steps": 30}}}},
        "train": {"tiny": {"steps": 20, "val_every": 10}}}}}
    monkeypatch.setattr(mpdiff.train, "load_preset", lambda name: presets.get(name) or load_preset(name))
    mpd, _ = mpdiff.train.resolve_config(str(OA), "mpd", "tiny", task="oa", num_demos=2)
    assert (mpd.dataset.pad_start, mpd.dataset.pad_end) == (2, 11)
    assert (mpd.train.grad_clip, mpd.train.steps, mpd.train.val_every) == (1.0, 30, 10)
    assert "data" not in mpd.policy and "train" not in mpd.policy
    beso, _ = mpdiff.train.resolve_config(str(OA), "beso", "tiny", task="oa", num_demos=2)
    assert (beso.dataset.pad_start, beso.train.grad_clip, beso.train.steps) == (0, 0.0, 20)
    user, _ = mpdiff.train.resolve_config(str(OA), "mpd", "tiny", task="oa", num_demos=2,
                                          overrides={"data.pad_end": 5, "train.grad_clip": 0.5})
    assert (user.dataset.pad_start, user.dataset.pad_end, user.train.grad_clip) == (2, 5, 0.5)


def _leaves(tree: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = tuple(value) if isinstance(value, list) else value
    return out


@pytest.mark.parametrize("preset", ["cpu", "tiny"])
@pytest.mark.parametrize("policy", ["mpd", "beso", "dp_t", "dp_c"])
def test_a_profile_changes_only_the_fields_it_names(policy: str, preset: str) -> None:
    # A partial section such as `optim: {batch_size: 64}` refines the policy's own defaults (BESO's betas,
    # DP-C's weight decay, BESO's 5 sampler steps), not the nested class's generic ones.
    from mpdiff.config import load_preset
    from mpdiff.policies.registry import policy_config

    named = _leaves(load_preset("policies.yaml")[policy][preset])
    paper = _leaves(to_dict(policy_config(policy, 4, 2, "paper")))
    profile = _leaves(to_dict(policy_config(policy, 4, 2, preset)))
    changed = {k for k in paper if paper[k] != profile[k]}
    assert changed <= set(named), f"{policy}/{preset} changed fields it does not name: {changed - set(named)}"
    assert all(profile[k] == v for k, v in named.items())


def test_an_override_keeps_the_policys_nested_defaults() -> None:
    from mpdiff.policies.registry import policy_config

    beso = policy_config("beso", 4, 2, "paper", {"diffusion.sigma_max": 2.0, "optim.lr": 3e-4})
    assert beso.diffusion.num_steps == 5 and beso.diffusion.sigma_max == 2.0 and beso.optim.lr == 3e-4
    assert beso.optim.betas == (0.9, 0.95) and beso.optim.warmup_steps == 1000 and beso.optim.ema_max_decay == 0.9999
    dpc = policy_config("dp_c", 4, 2, "cpu", {"ddpm.sampler": "ddim"})
    assert dpc.ddpm.num_steps == 10 and dpc.optim.weight_decay == 1e-6


@pytest.mark.parametrize("name", ["mpd", "beso", "dp_t", "dp_c", "mpd_cm"])
def test_setting_the_sampler_steps_changes_that_field_alone(name: str) -> None:
    from mpdiff.policies.registry import SAMPLER_STEPS, policy_config, sampler_steps, with_sampler_steps

    before = policy_config(name, 4, 2, "tiny")
    after = with_sampler_steps(name, before, 4)
    section, key = SAMPLER_STEPS[name]
    assert sampler_steps(name, after) == getattr(getattr(after, section), key) == 4 != sampler_steps(name, before)
    expected = to_dict(before)
    expected[section][key] = 4
    assert to_dict(after) == expected


@pytest.mark.parametrize(("steps", "ok"), [(4, True), (5, True), (10, True), (50, True), (100, True), (1, False),
                                           (3, False), (51, False), (60, False)])
def test_a_ddpm_grid_that_would_start_low_in_the_chain_is_refused(steps: int, ok: bool) -> None:
    # the leading grid starts at (n - 1) (100 // n): 80 for 5, 98 for 50, but 50 for 51 and 66 for 3
    from mpdiff.policies.dp import DDPMConfig

    if ok:
        assert DDPMConfig(num_steps=steps).num_steps == steps
    else:
        with pytest.raises(ValueError, match=rf"ddpm.num_steps={steps} starts DDPM's grid at step \d+ of 100"):
            DDPMConfig(num_steps=steps)
