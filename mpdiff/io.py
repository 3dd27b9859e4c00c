"""Atomic file writes: a temporary file in the same folder, flushed and fsynced, then renamed over the target."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the new one, never a part."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """JSON (indented, sorted keys kept in insertion order) written atomically."""
    write_bytes_atomic(path, (json.dumps(obj, indent=2) + "\n").encode())


def read_yaml_mapping(path: str | os.PathLike, what: str) -> dict[str, Any]:
    """The mapping in the YAML file `path` (an empty file gives {}). Raises FileNotFoundError when it is missing and
    InputError, naming the file, when it is not YAML or not a mapping (`what` says what it should hold)."""
    import yaml

    from mpdiff.errors import InputError

    path = Path(path)
    try:
        values = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"{path}: not valid YAML: {' '.join(str(e).split())}") from e
    values = {} if values is None else values
    if not isinstance(values, dict):
        raise InputError(f"{path}: expected a mapping of {what}")
    return values
