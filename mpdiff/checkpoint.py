"""Checkpoints without pickles: safetensors for tensors (weights, EMA, optimiser moments, RNG states) and JSON
for everything else. A checkpoint is a folder written under a temporary name and then swapped in, so a crash
leaves the previous one intact; loading never executes code."""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from mpdiff.errors import InputError

WEIGHTS = "weights.safetensors"  # model.* and ema.* tensors
TRAINING = "training.safetensors"  # optim.* and rng.* tensors
STATE = "state.json"
FILES = (WEIGHTS, TRAINING, STATE)


def _flatten_optimizer(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer.state_dict() -> tensors keyed optim.<param>.<name>, and the JSON-able rest."""
    tensors, scalars = {}, {}
    for pid, entries in state["state"].items():
        for name, value in entries.items():
            if isinstance(value, torch.Tensor):
                tensors[f"optim.{pid}.{name}"] = value.detach().contiguous().cpu()
            else:
                scalars[f"{pid}.{name}"] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict[str, Any]] = {}
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, pid, name = key.split(".", 2)
            state.setdefault(int(pid), {})[name] = value
    for key, value in meta["scalars"].items():
        pid, name = key.split(".", 1)
        state.setdefault(int(pid), {})[name] = value
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(folder: Path, *, model: dict[str, torch.Tensor], ema: dict[str, torch.Tensor],
                    optimizer: dict, rng: dict[str, torch.Tensor], state: dict) -> None:
    """Write one checkpoint folder atomically (a temporary folder, then a rename over the old one)."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    tmp.chmod(0o755)  # mkdtemp creates 0700
    try:
        weights = {f"model.{k}": v.detach().contiguous().cpu() for k, v in model.items()}
        weights |= {f"ema.{k}": v.detach().contiguous().cpu() for k, v in ema.items()}
        save_file(weights, str(tmp / WEIGHTS))
        optim_tensors, optim_meta = _flatten_optimizer(optimizer)
        save_file(optim_tensors | {f"rng.{k}": v.contiguous().cpu() for k, v in rng.items()}, str(tmp / TRAINING))
        (tmp / STATE).write_text(json.dumps({**state, "optimizer": optim_meta}, indent=1))
        old = folder.with_name(f".{folder.name}.old")
        if folder.exists():
            shutil.rmtree(old, ignore_errors=True)
            folder.rename(old)
        tmp.rename(folder)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def find_checkpoint(folder: Path) -> Path:
    """`folder`, or the `.old` copy left by a crash in the middle of a swap."""
    folder = Path(folder)
    if not folder.exists():
        old = folder.with_name(f".{folder.name}.old")
        if old.exists():
            return old
        raise InputError(f"{folder}: no such checkpoint")
    return folder


def load_checkpoint(folder: Path, *, training: bool = True) -> dict[str, Any]:
    """Read a checkpoint: {"model", "ema", "state"} and, with training, {"optimizer", "rng"}.

    Raises InputError naming the missing or corrupt file."""
    folder = find_checkpoint(folder)
    needed = FILES if training else (WEIGHTS, STATE)
    for name in needed:
        if not (folder / name).exists():
            raise InputError(f"{folder / name}: missing checkpoint file")
    def tensors(name: str) -> dict[str, torch.Tensor]:
        try:
            return load_file(str(folder / name))
        except (SafetensorError, OSError, ValueError) as e:
            raise InputError(f"{folder / name}: corrupt checkpoint tensors: {' '.join(str(e).split())}") from e

    weights = tensors(WEIGHTS)
    extra = tensors(TRAINING) if training else {}
    try:
        state = json.loads((folder / STATE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{folder / STATE}: corrupt checkpoint state: {e}") from e
    out = {
        "model": {k[6:]: v for k, v in weights.items() if k.startswith("model.")},
        "ema": {k[4:]: v for k, v in weights.items() if k.startswith("ema.")},
        "state": state,
    }
    if training:
        out["optimizer"] = _unflatten_optimizer(extra, state["optimizer"])
        out["rng"] = {k[4:]: v for k, v in extra.items() if k.startswith("rng.")}
    return out
