"""The report writer: strict JSON whatever the numbers, and never a half-written file."""

import json
import os

import numpy as np
import pytest

from wbc_jax._jsonfile import write_json_atomic, write_report


def _strict_load(path):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_report_writes_non_finite_numbers_as_null_and_numpy_values_as_plain_ones(tmp_path):
    doc = dict(t=float("nan"), rows=[dict(run_s=float("inf"), n=np.int64(3)), dict(run_s=-np.inf)],
               err=np.float32(0.25), arr=np.array([1.0, np.nan]), ok=np.bool_(True), name="x", nested=(1, 2))
    path = write_report(tmp_path / "sub" / "r.json", doc)
    assert path == tmp_path / "sub" / "r.json"
    got = _strict_load(path)
    assert got == dict(t=None, rows=[dict(run_s=None, n=3), dict(run_s=None)], err=0.25, arr=[1.0, None],
                       ok=True, name="x", nested=[1, 2])
    assert doc["t"] != doc["t"]  # the caller's document is left as it was (NaN stays NaN)
    (tmp_path / "plain.txt").write_text("")  # the file has the mode a plain write would give it
    assert path.stat().st_mode == (tmp_path / "plain.txt").stat().st_mode


def test_a_write_that_fails_midway_leaves_the_previous_file_whole_and_no_temporary_behind(tmp_path, monkeypatch):
    path = write_report(tmp_path / "r.json", dict(rows=[1, 2]))
    before = path.read_text()

    def disk_full(fd):  # the new text is in the temporary file, not yet on disk
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space"):
        write_report(path, dict(rows=[1, 2, 3]))
    assert path.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]
    monkeypatch.undo()
    with pytest.raises(TypeError):  # not serializable: refused before any file is touched
        write_report(path, dict(a=object()))
    assert path.read_text() == before


def test_parameter_files_still_refuse_non_finite_numbers(tmp_path):
    class Bad(Exception):
        pass

    with pytest.raises(ValueError):
        write_json_atomic(tmp_path / "p.json", dict(m=float("nan")), Bad)
    assert not any(tmp_path.iterdir())
