"""Files that readers may see at any moment: atomic writes, JSON that any reader accepts; and
files read back that stop the run, naming the path, when they are not what they should be.

``CorruptFileError`` is the one error for a file that exists but cannot be used (truncated,
empty, garbage, or missing a field): ``load_torch`` and ``read_json`` raise it, and they never
write, so the file is left exactly as it was for a person to look at.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

DEFAULT_HINT = "it was left as it is; delete it or move it away to start over"


class CorruptFileError(ValueError):
    """A file that exists but is not a readable ``what``: truncated, empty, garbage, or missing a
    field. ``path`` is the file, ``reason`` what is wrong, ``hint`` what a person can do.

    The message names the path; the readers that raise it never touch the file.
    """

    def __init__(self, path, what: str, reason: str, hint: str = DEFAULT_HINT):
        self.path = Path(path)
        self.what = what
        self.reason = reason
        self.hint = hint
        message = f"{self.path} is not a readable {what}: {reason}"
        super().__init__(f"{message}; {hint}" if hint else message)

    def __reduce__(self):  # survives pickling (worker processes send errors back)
        return type(self), (self.path, self.what, self.reason, self.hint)


def _reason(path: Path, error: BaseException) -> str:
    """Why ``path`` did not load: empty, or truncated/damaged with the reader's first line."""
    if path.stat().st_size == 0:
        return "it is empty (0 bytes)"
    text = str(error).splitlines()[0] if str(error) else ""
    detail = f"{type(error).__name__}: {text}" if text else type(error).__name__
    return f"it does not load, it is truncated or damaged ({detail})"


def load_torch(path, what: str, keys=(), hint: str = DEFAULT_HINT) -> dict:
    """``torch.load(path)`` of a dict with (at least) ``keys``, for files the study wrote itself.

    A missing file raises FileNotFoundError (and a file that cannot be opened its OSError: it
    names the path). Anything that stops the load itself (an unpickling, zip, EOF or torch
    error: a truncated, empty or garbage file), a payload that is not a dict or one without an
    expected key raises ``CorruptFileError`` naming ``path`` and ``what`` it should have been.
    """
    import torch  # deferred: the rest of this module, and its users, need no torch

    path = Path(path)
    if not path.is_file() and path.exists():
        raise CorruptFileError(path, what, "it is not a regular file", hint)
    with path.open("rb") as handle:  # a missing or unreadable file: the OSError names it
        try:
            data = torch.load(handle, weights_only=False)
        except Exception as error:
            # Garbage can fail anywhere in the unpickler: RuntimeError or OSError (torch's zip
            # reader), UnpicklingError, EOFError, but also ImportError, MemoryError...
            raise CorruptFileError(path, what, _reason(path, error), hint) from error
    if not isinstance(data, dict):
        raise CorruptFileError(path, what, f"it holds a {type(data).__name__}, not a dict", hint)
    missing = [key for key in keys if key not in data]
    if missing:
        raise CorruptFileError(path, what, f"it lacks the key(s) {missing}", hint)
    return data


def read_json(path, what: str, kind: type = dict, hint: str = DEFAULT_HINT) -> Any:
    """The JSON value in ``path``, which must be a ``kind`` (a dict by default).

    A missing file raises FileNotFoundError; bytes that are not UTF-8 JSON (a truncated, empty
    or garbage file) or a value of another type raise ``CorruptFileError`` naming ``path``.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (ValueError, RecursionError) as error:  # JSONDecodeError, UnicodeDecodeError
        raise CorruptFileError(path, what, _reason(path, error), hint) from error
    if not isinstance(data, kind):
        found = "null" if data is None else type(data).__name__
        raise CorruptFileError(path, what, f"it holds a JSON {found}, not a {kind.__name__}", hint)
    return data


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
    ``values`` change, the others are kept; written atomically with sorted keys.

    A file that is there but not a JSON object raises ``CorruptFileError`` and is left alone
    (its other keys would be lost otherwise)."""
    path = Path(path)
    data = read_json(path, "JSON object file") if path.exists() else {}
    data.update(to_jsonable(values))
    write_json_atomically(path, data, sort_keys=True)
