"""Human-readable JSON files written atomically and read with errors that name the file.

Every writer goes through :func:`write_bytes_atomic` (a temporary file in the target folder,
flushed to disk, then renamed over the target), so a reader, or a benchmark killed by a time
limit in the middle of a write, never leaves a half-written file:

* :func:`write_json_atomic` for files the toolkit reads back (parameter files): NaN and
  infinities are refused, since a parameter file holding them is a defect;
* :func:`write_report` for the reports of experiments and benchmarks: NaN and infinities (a
  timing that was not taken, a metric of a run that fell) become ``null``, so the file stays
  strict JSON that any reader (``jq``, JavaScript, ``json.loads``) accepts, and NumPy scalars and
  arrays become numbers and lists.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path


def write_bytes_atomic(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder, flushed to disk
    and renamed over ``path``: a reader sees the old file or the new one, never a part. The file
    gets the mode a plain ``open()`` would give it. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)  # mkstemp makes the file private: give it the mode open() would
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _write_text_atomic(path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def _plain(obj):
    """``obj`` with NumPy values as Python ones and non-finite floats as ``None``."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist") and hasattr(obj, "dtype"):  # NumPy / JAX scalars and arrays
        return _plain(obj.tolist())
    return obj


def write_report(path, doc, indent: int = 2) -> Path:
    """Write the report ``doc`` to ``path`` as indented, strict JSON, atomically; NaN and
    infinities are written as ``null`` and NumPy values as plain numbers and lists. Returns the
    path."""
    return _write_text_atomic(path, json.dumps(_plain(doc), indent=indent, allow_nan=False) + "\n")


def write_json_atomic(path, doc, error_cls, extra=None) -> Path:
    """Write ``doc`` (plus the ``extra`` entries, which may not overwrite a key of ``doc``) to
    ``path`` as indented JSON, through a temporary file in the same folder and a rename, so a
    reader never sees a half-written file. NaN and infinities are refused."""
    for k, v in (extra or {}).items():
        if k in doc:
            raise error_cls(f"extra entry {k!r} would overwrite a reserved entry")
        doc[k] = v
    return _write_text_atomic(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def read_json(path, what: str, error_cls):
    """``(path, parsed JSON)``; a missing, unreadable or invalid file raises ``error_cls``
    with ``what`` (e.g. ``"motor-parameter file"``) and the path in the message."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise error_cls(f"{what} not found: {path}") from None
    except OSError as e:
        raise error_cls(f"cannot read {what} {path}: {e}") from e
    try:
        return path, json.loads(text)
    except json.JSONDecodeError as e:
        raise error_cls(f"{path}: not valid JSON ({e})") from e
