"""`mpdiff info`: what a folder of demonstrations (or a dataset in another format, mpdiff.data.formats) holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpdiff.data import formats
from mpdiff.data.demos import demo_folders, load_demos
from mpdiff.data.spec import load_spec
from mpdiff.errors import InputError


def dataset_summary(root: Path, task: str | None, t_obs: int, t_pred: int, fmt: str | None = None,
                    mapping: formats.KeyMap | None = None, mask: str | None = None) -> dict:
    """Demonstration count and lengths, every key's shape, dtype and range, and the window count. `fmt`, `mapping`
    and `mask` as for `mpdiff.data.formats.read` (the format is detected when None)."""
    fmt = formats.detect_format(root) if fmt is None else fmt
    notes, masks = [], {}
    if fmt == "npz" and not mapping and mask is None:
        spec = load_spec(root, task) if task is not None or (Path(root) / "dataset.yaml").exists() else None
        # every key, so that a broken file anywhere is reported; camera frames are read lazily, never summed up
        cameras = tuple(spec.image_keys) if spec is not None and spec.image_keys else ()
        if not cameras and any((f / "rgb.npz").exists() or (f / "rgb").is_dir() for f in demo_folders(root)[:1]):
            cameras = ("rgb",)  # what `mpdiff demos --images` records
        demos = load_demos(root, image_keys=cameras)
    else:
        source = formats.read(root, fmt, mapping, task=task, mask=mask)
        demos, notes, masks = source.demos, source.notes, {k: len(v) for k, v in source.masks.items()}
        cameras = tuple(source.demos[0].images)
        spec = _spec(source.description)
    lengths = np.array([len(d) for d in demos])
    window = t_obs + t_pred - 1
    keys = {}
    for key in demos[0].arrays:
        if any(key not in d.arrays for d in demos):
            missing = next(d.path for d in demos if key not in d.arrays)
            raise InputError(f"{missing}: missing key {key!r} that {demos[0].path.name} has")
        data = np.concatenate([d.arrays[key].reshape(len(d), -1) for d in demos]).astype(np.float64)
        keys[key] = {"shape": list(demos[0].arrays[key].shape[1:]), "dtype": str(demos[0].arrays[key].dtype),
                     "min": data.min(0).tolist(), "max": data.max(0).tolist()}
    return {
        "path": str(root), "demos": len(demos), "steps": int(lengths.sum()),
        "length": {"min": int(lengths.min()), "mean": float(lengths.mean()), "max": int(lengths.max())},
        "keys": keys, "t_obs": t_obs, "t_pred": t_pred, "window": window,
        "windows": int(np.clip(lengths - window + 1, 0, None).sum()),
        "too_short": [d.path.name for d in demos if len(d) < window],
        "cameras": {k: list(demos[0].images[k][0].shape) for k in cameras},
        "spec": None if spec is None else {"dt": spec.dt, "obs_keys": list(spec.obs_keys),
                                           "action_key": spec.action_key, "normalization": spec.normalization,
                                           "image_keys": list(spec.image_keys)},
        "format": fmt, "notes": notes, "masks": masks,
    }


def _spec(description: dict) -> object:
    """The DatasetSpec of a description, None while it names no observations (info still shows the keys)."""
    from mpdiff.config import from_dict
    from mpdiff.data.spec import DatasetSpec

    try:
        return from_dict(DatasetSpec, {k: v for k, v in description.items() if v is not None})
    except InputError:
        return None


def format_summary(s: dict) -> str:
    """The summary as aligned text."""
    length = s["length"]
    lines = [f"{s['path']}: {s['demos']} demonstrations, {s['steps']} steps "
             f"(length {length['min']} / {length['mean']:.1f} / {length['max']} min / mean / max)"
             + (f", format {s['format']}" if s.get("format", "npz") != "npz" else "")]
    if s["spec"]:
        sp = s["spec"]
        lines.append(f"description: dt {sp['dt']:.4g} s, observations {', '.join(sp['obs_keys'])}, "
                     f"actions {sp['action_key']}, normalisation {sp['normalization']}"
                     + (f", cameras {', '.join(sp['image_keys'])} (train --obs rgb)" if sp["image_keys"] else ""))
    else:
        lines.append("description: none (add a dataset.yaml, pass --task or --map obs=KEY --map action=KEY)")
    lines += [f"note: {n}" for n in s.get("notes", [])]
    if s.get("masks"):
        lines.append("filter keys (--filter): " + ", ".join(f"{k} ({n})" for k, n in s["masks"].items()))
    lines.append(f"windows of t_obs + t_pred - 1 = {s['window']} steps: {s['windows']}"
                 + (f" ({len(s['too_short'])} demonstrations too short)" if s["too_short"] else ""))
    for key, shape in s.get("cameras", {}).items():
        lines.append(f"camera {key}: frames of {' x '.join(map(str, shape))} (H x W x C), one per step")
    lines.append(f"{'key':<18} {'shape':<10} {'dtype':<8} range per feature")
    for key, k in s["keys"].items():
        ranges = ", ".join(f"[{lo:.4g}, {hi:.4g}]" for lo, hi in list(zip(k["min"], k["max"], strict=True))[:4])
        more = " ..." if len(k["min"]) > 4 else ""
        lines.append(f"{key:<18} {str(tuple(k['shape'])):<10} {k['dtype']:<8} {ranges}{more}")
    return "\n".join(lines)
