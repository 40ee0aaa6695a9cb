"""The closed loop through the motors (eq. 3-4) at a short horizon: voltages from the F/T-based
torque estimate and eq. 4, joint torques from the true motor model in MJX.

One compiled batch of five rollouts of the actuation study's double-support setup
(:func:`experiments.actuation_study.rows_fn`, 1.05 s: 1 s of standing, then the CoM
sinusoid), the plant's true coefficients 30 % off nominal (seeded):

0. the controller with the true coefficients, accelerations from finite differences (the loop
   a real robot can run);
1. the controller with every coefficient 30 % below the true one;
2. the true coefficients, the estimator fed the plant's own accelerations and the PI error
   taken against the previous period's target (the two diagnostic switches), to check the
   estimator and the PI wiring against identities;
3. bad values inside the loop (NaN controller coefficients and a NaN acceleration switch, which
   the host-side checks would refuse): the documented fallbacks must keep the plant finite;
4. every coefficient 30 % above the true one.

The study's own example (``wbc-jax run actuation-study``) runs here too, on the program this
batch compiled (the same setup and row count: JAX's compilation cache holds it).
"""

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wbc_jax
from tests.conftest import assert_run_record, call_main, cli_example, moved_results
from wbc_jax.actuation import make_motor_actuation, true_motor_coefficients
from experiments.actuation_study import rows_fn
from experiments.double_support import setup as ds_setup
from wbc_jax import actuation

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

DURATION = 1.05  # the study's example's (tests/cli/test_cli.py's tiny size: the settling second and a bit)
N_ROWS = 5  # the study's rows (a_true, b_nominal, b_true_x1.3, b_true_x0.7, c_fitted)


def simulate_rows(duration=DURATION):
    """The rows of the module doc, in one vmapped rollout; returns the setup and the logs."""
    e = ds_setup("iCubGazeboV2_5", duration=duration, ft_noise=0.0, ft_noise_torque=None)  # as the study's
    cfg = e["cfg"]
    robot = e["robot"]
    tr = actuation.robot_transmission(robot)
    true = true_motor_coefficients(tr, seed=0, spread=0.3)
    act = make_motor_actuation(robot, e["plant"], cfg, true, true, sole_centres=e["centres"], qpos=e["qpos0"])
    nan = jnp.asarray(jnp.nan)
    rows = [act, act.replace(coeffs=true.scaled(0.7)),
            act.replace(plant_acceleration=jnp.asarray(1.0), delay_compensation=jnp.asarray(1.0)),
            act.replace(coeffs=true.scaled(nan), plant_acceleration=nan), act.replace(coeffs=true.scaled(1.3))]
    assert len(rows) == N_ROWS
    acts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rows)
    program = jax.jit(rows_fn(e)).lower(acts).compile()  # the study's program (compile_and_run's)
    logs = jax.tree_util.tree_map(np.asarray, program(acts))
    return dict(e, cfg=cfg, tr=tr, true=true, act=act, logs=logs, acts=acts, program=program)


@pytest.fixture(scope="module")
def loop():
    return simulate_rows()


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_motor_loop_is_finite_and_stands(loop):
    logs, robot = loop["logs"], loop["robot"]
    logs = {k: v[[0, 1, 2, 4]] for k, v in logs.items()}  # (row 3 is the NaN one)
    n_steps = loop["cfg"].n_control
    for k in ("tau", "tau_hat", "voltage", "tau_applied", "torque_integral"):
        assert logs[k].shape == (4, n_steps, robot.n_joints) and np.all(np.isfinite(logs[k])), k
    assert np.all(logs["actuation_ok"]) and np.all(logs["tsid_ok"])
    # the first step has no previous velocity: feed-forward only; every later estimate is used
    assert not np.any(logs["estimate_ok"][:, 0]) and np.all(logs["estimate_ok"][:, 1:])
    assert np.all(np.abs(logs["voltage"]) <= 1.0)
    h = logs["base_height"]
    assert np.max(np.abs(h - h[:, :1])) < 0.01
    fz = logs["foot_wrench_world"][:, -1, :, 2].sum(-1)
    weight = 9.81 * float(wbc_jax.dynamics.total_mass(robot))
    assert np.all(np.abs(fz - weight) < 0.1 * weight)


def test_each_lane_is_its_own_rollout(loop):
    """The same five rows in another order (each in another lane of the vmapped rollout, the NaN
    row among them) give the same logs, permuted: nothing leaks between robots of a batch."""
    perm = np.array([2, 3, 4, 0, 1])
    again = loop["program"](jax.tree_util.tree_map(lambda x: x[perm], loop["acts"]))  # same shapes: no recompile
    for k in ("tau", "tau_applied", "voltage", "base_height", "foot_wrench_world", "qpos"):
        np.testing.assert_allclose(np.asarray(again[k]), loop["logs"][k][perm], rtol=1e-6, atol=1e-9, err_msg=k)


def test_true_coefficients_track_better_than_30_percent_off(loop):
    logs, tr, act = loop["logs"], loop["tr"], loop["act"]
    err = logs["tau_applied"][:, 1:] - logs["tau"][:, 1:]
    rms_true, rms_off = _rms(err[0]), _rms(err[1])
    assert rms_true < rms_off and rms_true < _rms(err[4]), (rms_true, rms_off, _rms(err[4]))  # 30 % low, high
    # the PI of eq. 4 removes part of the model error: row 1 tracks better than its own feed-forward
    # alone would (eq. 3 inverted with the true coefficients for the feed-forward voltage of the model)
    T, Tinv = np.asarray(tr.T), np.asarray(tr.T_inv)
    model, true = act.coeffs.scaled(0.7), act.true_coeffs
    thd = logs["qdot_sample"][1] @ Tinv.T
    tau_m = logs["tau"][1] @ T
    ff = np.asarray(model.kt) * tau_m + np.asarray(actuation.friction_voltage(model, thd, act.gains.k_s))
    open_loop = (ff - np.asarray(actuation.friction_voltage(true, thd, act.plant_k_s))) / np.asarray(true.kt) @ Tinv
    assert rms_off < _rms(open_loop[1:] - logs["tau"][1, 1:])


def test_plant_torque_is_the_true_motor_model(loop):
    """The plant's joint torque at each F/T sample (MuJoCo's qfrc_actuator + qfrc_passive) is eq. 3
    inverted with the TRUE coefficients for the previous voltage and the sampled velocity, mapped by
    T^-T, with the plant's tanh smoothing; written out here in NumPy."""
    logs, tr, act = loop["logs"], loop["tr"], loop["act"]
    c = np.asarray(act.true_coeffs.to_array())
    ks = np.asarray(act.plant_k_s)
    Tinv = np.asarray(tr.T_inv)
    for r in range(3):
        V = logs["voltage"][r, :-1]
        thd = logs["qdot_sample"][r, 1:] @ Tinv.T
        pos, neg = thd > 0, thd < 0
        fric = (c[:, 1] * pos + c[:, 2] * neg) * thd + (c[:, 3] * pos + c[:, 4] * neg) * np.tanh(ks * thd)
        tau_q = ((V - fric) / c[:, 0]) @ Tinv
        np.testing.assert_allclose(logs["tau_applied_at_sample"][r, 1:], tau_q, rtol=0, atol=1e-9)


def inertial_torque_bound(m, qpos, dnudot):
    """Upper bound (T, n) on the joint torques that an acceleration error ``dnudot`` (T, nv, mixed)
    causes in a Newton-Euler estimate at the postures ``qpos`` (T, nq): for each joint, the sum
    over every body below it of the absolute value of that body's share ``s . ((x_b - p) x m_b a_b
    + I_b alpha_b)`` (CoM acceleration ``a_b`` and angular acceleration ``alpha_b`` of the error,
    from MuJoCo's body Jacobians; ``s``, ``p`` the joint's axis and anchor). The estimate sums the
    same shares over a subset of those bodies (those up to the next F/T sensor), so its error
    cannot exceed this (the velocity and gravity terms do not depend on the acceleration)."""
    import mujoco

    d = mujoco.MjData(m)
    joints = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    below = np.zeros((m.nbody, len(joints)), bool)
    for b in range(1, m.nbody):
        for k, j in enumerate(joints):
            x = b
            while x and x != m.jnt_bodyid[j]:
                x = m.body_parentid[x]
            below[b, k] = x != 0
    bound = np.zeros((len(qpos), len(joints)))
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for t, (q, dn) in enumerate(zip(qpos, dnudot)):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        dq = np.array(dn, dtype=float)
        dq[3:6] = d.xmat[1].reshape(3, 3).T @ dq[3:6]  # MuJoCo's free joint: angular part in base axes
        for b in range(1, m.nbody):
            mujoco.mj_jac(m, d, jacp, jacr, d.xipos[b], b)
            Rb = d.ximat[b].reshape(3, 3)
            f = m.body_mass[b] * (jacp @ dq)
            n_c = Rb @ (m.body_inertia[b] * (Rb.T @ (jacr @ dq)))
            for k in np.flatnonzero(below[b]):
                j = joints[k]
                bound[t, k] += abs((np.cross(d.xipos[b] - d.xanchor[j], f) + n_c) @ d.xaxis[j])
    return bound


def test_estimator_in_the_loop(loop):
    """Zero F/T noise, the controller's model equal to the plant's.

    With the plant's own accelerations (row 2) the estimate must equal MuJoCo's joint torques to
    the precision the estimator reaches against MuJoCo C in tests/estimation/test_estimation.py (1e-6 of the
    torque scale): every input is then exact, so any larger difference is a wiring error (contacts,
    sensor timing or sign, damping cancellation).

    With finite differences (row 0) the only error left is the inertial torque of the acceleration
    error (the backward difference is the mean over the last 10 ms; the estimate is affine in the
    acceleration, and no joint of the double-support case has an estimated contact below it in its
    sub-tree). It is bounded by :func:`inertial_torque_bound` of the logged acceleration error at
    the logged postures of the samples.
    """
    logs, e = loop["logs"], loop
    tau_true = logs["tau_applied_at_sample"][:, 1:]
    scale = np.max(np.abs(tau_true[2]))
    np.testing.assert_allclose(logs["tau_hat"][2, 1:], tau_true[2], rtol=0, atol=1e-6 * scale)

    da = logs["nudot_estimator"][0, 1:] - logs["nudot_plant"][0, 1:]
    bound = inertial_torque_bound(e["plant"].mj_model, logs["qpos_sample"][0, 1:], da)
    err = np.abs(logs["tau_hat"][0, 1:] - tau_true[0])
    assert np.all(err <= bound + 1e-6 * scale), float(np.max(err - bound))
    # the bound is not vacuous: the finite difference is a real approximation and the error it
    # causes is a small part of the torques
    assert np.max(np.abs(da)) > 1e-3 and _rms(err) < 0.05 * _rms(tau_true[0])


def test_pi_state_is_carried_through_the_scan(loop):
    """Integral increments from the logs: I_{k+1} - I_k = T^T (tau_hat_k - tau_ref_k) dt with
    tau_ref = tau_d_k (rows 0, 1) or tau_d_{k-1} (row 2, delay compensation), wherever the clamp
    and the anti-windup are inactive (checked: |ki I| below its limit, voltage unsaturated)."""
    logs, tr, act, cfg = loop["logs"], loop["tr"], loop["act"], loop["cfg"]
    T = np.asarray(tr.T)
    ki, lim = np.asarray(act.gains.ki), np.asarray(act.gains.integral_limit)
    for r in range(3):
        I = logs["torque_integral"][r]
        ref = logs["tau"][r].copy()
        if r == 2:
            ref[1:] = logs["tau"][r, :-1]
        inc = ((logs["tau_hat"][r] - ref) @ T) * cfg.control_dt
        free = (np.abs(ki * I) < lim) & (np.abs(logs["voltage"][r]) < 1.0)
        k = np.arange(2, I.shape[0])
        sel = free[k] & free[k - 1]
        assert sel.mean() > 0.9
        np.testing.assert_allclose((I[k] - I[k - 1])[sel], inc[k][sel], rtol=0, atol=1e-12)
        np.testing.assert_allclose(I[0], 0.0)  # step 0: no estimate, zero error


def test_fallbacks_keep_nan_away_from_the_plant(loop):
    """Row 3: the acceleration is NaN, so no estimate is usable (PI error zero, integral held at
    0), and the voltage of the NaN coefficients is not finite, so the amplifiers get 0: the
    plant's joint torques are then the back-driven motors' friction, finite, and so is the
    plant's state."""
    logs, act, tr = loop["logs"], loop["act"], loop["tr"]
    assert not np.any(logs["estimate_ok"][3]) and not np.any(logs["actuation_ok"][3])
    np.testing.assert_array_equal(logs["voltage"][3], 0.0)
    np.testing.assert_array_equal(logs["torque_integral"][3], 0.0)
    for k in ("tau_applied", "tau_applied_at_sample", "qpos_sample", "qdot_sample", "base_height",
              "foot_wrench_world"):
        assert np.all(np.isfinite(logs[k][3])), k
    # zero voltage: the plant torque is minus the true friction at the sampled velocity (eq. 3),
    # within the actuators' range (MuJoCo clips the joint torque plus the cancelled damping to
    # ctrlrange: a collapsing robot back-drives its motors fast enough to reach it)
    Tinv = np.asarray(tr.T_inv)
    qd = logs["qdot_sample"][3, 1:]
    thd = qd @ Tinv.T
    fric = np.asarray(actuation.friction_voltage(act.true_coeffs, thd, act.plant_k_s))
    m = loop["plant"].mj_model
    damping = m.dof_damping[m.nv - qd.shape[1]:]
    lo, hi = np.where(m.actuator_ctrllimited[:, None] > 0, m.actuator_ctrlrange, [-np.inf, np.inf]).T
    want = np.clip((-fric / np.asarray(act.true_coeffs.kt)) @ Tinv + damping * qd, lo, hi) - damping * qd
    np.testing.assert_allclose(logs["tau_applied_at_sample"][3, 1:], want, rtol=0, atol=1e-9)


def test_bad_parameter_files_are_refused_at_build_time(loop, tmp_path):
    robot, tr, plant, cfg = loop["robot"], loop["tr"], loop["plant"], loop["cfg"]
    c = loop["true"]
    other = actuation.save_motor_parameters(tmp_path / "other.json", "iCubGenova04", tr, c)
    with pytest.raises(actuation.RobotMismatchError, match="'iCubGenova04', not 'iCubGazeboV2_5'"):
        make_motor_actuation(robot, plant, cfg, other)
    keep = [i for i, mname in enumerate(tr.motor_names) if mname not in ("l_knee", "0B4M0")]
    partial = actuation.save_motor_parameters(tmp_path / "partial.json", robot, [tr.motor_names[i] for i in keep],
                                      c.select(keep))
    with pytest.raises(actuation.MissingMotorsError, match="2 of 32 motors.*l_knee.*0B4M0|2 of 32 motors.*0B4M0.*l_knee"):
        make_motor_actuation(robot, plant, cfg, None, partial)  # as the plant's true coefficients too
    with pytest.raises(actuation.MissingMotorsError):
        make_motor_actuation(robot, plant, cfg, partial)
    with pytest.raises(actuation.ParameterFileError, match="32 motors"):
        make_motor_actuation(robot, plant, cfg, c.select(keep))
    bad = dataclasses.replace(c, kt=c.kt.at[3].set(-1.0))
    with pytest.raises(actuation.ParameterFileError, match="kt <= 0.*" + tr.motor_names[3]):
        make_motor_actuation(robot, plant, cfg, bad)
    # a good file loads to the same coefficients
    good = actuation.save_motor_parameters(tmp_path / "good.json", robot, tr, c)
    act = make_motor_actuation(robot, plant, cfg, good, c)
    np.testing.assert_allclose(np.asarray(act.coeffs.to_array()), np.asarray(c.to_array()), rtol=1e-15)


def test_actuation_study_example_writes_its_folder(loop, tmp_path):
    """``wbc-jax run actuation-study``'s example at its tiny size (1.05 s, a 4 s excitation log),
    run after :func:`simulate_rows` compiled the same batched rollout: every row's metrics, the
    true and fitted parameter files, the table; no row falls."""
    argv = moved_results(cli_example("run", "actuation-study"), tmp_path) + ["--duration", str(DURATION),
                                                                             "--log-duration", "4"]
    from wbc_jax_cli import main as cli

    code, out, err = call_main(cli.main, argv)
    assert code == 0, err[-3000:]
    act = Path(argv[argv.index("--out") + 1])
    doc = json.loads((act / "actuation_study.json").read_text())
    assert {"a_true", "b_nominal", "c_fitted"} <= set(doc["rows"]) and doc["duration_s"] == pytest.approx(DURATION)
    assert len(doc["rows"]) == N_ROWS and doc["batch"] == N_ROWS
    assert not any(r["fell"] for r in doc["rows"].values())
    assert doc["rows"]["a_true"]["coefficient_error"]["max"] == 0.0
    assert doc["rows"]["b_nominal"]["coefficient_error"]["max"] > 0.0
    assert (act / "true_motor_parameters.json").is_file() and (act / "fitted_motor_parameters.json").is_file()
    table = (act / "actuation_study.md").read_text()
    assert all(doc["labels"][r] in table for r in doc["rows"])
    assert_run_record(act)
