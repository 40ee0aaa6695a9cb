"""The closed loop through the motors (eq. 3-4) at a short horizon: voltages from the F/T-based
torque estimate and eq. 4, joint torques from the true motor model in MJX.

One compiled batch of four rollouts (0.3 s, the CoM reference moving from t = 0), the plant's
true coefficients 30 % off nominal (seeded):

0. the controller with the true coefficients, accelerations from finite differences (the loop
   a real robot can run);
1. the controller with every coefficient 30 % below the true one;
2. the true coefficients, the estimator fed the plant's own accelerations and the PI error
   taken against the previous period's target (the two diagnostic switches), to check the
   estimator and the PI wiring against identities;
3. bad values inside the loop (NaN controller coefficients and a NaN acceleration switch, which
   the host-side checks would refuse): the documented fallbacks must keep the plant finite.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import wbc_jax
from wbc_jax.sim import FAST_COMPILE_OPTIONS, LoopConfig, rollout
from wbc_jax.actuation import make_motor_actuation, true_motor_coefficients
from experiments.double_support import setup as ds_setup
from wbc_jax import actuation

pytestmark = pytest.mark.slow  # closed loops / examples: in the full suite, not in -m 'not slow'

DURATION = 0.3


def simulate_rows(duration=DURATION):
    """The four rows of the module doc, in one vmapped rollout; returns the setup and the logs."""
    e = ds_setup(duration=duration)
    cfg = LoopConfig(duration=duration, settle=0.0)
    robot = e["robot"]
    tr = actuation.robot_transmission(robot)
    true = true_motor_coefficients(tr, seed=0, spread=0.3)
    act = make_motor_actuation(robot, e["plant"], cfg, true, true, sole_centres=e["centres"], qpos=e["qpos0"])
    nan = jnp.asarray(jnp.nan)
    rows = [act, act.replace(coeffs=true.scaled(0.7)),
            act.replace(plant_acceleration=jnp.asarray(1.0), delay_compensation=jnp.asarray(1.0)),
            act.replace(coeffs=true.scaled(nan), plant_acceleration=nan)]
    acts = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *rows)
    key = jax.random.PRNGKey(0)
    run = jax.jit(jax.vmap(lambda a: rollout(robot, e["plant"], e["params"], cfg, e["qpos0"], key, actuation=a,
                                             sole_centres=e["centres"])))
    compiled = run.lower(acts).compile(FAST_COMPILE_OPTIONS)  # short horizon: compilation dominates
    logs = jax.tree_util.tree_map(np.asarray, compiled(acts))
    return dict(e, cfg=cfg, tr=tr, true=true, act=act, logs=logs, compiled=compiled, acts=acts)


@pytest.fixture(scope="module")
def loop():
    return simulate_rows()


def _rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def test_motor_loop_is_finite_and_stands(loop):
    logs, robot = loop["logs"], loop["robot"]
    logs = {k: v[:3] for k, v in logs.items()}
    n_steps = loop["cfg"].n_control
    for k in ("tau", "tau_hat", "voltage", "tau_applied", "torque_integral"):
        assert logs[k].shape == (3, n_steps, robot.n_joints) and np.all(np.isfinite(logs[k])), k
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
    """The same four rows in another order (each in another lane of the vmapped rollout, the NaN
    row among them) give the same logs, permuted: nothing leaks between robots of a batch."""
    perm = np.array([2, 3, 0, 1])
    again = loop["compiled"](jax.tree_util.tree_map(lambda x: x[perm], loop["acts"]))  # same shapes: no recompile
    for k in ("tau", "tau_applied", "voltage", "base_height", "foot_wrench_world", "qpos"):
        np.testing.assert_allclose(np.asarray(again[k]), loop["logs"][k][perm], rtol=1e-6, atol=1e-9, err_msg=k)


def test_true_coefficients_track_better_than_30_percent_off(loop):
    logs, tr, act = loop["logs"], loop["tr"], loop["act"]
    err = logs["tau_applied"][:, 1:] - logs["tau"][:, 1:]
    rms_true, rms_off = _rms(err[0]), _rms(err[1])
    assert rms_true < rms_off, (rms_true, rms_off)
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
    # zero voltage: the plant torque is minus the true friction at the sampled velocity (eq. 3)
    Tinv = np.asarray(tr.T_inv)
    thd = logs["qdot_sample"][3, 1:] @ Tinv.T
    fric = np.asarray(actuation.friction_voltage(act.true_coeffs, thd, act.plant_k_s))
    np.testing.assert_allclose(logs["tau_applied_at_sample"][3, 1:], (-fric / np.asarray(act.true_coeffs.kt)) @ Tinv,
                               rtol=0, atol=1e-9)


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
