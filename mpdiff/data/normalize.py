"""Per-feature normalisation fitted on the training demonstrations only (the reference also uses validation
data, reference-mpd.md §6.2 and §9.14), saved as JSON beside a run."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Normalizer:
    """x_norm = (x - offset) / scale per key and feature; velocities use the scale alone.

    minmax maps [min, max] to [-1, 1] (offset (max + min) / 2, scale (max - min) / 2); standard uses mean and std.
    A constant feature gets scale 1, so it maps to 0."""

    mode: str
    offset: dict[str, np.ndarray]
    scale: dict[str, np.ndarray]

    @classmethod
    def fit(cls, arrays: dict[str, list[np.ndarray]], mode: str) -> Normalizer:
        """Statistics per key over every time step of every array in `arrays[key]` (each (K, ...))."""
        offset, scale = {}, {}
        for key, parts in arrays.items():
            data = np.concatenate([p.reshape(len(p), -1) for p in parts]).astype(np.float64)
            if mode == "minmax":
                lo, hi = data.min(0), data.max(0)
                off, sc = (hi + lo) / 2, (hi - lo) / 2
            elif mode == "standard":
                off, sc = data.mean(0), data.std(0)
            else:
                raise ValueError(f"normalization must be minmax or standard, got {mode!r}")
            sc = np.where(sc > 1e-12, sc, 1.0)
            offset[key], scale[key] = off, sc
        return cls(mode, offset, scale)

    def normalize(self, key: str, x: np.ndarray) -> np.ndarray:
        """(..., F) raw -> normalised, float32."""
        return ((x - self.offset[key]) / self.scale[key]).astype(np.float32)

    def denormalize(self, key: str, x: np.ndarray) -> np.ndarray:
        """(..., F) normalised -> raw units."""
        return x * self.scale[key] + self.offset[key]

    def to_json(self) -> dict:
        return {"mode": self.mode, "offset": {k: v.tolist() for k, v in self.offset.items()},
                "scale": {k: v.tolist() for k, v in self.scale.items()}}

    @classmethod
    def from_json(cls, data: dict) -> Normalizer:
        return cls(data["mode"], {k: np.asarray(v, np.float64) for k, v in data["offset"].items()},
                   {k: np.asarray(v, np.float64) for k, v in data["scale"].items()})
