"""`mpdiff distill`: a one-step MPD from a trained MPD run (policies/consistency.py; issue 21).

The student's run is an ordinary training run of policy `mpd_cm`: the teacher's data, dataset description,
split seed (hence the same normaliser), network sizes and closed-loop checkpoint selection, its network and target
network starting from the teacher's EMA weights. `mpdiff eval`, `mpdiff.load`, `mpdiff train --resume` and
`mpdiff report` work on it as on any run.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mpdiff.config import dotted_to_nested, from_dict, merge, to_dict
from mpdiff.errors import InputError
from mpdiff.policies.base import Policy
from mpdiff.policies.consistency import ConsistencyConfig
from mpdiff.train import RunConfig, TrainConfig, load_run_config

# The distillation's own budget, method and sampling; everything else is the teacher's. lr: a fine-tune of the
# teacher's weights. Direct distillation measured better than consistency distillation (docs/experiments/
# distillation.md: OA 87/100 against 27, the teacher 94; BTM 100/100 against 98, the teacher 100), and sampling
# the steadiest of 4 draws better than one (OA 384/400 against 326/400 over four students of a teacher at 94/100).
DISTILL_CONSISTENCY = {"method": "direct", "pick": 4}
DISTILL_TRAIN = {"steps": 4000, "val_every": 500, "checkpoint_every": 500}
DISTILL_OPTIM = {"lr": 2e-4, "warmup_steps": 100}


def distill_config(teacher_run: str | Path, *, checkpoint: str = "last", steps: int | None = None,
                   overrides: dict[str, Any] | None = None) -> RunConfig:
    """The student's run config from the teacher's config.json. overrides: dotted keys, `train.*` for the loop,
    `consistency.*` (ConsistencyConfig) and any other policy field (e.g. `optim.lr`)."""
    teacher_run = Path(teacher_run).resolve()
    teacher = load_run_config(teacher_run)
    if teacher.policy_name != "mpd":
        raise InputError(f"{teacher_run / 'config.json'}: a {teacher.policy_name} run; only MPD runs can be distilled")
    if not (teacher_run / "checkpoints" / checkpoint).is_dir():
        raise InputError(f"{teacher_run / 'checkpoints' / checkpoint}: missing; is the teacher trained?")
    over = dotted_to_nested(overrides or {})
    train_values = merge(merge(to_dict(teacher.train), DISTILL_TRAIN), over.pop("train", {}))
    if steps is not None:
        train_values["steps"] = steps
    sampling = dict(DISTILL_CONSISTENCY)
    if over.get("consistency", {}).get("sample_steps", 1) != 1:
        sampling["pick"] = 1  # it picks among one-step draws only
    consistency = merge(to_dict(ConsistencyConfig()), {"teacher": str(teacher_run), "teacher_checkpoint": checkpoint,
                                                       **sampling})
    policy = merge(merge(teacher.policy, {"optim": DISTILL_OPTIM, "consistency": consistency}), over)
    from mpdiff.policies.registry import POLICIES

    config_cls, _ = POLICIES["mpd_cm"]
    policy_cfg = from_dict(config_cls, policy)  # validates the overrides
    return dataclasses.replace(teacher, policy_name="mpd_cm", train=from_dict(TrainConfig, train_values, "train."),
                               policy=to_dict(policy_cfg))


def initialise_from_teacher(student: Policy) -> None:
    """`initialise` for `mpdiff.train.train`: the student's network, target network and observation encoder <- the
    teacher's EMA weights. A transformer student with more decoder layers than its teacher (`--net.n_layers`)
    gets the teacher's layers first and starts its extra ones as the identity, so it starts as the teacher's
    denoiser too; one with fewer gets the teacher's first layers (and the readout after the last), a faster student
    that starts further from the teacher."""
    teacher = student.teacher()
    with torch.no_grad():
        for net in (student.net, student.target):
            _load_grown(net, teacher.net.state_dict(), student.config.consistency.teacher)
        student.encoder.load_state_dict(teacher.encoder.state_dict())


def _load_grown(net: nn.Module, state: dict[str, torch.Tensor], teacher: str) -> None:
    """net <- state; decoder blocks that state lacks get zero output projections on their three residual branches
    (self-attention, cross-attention, MLP), which makes each of them the identity; blocks that net lacks are
    dropped."""
    try:
        missing, unexpected = net.load_state_dict(state, strict=False)
    except RuntimeError as error:  # a size mismatch
        raise InputError(f"{teacher}: the student's network does not fit the teacher's weights: only "
                         f"net.n_layers may differ ({str(error).splitlines()[-1].strip()})") from None
    grown = {int(key.split(".")[1]) for key in missing if key.startswith("blocks.")}
    others = [key for key in missing if not key.startswith("blocks.")]
    unexpected = [key for key in unexpected if not key.startswith("blocks.")]  # a shorter student's dropped layers
    if unexpected or others:
        raise InputError(f"{teacher}: the student's network does not fit the teacher's weights: only net.n_layers "
                         f"may differ (missing {others[:3]}, unexpected {unexpected[:3]})")
    for i in sorted(grown):
        block = net.blocks[i]
        for layer in (block.self_attn.proj, block.cross_attn.proj, block.mlp[3]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
