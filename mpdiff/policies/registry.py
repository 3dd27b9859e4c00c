"""Policy names -> (config class, policy class), their sampler-steps fields, and `make_policy` with the YAML
profiles."""

from __future__ import annotations

import dataclasses
from typing import Any

from mpdiff.config import dotted_to_nested as _nested
from mpdiff.config import from_dict, load_preset, merge
from mpdiff.errors import InputError
from mpdiff.policies import PRESETS
from mpdiff.policies.base import Policy, PolicyConfig
from mpdiff.policies.beso import BESOConfig, BESOPolicy
from mpdiff.policies.consistency import MPDConsistencyConfig, MPDConsistencyPolicy
from mpdiff.policies.dp import DPCConfig, DPCPolicy, DPTConfig, DPTPolicy
from mpdiff.policies.mpd import MPDConfig, MPDPolicy

POLICIES: dict[str, tuple[type[PolicyConfig], type[Policy]]] = {
    "mpd": (MPDConfig, MPDPolicy),
    "beso": (BESOConfig, BESOPolicy),
    "dp_t": (DPTConfig, DPTPolicy),
    "dp_c": (DPCConfig, DPCPolicy),
    "mpd_cm": (MPDConsistencyConfig, MPDConsistencyPolicy),  # made by `mpdiff distill` from an MPD run
}
PRESET_OF = {"mpd_cm": "mpd"}  # policies whose profiles are another's (the student has its teacher's sizes)
# The config field (section, key) that holds each policy's number of denoising steps per chunk.
SAMPLER_STEPS: dict[str, tuple[str, str]] = {
    "mpd": ("diffusion", "num_steps"),
    "beso": ("diffusion", "num_steps"),
    "dp_t": ("ddpm", "num_steps"),
    "dp_c": ("ddpm", "num_steps"),
    "mpd_cm": ("consistency", "sample_steps"),
}


def _lookup(name: str) -> tuple[type[PolicyConfig], type[Policy]]:
    if name not in POLICIES:
        raise InputError(f"policy: unknown policy {name!r}; known: {', '.join(POLICIES)}")
    return POLICIES[name]


def policy_config(name: str, obs_dim: int, action_dim: int, preset: str = "paper",
                  overrides: dict[str, Any] | None = None) -> PolicyConfig:
    """The config of policy `name` for a profile, with dotted overrides ({"net.d_model": 128}) applied last."""
    config_cls, _ = _lookup(name)
    if preset not in PRESETS:
        raise InputError(f"preset: unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    values = merge(load_preset("policies.yaml")[PRESET_OF.get(name, name)][preset],
                   {"obs_dim": obs_dim, "action_dim": action_dim})
    return from_dict(config_cls, merge(values, _nested(overrides or {})))


def build_policy(name: str, config: PolicyConfig) -> Policy:
    """The policy `name` built from its config."""
    config_cls, policy_cls = _lookup(name)
    if not isinstance(config, config_cls):
        raise TypeError(f"policy {name!r} needs a {config_cls.__name__}, got {type(config).__name__}")
    return policy_cls(config)


def make_policy(name: str, obs_dim: int, action_dim: int, preset: str = "paper",
                overrides: dict[str, Any] | None = None) -> Policy:
    """A fresh policy: name in mpd | beso | dp_t | dp_c, preset in paper | cpu | tiny (see presets/policies.yaml).

    Args:
        obs_dim: O, observation features per step; action_dim: D.
        overrides: dotted config keys, e.g. {"dt": 1 / 30, "prodmp.num_basis": 12}.
    Raises:
        InputError: unknown policy, preset or option, or an invalid value (names it).
    """
    return build_policy(name, policy_config(name, obs_dim, action_dim, preset, overrides))


def sampler_steps(name: str, config: PolicyConfig) -> int:
    """The number of denoising steps per chunk that policy `name` samples with under `config`."""
    section, key = SAMPLER_STEPS[name]
    return getattr(getattr(config, section), key)


def with_sampler_steps(name: str, config: PolicyConfig, steps: int) -> PolicyConfig:
    """`config` of policy `name` with its number of denoising steps per chunk set to `steps` (SAMPLER_STEPS).
    Raises ValueError for steps out of the sampler's range (the sampler config's own check)."""
    section, key = SAMPLER_STEPS[name]
    sampler = getattr(config, section)
    return dataclasses.replace(config, **{section: dataclasses.replace(sampler, **{key: steps})})
