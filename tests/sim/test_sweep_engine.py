"""Tests of wbc_jax.sim.sweep, the sweep engine, with a rollout of closed form (no robot):
the table of a design, the chunked results folder and its resume, the refusal of another
design's folder, and the metrics of every row against the closed form."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wbc_jax.errors import DesignError, ResultsFolderError, UnknownNameError
from wbc_jax.sim import sweep

PARAMS = {"kp": sweep.Parameter(30.0, "1/s^2", "posture stiffness", 0.0, strict_low=True),
          "gain": sweep.Parameter(1.0, "", "a gain", -2.0, 2.0),
          "half_gain": sweep.Parameter("gain", "", "like gain by default")}


ROOT = Path(__file__).resolve().parents[2]
SIZE, CHUNK = 12, 2  # the multi-process sweep: 6 chunks of 2 rollouts, one per device of a process


class ClosedForm(sweep.ChunkRunner):
    def rollout_fn(self, micro, local_n):
        def fn(p, i):
            return {"score": p["kp"] * p["gain"] + i.astype(p["kp"].dtype), "ok": p["gain"] > 0}
        return fn


def _design(size=8, **axes):
    axes = axes or {"kp": {"logspace": [10.0, 1000.0]}, "gain": [-1.0, 1.0]}
    ax, fx, reps = sweep.normalize_axes(axes, {"half_gain": {"like": "gain", "scale": 0.5}}, "grid", size, PARAMS)
    return dict(name="closed form", size=size, duration=1.0, kind="grid", seed=0, parameters=ax, fixed=fx,
                replicates=reps, dtype="float32")


def test_table_resolves_axes_defaults_and_likes():
    d = _design()
    assert d["parameters"]["kp"]["num"] == 4 and d["parameters"]["gain"]["num"] == 2
    t = sweep.expand_table(d, PARAMS)
    assert set(t) == {"kp", "gain", "half_gain", "index"} and t["index"].tolist() == list(range(8))
    np.testing.assert_allclose(np.unique(t["kp"]), np.geomspace(10, 1000, 4))
    np.testing.assert_allclose(t["half_gain"], 0.5 * t["gain"])
    with pytest.raises(UnknownNameError, match="kd"):
        sweep.normalize_axes({"kd": [1.0]}, {}, "grid", 1, PARAMS)
    with pytest.raises(DesignError, match="'gain'.*<= 2"):
        sweep.normalize_axes({"gain": [1.0, 3.0]}, {}, "grid", 2, PARAMS)
    with pytest.raises(DesignError, match="multiple"):
        sweep.normalize_axes({"kp": {"linspace": [1, 2], "num": 3}}, {}, "grid", 4, PARAMS)


def test_chunks_resume_and_refuse_another_design(tmp_path):
    d = _design()
    table = sweep.expand_table(d, PARAMS)
    out = tmp_path / "run"
    make = lambda devs: ClosedForm(d, devs, tuple(PARAMS))  # noqa: E731
    with pytest.raises(sweep.InjectedFailure):
        sweep.run_chunks(d, table, out, make, chunk=3, quiet=True, log=lambda *a: None, fail_after=1)
    store, man, _ = sweep.run_chunks(d, table, out, make, chunk=3, quiet=True, log=lambda *a: None)
    assert store.n_chunks == 3 and [r["chunks_computed"] for r in man["runs"]] == [[0], [1, 2]]
    cols = {k: np.concatenate([store.read_chunk(i)[k] for i in range(3)]) for k in ("index", "kp", "gain", "score")}
    np.testing.assert_allclose(cols["score"], cols["kp"] * cols["gain"] + cols["index"], rtol=1e-6)
    # a finished sweep recomputes nothing; another design's folder is refused, untouched
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (out / "chunks").iterdir())
    sweep.run_chunks(d, table, out, make, quiet=True, log=lambda *a: None)
    other = _design(kp=[5.0, 6.0], gain=[1.0])
    other["size"] = 2
    with pytest.raises(ResultsFolderError, match="another sweep"):
        sweep.run_chunks(other, sweep.expand_table(other, PARAMS), out, make, quiet=True, log=lambda *a: None)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (out / "chunks").iterdir()) == before
    assert json.loads((out / "manifest.json").read_text())["design_hash"] == sweep.design_hash(d)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes(out, pause=0.0, nproc=2):
    """Start the ``nproc`` processes of one multi-process sweep into ``out``."""
    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return [subprocess.Popen([sys.executable, "-m", "tests.sim.distributed_worker", str(port), str(nproc), str(p),
                              str(out), str(pause)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT) for p in range(nproc)]


def _wait(procs, timeout=240):
    logs = [p.communicate(timeout=timeout)[0].decode() for p in procs]
    assert all(p.returncode == 0 for p in procs), "\n".join(x[-3000:] for x in logs)
    return logs


def _columns(out):
    store = sweep.Store(out, None, SIZE // CHUNK, CHUNK)
    parts = [store.read_chunk(i) for i in range(SIZE // CHUNK)]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def test_two_processes_give_the_results_of_one_and_resume_after_a_kill(tmp_path):
    """The engine's multi-host path: two processes on 127.0.0.1 (CPU backend, ``jax.distributed``,
    two host devices each) share one results folder; process p computes the chunks i % 2 == p,
    process 0 consolidates. Killed mid-way (both, after process 1 wrote its first chunk, as a
    scheduler ends a job whose task died) and started again, the two processes complete the
    sweep, none of the chunks computed twice, and its chunks equal those of one process."""
    d = _design(size=SIZE)
    table = sweep.expand_table(d, PARAMS)
    one, _, _ = sweep.run_chunks(d, table, tmp_path / "one", lambda devs: ClosedForm(d, devs, tuple(PARAMS)),
                                 chunk=CHUNK, quiet=True, log=lambda *a: None)
    ref = _columns(one.out)

    out = tmp_path / "two"
    procs = _processes(out, pause=60.0)
    rec = out / "chunks" / "chunk_000001.json"  # process 1's first chunk
    t0 = time.time()
    while not rec.exists() and all(p.poll() is None for p in procs) and time.time() - t0 < 240:
        time.sleep(0.05)
    for p in procs:
        p.kill()
        p.communicate()
    assert rec.exists()
    first = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz")}
    assert 1 <= len(first) < SIZE // CHUNK
    logs = _wait(_processes(out))
    assert "process 0: consolidated, 2 local devices" in logs[0] and "process 1: done" in logs[1]
    man = json.loads((out / "manifest.json").read_text())
    assert [r["n_processes"] for r in man["runs"]] == [2, 2]
    # process p computed the chunks i % 2 == p; every chunk once: the killed run's kept, the others run 1's
    assert {i: man["chunks"][str(i)]["process"] for i in range(SIZE // CHUNK)} == {i: i % 2 for i in range(6)}
    kept = sorted(int(n[6:12]) for n in first)
    assert [man["chunks"][str(i)]["run"] for i in range(SIZE // CHUNK)] == [0 if i in kept else 1 for i in range(6)]
    assert {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz") if p.name in first} == first
    got = _columns(out)
    assert set(got) == set(ref)
    for k in ref:
        np.testing.assert_array_equal(got[k], ref[k], err_msg=k)
