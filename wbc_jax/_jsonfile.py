"""Human-readable JSON files written atomically and read with errors that name the file."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def write_json_atomic(path, doc, error_cls, extra=None) -> Path:
    """Write ``doc`` (plus the ``extra`` entries, which may not overwrite a key of ``doc``) to
    ``path`` as indented JSON, through a temporary file in the same folder and a rename, so a
    reader never sees a half-written file. NaN and infinities are refused."""
    for k, v in (extra or {}).items():
        if k in doc:
            raise error_cls(f"extra entry {k!r} would overwrite a reserved entry")
        doc[k] = v
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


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
