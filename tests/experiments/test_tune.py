"""Gradient tuning (experiments.tune): the closed-loop gradient w.r.t. the log-gains against
central finite differences of the same loss, on a short horizon."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# (the compilation cache is the session's: tests/conftest.py)


# Reverse mode through 5 control periods of the MJX iCub compiles for about 4 minutes on a 2-core
# CPU, too long for the default suite: run it with ``pytest -m expensive tests/experiments/test_tune.py``
# (``python -m experiments.tune`` prints the same check on every run).
@pytest.mark.slow
@pytest.mark.expensive
def test_gradient_matches_central_differences():
    from experiments.tune import GAINS, HAND_GAINS, fd_check, make_loss, model_rows, tune_base

    base = tune_base("iCubGazeboV2_5", 0.05, jnp.float64, settle=0.0)
    rows = model_rows(1, 100, jnp.float64)
    keys = jax.random.split(jax.random.PRNGKey(100), 1)
    r = fd_check(make_loss(base), jnp.log(jnp.asarray(HAND_GAINS, jnp.float64)), rows, keys, eps=1e-4)
    g, fd = np.asarray(r["grad"]), np.asarray(r["fd"])
    assert g.shape == (len(GAINS),) and np.all(np.isfinite(g))
    assert np.max(np.abs(fd)) > 0  # the loss depends on the gains at this horizon
    assert r["max_rel_error"] < 1e-3, r
    assert r["direction_rel_error"] < 1e-3, r
