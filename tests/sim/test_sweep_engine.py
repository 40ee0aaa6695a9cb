"""Tests of wbc_jax.sim.sweep, the sweep engine, with a rollout of closed form (no robot):
the table of a design, the chunked results folder and its resume, the refusal of another
design's folder, and the metrics of every row against the closed form."""

import json

import numpy as np
import pytest

from wbc_jax.errors import DesignError, ResultsFolderError, UnknownNameError
from wbc_jax.sim import sweep

PARAMS = {"kp": sweep.Parameter(30.0, "1/s^2", "posture stiffness", 0.0, strict_low=True),
          "gain": sweep.Parameter(1.0, "", "a gain", -2.0, 2.0),
          "half_gain": sweep.Parameter("gain", "", "like gain by default")}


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
