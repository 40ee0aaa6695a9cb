"""The global-CoP counterexample (Nori et al. 2015, Section 2.3.3, Appendix B).

Statics of the Figure A1 model against the paper's closed forms (A10) and its bound
``m g l / 6``; the pivoting dynamics of B.3; the MJX simulation against MuJoCo C and against
the bound; the model generator's validation; the experiment's CLI, its ``--help`` example and its
notebook.
"""

import json
import sys
from pathlib import Path

import mujoco
import numpy as np
import pytest

from experiments import counterexample as ce
from experiments.counterexample_model import (CounterexampleParams, build_counterexample_mjcf, counterexample_model,
                                   counterexample_xml)
from wbc_jax.errors import ModelError, ShapeError

pytestmark = pytest.mark.slow  # closed-loop simulations of the planar system

ROOT = Path(__file__).resolve().parents[2]

G = 9.81
# Parameter sets with h = l/2 and width 2h (the paper's choice): different sizes and mass splits.
PAPER_SETS = [
    CounterexampleParams(),
    CounterexampleParams(l=0.4, m1=0.5, m2=3.0, m3=3.0, m4=0.5),
    CounterexampleParams(l=0.1, m1=2.0, m2=0.3, m3=0.3, m4=2.0, gravity=3.7),
]
# The sweep of the simulation tests (and, same batch size, of the CLI test: one compilation).
N_TAUS = 9


# --------------------------------------------------------------------------- the model


def test_model_geometry_is_the_one_of_appendix_b():
    p = CounterexampleParams(l=0.3, m1=1.5, m2=2.5, m3=2.5, m4=1.5)
    l, h = p.l, p.h
    assert h == pytest.approx(l / 2) and p.foot_width == pytest.approx(2 * h)
    m = counterexample_model(p)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert (m.nq, m.nv, m.nu) == (6, 6, 3)
    # planar by construction: every hinge turns about -y, slides along x and z
    assert np.allclose(d.xaxis[m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE], [0, -1, 0])
    jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
    bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)  # noqa: E731
    sid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n)  # noqa: E731
    np.testing.assert_allclose(d.xanchor[[jid("joint_1"), jid("joint_2"), jid("joint_3")]],
                               [[-l, 0, h], [0, 0, h + l], [l, 0, h]], atol=1e-15)
    np.testing.assert_allclose(d.site_xpos[[sid("sole_l"), sid("sole_r"), sid("plate")]],
                               [[-l, 0, 0], [l, 0, 0], [0, 0, 0]], atol=1e-15)
    # masses m1..m4; link CoMs on the verticals through the ankles, feet CoMs above the soles
    bodies = [bid(n) for n in ("left_foot", "left_link", "right_link", "right_foot")]
    np.testing.assert_allclose(m.body_mass[bodies], [p.m1, p.m2, p.m3, p.m4])
    np.testing.assert_allclose(d.xipos[bodies, 0], [-l, -l, l, l], atol=1e-15)
    # both feet flat on the ground, touching it, 4 corners each, and nothing else in contact
    assert d.ncon == 8 and np.allclose([c.dist for c in d.contact], 0.0, atol=1e-15)
    # the motors take the paper's torques: tau_1 ccw on the left link, tau_3 ccw on the right link
    d.ctrl[:] = [1.0, 0.0, 0.0]
    mujoco.mj_forward(m, d)
    assert d.qfrc_actuator[jid("joint_1")] == pytest.approx(1.0)
    d.ctrl[:] = [0.0, 0.0, 1.0]
    mujoco.mj_forward(m, d)
    assert d.qfrc_actuator[jid("joint_3")] == pytest.approx(-1.0)  # the right foot is joint 3's child
    assert "plate_force" in counterexample_xml(p) and build_counterexample_mjcf(p).tag == "mujoco"


@pytest.mark.parametrize("kwargs, culprit", [
    ({"l": 0.0}, "l must be positive"),
    ({"l": -0.2}, "l must be positive"),
    ({"l": float("nan")}, "l must be positive and finite"),
    ({"l": "long"}, "l must be a number"),
    ({"h": 0.0}, "h must be positive"),
    ({"foot_width": -0.1}, "foot_width must be positive"),
    ({"foot_depth": 0.0}, "foot_depth must be positive"),
    ({"m1": 0.0}, "m1 must be positive"),
    ({"m3": -2.0}, "m3 must be positive"),
    ({"m4": float("inf")}, "m4 must be positive and finite"),
    ({"gravity": 0.0}, "gravity must be positive"),
    ({"timestep": 0.001, "solref": (0.001, 1.0)}, "solref"),
])
def test_generator_refuses_bad_parameters(kwargs, culprit):
    with pytest.raises(ModelError, match=culprit):
        CounterexampleParams(**kwargs)


def test_generator_refuses_a_non_params_argument():
    with pytest.raises(ModelError, match="expected CounterexampleParams"):
        build_counterexample_mjcf({"l": 0.2})


# --------------------------------------------------------------------------- statics (B.2)


def test_statics_is_an_equilibrium_and_reproduces_a10():
    p = PAPER_SETS[1]
    statics = ce.Statics(p)
    for tau in (-1.7, 0.0, 0.6, 2.9):
        s = statics.solve(tau * ce.SYMMETRIC)
        # MuJoCo's forward dynamics with the solved wrenches applied: at rest
        assert s.qacc_residual < 1e-9 and s.base_residual < 1e-9
        # FRI from the feet's Newton-Euler equations == CoP of the contact wrenches (A7)
        assert s.fri_l == pytest.approx(s.cop_l, abs=1e-12) and s.fri_r == pytest.approx(s.cop_r, abs=1e-12)
        # the paper's solution (A10a-b)
        np.testing.assert_allclose(s.w_r, [tau / p.l, (p.m3 + p.m4) * p.gravity, -tau * (1 + p.h / p.l)],
                                   rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(s.w_l, [-tau / p.l, (p.m1 + p.m2) * p.gravity, tau * (1 + p.h / p.l)],
                                   rtol=1e-10, atol=1e-10)
    with pytest.raises(ShapeError, match=r"shape \(3,\)"):
        statics.solve([1.0, 0.0])


@pytest.mark.parametrize("p", PAPER_SETS, ids=["default", "long_light_feet", "short_heavy_feet_mars"])
def test_static_bound_is_mgl_over_6(p):
    statics = ce.Statics(p)
    tau_static = statics.bound()
    formula = p.total_mass * p.gravity * p.l / 6.0  # m = m1 + m2 + m3 + m4
    assert tau_static == pytest.approx(formula, rel=1e-10)
    assert p.tau_bound_formula == pytest.approx(formula, rel=1e-15)
    # inside just below, outside just above, and the FRIs leave inward (left foot to its right)
    below, above = statics.solve(0.999 * formula * ce.SYMMETRIC), statics.solve(1.001 * formula * ce.SYMMETRIC)
    hw = 0.5 * p.foot_width
    assert abs(below.fri_l) < hw and abs(below.fri_r) < hw
    assert above.fri_l > hw and above.fri_r < -hw


def test_static_bound_for_other_foot_sizes():
    # h != l/2 and width != 2h: the bound of (A10) is (w/2) (m/2) g l / (l + h), no longer m g l / 6
    p = CounterexampleParams(l=0.3, h=0.05, foot_width=0.18, m1=1.0, m2=1.0, m3=1.0, m4=1.0)
    tau = ce.Statics(p).bound()
    assert tau == pytest.approx(0.09 * 2.0 * G * 0.3 / 0.35, rel=1e-10)
    assert tau == pytest.approx(p.tau_bound_general, rel=1e-10)
    assert abs(tau / p.tau_bound_formula - 1.0) > 0.1


@pytest.mark.parametrize("p", PAPER_SETS[:2], ids=["default", "long_light_feet"])
def test_static_gcop_stays_at_the_centre_for_every_tau(p):
    statics = ce.Statics(p)
    taus = np.linspace(-3.0, 3.0, 25) * p.tau_bound_formula
    sols = [statics.solve(t * ce.SYMMETRIC) for t in taus]
    assert max(abs(s.gcop) for s in sols) < 1e-12 * p.l
    # ... while the FRIs move linearly with tau (A10): FRI_r = -tau (h + l) / (m l g / 2)
    fri_r = np.array([s.fri_r for s in sols])
    np.testing.assert_allclose(fri_r, -taus * (p.h + p.l) / (p.total_mass * p.l * p.gravity / 2),
                               rtol=1e-10, atol=1e-14)


def test_pivoting_feet_accelerate_inward_exactly_above_the_bound():
    p = PAPER_SETS[0]
    statics = ce.Statics(p)
    formula = p.tau_bound_formula
    assert ce.pivot_bound(statics) == pytest.approx(formula, rel=1e-10)
    sols = [ce.pivot_dynamics(statics, r * formula) for r in (1.1, 1.3, 1.5)]
    # B.3: qacc_r = k (6 tau - m g l) > 0 (ccw), qacc_l = -qacc_r, vertical forces positive
    k = [s.qacc_r / (6 * s.tau - p.total_mass * p.gravity * p.l) for s in sols]
    assert min(k) > 0 and np.ptp(k) < 1e-9 * max(k)
    for s in sols:
        assert s.qacc_l == pytest.approx(-s.qacc_r, rel=1e-9)
        assert s.f_l[1] > 0 and s.f_r[1] > 0
    # ... and increasing linearly with tau (f^y = k3 tau + k4)
    fy = [s.f_r[1] for s in sols]
    assert fy[2] - fy[1] == pytest.approx(fy[1] - fy[0], rel=1e-9) and fy[1] > fy[0]


# --------------------------------------------------------------------------- simulation (MJX)


@pytest.fixture(scope="module")
def sim():
    """One compilation: a coarse and a fine sweep of N_TAUS torques from 0.8 to 1.2 x m g l / 6."""
    p, config = CounterexampleParams(), ce.SimConfig()
    tau_sim, resolution, coarse, fine = ce.simulated_bound(p, config, p.tau_bound_formula, N_TAUS, span=(0.8, 1.2))
    return dict(p=p, config=config, tau_sim=tau_sim, resolution=resolution, coarse=coarse, fine=fine)


def test_simulated_feet_flat_below_and_tipping_inward_above(sim):
    p, config = sim["p"], sim["config"]
    taus, res = sim["coarse"]
    assert taus[0] == pytest.approx(0.8 * p.tau_bound_formula) and taus[-1] == pytest.approx(1.2 * p.tau_bound_formula)
    rot = np.max(np.abs(res["pitch"]), axis=1)  # (B, 2)
    assert rot[0].max() < 0.1 * config.tip_threshold_rad  # flat at 0.8 x: contact compliance only
    assert rot[-1].min() > 5 * config.tip_threshold_rad  # tipping at 1.2 x
    assert res["pitch"][-1, -1, 0] < 0 < res["pitch"][-1, -1, 1]  # left foot cw, right foot ccw: inward
    tip = ce.tipped(res, config)
    assert not tip[0] and tip[-1] and np.all(tip[np.argmax(tip):])


def test_simulated_bound_brackets_the_formula(sim):
    p = sim["p"]
    formula = p.tau_bound_formula
    assert 0.8 * formula < sim["tau_sim"] <= 1.2 * formula
    assert abs(sim["tau_sim"] / formula - 1.0) < 0.03  # soft contacts and a finite horizon: slightly above
    assert sim["resolution"] == pytest.approx(0.4 * formula / (N_TAUS - 1) ** 2)


def test_simulated_gcop_stays_at_the_centre(sim):
    p, config = sim["p"], sim["config"]
    for _, res in (sim["coarse"], sim["fine"]):
        g = res["gcop"]
        assert np.all(np.sum(np.isfinite(g), axis=1) > 100)  # read at every tau, most of the horizon
        # at the centre (the support hull is +-(l + h), the inner foot edges +-(l - h)) while the feet tip
        assert np.nanmax(np.abs(g)) < 1e-3 * (p.l + p.h)
    # the force plate carries the whole weight while the feet are flat (mean over the hold;
    # closer to the bound the lightly loaded outer corners stick and slip and fz fluctuates)
    taus, res = sim["coarse"]
    flat = taus <= 0.9 * p.tau_bound_formula
    hold = res["t"] > config.settle_s + config.ramp_s
    assert flat.sum() >= 2
    np.testing.assert_allclose(res["fz"][flat][:, hold].mean(axis=1), p.total_mass * p.gravity, rtol=2e-3)


def test_mjx_sweep_matches_mujoco_c(sim):
    p, config = sim["p"], sim["config"]
    taus, res = sim["coarse"]
    i = len(taus) - 1  # a tipping trial: the most sensitive one
    m = counterexample_model(p)
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    feet = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in ("left_foot", "right_foot")]
    pitch, gcop = [], []
    for k in range(res["t"].size):
        s = np.clip((k * m.opt.timestep - config.settle_s) / config.ramp_s, 0.0, 1.0)
        d.ctrl[:] = taus[i] * s * ce.SYMMETRIC
        mujoco.mj_step(m, d)
        R = d.xmat[feet].reshape(2, 3, 3)
        pitch.append(np.arctan2(R[:, 2, 0], R[:, 0, 0]))
        gcop.append(-d.sensordata[4] / max(d.sensordata[2], 1e-9))
    np.testing.assert_allclose(res["pitch"][i], pitch, atol=1e-8)
    ok = np.isfinite(res["gcop"][i])
    np.testing.assert_allclose(res["gcop"][i][ok], np.array(gcop)[ok], atol=1e-9)


# --------------------------------------------------------------------------- the experiment


def test_cli_writes_metrics_and_reuses_the_compiled_sweep(sim, tmp_path, capsys, monkeypatch):
    # the CLI must not need matplotlib: hide it, with any of its modules an earlier test imported
    for name in [m for m in list(sys.modules) if m == "matplotlib" or m.startswith("matplotlib.")]:
        monkeypatch.setitem(sys.modules, name, None)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    out = tmp_path / "run"
    ce.main(["--out", str(out), "--n-taus", str(N_TAUS)])
    metrics = json.loads((out / "metrics.json").read_text())
    printed = capsys.readouterr().out
    assert "skipped the plot" in printed and metrics["plot"] is None and not (out / "counterexample.png").exists()
    formula = sim["p"].total_mass * G * sim["p"].l / 6
    assert metrics["tau_bound_formula"] == pytest.approx(formula, rel=1e-15)
    assert metrics["tau_bound_static"] == pytest.approx(formula, rel=1e-10)
    assert metrics["tau_bound_pivot"] == pytest.approx(formula, rel=1e-10)
    assert 1.0 < metrics["tau_bound_simulated"] / formula < 1.05
    assert metrics["gcop_max_offset_static_m"] < 1e-12
    assert metrics["gcop_max_offset_m"] < 0.01 * metrics["support_hull_half_width_m"]
    assert metrics["sim_feet_tip_inward_above_bound"] is True and metrics["sim_dtype"] == "float64"
    assert f"{metrics['tau_bound_static']:.10f}" in printed
    # the CLI's sweeps had the tests' batch size: the sweep was compiled once for all of them
    assert ce.make_sweep(sim["p"], sim["config"]).jitted._cache_size() == 1


def test_example_writes_its_folder_and_the_notebook_reads_it(sim, tmp_path, monkeypatch):
    """``wbc-jax run counterexample``'s ``--help`` example as written (``results/`` moved to a
    temporary folder, ``--n-taus`` at the tests' batch size: the sweep compiled above), with its
    plot; then notebooks/02_counterexample.ipynb at its reduced size on what it wrote."""
    from tests.conftest import assert_run_record, call_main, cli_example, moved_results, run_notebook

    from wbc_jax_cli import main as cli

    argv = moved_results(cli_example("run", "counterexample"), tmp_path) + ["--n-taus", str(N_TAUS)]
    code, _, err = call_main(cli.main, argv)
    assert code == 0, err[-3000:]
    folder = Path(argv[argv.index("--out") + 1])
    assert folder.parent == tmp_path
    m = json.loads((folder / "metrics.json").read_text())
    assert m["tau_bound_static"] == pytest.approx(m["tau_bound_formula"], rel=1e-9)
    assert m["gcop_inside_support_hull"] and m["sim_n_taus"] == N_TAUS
    assert (folder / "counterexample.png").stat().st_size > 0
    assert_run_record(folder)
    assert ce.make_sweep(sim["p"], sim["config"]).jitted._cache_size() == 1
    before = sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir())
    run_notebook(ROOT / "notebooks" / "02_counterexample.ipynb", tmp_path, monkeypatch)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in folder.iterdir()) == before  # read, not rewritten
