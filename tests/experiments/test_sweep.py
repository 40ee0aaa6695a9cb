"""Sweeps (experiments.sweep): designs, in-loop metrics against the full logs, resume after an
injected failure and after a killed subprocess, memory splitting, bad input.

One reference sweep (the default study's grid at 16 rollouts, 0.15 s, float64, with a push, F/T
bias and a lower friction fixed), sharded over the 4 host devices the test session forces
(tests/conftest.py), is shared by the tests; every rollout's metrics equal those of the same
rollout run alone on one device from its full logs. Compiled functions are shared through the
sweep module's cache and, across processes, JAX's persistent compilation cache.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wbc_jax.errors import DesignError, ResultsFolderError, UnknownNameError

from experiments import sweep
from experiments.sweep_loop import METRICS, PARAMETERS

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

ROOT = Path(__file__).resolve().parents[2]  # (the session's compilation cache: tests/conftest.py)

SIZE, CHUNK = 16, 8  # two chunks, each 2 rollouts on each of the 4 devices


def _design():
    """The reference design: from the straight-legged posture at the posture stiffness of 30 s^-2
    (``default_straight_knees.json``), which starts both soles 10.5 um above the floor. (The
    bent-legged home posture has its lower sole at exactly zero distance from the floor, where
    the rounding of float32 decides whether its contacts are active in the first step, so that
    the Warp plant's float32 logs leave the float64 reference by 3e-4 m within the periods
    ``test_warp_plant_logs_match_the_reference_before_the_push`` compares.)"""
    d = dict(sweep.DEFAULT_DESIGN, dtype="float64", duration=0.15, settle=0.05, knee_bend=-0.4)
    d["fixed"] = dict(d["fixed"], push_impulse=4.0, push_time=0.06, push_direction=45.0, friction=0.8, ft_bias=1.0,
                      posture_kp=30.0)
    return d


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    """The uninterrupted reference sweep (4 devices: a chunk of 8 is 2 rollouts per device, run
    through one recycled slot, which takes the second rollout when the first has ended)."""
    assert len(jax.local_devices()) == 4, "tests/conftest.py forces 4 host devices"
    out = tmp_path_factory.mktemp("sweep") / "ref"
    summary = sweep.run_sweep(_design(), SIZE, out, chunk=CHUNK, slots=1, fast_compile=True, quiet=True)
    assert json.loads((out / "manifest.json").read_text())["runs"][0]["n_devices"] == 4
    with np.load(out / "results.npz") as z:
        cols = {k: z[k] for k in z.files}
    return out, summary, cols


def _results(out):
    with np.load(Path(out) / "results.npz") as z:
        return {k: z[k] for k in z.files}


def _same(a, b, exact=True):
    assert set(a) == set(b)
    for k in a:
        if exact or a[k].dtype.kind in "biu":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-9, atol=1e-12, err_msg=k)


def test_default_design_and_grid_counts():
    d = sweep.normalize_design(sweep.load_design("default"))
    assert d["size"] == 4096 and [a["num"] for a in d["parameters"].values()] == [16, 16, 16]
    t = sweep.expand_design(d)
    assert len(t["index"]) == 4096 and len(np.unique(np.stack([t[k] for k in d["parameters"]], 1), axis=0)) == 4096
    np.testing.assert_allclose(t["ft_noise_torque"], 0.1 * t["ft_noise"])
    from wbc_jax.sim.sweep import factor_counts

    assert factor_counts(12, 3) == [3, 2, 2] and factor_counts(7, 2) == [7, 1]
    # a four-contact design holds the CoM, as the experiment does, unless it asks for the sinusoid
    fc = sweep.normalize_design({"experiment": "four_contacts", "parameters": {"table_height": [0.0, 0.01]}}, size=2)
    assert sweep.expand_design(fc)["com_amplitude"].tolist() == [0.0, 0.0] and list(fc["parameters"]) == ["table_height"]
    fc = sweep.normalize_design({"experiment": "four_contacts", "parameters": {"com_amplitude": [0.01, 0.02]}}, size=2)
    assert sweep.expand_design(fc)["com_amplitude"].tolist() == [0.01, 0.02]
    r = sweep.normalize_design({"kind": "random", "parameters": {"friction": {"uniform": [0.5, 1.0]}}}, size=5)
    t = sweep.expand_design(r)
    assert t["friction"].shape == (5,) and np.all((t["friction"] >= 0.5) & (t["friction"] <= 1.0))


@pytest.mark.parametrize("path", sorted((Path(__file__).resolve().parents[2] / "experiments" / "designs").glob("*.json")),
                         ids=lambda p: p.stem)
def test_every_shipped_design_is_valid_and_expands_to_its_size(path):
    d = sweep.normalize_design(sweep.load_design(str(path)))
    table = sweep.expand_design(d)
    assert d["size"] == 4096 and all(len(v) == 4096 for v in table.values())
    assert set(d["parameters"]) <= set(table) and d["experiment"] == "double_support"


def test_shipped_fast_plant_design_is_the_default_study_with_a_capped_plant_solver():
    path = Path(__file__).resolve().parents[2] / "experiments" / "designs" / "default_fast_plant.json"
    fast, default = sweep.normalize_design(sweep.load_design(str(path))), sweep.normalize_design(sweep.load_design("default"))
    assert (fast["solver_iterations"], fast["solver_ls_iterations"]) == (4, 8)
    assert (default["solver_iterations"], default["solver_ls_iterations"]) == (0, 0)
    same = {k for k in default if k not in ("name", "solver_iterations", "solver_ls_iterations")}
    assert {k: fast[k] for k in same} == {k: default[k] for k in same}


def test_shipped_fast_feet_design_combines_the_capped_solver_and_the_feet_contacts():
    designs = Path(__file__).resolve().parents[2] / "experiments" / "designs"
    both, fast, feet = (sweep.normalize_design(sweep.load_design(str(designs / f"default_{k}.json")))
                        for k in ("fast_feet", "fast_plant", "feet_contacts"))
    assert (both["solver_iterations"], both["solver_ls_iterations"], both["plant_contacts"]) == (4, 8, "feet")
    same = {k for k in fast if k not in ("name", "plant_contacts")}
    assert {k: both[k] for k in same} == {k: fast[k] for k in same}
    assert both["plant_contacts"] == feet["plant_contacts"] and fast["plant_contacts"] == "all"


def test_default_study_holds_the_home_posture_and_the_straight_knee_design_the_old_one():
    """The default study's rollouts start from, and their posture task holds, the iCub's home
    posture (knees bent) with the posture stiffness of its description (300 s^-2), the sweep
    table's default too; ``default_straight_knees.json`` is the same study stretched to straight
    knees (``knee_bend`` -0.4) at 30 s^-2, the defaults before the description set them; a
    design without ``knee_bend`` keeps its hash (no key in its normalized form)."""
    from experiments.double_support import bent_knee_posture
    from experiments.sweep_loop import BaseSpec, make_base

    path = Path(__file__).resolve().parents[2] / "experiments" / "designs" / "default_straight_knees.json"
    straight = sweep.normalize_design(sweep.load_design(str(path)))
    default = sweep.normalize_design(sweep.load_design("default"))
    assert straight["knee_bend"] == -0.4 and "knee_bend" not in default
    assert straight["fixed"]["posture_kp"] == 30.0 and "posture_kp" not in default["fixed"]
    assert {k: straight[k] for k in default if k not in ("name", "fixed")} == \
        {k: default[k] for k in default if k not in ("name", "fixed")}
    np.testing.assert_array_equal(sweep.expand_design(dict(default, size=4))["posture_kp"], 300.0)
    np.testing.assert_array_equal(sweep.expand_design(dict(straight, size=4))["posture_kp"], 30.0)
    e = make_base(BaseSpec(duration=1.5, dtype="float64"))
    r = e["robot"]
    np.testing.assert_array_equal(e["qpos0"], r.mj_model.key_qpos[0])
    np.testing.assert_allclose(np.asarray(e["params"].q_des), e["qpos0"][7:])
    np.testing.assert_array_equal(np.asarray(e["params"].posture_kp), 300.0)
    s = make_base(BaseSpec(duration=1.5, dtype="float64", knee_bend=-0.4))
    np.testing.assert_array_equal(s["qpos0"], bent_knee_posture(r, r.mj_model.key_qpos[0], -0.4))
    np.testing.assert_allclose(np.asarray(s["params"].q_des), s["qpos0"][7:])
    assert s["qpos0"][7 + r.joint_index("l_knee")] == 0.0


def test_feet_contacts_design_takes_the_arms_out_of_collision_only():
    """The shipped ``default_feet_contacts.json`` is the default study with ``plant_contacts``
    "feet": its plant collides only the soles (8 contacts instead of 16 in MJX, 64 constraint
    rows instead of 96), and standing on its soles, the arms touching nothing, MuJoCo C gives it
    the same accelerations and contact forces as the full scene."""
    import mujoco
    from mujoco import mjx

    import wbc_jax
    from wbc_jax.sim import feet_only_contacts, make_plant

    path = Path(__file__).resolve().parents[2] / "experiments" / "designs" / "default_feet_contacts.json"
    feet, default = sweep.normalize_design(sweep.load_design(str(path))), sweep.normalize_design(sweep.load_design("default"))
    assert (feet["plant_contacts"], default["plant_contacts"]) == ("feet", "all")
    same = {k for k in default if k not in ("name", "plant_contacts")}
    assert {k: feet[k] for k in same} == {k: default[k] for k in same}

    robot = wbc_jax.load_robot("iCubGazeboV2_5", scene="flat")
    full = make_plant(robot.mj_model)
    cut = feet_only_contacts(full)
    assert cut.mj_model is not full.mj_model and cut.arm_geoms == full.arm_geoms
    arms = [g for pair in full.arm_geoms for g in pair]
    assert np.all(full.mj_model.geom_contype[arms] == 1)  # the original is untouched
    assert np.all(cut.mj_model.geom_contype[arms] == 0) and np.all(cut.mj_model.geom_conaffinity[arms] == 0)
    others = [g for g in range(full.mj_model.ngeom) if g not in arms]
    np.testing.assert_array_equal(cut.mj_model.geom_contype[others], full.mj_model.geom_contype[others])
    n_con = [mjx.make_data(p.mjx_model)._impl.contact.dist.shape[0] for p in (full, cut)]
    assert n_con == [16, 8]
    d = mujoco.MjData(full.mj_model)  # standing on its soles: 0.1 s after the keyframe, no torque
    d.qpos[:] = full.mj_model.key_qpos[0]
    for _ in range(100):
        mujoco.mj_step(full.mj_model, d)
    acc = []
    for p in (full, cut):
        e = mujoco.MjData(p.mj_model)
        e.qpos[:], e.qvel[:] = d.qpos, d.qvel
        mujoco.mj_forward(p.mj_model, e)
        acc.append((e.qacc.copy(), e.ncon, float(np.abs(e.efc_force).sum())))
    np.testing.assert_allclose(acc[1][0], acc[0][0], rtol=1e-12, atol=1e-9)
    assert acc[0][1] == acc[1][1] > 0  # the same contacts are active: the soles'
    np.testing.assert_allclose(acc[1][2], acc[0][2], rtol=1e-12)


@pytest.mark.parametrize("design, size, error, match", [
    ({"parameters": {"mass_eror": [0.1]}}, 1, UnknownNameError, "mass_eror"),
    ({"parameters": {}}, 4, DesignError, "varies no parameter"),
    ({"parameters": {"mass_error": []}}, 4, DesignError, "empty list"),
    ({"parameters": {"mass_error": [0.0, 0.1, 0.2]}}, 4, DesignError, "multiple of the grid"),
    ({"parameters": {"mass_error": [0.0]}}, 0, DesignError, "empty"),
    ({"parameters": {"mass_error": [0.0]}, "duration": 0.5, "settle": 1.0}, 1, DesignError, "must exceed settle"),
    ({"parameters": {"ft_noise": [0.0, 1.0]}}, 2, DesignError, "actuation"),
    ({"parameters": {"table_height": [0.0, 0.01]}}, 2, DesignError, "four_contacts"),
    ({"parameters": {"friction": [0.0, 1.0]}}, 2, DesignError, "friction"),
    ({"parameters": {"mass_error": [0.1]}, "fixed": {"mass_error": 0.2}}, 1, DesignError, "both varied and fixed"),
    ({"parameters": {"mass_error": [0.1]}, "color": 1}, 1, DesignError, "color"),
    ({"parameters": {"mass_error": [0.1]}, "plant_contacts": "hands"}, 1, DesignError, "plant_contacts"),
    ({"experiment": "four_contacts", "parameters": {"mass_error": [0.1]}, "plant_contacts": "feet"}, 1, DesignError,
     "needs the arms"),
    ({"kind": "random", "parameters": {"com_omega": {"loguniform": [0.0, 2.0]}}}, 3, DesignError, "com_omega"),
    ({"parameters": {"mass_error": [0.1]}, "knee_bend": float("inf")}, 1, DesignError, "knee_bend"),
    ({"parameters": {"mass_error": [0.1]}, "knee_bend": "0.4"}, 1, DesignError, "knee_bend"),
    ({"experiment": "four_contacts", "parameters": {"mass_error": [0.1]}, "knee_bend": 0.4}, 1, DesignError,
     "knee_bend is for double_support"),
    ({"parameters": {"mass_error": [0.1]}, "knee_bend": 1.0}, 1, DesignError, "l_ankle_pitch"),
    ({"parameters": {"mass_error": [0.1]}, "knee_bend": -0.6}, 1, DesignError, "l_knee"),
    ({"parameters": {"mass_error": [0.1]}, "controller": "mpc"}, 1, DesignError, "controller 'mpc'"),
    ({"experiment": "four_contacts", "parameters": {"mass_error": [0.1]}, "controller": "qp"}, 1, DesignError,
     "controller 'qp' is for double_support"),
])
def test_bad_designs_are_refused(design, size, error, match, tmp_path):
    with pytest.raises(error, match=match):
        sweep.run_sweep(design, size, tmp_path / "out", quiet=True)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("kwargs, match", [
    (dict(slots=0), "slots must be an integer >= 1"), (dict(slots=2.5), "slots must be an integer"),
    (dict(slots=1, swap_every=0), "swap_every must be an integer >= 1"),
    (dict(slots=2, micro_batch=2), "not both"),
])
def test_bad_slots_are_refused_before_anything_is_written(kwargs, match, tmp_path):
    with pytest.raises(DesignError, match=match):
        sweep.run_sweep(_design(), SIZE, tmp_path / "out", quiet=True, **kwargs)
    assert not (tmp_path / "out").exists()


@pytest.fixture(scope="module")
def logs_fn():
    """The full-log rollout of a parameter row of the reference design (jitted once)."""
    from wbc_jax.sim import FAST_COMPILE_OPTIONS
    from experiments.sweep_loop import rollout_logs

    d = sweep.normalize_design(_design(), size=SIZE)
    base = sweep._base(d)
    fn = jax.jit(lambda p, k: rollout_logs(base, p, k))
    compiled = {}

    def run(p, r):
        key = jax.random.fold_in(jax.random.PRNGKey(d["seed"]), r)
        if not compiled:  # the sweep's fast-compile options (about 20 % less compilation on a CPU)
            compiled["c"] = fn.lower(p, key).compile(compiler_options=FAST_COMPILE_OPTIONS)
        return jax.tree_util.tree_map(np.asarray, compiled["c"](p, key))

    return d, base, run


def test_metrics_match_the_full_logs(ref, logs_fn):
    """Every in-loop metric of every rollout of the sharded sweep (two chunks, each rollout on one
    of the 4 devices) equals the same quantity computed by the experiments' NumPy evaluation
    (experiments.double_support) from the full per-step logs of rollout() run alone."""
    for r in range(SIZE):
        _check_metrics_against_full_logs(ref, logs_fn, r)


def _check_metrics_against_full_logs(ref, logs_fn, r):
    from experiments.double_support import evaluate, evaluation_window, foot_cops, posture_metrics

    cols = ref[2]
    d, base, run = logs_fn
    cfg = base["cfg"]
    logs = run({k: jnp.asarray(cols[k][r]) for k in PARAMETERS}, r)
    ev, _ = evaluate(logs, cfg, base["polygons"], base["robot"].joint_names)
    got = {k: cols[k][r] for k in METRICS}
    np.testing.assert_allclose([got["com_rms_error_x_m"], got["com_rms_error_y_m"], got["com_rms_error_z_m"]],
                               ev["com_rms_error_m"], rtol=1e-7)
    np.testing.assert_allclose(got["min_cop_margin_m"], ev["min_cop_margin_m"], rtol=1e-7)
    np.testing.assert_allclose(got["min_normal_force_N"], ev["min_normal_force_N"], rtol=1e-7)
    np.testing.assert_allclose(got["torque_tracking_rms_Nm"], ev["torque_tracking_rms_Nm"], rtol=1e-7)
    np.testing.assert_allclose(got["estimator_error_rms_Nm"], ev["torque_estimation_rms_Nm"], rtol=1e-7)
    np.testing.assert_allclose(got["tsid_ok_fraction"], ev["tsid_ok_fraction"])
    assert got["fell"] == ev["fell"]
    _, _, viol = foot_cops(logs, mu=cols["friction"][r])
    np.testing.assert_allclose(got["max_friction_cone_violation_N"], max(0.0, viol.max()), rtol=1e-7, atol=1e-9)
    sat = np.any(np.abs(logs["tau"]) >= np.asarray(base["torque_limit"]), -1) | \
        np.any(np.abs(logs["voltage"]) >= 1.0 - 1e-6, -1)
    np.testing.assert_allclose(got["torque_saturation_s"], sat.sum() * cfg.control_dt, atol=1e-12)
    post = posture_metrics(logs, evaluation_window(logs["t"], cfg), base["plant"].mj_model, base["robot"].joint_names)
    np.testing.assert_allclose(got["posture_rms_error_rad"], post["posture_rms_error_rad"], rtol=1e-7)
    np.testing.assert_allclose(got["max_posture_error_rad"], post["max_posture_error_rad"], rtol=1e-7)
    lo, hi = np.asarray(base["joint_range"]).T
    at = np.any((logs["q"] <= lo + 1e-3) | (logs["q"] >= hi - 1e-3), -1)
    assert got["joint_limit_s"] == pytest.approx(at.sum() * cfg.control_dt, abs=1e-12)
    assert (got["joint_limit_s"] > 0) == bool(post["joints_at_limit"])
    # which joint: the longest at a limit (per joint and side) and the first, from the logs
    per = np.concatenate([(logs["q"] <= lo + 1e-3).sum(0), (logs["q"] >= hi - 1e-3).sum(0)]) * cfg.control_dt
    n = len(lo)
    if per.max() > 0:
        assert got["limit_joint"] == per.argmax() % n and got["limit_joint_upper"] == (per.argmax() >= n)
        assert got["limit_joint_time_s"] == pytest.approx(per.max(), abs=1e-9)
        k0 = int(np.argmax(at))
        hit = (logs["q"][k0] <= lo + 1e-3) | (logs["q"][k0] >= hi - 1e-3)
        assert got["first_limit_joint"] == int(np.argmax(hit)) and got["first_limit_time_s"] == pytest.approx(logs["t"][k0])
    else:
        assert got["limit_joint"] == -1 and got["first_limit_joint"] == -1 and np.isnan(got["first_limit_time_s"])
    assert got["success"] == (not got["fell"] and got["min_cop_margin_m"] > 0 and got["tsid_ok_fraction"] == 1.0
                              and got["joint_limit_s"] == 0 and not got["plant_overflow"] and not got["plant_diverged"])
    assert not got["plant_overflow"]  # the jax plant's slots are static
    assert np.all(np.isfinite([got[k] for k in METRICS if k not in ("fall_time_s", "arm_force_rel_error",
                                                                     "first_limit_time_s", "qp_solved_fraction")]))
    assert np.isnan(got["fall_time_s"]) == (not got["fell"]) and np.isnan(got["arm_force_rel_error"])
    assert np.isnan(got["qp_solved_fraction"]) and "qp_status" not in logs  # the analytic controller


def _warp_or_skip():
    from wbc_jax.sim import warp_unavailable

    if warp_unavailable():
        pytest.skip(warp_unavailable())


def test_warp_plant_runner_takes_one_rollout_per_vmap_over_host_devices():
    """On several host CPU devices a MuJoCo Warp call with more than one world stalls, so the
    runner plans one rollout per vmap there, and refuses a larger micro-batch before anything
    runs; on one device it keeps its usual micro-batch. (Planning only: nothing is compiled.)"""
    _warp_or_skip()
    d = sweep.normalize_design(dict(_design(), dtype="float32", plant_impl="warp"), size=SIZE)
    devs = jax.local_devices()
    assert len(devs) == 4
    r = sweep.Runner(d, devs)
    assert r.one_world and r._plan(SIZE) == (1, SIZE // 4)
    with pytest.raises(DesignError, match="one rollout per vmap"):
        sweep.Runner(d, devs, micro_batch=2)
    one = sweep.Runner(d, devs[:1])
    assert not one.one_world and one._plan(SIZE) == (8, SIZE)
    assert not sweep.Runner(sweep.normalize_design(_design(), size=SIZE), devs).one_world


def test_warp_plant_logs_match_the_reference_before_the_push(logs_fn):
    """Rollout 0 of the reference design on the Warp plant (float32) against the JAX plant
    (float64) until the push starts: base and joints, the feet's contact wrenches (from their
    bodies' cfrc_ext against the contact sums), the commanded torques; no slot overflowed.
    (The sweep runner's own path with the warp plant, over the devices and on the GPU, is in
    experiments/measured/h100-2026-12-23-warp-plant.)"""
    _warp_or_skip()
    from experiments.sweep_loop import rollout_logs

    d, base, run = logs_fn
    table = sweep.expand_design(d)
    p = {k: jnp.asarray(table[k][0]) for k in PARAMETERS}
    ref_logs = run(p, 0)
    dw = sweep.normalize_design(dict(_design(), dtype="float32", plant_impl="warp"), size=SIZE)
    bw = sweep._base(dw)
    key = jax.random.fold_in(jax.random.PRNGKey(d["seed"]), 0)
    logs = jax.tree_util.tree_map(np.asarray, jax.jit(lambda p, k: rollout_logs(bw, p, k))(
        {k: v.astype(jnp.float32) for k, v in p.items()}, key))
    before = ref_logs["t"] < float(table["push_time"][0])
    assert before.sum() >= 5
    assert not logs["plant_overflow"].any()
    # float32 against float64 over 5 control periods (observed: 5e-6 m on the CoM, half a newton
    # on the feet's 160 N, 0.02 N m on the torques, 1e-3 rad on the light, softly held wrists and
    # forearms, whose swing turns the base by 2e-4 rad); a sign or frame error in the wrenches
    # would be tens of newtons
    split = lambda g: dict(g, base_pos=g["qpos"][:, :3], base_quat=g["qpos"][:, 3:7], joints=g["qpos"][:, 7:])  # noqa: E731
    got, want = split(logs), split(ref_logs)
    for k, atol in (("base_pos", 3e-5), ("base_quat", 5e-4), ("joints", 3e-3), ("com", 2e-5),
                    ("foot_wrench_world", 1.5), ("tau", 0.07)):
        np.testing.assert_allclose(got[k][before], want[k][before], atol=atol, rtol=0, err_msg=k)


def test_push_moves_the_base(ref, logs_fn):
    """The fixed push (4 N s at 45 deg) moves the CoM along its direction relative to the same
    rollout without it."""
    cols = ref[2]
    _, _, run = logs_fn
    p = {k: jnp.asarray(cols[k][0]) for k in PARAMETERS}
    pushed = run(p, 0)["com"]
    calm = run(dict(p, push_impulse=jnp.zeros_like(p["push_impulse"])), 0)["com"]  # same dtype: no recompile
    dv = pushed[-1] - calm[-1]
    assert dv[0] > 1e-4 and dv[1] > 1e-4 and abs(dv[0] - dv[1]) < 0.3 * abs(dv[0])


def test_resume_after_an_injected_failure(ref, tmp_path):
    out = tmp_path / "resumed"
    with pytest.raises(sweep.InjectedFailure):
        sweep.run_sweep(_design(), SIZE, out, chunk=CHUNK, slots=1, fast_compile=True, quiet=True,
                    fail_after=1)
    man = json.loads((out / "manifest.json").read_text())
    assert man["runs"][0]["chunks_computed"] == [0] and not (out / "chunks" / "chunk_000001.json").exists()
    first = (out / "chunks" / "chunk_000000.npz").stat().st_mtime_ns
    sweep.run_sweep(_design(), SIZE, out, chunk=CHUNK, slots=1, fast_compile=True, quiet=True)
    sweep.run_sweep(_design(), SIZE, out, chunk=CHUNK, slots=1, fast_compile=True, quiet=True)  # complete
    man = json.loads((out / "manifest.json").read_text())
    assert [r["chunks_computed"] for r in man["runs"]] == [[0], [1], []]
    assert [man["chunks"][str(i)]["run"] for i in range(2)] == [0, 1]
    assert (out / "chunks" / "chunk_000000.npz").stat().st_mtime_ns == first
    _same(_results(out), ref[2])


def test_killed_sharded_sweep_resumes(ref, tmp_path):
    """A sweep on 4 host devices in a subprocess (the command line) killed after its first chunk,
    resumed here: the same results as the uninterrupted sweep, no chunk twice. (The subprocess
    inherits the session's XLA_FLAGS and compilation cache, so it loads the reference's program.)"""
    out = tmp_path / "killed"
    design = tmp_path / "design.json"
    design.write_text(json.dumps(_design()))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    assert "--xla_force_host_platform_device_count=4" in env["XLA_FLAGS"]
    cmd = [sys.executable, "-m", "experiments.sweep", "--design", str(design), "--size", str(SIZE), "--out",
           str(out), "--chunk", str(CHUNK), "--slots", "1", "--fast-compile", "--pause-after-chunk", "30"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    rec = out / "chunks" / "chunk_000000.json"

    def recorded():  # the chunk's file and its manifest entry: the process is in its pause then
        try:
            return rec.exists() and json.loads((out / "manifest.json").read_text())["runs"][0]["chunks_computed"]
        except (OSError, ValueError, KeyError, IndexError):
            return False

    t0 = time.time()
    while not recorded() and proc.poll() is None and time.time() - t0 < 600:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    log = proc.communicate()[0].decode()
    assert rec.exists(), log[-3000:]
    man = json.loads((out / "manifest.json").read_text())
    assert man["runs"][0]["n_devices"] == 4 and man["runs"][0]["chunks_computed"] == [0]
    assert not (out / "chunks" / "chunk_000001.json").exists()
    sweep.run_sweep(str(design), SIZE, out, chunk=CHUNK, slots=1, fast_compile=True, quiet=True)
    man = json.loads((out / "manifest.json").read_text())
    assert [r["chunks_computed"] for r in man["runs"]] == [[0], [1]]
    assert man["runs"][1]["n_devices"] == 4
    _same(_results(out), ref[2])


def test_chunk_too_large_for_memory_is_split(ref, tmp_path, monkeypatch):
    """A slot count (the micro-batch of a recycled sweep) whose compiled program needs more than
    80 % of the memory limit is halved before it runs. The memory of 2 slots is reported
    without compiling it (twice that of 1 slot, the compiled reference's, from XLA's memory
    analysis): its compilation would
    take minutes on a CPU, and what is tested is the runner's decision."""
    man = json.loads((ref[0] / "manifest.json").read_text())
    need_1 = man["runs"][0]["memory_bytes_per_device"][f"1x{CHUNK // 4}"]
    assert need_1 > 0
    real = sweep.Runner.compiled
    asked = []

    def compiled(self, micro, local_n):
        asked.append(micro)
        if micro == 1:
            return real(self, micro, local_n)
        self.memory[(micro, local_n)] = 2 * need_1
        return None, None, 2 * need_1  # never run: the runner splits first

    monkeypatch.setattr(sweep.Runner, "compiled", compiled)
    out = tmp_path / "split"
    sweep.run_sweep(_design(), SIZE, out, chunk=CHUNK, slots=2, memory_limit=need_1 / 0.8 * 1.001,
                fast_compile=True, quiet=True)
    run = json.loads((out / "manifest.json").read_text())["runs"][0]
    assert asked[:2] == [2, 1] and set(asked) == {1, 2}
    assert run["splits"] and run["splits"][0]["micro"] == 2 and run["splits"][0]["bytes"] == 2 * need_1
    rec = json.loads((out / "chunks" / "chunk_000000.json").read_text())
    assert rec["micro_batch"] == 1 and rec["recycled_slots"] == 1
    _same(_results(out), ref[2])


def test_compare_sweeps_rollout_by_rollout(ref, tmp_path):
    """compare_sweeps of the reference with itself finds nothing; with a copy in which one
    rollout's outcome and another's metric changed, it finds exactly those."""
    same = sweep.compare_sweeps(ref[0], ref[0])
    assert same["outcome_differs"] == 0 and same["n_rollouts"] == SIZE and same["stood_both"] == SIZE
    assert all(v == 0.0 for v in same["standing_metric_max_rel_diff"].values())
    cols = dict(ref[2])
    cols["fell"] = cols["fell"].copy()
    cols["fell"][3] = True
    cols["com_rms_error_m"] = cols["com_rms_error_m"] * np.where(np.arange(SIZE) == 5, 1.01, 1.0)
    (tmp_path / "other").mkdir()
    np.savez(tmp_path / "other" / "results.npz", **cols)
    diff = sweep.compare_sweeps(ref[0], tmp_path / "other")
    assert diff["outcome_differs"] == 1 and diff["stood_both"] == SIZE - 1
    assert diff["standing_metric_max_rel_diff"]["com_rms_error_m"] == pytest.approx(0.01 / 1.01)
    with pytest.raises(ResultsFolderError, match="no results.npz"):
        sweep.compare_sweeps(ref[0], tmp_path)


def test_results_folder_of_another_sweep_is_refused(ref, tmp_path):
    out = ref[0]
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    other = dict(_design(), duration=0.2)
    with pytest.raises(ResultsFolderError, match="another sweep"):
        sweep.run_sweep(other, SIZE, out, chunk=CHUNK, quiet=True)
    with pytest.raises(ResultsFolderError, match="--chunk"):
        sweep.run_sweep(_design(), SIZE, out, chunk=2, quiet=True)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    stranger = tmp_path / "stranger"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("mine")
    with pytest.raises(ResultsFolderError, match="no manifest"):
        sweep.run_sweep(_design(), SIZE, stranger, quiet=True)
    assert sorted(p.name for p in stranger.iterdir()) == ["notes.txt"]


def test_summary_and_plots(ref):
    out, summary, cols = ref
    s = json.loads((out / "summary.json").read_text())
    for k in ("n_rollouts", "success_rate", "rollouts_per_second", "device"):
        assert k in s
    assert s["n_rollouts"] == SIZE and s["success_rate"] == pytest.approx(np.mean(cols["success"]))
    assert s["fell_rate"] == pytest.approx(np.mean(cols["fell"]))
    assert s["joint_limit_rate"] == pytest.approx(np.mean(cols["joint_limit_s"] > 0))
    assert (out / "success_map.png").stat().st_size > 0 and (out / "com_error_map.png").stat().st_size > 0
    assert s["fragile_table"].count("\n") == 2 + min(10, SIZE) - 1
    assert np.array_equal(cols["index"], np.arange(SIZE))


def test_sweep_notebook_reads_the_reference_sweep(ref, tmp_path, monkeypatch):
    """``wbc-jax sweep`` and notebooks/05_sweep_study.ipynb on a copy of this sweep's folder (as
    ``RESULTS/sweep``): the command resumes the finished sweep without computing; the notebook
    reads the summary, the columns and the maps, and checks the metric means against the summary."""
    from tests.conftest import run_notebook

    from wbc_jax_cli import main as cli

    shutil.copytree(ref[0], tmp_path / "sweep")
    # `wbc-jax sweep` with the reference's design on the finished folder: it resumes, computes nothing
    (tmp_path / "design.json").write_text(json.dumps(_design()))
    assert cli.main(["sweep", "--design", str(tmp_path / "design.json"), "--size", str(SIZE), "--chunk", str(CHUNK),
                     "--slots", "1", "--fast-compile", "--no-plots", "--out", str(tmp_path / "sweep")]) == 0
    runs = json.loads((tmp_path / "sweep" / "manifest.json").read_text())["runs"]
    assert len(runs) == 2 and runs[-1]["chunks_computed"] == []
    _same(_results(tmp_path / "sweep"), ref[2])
    before = sorted(p.name for p in (tmp_path / "sweep").rglob("*"))  # (the command added its run.json)
    run_notebook(ROOT / "notebooks" / "05_sweep_study.ipynb", tmp_path, monkeypatch)
    assert sorted(p.name for p in (tmp_path / "sweep").rglob("*")) == before  # read, not recomputed


def test_sweep_notebook_reads_the_shipped_h100_study(tmp_path, monkeypatch):
    """notebooks/05_sweep_study.ipynb on the default study at full size that ships with the
    repository (4096 rollouts, H100): it reads it without computing anything, the metric means
    agree with its summary, and the failure breakdown adds up to every rollout."""
    from tests.conftest import run_notebook

    shipped = ROOT / "experiments" / "measured" / "h100-2026-12-22-warm-qp-study" / "study"
    s = json.loads((shipped / "summary.json").read_text())
    assert s["n_rollouts"] == 4096 and s["device"].startswith("NVIDIA H100")
    before = sorted((p.name, p.stat().st_mtime_ns) for p in shipped.iterdir())
    monkeypatch.setenv("WBC_JAX_SWEEP", str(shipped))
    run_notebook(ROOT / "notebooks" / "05_sweep_study.ipynb", tmp_path, monkeypatch)
    assert not (tmp_path / "sweep").exists()
    assert sorted((p.name, p.stat().st_mtime_ns) for p in shipped.iterdir()) == before


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_success_counts_tsid_steps_without_a_quotient(dtype):
    """A rollout succeeds only if every TSID step passed, and the fraction is then exactly 1.0;
    one failed step makes the rollout fail, with the fraction (T - 1) / T; so does one step with a
    non-finite plant state (``plant_diverged``). (The reducer compares
    counts because the quotient compared with 1.0 failed on the GPU, where 150 / 150 came out as
    0.99999994; the CPU divides exactly, so this test checks the rule, not that rounding.)"""
    from wbc_jax.sim import LoopConfig
    from experiments.sweep_loop import MetricsReducer

    cfg = LoopConfig(duration=1.5, settle=0.1)
    square = jnp.asarray([[-0.05, -0.03], [0.05, -0.03], [0.05, 0.03], [-0.05, 0.03]], dtype)
    red = MetricsReducer((square, square), cfg, jnp.asarray(1.0, dtype), jnp.full(3, 10.0, dtype), None,
                         jnp.asarray(2.0, dtype), dtype, jnp.asarray([[-1.0, 1.0]] * 3, dtype))
    T = 150
    update = jax.jit(red.update)

    def run(bad_step, nan_step=-1, qp_unsolved=None):
        acc = red.init()
        for k in range(T):
            log = dict(t=jnp.asarray(k * cfg.control_dt, dtype), base_height=jnp.asarray(0.6, dtype),
                       qpos=jnp.full(3, jnp.nan if k == nan_step else 0.6, dtype),
                       com=jnp.zeros(3, dtype), com_des=jnp.zeros(3, dtype),
                       foot_wrench_world=jnp.asarray([[0.0, 0.0, 160.0, 0.0, 0.0, 0.0]] * 2, dtype),
                       sole_pos=jnp.zeros((2, 3), dtype),
                       sole_rot=jnp.tile(jnp.eye(3, dtype=dtype).reshape(1, 9), (2, 1)),
                       tau=jnp.zeros(3, dtype), tau_applied=jnp.zeros(3, dtype), tsid_ok=jnp.asarray(k != bad_step),
                       q=jnp.zeros(3, dtype), q_des=jnp.zeros(3, dtype), skin=jnp.zeros(2, bool),
                       arm_wrench_world=jnp.zeros((2, 6), dtype))
            if qp_unsolved is not None:  # the QP controller's status (0 solved, 1 at the iteration limit)
                log["qp_status"] = jnp.asarray(1 if k in qp_unsolved else 0, jnp.int32)
            acc = (update if qp_unsolved is None else red.update)(acc, log)
        return red.finalize(acc)

    good, bad, diverged = run(-1), run(70), run(-1, nan_step=90)
    assert np.isnan(float(good["qp_solved_fraction"]))  # no QP in the logs
    assert float(run(-1, qp_unsolved=())["qp_solved_fraction"]) == 1.0  # counts, as tsid_ok_fraction
    assert float(run(-1, qp_unsolved=(3, 50, 149))["qp_solved_fraction"]) == pytest.approx((T - 3) / T, rel=1e-6)
    assert bool(good["success"]) and float(good["tsid_ok_fraction"]) == 1.0
    assert int(good["limit_joint"]) == -1 and int(good["first_limit_joint"]) == -1
    assert np.isnan(float(good["first_limit_time_s"])) and float(good["limit_joint_time_s"]) == 0.0
    assert not bool(good["plant_diverged"]) and not bool(bad["plant_diverged"])
    # one non-finite plant state: flagged, no success, although nothing else failed
    assert bool(diverged["plant_diverged"]) and not bool(diverged["success"]) and not bool(diverged["fell"])
    assert not bool(bad["success"])
    assert float(bad["tsid_ok_fraction"]) == pytest.approx((T - 1) / T, rel=1e-6)


@pytest.mark.parametrize("arms", [False, True])
def test_reducer_windows_follow_the_experiments(arms):
    """The in-loop reductions over synthetic logs: CoM and posture errors over 3 reference periods
    after settling (double support) or over the whole run (four contacts, as
    experiments.four_contacts); joint_limit_s counts the steps with any joint at a limit, over the
    whole run, and a joint at a limit makes the rollout fail."""
    from wbc_jax.sim import LoopConfig
    from experiments.sweep_loop import MetricsReducer

    cfg = LoopConfig(duration=0.3, settle=0.1, arms=arms)
    square = jnp.asarray([[-0.05, -0.03], [0.05, -0.03], [0.05, 0.03], [-0.05, 0.03]])
    red = MetricsReducer((square, square), cfg, jnp.asarray(1.0), jnp.full(3, 10.0), None, jnp.asarray(2.0),
                         jnp.float64, jnp.asarray([[-1.0, 1.0]] * 3))
    rng = np.random.default_rng(3)
    T = 30
    t = np.arange(T) * cfg.control_dt
    com_err, q_err = rng.normal(size=(T, 3)) * 1e-3, rng.normal(size=(T, 3)) * 1e-2
    q = q_err.copy()
    q[25, 1] = 1.0  # at the upper limit for one step
    q[27:, 2] = -1.0  # at the lower limit for the last three steps
    acc = red.init()
    for k in range(T):
        log = dict(t=t[k], base_height=jnp.asarray(0.6), com=jnp.asarray(com_err[k]), com_des=jnp.zeros(3),
                   foot_wrench_world=jnp.asarray([[0.0, 0.0, 160.0, 0.0, 0.0, 0.0]] * 2),
                   sole_pos=jnp.zeros((2, 3)), sole_rot=jnp.tile(jnp.eye(3).reshape(1, 9), (2, 1)),
                   tau=jnp.zeros(3), tau_applied=jnp.zeros(3), tsid_ok=jnp.asarray(True), q=jnp.asarray(q[k]),
                   q_des=jnp.zeros(3), skin=jnp.zeros(2, bool), arm_wrench_world=jnp.zeros((2, 6)))
        acc = red.update(acc, log)
    out = red.finalize(acc)
    win = np.ones(T, bool) if arms else t >= 0.1  # the window of 3 periods outlasts this run
    np.testing.assert_allclose([out["com_rms_error_x_m"], out["com_rms_error_y_m"], out["com_rms_error_z_m"]],
                               np.sqrt(np.mean(com_err[win] ** 2, 0)), rtol=1e-12)
    e = q[win] - 0.0
    np.testing.assert_allclose(out["posture_rms_error_rad"], np.sqrt(np.mean(e ** 2)), rtol=1e-12)
    np.testing.assert_allclose(out["max_posture_error_rad"], np.max(np.abs(e)), rtol=1e-12)
    assert float(out["joint_limit_s"]) == pytest.approx(4 * cfg.control_dt) and not bool(out["success"])
    # which joint: the longest at a limit is joint 2 (lower, 3 steps); the first was joint 1 at step 25
    assert int(out["limit_joint"]) == 2 and not bool(out["limit_joint_upper"])
    assert float(out["limit_joint_time_s"]) == pytest.approx(3 * cfg.control_dt)
    assert int(out["first_limit_joint"]) == 1 and float(out["first_limit_time_s"]) == pytest.approx(t[25])
    assert float(out["min_cop_margin_m"]) == pytest.approx(0.03)
