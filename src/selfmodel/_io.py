"""Atomic file writes and validated JSON records: the IO every stage shares.

Every file selfmodel writes is either absent (or its old version) or complete, never
half-written: the bytes go to a temporary file in the same folder, are flushed to disk and
renamed over the target. Records (``dataset.json``, ``run.json``) are JSON objects with a
``format`` tag; :func:`read_json_record` turns every problem with one into a one-line
:class:`~selfmodel.errors.SelfModelError`.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

from .errors import SelfModelError

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write a file so that it is either absent/old or complete, never half-written."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except FileNotFoundError:
        raise SelfModelError(f"folder does not exist: {path.parent}") from None
    except PermissionError:
        raise SelfModelError(f"cannot write to {path.parent}: permission denied") from None
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes 0600 files; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    """:func:`atomic_write_bytes` of ``obj`` as indented JSON (one trailing newline)."""
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def read_json_object(path: Path) -> dict:
    """The JSON object in ``path``; an unreadable or malformed file is one clear :class:`SelfModelError` line."""
    path = Path(path)
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise SelfModelError(f"cannot read {path}: {e}") from None
    if not isinstance(rec, dict):
        raise SelfModelError(f"{path} is malformed: expected a JSON object")
    return rec


def read_json_record(folder: Path, filename: str, fmt: str, what: str, required: tuple[str, ...]) -> dict:
    """Read ``folder/filename``, a JSON object whose ``format`` is ``fmt`` and which holds the
    ``required`` keys; every problem is one clear :class:`SelfModelError` line."""
    folder = Path(folder)
    if not folder.exists():
        raise SelfModelError(f"{what} not found: {folder}")
    if not folder.is_dir():
        raise SelfModelError(f"{what} path is not a folder: {folder}")
    path = folder / filename
    if not path.exists():
        raise SelfModelError(f"{folder} is not a selfmodel {what} (no {filename})")
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise SelfModelError(f"cannot read {path}: {e}") from None
    if not isinstance(rec, dict) or rec.get("format") != fmt:
        raise SelfModelError(f"{path} is not a selfmodel {what} record")
    for k in required:
        if k not in rec:
            raise SelfModelError(f"{path} lacks the field {k!r}")
    return rec


__all__ = ["atomic_write_bytes", "atomic_write_json", "read_json_object", "read_json_record"]
