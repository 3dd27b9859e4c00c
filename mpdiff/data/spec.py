"""What a dataset holds and how a policy sees it: observation and action keys, dt, normalisation.

A description comes from the task registry (`mpdiff.tasks`, e.g. `--task oa`) or from a `dataset.yaml` beside
the demonstrations (which wins), with the same fields as `DatasetSpec`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mpdiff.config import from_dict
from mpdiff.errors import InputError
from mpdiff.io import read_yaml_mapping
from mpdiff.tasks import TASKS

NORMALIZATIONS = ("minmax", "standard")


@dataclass(frozen=True)
class DatasetSpec:
    """Description of a folder of demonstrations (reference-mpd.md §6.2)."""

    dt: float = 0.1  # control period, s
    obs_keys: tuple[str, ...] = ()  # concatenated in this order into the observation features, per step
    action_key: str = "action"  # commanded actions; a_t leads the observation of step t by one step
    velocities: dict[str, str] = field(default_factory=dict)  # derived key -> position key, backward differences
    # of the normalised positions (v[0] = 0), in normalised units per second (§6.2 step 5)
    normalization: str = "minmax"  # minmax: to [-1, 1]; standard: zero mean, unit std (fitted on training demos)
    pad_start: int = 0  # repeat the first frame this many times (the env starts with t_obs copies)
    pad_end: int = 0  # repeat the last frame this many times, so the states of a demonstration's last t_pred - 1
    # steps are also a window's current state (their targets: hold still), as Diffusion Policy's sampler pads
    skip_short: bool = False  # drop demonstrations shorter than one window instead of failing
    val_fraction: float = 0.1  # share of demonstrations held out, split by demonstration
    image_keys: tuple[str, ...] = ()  # cameras: keys read lazily as uint8 RGB frames, one network each

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if not self.obs_keys and not self.image_keys:
            raise ValueError("obs_keys or image_keys must name at least one key")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.pad_start < 0 or self.pad_end < 0:
            raise ValueError(f"pad_start and pad_end must be >= 0, got {self.pad_start} and {self.pad_end}")
        for derived, source in self.velocities.items():
            if source in self.velocities:
                raise ValueError(f"velocities: {derived} is derived from another derived key {source}")

    @property
    def stored_keys(self) -> list[str]:
        """Keys read from disk: observations (minus derived ones), their velocity sources, the action."""
        keys = [k for k in self.obs_keys if k not in self.velocities]
        keys += [s for s in self.velocities.values() if s not in keys]
        return keys + ([self.action_key] if self.action_key not in keys else [])

    @property
    def normalized_keys(self) -> list[str]:
        """Keys normalised with fitted statistics (derived velocities are scaled with their source)."""
        return self.stored_keys


def load_spec(data_dir: Path, task: str | None) -> DatasetSpec:
    """`data_dir/dataset.yaml` when present, else the dataset description of `task` in the registry. Raises
    InputError when neither exists."""
    path = Path(data_dir) / "dataset.yaml"
    if task is not None and task not in TASKS:
        raise InputError(f"--task: unknown task {task!r}; known: {', '.join(TASKS)}")
    if path.exists():
        values = read_yaml_mapping(path, "DatasetSpec fields")
        try:
            return from_dict(DatasetSpec, values)
        except InputError as e:
            raise InputError(f"{path}: {e}") from e
    if task is None:
        raise InputError(f"{data_dir}: no dataset.yaml here; pass --task ({', '.join(TASKS)}) to describe the data"
                         " or record the data with mpdiff demos, which writes one")
    return from_dict(DatasetSpec, TASKS[task].dataset_spec())
