"""Identification of the motor coefficients of eq. 3 (Nori et al. 2015, §3.3.2) from logs.

Eq. 3 is linear in the five coefficients of each motor, ``V = Phi(tau, thetadot) @ [kt, kvp,
kvn, kcp, kcn]`` (:func:`wbc_jax.actuation.motor_regressor`), so they are fitted by
least squares, for all motors at once (a batch of m independent 5x5 problems):

* :func:`fit_least_squares`: closed form (normal equations of the column-scaled regressor);
* :func:`fit_gradient`: the same loss minimized with optax (L-BFGS by default, any optax
  optimizer accepted); both return the same coefficients on the same data.

Coupled joints are fitted on the motor side: the log's joint velocities and torques are
mapped through the transmission, ``thetadot = T^-1 qdot``, ``tau_theta = T^T tau_q`` (eq. 6).

**Log file** (``.npz``, :func:`save_log` / :func:`load_log`):

==================== =========== ==========================================================
key                  shape       meaning
==================== =========== ==========================================================
``time``             (T,)        s, finite, strictly increasing
``joint_names``      (n,) str    the logged joints (any subset of the robot's)
``joint_velocities`` (T, n)      rad/s
``joint_torques``    (T, n)      N m (e.g. the F/T-based joint-torque estimate)
``motor_names``      (m,) str    a joint's name for an uncoupled joint's motor, the motor
                                 name for a coupled group (iCub torso: ``0B4M0``,
                                 ``0B3M0``, ``0B3M1``, whose three joints must be logged)
``voltages``         (T, m)      the command, in PWM duty ``[-1, 1]``
``voltage_unit``     () str      optional, default ``"pwm_duty"``
==================== =========== ==========================================================

**Sample selection.** Samples with ``|thetadot| < min_speed`` are left out: there the sign of
eq. 3 is decided by noise and the motor may stick (eq. 3 models sliding friction only).

**Identifiability** (:func:`identifiability`): a coefficient is reported as unidentified,
with the reason, instead of being guessed, when the log cannot determine it: a motor that
never moves in one direction (``kvp``/``kcp`` or ``kvn``/``kcn``), velocities of one sign at
a single speed (viscous and Coulomb terms cannot be told apart), or columns of the regressor
that are linearly dependent in the log (e.g. a constant torque makes ``kt`` indistinguishable
from the Coulomb terms).

**Noise.** Torque noise biases ``kt`` towards zero by the factor ``var(tau) / (var(tau) +
sigma_tau^2)`` (errors in the variables); when the noise level of the torque estimate is
known, ``torque_noise_std`` removes that bias (corrected normal equations, the same
correction in the gradient loss). Velocity noise flips the sign of samples close to zero
speed; ``min_speed`` a few times the velocity noise keeps that bias small.

**Command line**::

    python -m identification.motors --log LOG.npz --robot iCubGazeboV2_5 --out PARAMS.json

writes the parameter file of :mod:`wbc_jax.actuation.parameters` (per motor ``kt, kvp, kvn,
kcp, kcn``, ``null`` with a reason for what could not be identified, robot name, format
version). Bad input exits with status 2 and a message naming the culprit, without touching
``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from wbc_jax.actuation import (COEFFICIENT_NAMES, VOLTAGE_UNIT, MotorCoefficients, Transmission,
                               robot_transmission, motor_regressor, motor_torque, motor_voltage,
                               save_motor_parameters)
from wbc_jax.errors import WbcError

__all__ = ["LOG_KEYS", "MotorLogError", "MotorLog", "save_log", "load_log", "validate_log", "MotorData",
           "motor_side", "identifiability", "fit_least_squares", "fit_gradient", "MotorFit", "fit_motor_log",
           "velocity_sweep", "multisine", "torque_excitation", "simulate_log", "fit_error_study", "write_parameters",
           "transmission_for_robot", "main"]

LOG_KEYS = ("time", "joint_names", "joint_velocities", "joint_torques", "motor_names", "voltages")


class MotorLogError(WbcError, ValueError):
    """A motor log is malformed: missing keys, wrong shapes, non-finite values, bad times, unknown names."""


# --- the log ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MotorLog:
    """A log in memory (NumPy arrays; keys and units in the module doc)."""

    time: np.ndarray
    joint_names: tuple
    joint_velocities: np.ndarray
    joint_torques: np.ndarray
    motor_names: tuple
    voltages: np.ndarray
    voltage_unit: str = VOLTAGE_UNIT
    dropped_rows: tuple = ()  # rows removed by validate_log(drop_nonfinite=True), in the original numbering


def save_log(path, log: MotorLog) -> Path:
    """Write ``log`` as an ``.npz`` with the documented keys."""
    path = Path(path)
    np.savez(path, time=np.asarray(log.time, np.float64), joint_names=np.asarray(log.joint_names, dtype=str),
             joint_velocities=np.asarray(log.joint_velocities, np.float64),
             joint_torques=np.asarray(log.joint_torques, np.float64),
             motor_names=np.asarray(log.motor_names, dtype=str), voltages=np.asarray(log.voltages, np.float64),
             voltage_unit=np.asarray(log.voltage_unit))
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def load_log(path, *, drop_nonfinite=False) -> MotorLog:
    """Read and validate (:func:`validate_log`) a log file."""
    path = Path(path)
    if not path.is_file():
        raise MotorLogError(f"log file not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
    except Exception as e:  # zip/format errors come in several types
        raise MotorLogError(f"{path}: not a readable .npz file ({e})") from e
    with z:
        missing = [k for k in LOG_KEYS if k not in z.files]
        if missing:
            raise MotorLogError(f"{path}: missing keys {missing} (the file has {sorted(z.files)}; a log needs "
                                f"{list(LOG_KEYS)})")
        try:
            arrays = {k: z[k] for k in LOG_KEYS}
            unit = str(z["voltage_unit"]) if "voltage_unit" in z.files else VOLTAGE_UNIT
        except ValueError as e:  # object arrays need pickle
            raise MotorLogError(f"{path}: {e} (store names as plain string arrays)") from e
    for k in ("joint_names", "motor_names"):
        if arrays[k].dtype.kind not in "US":
            raise MotorLogError(f"{path}: {k} must be an array of strings, got dtype {arrays[k].dtype}")
    log = MotorLog(arrays["time"], tuple(str(s) for s in arrays["joint_names"].reshape(-1)),
                   arrays["joint_velocities"], arrays["joint_torques"],
                   tuple(str(s) for s in arrays["motor_names"].reshape(-1)), arrays["voltages"], unit)
    return validate_log(log, drop_nonfinite=drop_nonfinite, source=str(path))


def _rows_text(rows, k=5):
    rows = list(rows)
    return ", ".join(map(str, rows[:k])) + (f", ... ({len(rows)} rows)" if len(rows) > k else "")


def validate_log(log: MotorLog, *, drop_nonfinite=False, min_rows=10, source="log") -> MotorLog:
    """Check shapes, names, times and values; raise :class:`MotorLogError` naming the culprit.

    With ``drop_nonfinite`` the rows with a non-finite velocity, torque or voltage are removed
    (their indices are kept in ``dropped_rows``) instead of raising; non-finite times always
    raise.
    """
    t = np.asarray(log.time)
    if t.ndim != 1:
        raise MotorLogError(f"{source}: time must have shape (T,), got {t.shape}")
    if not np.issubdtype(t.dtype, np.number):
        raise MotorLogError(f"{source}: time must be numeric, got dtype {t.dtype}")
    t = t.astype(np.float64)
    T = t.shape[0]
    for names_key in ("joint_names", "motor_names"):
        names = getattr(log, names_key)
        if len(names) == 0:
            raise MotorLogError(f"{source}: {names_key} is empty")
        dup = sorted({s for s in names if names.count(s) > 1})
        if dup:
            raise MotorLogError(f"{source}: duplicate {names_key}: {dup}")
    n, m = len(log.joint_names), len(log.motor_names)
    arrs = {}
    for key, width in (("joint_velocities", n), ("joint_torques", n), ("voltages", m)):
        a = np.asarray(getattr(log, key))
        if a.shape != (T, width):
            raise MotorLogError(f"{source}: {key} must have shape (T, {width}) = ({T}, {width}) to match time and "
                                f"{'joint_names' if width == n and key != 'voltages' else 'motor_names'}, got "
                                f"{a.shape}")
        if not np.issubdtype(a.dtype, np.number):
            raise MotorLogError(f"{source}: {key} must be numeric, got dtype {a.dtype}")
        arrs[key] = a.astype(np.float64)
    bad_t = np.flatnonzero(~np.isfinite(t))
    if bad_t.size:
        raise MotorLogError(f"{source}: non-finite time at rows {_rows_text(bad_t)}")
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        k = back[0]
        raise MotorLogError(f"{source}: time is not strictly increasing: time[{k + 1}] = {float(t[k + 1])!r} <= "
                            f"time[{k}] = {float(t[k])!r} ({back.size} such steps; sort the log and remove "
                            f"duplicates)")
    bad = np.zeros(T, bool)
    culprits = []
    for key, names in (("joint_velocities", log.joint_names), ("joint_torques", log.joint_names),
                       ("voltages", log.motor_names)):
        nf = ~np.isfinite(arrs[key])
        if nf.any():
            cols = [names[j] for j in np.flatnonzero(nf.any(0))]
            culprits.append(f"{key} of {cols[:6]}{' ...' if len(cols) > 6 else ''}")
            bad |= nf.any(1)
    dropped = ()
    if bad.any():
        rows = np.flatnonzero(bad)
        if not drop_nonfinite:
            raise MotorLogError(f"{source}: non-finite values (NaN/inf) at rows {_rows_text(rows)} in "
                                f"{'; '.join(culprits)} (fix the log or drop those rows)")
        keep = ~bad
        t = t[keep]
        arrs = {k: v[keep] for k, v in arrs.items()}
        dropped = tuple(int(r) for r in rows)
    if t.shape[0] < min_rows:
        raise MotorLogError(f"{source}: {t.shape[0]} usable rows; at least {min_rows} are needed")
    return MotorLog(t, tuple(log.joint_names), arrs["joint_velocities"], arrs["joint_torques"],
                    tuple(log.motor_names), arrs["voltages"], str(log.voltage_unit), dropped)


# --- joint side -> motor side -------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MotorData:
    """Motor-side samples (T, m) of the log's motors, and the joint->motor torque map ``P``
    (n_logged, m): ``tau_theta = tau_q @ P`` (used to map joint torque noise to the motors)."""

    motor_names: tuple
    thetadot: np.ndarray
    tau: np.ndarray
    voltage: np.ndarray
    P: np.ndarray


def motor_side(log: MotorLog, transmission: Transmission) -> MotorData:
    """Map a validated log to the motor side with the robot's ``transmission``.

    Raises :class:`MotorLogError` for logged joints or motors the robot does not have and for a
    motor whose joints are not (all) logged.
    """
    robot_joints = set(transmission.joint_names)
    unknown = [j for j in log.joint_names if j not in robot_joints]
    if unknown:
        raise MotorLogError(f"joints {unknown} of the log are not joints of the robot (it has "
                            f"{len(transmission.joint_names)}: {list(transmission.joint_names)[:8]} ...)")
    unknown_m = [mm for mm in log.motor_names if mm not in transmission.motor_names]
    if unknown_m:
        hints = []
        for g in transmission.groups:
            if set(unknown_m) & set(g.joints):
                hints.append(f"the joints {list(g.joints)} are driven through the {g.name} coupling by motors "
                             f"{list(g.motors)}: log those motors' voltages")
        raise MotorLogError(f"motors {unknown_m} of the log are not motors of the robot" +
                            (f"; {'; '.join(hints)}" if hints else ""))
    need = []
    for mm in log.motor_names:
        for j in transmission.joints_of_motor(mm):
            if j not in log.joint_names:
                need.append((mm, j))
    if need:
        by_motor = {}
        for mm, j in need:
            by_motor.setdefault(mm, []).append(j)
        raise MotorLogError("the log lacks joints needed to express its motors on the motor side: " +
                            "; ".join(f"motor {mm!r} needs {js}" for mm, js in by_motor.items()))
    # the joints involved: the logged motors' joints (complete groups), in the log's order
    involved = [j for j in log.joint_names if any(j in transmission.joints_of_motor(mm) for mm in log.motor_names)]
    sub = transmission.restrict(involved)
    jidx = [log.joint_names.index(j) for j in involved]
    midx = [sub.motor_names.index(mm) for mm in log.motor_names]
    T = np.asarray(sub.T, np.float64)
    Tinv = np.asarray(sub.T_inv, np.float64)
    qdot, tau_q = log.joint_velocities[:, jidx], log.joint_torques[:, jidx]
    thetadot = (qdot @ Tinv.T)[:, midx]
    tau = (tau_q @ T)[:, midx]
    P = np.zeros((len(log.joint_names), len(midx)))
    P[jidx] = T[:, midx]
    return MotorData(tuple(log.motor_names), thetadot, tau, np.asarray(log.voltages, np.float64), P)


# --- identifiability -----------------------------------------------------------------------------

def _scaled_normal(tau, thetadot, voltage, weights, k_s=None):
    """Column scales (m, 5), voltage scale (m,), scaled normal matrix (m, 5, 5) and rhs (m, 5)."""
    Phi = motor_regressor(tau, thetadot, k_s)  # (T, m, 5)
    w = weights[..., None]
    n = jnp.maximum(jnp.sum(weights, axis=0), 1.0)  # (m,)
    scale = jnp.sqrt(jnp.sum(w * Phi ** 2, axis=0) / n[:, None])  # (m, 5)
    scale = jnp.where(scale > 0, scale, 1.0)
    vscale = jnp.sqrt(jnp.sum(weights * voltage ** 2, axis=0) / n)
    vscale = jnp.where(vscale > 0, vscale, 1.0)
    Phis = Phi / scale
    Vs = voltage / vscale
    A = jnp.einsum("tm,tmi,tmj->mij", weights, Phis, Phis) / n[:, None, None]
    b = jnp.einsum("tm,tmi,tm->mi", weights, Phis, Vs) / n[:, None]
    return scale, vscale, A, b, n


def identifiability(thetadot, tau, *, min_speed=0.05, min_samples=50, k_s=None, min_spread=0.2, eig_tol=1e-6,
                    motor_names=None):
    """Which coefficients the samples determine.

    Host-side (NumPy) checks on motor-side ``thetadot``, ``tau`` (T, m), per motor: samples
    moving faster than ``min_speed`` rad/s in each direction (at least ``min_samples``); a speed
    spread ``(max - min) / max >= min_spread`` in each direction; then the smallest eigenvalue
    of the column-normalized normal matrix of the remaining columns (``< eig_tol``: the columns
    of its eigenvector are linearly dependent in the log).

    Returns ``(identified, solve, reasons)``: ``identified`` (m, 5) bool, the coefficients the
    log determines; ``solve`` (m, 5) bool, the columns to keep in the least-squares problem
    (a dependent set loses one column only, so that the span of the others still absorbs its
    effect and the independent coefficients stay unbiased); ``reasons`` ``{motor: {coef:
    reason}}`` for every coefficient not identified.
    """
    thetadot, tau = np.asarray(thetadot, np.float64), np.asarray(tau, np.float64)
    m = thetadot.shape[1]
    names = tuple(motor_names) if motor_names is not None else tuple(f"motor {k}" for k in range(m))
    identified = np.ones((m, 5), bool)
    solve = np.ones((m, 5), bool)
    reasons = {}

    def report(k, cols, why):
        for c in cols:
            ci = COEFFICIENT_NAMES.index(c)
            if identified[k, ci]:
                identified[k, ci] = False
                reasons.setdefault(names[k], {})[c] = why

    for k in range(m):
        th = thetadot[:, k]
        for sign, word, (cv, cc) in ((1, "positive", ("kvp", "kcp")), (-1, "negative", ("kvn", "kcn"))):
            v = sign * th
            sel = v >= min_speed
            cnt = int(sel.sum())
            if cnt < min_samples:
                report(k, (cv, cc), f"the motor never moves in the {word} direction faster than {min_speed:g} rad/s "
                                    f"({cnt} samples, {min_samples} needed; fastest {word} speed in the log: "
                                    f"{max(float(v.max()), 0.0):.3g} rad/s)")
                solve[k, [COEFFICIENT_NAMES.index(cv), COEFFICIENT_NAMES.index(cc)]] = False
                continue
            lo, hi = float(v[sel].min()), float(v[sel].max())
            if (hi - lo) < min_spread * hi:
                report(k, (cv, cc), f"{word} speeds span only {lo:.3g}..{hi:.3g} rad/s: the viscous and Coulomb "
                                    f"terms cannot be told apart (sweep slow and fast in that direction)")
                solve[k, COEFFICIENT_NAMES.index(cv)] = False  # the Coulomb column absorbs v kv + kc
    w = (np.abs(thetadot) >= min_speed).astype(np.float64) if k_s is None else np.ones_like(thetadot)
    _, _, A, _, _ = _scaled_normal(jnp.asarray(tau), jnp.asarray(thetadot), jnp.zeros_like(jnp.asarray(tau)),
                                   jnp.asarray(w), k_s)
    A = np.asarray(A)
    for k in range(m):
        for _ in range(5):
            idx = np.flatnonzero(solve[k])
            if idx.size == 0:
                break
            evals, evecs = np.linalg.eigh(A[k][np.ix_(idx, idx)])
            if evals[0] >= eig_tol:
                break
            vec = np.abs(evecs[:, 0])
            dep_idx = idx[np.flatnonzero(vec > 0.1 * vec.max())]
            dep = [COEFFICIENT_NAMES[i] for i in dep_idx]
            extra = ""
            if "kt" in dep:
                tk = tau[np.abs(thetadot[:, k]) >= min_speed, k]
                tstd = float(np.std(tk)) if tk.size else 0.0
                if tstd < 1e-3 * (1.0 + float(np.max(np.abs(tau[:, k])))):
                    extra = f"; the torque is nearly constant (std {tstd:.3g} N m)"
            report(k, dep, f"the regressor columns of {dep} are linearly dependent in this log (smallest "
                           f"normalized eigenvalue {evals[0]:.2g}): the log does not excite them "
                           f"independently{extra}")
            solve[k, idx[int(np.argmax(vec))]] = False
    return identified, solve, reasons


# --- the two solvers ------------------------------------------------------------------------------

def _motor_noise_var(torque_noise_var, m, dtype):
    if torque_noise_var is None:
        return jnp.zeros((m,), dtype)
    return jnp.broadcast_to(jnp.asarray(torque_noise_var, dtype), (m,))


def fit_least_squares(tau, thetadot, voltage, weights, mask, k_s=None, torque_noise_var=None):
    """Closed-form least squares of eq. 3 for all motors at once.

    Args:
      tau, thetadot, voltage: motor-side samples (T, m) (N m, rad/s, voltage unit).
      weights: (T, m) sample weights (0/1: the selected samples).
      mask: (m, 5) bool, the coefficients to fit; the others are returned as 0.
      k_s: ``None`` (exact sign, eq. 3) or the smoothing of the sign (s/rad).
      torque_noise_var: ``None`` or the motor-side variance (scalar or (m,)) of the torque
        noise, N^2 m^2, to remove the errors-in-variables bias of ``kt``.

    Returns:
      (m, 5) coefficients ``[kt, kvp, kvn, kcp, kcn]``. Pure, ``jit``/``vmap``-able.
    """
    tau, thetadot, voltage, weights = map(jnp.asarray, (tau, thetadot, voltage, weights))
    mask = jnp.asarray(mask, tau.dtype)
    scale, vscale, A, b, _ = _scaled_normal(tau, thetadot, voltage, weights, k_s)
    sig = _motor_noise_var(torque_noise_var, tau.shape[1], tau.dtype)
    A = A.at[:, 0, 0].add(-sig / scale[:, 0] ** 2)
    Am = A * mask[:, :, None] * mask[:, None, :] + jnp.eye(5, dtype=tau.dtype) * (1.0 - mask)[:, None, :]
    xs = jnp.linalg.solve(Am, (b * mask)[..., None])[..., 0]
    return xs * mask * vscale[:, None] / scale


def fit_gradient(tau, thetadot, voltage, weights, mask, k_s=None, torque_noise_var=None, optimizer=None,
                 max_steps=500, tol=None):
    """The same fit as :func:`fit_least_squares`, by gradient descent on the loss with optax.

    The loss, per motor, is the mean squared residual of the scaled eq. 3 on the selected
    samples (minus the noise-bias correction of ``kt`` when ``torque_noise_var`` is given),
    summed over the motors; the parameters are the scaled coefficients, those outside ``mask``
    held at 0. ``optimizer``: an optax ``GradientTransformation`` (default ``optax.lbfgs()``,
    whose line search reuses the value and gradient it stores in its state; any other, e.g.
    ``optax.adam(1e-2)``, gets plain ``jax.value_and_grad``); iterates until the gradient norm
    is below ``tol`` (default ``1e3 * eps`` of the dtype) or for ``max_steps``. Returns (m, 5).
    Pure, ``jit``-able (``optimizer`` and ``max_steps`` static).
    """
    tau, thetadot, voltage, weights = map(jnp.asarray, (tau, thetadot, voltage, weights))
    dtype = tau.dtype
    mask = jnp.asarray(mask, dtype)
    m = tau.shape[1]
    Phi = motor_regressor(tau, thetadot, k_s)
    scale, vscale, _, _, n = _scaled_normal(tau, thetadot, voltage, weights, k_s)
    Phis = Phi / scale
    Vs = voltage / vscale
    corr = _motor_noise_var(torque_noise_var, m, dtype) / scale[:, 0] ** 2

    def loss(xs):
        xs = xs * mask
        r = jnp.einsum("tmi,mi->tm", Phis, xs) - Vs
        return jnp.sum(jnp.sum(weights * r ** 2, axis=0) / n - corr * xs[:, 0] ** 2)

    opt = optax.with_extra_args_support(optimizer if optimizer is not None else optax.lbfgs())
    tol = tol if tol is not None else 1e3 * jnp.finfo(dtype).eps
    x0 = jnp.zeros((m, 5), dtype)
    state0 = opt.init(x0)
    if optax.tree_utils.tree_get(state0, "value") is not None:  # a line search keeps value and gradient
        value_and_grad = optax.value_and_grad_from_state(loss)
    else:
        plain = jax.value_and_grad(loss)
        value_and_grad = lambda x, state: plain(x)  # noqa: E731

    def cond(carry):
        k, _, _, gnorm = carry
        return (k < max_steps) & (gnorm > tol)

    def body(carry):
        k, x, state, _ = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        x = optax.apply_updates(x, updates)
        return k + 1, x, state, jnp.linalg.norm(grad)

    _, xs, _, _ = jax.lax.while_loop(cond, body, (0, x0, state0, jnp.asarray(jnp.inf, dtype)))
    return xs * mask * vscale[:, None] / scale


# --- the whole fit ------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class MotorFit:
    """Result of :func:`fit_motor_log`: ``coefficients`` (m, 5) with NaN where ``identified`` is
    False, ``reasons`` ``{motor: {coef: reason}}``, per-motor sample counts and residual RMS
    (voltage unit) on the selected samples."""

    motor_names: tuple
    coefficients: np.ndarray
    identified: np.ndarray
    reasons: dict
    n_samples: np.ndarray
    residual_rms: np.ndarray
    method: str
    other_method_max_rel_diff: float | None = None

    def as_coefficients(self, fallback: MotorCoefficients | None = None, dtype=jnp.float64) -> MotorCoefficients:
        """The coefficients as a pytree; unidentified ones taken from ``fallback`` (required if any)."""
        x = self.coefficients.copy()
        if not self.identified.all():
            if fallback is None:
                raise ValueError(f"unidentified coefficients {self.reasons}; pass fallback coefficients")
            x = np.where(self.identified, x, np.asarray(fallback.to_array(), np.float64))
        return MotorCoefficients.from_array(jnp.asarray(x, dtype))


_jit_ls = jax.jit(fit_least_squares)
_jit_gd = jax.jit(fit_gradient, static_argnames=("optimizer", "max_steps"))


def fit_motor_log(log: MotorLog, transmission: Transmission, *, method="least_squares", min_speed=0.05,
                  min_samples=50, k_s=None, torque_noise_std=None, compare=True) -> MotorFit:
    """Fit the coefficients of every motor of a validated ``log`` at once.

    Args:
      log: a :class:`MotorLog` (validated).
      transmission: the robot's transmission (:func:`transmission_for_robot`).
      method: ``"least_squares"`` (closed form) or ``"gradient"`` (optax).
      min_speed: rad/s, samples slower than this are left out (``k_s`` given: none are, and the
        smoothed sign is fitted).
      min_samples: samples needed per direction.
      k_s: ``None`` for eq. 3 with the exact sign, or the plant's sign smoothing (s/rad).
      torque_noise_std: ``None`` or the joint-torque noise std (N m; scalar or per logged
        joint) of the log, to remove the noise bias of ``kt``.
      compare: also run the other method and record the largest relative difference.
    """
    if method not in ("least_squares", "gradient"):
        raise ValueError(f"method must be 'least_squares' or 'gradient', got {method!r}")
    data = motor_side(log, transmission)
    mask, solve, reasons = identifiability(data.thetadot, data.tau, min_speed=min_speed, min_samples=min_samples,
                                           k_s=k_s, motor_names=data.motor_names)
    w = (np.abs(data.thetadot) >= min_speed).astype(np.float64)
    if k_s is not None:
        w = np.ones_like(w)
    var = None
    if torque_noise_std is not None:
        s = np.broadcast_to(np.asarray(torque_noise_std, np.float64), (len(log.joint_names),))
        var = (data.P ** 2).T @ (s ** 2)
    args = tuple(jnp.asarray(a) for a in (data.tau, data.thetadot, data.voltage, w)) + (jnp.asarray(solve),)
    solvers = {"least_squares": lambda: _jit_ls(*args, k_s=k_s, torque_noise_var=var),
               "gradient": lambda: _jit_gd(*args, k_s=k_s, torque_noise_var=var)}
    x = np.asarray(solvers[method]())
    diff = None
    if compare:
        other = "gradient" if method == "least_squares" else "least_squares"
        y = np.asarray(solvers[other]())
        sel = mask & (np.abs(x) > 0)
        diff = float(np.max(np.abs(x - y)[sel] / np.abs(x)[sel])) if sel.any() else 0.0
    for k, name in enumerate(data.motor_names):
        if mask[k, 0] and x[k, 0] <= 0:
            mask[k, 0] = False
            reasons.setdefault(name, {})["kt"] = (f"the fitted kt = {x[k, 0]:.3g} is not positive: the voltage does "
                                                  f"not grow with the torque in this log (check signs and units)")
    Phi = np.asarray(motor_regressor(jnp.asarray(data.tau), jnp.asarray(data.thetadot), k_s))
    res = np.einsum("tmi,mi->tm", Phi, np.where(solve, x, 0.0)) - data.voltage
    nsel = np.maximum(w.sum(0), 1.0)
    rms = np.sqrt((w * res ** 2).sum(0) / nsel)
    coeffs = np.where(mask, x, np.nan)
    return MotorFit(data.motor_names, coeffs, mask, reasons, w.sum(0).astype(int), rms, method, diff)


# --- excitation and simulated logs -----------------------------------------------------------------

def velocity_sweep(duration, dt, n_motors, speeds=(0.05, 0.15, 0.5, 1.5), ramp_fraction=0.25, stagger=True):
    """Motor-velocity excitation (T, n_motors) rad/s and its time (T,) s.

    The time is cut into ``2 len(speeds)`` equal segments of length ``L``; segment ``2i`` moves
    at ``+speeds[i]``, segment ``2i+1`` at ``-speeds[i]`` (both directions, slow to fast), each
    with raised-cosine ramps over ``ramp_fraction`` of the segment at both ends, so each pair
    returns the motor to where it started (excursion ``<= speeds[i] L`` rad: choose ``duration``
    for the joint limits). With ``stagger`` motor k's sweep is shifted by ``k L / n_motors`` so
    that motors of a coupled group do not move in lockstep.
    """
    t = np.arange(int(round(duration / dt))) * dt
    nseg = 2 * len(speeds)
    L = duration / nseg
    out = np.zeros((t.size, n_motors))
    for k in range(n_motors):
        tk = (t + (k * L / n_motors if stagger else 0.0)) % duration
        seg = np.minimum((tk // L).astype(int), nseg - 1)
        u = (tk - seg * L) / L  # 0..1 within the segment
        r = ramp_fraction
        env = np.where(u < r, 0.5 - 0.5 * np.cos(np.pi * u / r),
                       np.where(u > 1 - r, 0.5 - 0.5 * np.cos(np.pi * (1 - u) / r), 1.0))
        v = np.asarray(speeds, np.float64)[seg // 2] * np.where(seg % 2 == 0, 1.0, -1.0)
        out[:, k] = v * env
    return t, out


def multisine(t, amplitude, seed=0, offset=0.3):
    """A smooth random signal (T, m): per column, an offset of ``offset * amplitude`` plus three
    sinusoids of random frequency in [0.07, 0.9] Hz and random phase, of total amplitude
    ``amplitude`` (m,) (weights 0.5, 0.3, 0.2)."""
    rng = np.random.default_rng(seed)
    amplitude = np.asarray(amplitude, np.float64)
    m = amplitude.shape[0]
    f = rng.uniform(0.07, 0.9, size=(3, m))
    ph = rng.uniform(0, 2 * np.pi, size=(3, m))
    wts = np.array([0.5, 0.3, 0.2])[:, None]
    s = np.sum(wts[None] * np.sin(2 * np.pi * f[None] * np.asarray(t)[:, None, None] + ph[None]), axis=1)
    return amplitude * (offset + s)


def torque_excitation(t, amplitude, seed=0, offset=0.3):
    """Motor torques (T, m) N m varying independently of the velocity sweep (:func:`multisine`
    of amplitude ``amplitude`` (m,) N m). On the robot the load comes from gravity and the
    motion; what matters for the fit is that it varies and is not a function of the velocity."""
    return multisine(t, amplitude, seed, offset)


def simulate_log(transmission: Transmission, true_coeffs: MotorCoefficients, time, thetadot, tau_theta=None, *,
                 voltage=None, velocity_noise_std=0.0, torque_noise_std=0.0, seed=0, k_s=None) -> MotorLog:
    """A log of the true motor model, recorded on the joint side through ``transmission``
    (``qdot = T thetadot``, ``tau_q = T^-T tau_theta``).

    Give exactly one of ``tau_theta`` (T, n) N m (then ``V`` comes from eq. 3) or ``voltage``
    (T, n) in the voltage unit (then the torque comes from the inverse of eq. 3, as a motor
    driven by that voltage at the velocity ``thetadot`` (T, n) rad/s would deliver); ``k_s`` is
    the plant's sign smoothing (``None``: exact sign). White Gaussian noise of
    ``velocity_noise_std`` (rad/s) and ``torque_noise_std`` (N m; scalar or per joint) is added
    to the joint velocities and torques; the voltage is exact (it is the command).
    """
    if (tau_theta is None) == (voltage is None):
        raise ValueError("simulate_log: give exactly one of tau_theta and voltage")
    thetadot = jnp.asarray(thetadot)
    if voltage is None:
        tau_theta = jnp.asarray(tau_theta)
        V = np.asarray(motor_voltage(true_coeffs, tau_theta, thetadot, k_s))
    else:
        V = np.asarray(voltage, np.float64)
        tau_theta = motor_torque(true_coeffs, jnp.asarray(V), thetadot, k_s)
    qdot = np.asarray(transmission.joint_velocity(thetadot))
    tau_q = np.asarray(transmission.joint_torque(tau_theta))
    rng = np.random.default_rng(seed)
    qdot = qdot + velocity_noise_std * rng.standard_normal(qdot.shape)
    tau_q = tau_q + np.asarray(torque_noise_std) * rng.standard_normal(tau_q.shape)
    return MotorLog(np.asarray(time, np.float64), transmission.joint_names, qdot, tau_q, transmission.motor_names,
                    V)


def fit_error_study(transmission: Transmission, *, duration=60.0, dt=0.01, velocity_noise_std=0.01,
                    torque_noise_frac=0.01, spread=0.3, seed=0, min_speed=0.05) -> dict:
    """Relative errors of the fit on simulated logs of the true motor model, all motors at once.

    The true coefficients are the nominal ones perturbed by up to ``spread``; the excitation is
    :func:`velocity_sweep` (0.05 to 1.5 rad/s both ways) with :func:`torque_excitation` of
    amplitude 30 % of each motor's stall torque. Three cases: noise-free; noisy (white noise of
    ``velocity_noise_std`` rad/s on the joint velocities and ``torque_noise_frac`` times the
    motor's stall torque, N m, on the joint torques); noisy with the ``kt`` bias correction.
    Returns ``{case: {"median": {coef: err}, "max": {coef: err}}, "noise": {...}}``.
    """
    from wbc_jax.actuation import nominal_coefficients, perturbed_coefficients

    nominal = nominal_coefficients(transmission)
    true = perturbed_coefficients(nominal, jax.random.PRNGKey(seed), spread)
    x = np.asarray(true.to_array())
    stall = 1.0 / np.asarray(nominal.kt)
    t, thd = velocity_sweep(duration, dt, transmission.n)
    tau = torque_excitation(t, 0.3 * stall, seed=seed + 1)
    sigma_tau = torque_noise_frac * stall  # per slot (joint i and motor i share the slot)
    out = {"noise": {"velocity_std_rad_s": velocity_noise_std, "torque_std_N_m": dict(zip(transmission.joint_names,
                                                                                          sigma_tau.tolist())),
                     "samples": int(t.size), "duration_s": duration}}
    cases = {"noise_free": (simulate_log(transmission, true, t, thd, tau), None),
             "noisy": (simulate_log(transmission, true, t, thd, tau, velocity_noise_std=velocity_noise_std,
                                    torque_noise_std=sigma_tau, seed=seed + 2), None)}
    cases["noisy_corrected"] = (cases["noisy"][0], sigma_tau)
    for name, (log, corr) in cases.items():
        fit = fit_motor_log(log, transmission, min_speed=min_speed, torque_noise_std=corr)
        err = np.abs(fit.coefficients - x) / np.abs(x)
        out[name] = {"median": dict(zip(COEFFICIENT_NAMES, np.median(err, 0).tolist())),
                     "max": dict(zip(COEFFICIENT_NAMES, np.max(err, 0).tolist())),
                     "max_rel_diff_least_squares_vs_gradient": fit.other_method_max_rel_diff}
    return out


# --- parameter files and the command line ---------------------------------------------------------

def transmission_for_robot(robot, dtype=jnp.float64, r=None, R=None) -> Transmission:
    """The robot's transmission (:func:`wbc_jax.actuation.robot_transmission`: the coupled
    groups of its description, identity elsewhere), with the pulley radii ``r``, ``R`` of its
    differentials replaced where given."""
    kw = {k: v for k, v in (("r", r), ("R", R)) if v is not None}
    overrides = {name: kw for name, *_ in robot.couplings} if kw else None
    return robot_transmission(robot, dtype=dtype, overrides=overrides)


def write_parameters(path, fit: MotorFit, robot_name: str, transmission: Transmission | None = None,
                     voltage_unit=VOLTAGE_UNIT, extra=None) -> Path:
    """Write ``fit`` as a parameter file (unidentified coefficients ``null`` with their reason)."""
    info = {"method": fit.method, "samples": {m: int(c) for m, c in zip(fit.motor_names, fit.n_samples)},
            "residual_rms": {m: float(r) for m, r in zip(fit.motor_names, fit.residual_rms)}}
    if fit.other_method_max_rel_diff is not None:
        info["max_rel_diff_least_squares_vs_gradient"] = fit.other_method_max_rel_diff
    info.update(extra or {})
    return save_motor_parameters(path, robot_name, fit.motor_names, fit.coefficients, unidentified=fit.reasons,
                                 transmission=transmission, voltage_unit=voltage_unit, extra={"fit": info})


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m identification.motors",
                                description="Fit the motor coefficients of eq. 3 (kt, kvp, kvn, kcp, kcn) from a log.")
    p.add_argument("--log", required=True, help=".npz log (keys in the module doc)")
    p.add_argument("--robot", required=True, help="robot name (icub-models name or model path)")
    p.add_argument("--out", required=True, help="output parameter file (.json)")
    p.add_argument("--method", choices=("least_squares", "gradient"), default="least_squares")
    p.add_argument("--min-speed", type=float, default=0.05, help="rad/s; slower samples are left out")
    p.add_argument("--min-samples", type=int, default=50, help="samples needed per direction and motor")
    p.add_argument("--sign-smoothing", type=float, default=None, help="fit tanh(k_s thetadot) instead of sign")
    p.add_argument("--torque-noise-std", type=float, default=None, help="N m; removes the noise bias of kt")
    p.add_argument("--drop-nonfinite", action="store_true", help="drop rows with NaN/inf instead of failing")
    p.add_argument("--pulley-r", type=float, default=None, help="torso pulley radius r (m)")
    p.add_argument("--pulley-R", type=float, default=None, help="torso pulley radius R (m)")
    a = p.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    from wbc_jax import load_robot

    try:
        log = load_log(a.log, drop_nonfinite=a.drop_nonfinite)
        try:
            robot = load_robot(a.robot)
        except (WbcError, FileNotFoundError, ValueError) as e:
            raise MotorLogError(f"cannot load robot {a.robot!r}: {e}") from e
        tr = transmission_for_robot(robot, r=a.pulley_r, R=a.pulley_R)
        fit = fit_motor_log(log, tr, method=a.method, min_speed=a.min_speed, min_samples=a.min_samples,
                            k_s=a.sign_smoothing, torque_noise_std=a.torque_noise_std)
        used = tr.restrict([j for j in log.joint_names if any(j in tr.joints_of_motor(mm) for mm in log.motor_names)])
        extra = {"log": str(a.log), "min_speed": a.min_speed, "dropped_rows": len(log.dropped_rows)}
        write_parameters(a.out, fit, robot.name, used, log.voltage_unit, extra)
    except WbcError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    n_un = sum(len(v) for v in fit.reasons.values())
    print(f"wrote {a.out}: {len(fit.motor_names)} motors, {n_un} coefficients not identified")
    for mname, why in fit.reasons.items():
        for c, reason in why.items():
            print(f"  {mname}.{c}: {reason}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
