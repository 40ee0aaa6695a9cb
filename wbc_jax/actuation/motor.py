"""The motor transfer function of Nori et al. 2015, eq. 3, and its inverse.

Per motor ``i`` (motor side: for a coupled group, the motor's own torque and velocity, see
:mod:`wbc_jax.actuation.coupling`)::

    V = kt tau + (kvp s(thetadot) + kvn s(-thetadot)) thetadot
               + (kcp s(thetadot) + kcn s(-thetadot)) sign(thetadot)            (eq. 3)

with ``s`` the step function (1 for x > 0, else 0) and ``sign(0) = 0``.

Units and conventions (the one place they are written down for the actuation code):

* ``V``: the voltage command in **PWM duty**, a fraction of the full-scale PWM in
  ``[-1, 1]`` (1 = 100 % duty). The iCub's boards take PWM counts; one full-scale count
  range maps to 1.0 here. Any other unit works if the coefficients are expressed in it.
* ``tau``: torque on the output (link) side of the harmonic drive, N m.
  ``thetadot``: motor angular velocity measured on the output side of the gearbox, rad/s
  (for an uncoupled joint it is the joint velocity).
* Coefficients: ``kt`` [duty / (N m)] (``1 / kt`` is the stall torque at full duty);
  ``kvp``, ``kvn`` [duty s / rad] (viscous, moving positive / negative); ``kcp``, ``kcn``
  [duty] (Coulomb, moving positive / negative). Friction coefficients are positive for a
  dissipative motor: moving negative costs ``-kvn |thetadot| - kcn`` of voltage.
  Equivalent friction torques are ``kv / kt`` (N m s/rad) and ``kc / kt`` (N m).

:class:`MotorCoefficients` is a pytree of five arrays of the same shape (``(m,)`` for m
motors, or with leading batch axes), so it can be fitted with ``jax.grad`` and ``vmap``-ed.
"""

from __future__ import annotations

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.errors import ShapeError, UnknownNameError

__all__ = ["COEFFICIENT_NAMES", "MotorCoefficients", "step", "smooth_sign", "friction_voltage", "motor_voltage",
           "motor_torque", "motor_regressor", "nominal_coefficients", "perturbed_coefficients"]

COEFFICIENT_NAMES = ("kt", "kvp", "kvn", "kcp", "kcn")


@dataclasses.dataclass(frozen=True)
class MotorCoefficients:
    """Per-motor coefficients of eq. 3 (each an array of shape ``(..., m)``; units in the module doc)."""

    kt: jax.Array
    kvp: jax.Array
    kvn: jax.Array
    kcp: jax.Array
    kcn: jax.Array

    @staticmethod
    def create(kt, kvp, kvn, kcp, kcn, dtype=None) -> "MotorCoefficients":
        """Coefficients from five array-likes of one shape (scalars broadcast to the others' shape)."""
        arrs = [jnp.asarray(x, dtype=dtype) for x in (kt, kvp, kvn, kcp, kcn)]
        arrs = [a if jnp.issubdtype(a.dtype, jnp.floating) else a.astype(jnp.result_type(float)) for a in arrs]
        shape = jnp.broadcast_shapes(*(a.shape for a in arrs))
        return MotorCoefficients(*(jnp.broadcast_to(a, shape) for a in arrs))

    @staticmethod
    def from_array(x) -> "MotorCoefficients":
        """From an array ``(..., m, 5)`` whose last axis is ``(kt, kvp, kvn, kcp, kcn)``."""
        x = jnp.asarray(x)
        if x.shape[-1:] != (5,):
            raise ShapeError(f"MotorCoefficients.from_array: last axis must be the 5 coefficients "
                             f"{COEFFICIENT_NAMES}, got shape {x.shape}")
        return MotorCoefficients(*(x[..., k] for k in range(5)))

    def to_array(self) -> jax.Array:
        """``(..., m, 5)``, last axis ``(kt, kvp, kvn, kcp, kcn)``."""
        return jnp.stack([self.kt, self.kvp, self.kvn, self.kcp, self.kcn], axis=-1)

    @property
    def n_motors(self) -> int:
        return self.kt.shape[-1]

    def astype(self, dtype) -> "MotorCoefficients":
        return jax.tree_util.tree_map(lambda a: a.astype(dtype), self)

    def scaled(self, factor) -> "MotorCoefficients":
        """Every coefficient multiplied by ``factor`` (scalar or broadcastable), e.g. 1.3 for a
        model 30 % off."""
        return jax.tree_util.tree_map(lambda a: a * factor, self)

    def select(self, index) -> "MotorCoefficients":
        """The coefficients of the motors ``index`` (last axis)."""
        index = np.asarray(index)
        return jax.tree_util.tree_map(lambda a: a[..., index], self)


jax.tree_util.register_dataclass(MotorCoefficients, data_fields=list(COEFFICIENT_NAMES), meta_fields=[])


def step(x):
    """The step function of eq. 3: 1 where ``x > 0``, else 0 (dtype of ``x``)."""
    return (x > 0).astype(x.dtype)


def smooth_sign(x, k_s=None):
    """``sign(x)`` (``k_s is None``) or its smoothing ``tanh(k_s x)`` of eq. 4 (``k_s`` in s/rad
    when ``x`` is a velocity in rad/s; scalar or per motor)."""
    x = jnp.asarray(x)
    if k_s is None:
        return jnp.sign(x)
    return jnp.tanh(jnp.asarray(k_s, x.dtype) * x)


def friction_voltage(c: MotorCoefficients, thetadot, k_s=None):
    """The friction part of eq. 3 (``k_s=None``: exact sign) or of eq. 4 (``tanh(k_s thetadot)``).

    ``thetadot`` (..., m) rad/s; returns (..., m) in the voltage unit. The step functions
    choose the viscous and Coulomb coefficients by the sign of the velocity; only the sign
    function itself is smoothed (as in eq. 4).
    """
    thetadot = jnp.asarray(thetadot)
    pos, neg = step(thetadot), step(-thetadot)
    viscous = (c.kvp * pos + c.kvn * neg) * thetadot
    coulomb = (c.kcp * pos + c.kcn * neg) * smooth_sign(thetadot, k_s)
    return viscous + coulomb


def motor_voltage(c: MotorCoefficients, tau, thetadot, k_s=None):
    """Eq. 3: voltage (..., m) from motor torque ``tau`` (..., m) N m and velocity ``thetadot``
    (..., m) rad/s. ``k_s`` smooths the sign (``None``: exact sign)."""
    return c.kt * jnp.asarray(tau) + friction_voltage(c, thetadot, k_s)


def motor_torque(c: MotorCoefficients, voltage, thetadot, k_s=None):
    """Inverse of eq. 3: torque (..., m) N m that voltage ``voltage`` produces at ``thetadot``.

    ``tau = (V - friction(thetadot)) / kt``; ``kt`` must be positive (it is validated where
    coefficients are loaded or fitted, on the host).
    """
    return (jnp.asarray(voltage) - friction_voltage(c, thetadot, k_s)) / c.kt


def motor_regressor(tau, thetadot, k_s=None):
    """Eq. 3 is linear in the coefficients: ``V = motor_regressor(tau, thetadot) @ [kt, kvp,
    kvn, kcp, kcn]``.

    Returns (..., 5): ``[tau, s(th) th, s(-th) th, s(th) sgn(th), s(-th) sgn(th)]`` with
    ``sgn`` the (optionally smoothed) sign. The columns are zero where they carry no
    information: a motor that never moves positive has zero ``kvp``/``kcp`` columns.
    """
    tau, thetadot = jnp.asarray(tau), jnp.asarray(thetadot)
    pos, neg = step(thetadot), step(-thetadot)
    sg = smooth_sign(thetadot, k_s)
    return jnp.stack([tau, pos * thetadot, neg * thetadot, pos * sg, neg * sg], axis=-1)


# --- nominal coefficients -----------------------------------------------------------------
#
# A robot's nominal (not measured) coefficients come from its description's [[motors]] table
# (carried by its Transmission): each row (pattern on the motor name, stall torque at full
# duty [N m], viscous torque [N m s/rad], Coulomb torque [N m]) gives kt = 1 / stall,
# kv = viscous / stall, kc = coulomb / stall, the same in both directions (a data sheet does
# not know the asymmetry the paper observed; identification does).


def nominal_coefficients(motors, dtype=jnp.float64, table=None) -> MotorCoefficients:
    """Nominal (not measured) coefficients (m,) of the motors of a
    :class:`~wbc_jax.actuation.Transmission` (its robot's ``nominal_table``), or of the named
    ``motors`` with the rows ``table`` (``((pattern, stall, viscous, coulomb), ...)``, first
    match wins).

    Raises :class:`~wbc_jax.errors.UnknownNameError` for a motor no row of the table matches
    (or when the robot's description has no ``[[motors]]`` table).
    """
    if table is None:
        table = getattr(motors, "nominal_table", ())
    motor_names = tuple(getattr(motors, "motor_names", motors))
    rows = []
    for name in motor_names:
        for pattern, stall, visc, coul in table:
            if re.search(pattern, name):
                rows.append((1.0 / stall, visc / stall, visc / stall, coul / stall, coul / stall))
                break
        else:
            raise UnknownNameError("motor (no nominal coefficients)", name, [p for p, *_ in table])
    x = np.asarray(rows, dtype=np.float64).reshape(len(rows), 5)
    return MotorCoefficients.from_array(jnp.asarray(x, dtype=dtype))


def perturbed_coefficients(nominal: MotorCoefficients, key, spread=0.3) -> MotorCoefficients:
    """"True" coefficients for a simulated plant: each of the five coefficients of each motor
    is the nominal one times an independent factor uniform in ``[1 - spread, 1 + spread]``, so
    the friction becomes asymmetric (``kvp != kvn``, ``kcp != kcn``) and differs per motor."""
    x = nominal.to_array()
    f = jax.random.uniform(key, x.shape, x.dtype, 1.0 - spread, 1.0 + spread)
    return MotorCoefficients.from_array(x * f)
