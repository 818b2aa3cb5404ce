"""Files that readers may see at any moment: atomic writes, JSON that any reader accepts."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any


def atomic_write(path, write: Callable[[IO], None], binary: bool = False) -> Path:
    """Write ``path`` through ``write(handle)`` so that a reader sees the old file or the new
    one, never half of one: a temporary file beside it, flushed, then renamed over it.

    The file gets mode 0o644 (temporary files are owner-only; study outputs are shared).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle = tempfile.NamedTemporaryFile(
        "wb" if binary else "w",
        dir=path.parent,
        prefix=f".{path.name}.",
        suffix=".tmp",
        delete=False,
    )
    try:
        os.chmod(handle.name, 0o644)
        with handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(handle.name, path)
    except BaseException:
        Path(handle.name).unlink(missing_ok=True)
        raise
    return path


def to_jsonable(value: Any) -> Any:
    """``value`` as plain JSON types: numpy/torch scalars and arrays become numbers and lists.

    Non-finite floats become None, so the files stay strict JSON that any reader accepts.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, dict):
        return {str(key): to_jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [to_jsonable(item) for item in value]
    # numpy scalars and arrays, and torch tensors, all know how to become Python values.
    if hasattr(value, "tolist"):
        return to_jsonable(value.tolist())
    raise TypeError(f"cannot record a value of type {type(value).__name__} as JSON: {value!r}")


def write_json_atomically(path: Path, payload: dict, sort_keys: bool = False) -> None:
    """Write ``payload`` as indented strict JSON with ``atomic_write``."""

    def write(handle):
        json.dump(payload, handle, indent=2, allow_nan=False, sort_keys=sort_keys)
        handle.write("\n")

    atomic_write(path, write)


def update_json(path: Path, values: dict) -> None:
    """Read-modify-write of a JSON object file (``results/benchmarks.json``): only the keys of
    ``values`` change, the others are kept; written atomically with sorted keys."""
    path = Path(path)
    data = json.loads(path.read_text()) if path.exists() else {}
    data.update(to_jsonable(values))
    write_json_atomically(path, data, sort_keys=True)
