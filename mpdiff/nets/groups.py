"""AdamW parameter groups by one explicit rule (reference-mpd.md §2.1)."""

from __future__ import annotations

from torch import nn


def decay_groups(module: nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on the weights of Linear, Conv and attention projections; none on biases, norms,
    embeddings and positional embeddings. Returns two AdamW groups (empty groups are dropped)."""
    decay, no_decay = [], []
    for sub in module.modules():
        for name, param in sub.named_parameters(recurse=False):
            if not param.requires_grad:
                continue
            if name == "weight" and isinstance(sub, nn.Linear | nn.Conv1d | nn.ConvTranspose1d | nn.Conv2d):
                decay.append(param)
            else:
                no_decay.append(param)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]
