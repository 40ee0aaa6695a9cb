"""Motor-level joint-torque controller of Nori et al. 2015, eq. 4.

Per motor (motor side; coupled groups are mapped by :mod:`wbc_jax.actuation.layer`)::

    V = kt (tau_d - kp tau~ - ki I) + (kvp s(thd) + kvn s(-thd)) thd
                                    + (kcp s(thd) + kcn s(-thd)) tanh(k_s thd)      (eq. 4)

    tau~ = tau_hat - tau_d   (estimated minus desired torque, N m),   I = int tau~ dt  (N m s)

with the coefficients of eq. 3 (:class:`~wbc_jax.actuation.motor.MotorCoefficients`), the
measured (estimated) motor velocity ``thd`` (rad/s) and gains ``kp`` (dimensionless),
``ki`` (1/s), ``k_s`` (s/rad). The first term is the inverse of eq. 3 applied to the
corrected torque, so with exact coefficients and zero error the motor delivers ``tau_d``.

Discretization and anti-windup (at the control period ``dt``):

* ``I_{k+1} = I_k + tau~_k dt`` (the current error is included in the current command);
* the integral is clamped so that ``|ki I| <= integral_limit`` (N m);
* conditional integration: the command is saturated to ``|V| <= v_max``; while the command
  (with the previous integral) is out of range, an update of ``I`` that would push it further
  out is skipped, so the integral does not wind up while the amplifier is saturated (it
  overshoots the saturation by at most one period's increment).

The state (:class:`TorqueControlState`, the integral) is a pytree carried by the caller,
e.g. in the ``lax.scan`` of a closed loop.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from wbc_jax.actuation.motor import MotorCoefficients, friction_voltage
from wbc_jax.errors import ShapeError

__all__ = ["TorqueControlGains", "TorqueControlState", "init_torque_control_state", "torque_control_step"]


@dataclasses.dataclass(frozen=True)
class TorqueControlGains:
    """Gains of eq. 4, per motor (m,): ``kp`` [-], ``ki`` [1/s], ``k_s`` [s/rad],
    ``integral_limit`` [N m] (bound on ``|ki I|``), ``v_max`` [voltage unit] (saturation)."""

    kp: jax.Array
    ki: jax.Array
    k_s: jax.Array
    integral_limit: jax.Array
    v_max: jax.Array

    @staticmethod
    def create(n_motors: int, kp=0.3, ki=10.0, k_s=50.0, integral_limit=5.0, v_max=1.0,
               dtype=jnp.float64) -> "TorqueControlGains":
        """Defaults: ``kp = 0.3``, ``ki = 10 1/s``, ``k_s = 50 s/rad`` (``tanh`` at 76 % for
        0.02 rad/s), ``integral_limit = 5 N m``, ``v_max = 1`` (full PWM).

        With a torque estimate one period old and a static motor, the discrete loop
        ``e_{k+1} = rho (-kp e_k - ki I_{k+1}) + const`` (``rho = kt_model / kt_true``) has the
        characteristic polynomial ``z^2 - (1 - rho (kp + ki dt)) z - rho kp``; it is stable for
        ``rho kp < 1`` and ``rho < 2 / (2 kp + ki dt)``: with the defaults at 100 Hz, for a model
        ``kt`` up to 2.8 times the true one.
        """
        vals = []
        for name, x in (("kp", kp), ("ki", ki), ("k_s", k_s), ("integral_limit", integral_limit), ("v_max", v_max)):
            x = jnp.asarray(x, dtype)
            if x.ndim == 0:
                x = jnp.broadcast_to(x, (n_motors,))
            elif x.shape != (n_motors,):
                raise ShapeError(f"TorqueControlGains: {name} must be a scalar or have shape ({n_motors},), "
                                 f"got {x.shape}")
            vals.append(x)
        return TorqueControlGains(*vals)

    def astype(self, dtype) -> "TorqueControlGains":
        return jax.tree_util.tree_map(lambda a: a.astype(dtype), self)


@dataclasses.dataclass(frozen=True)
class TorqueControlState:
    """``integral`` (m,) N m s: the integral of ``tau_hat - tau_d`` (motor side)."""

    integral: jax.Array


jax.tree_util.register_dataclass(TorqueControlGains, data_fields=["kp", "ki", "k_s", "integral_limit", "v_max"],
                                 meta_fields=[])
jax.tree_util.register_dataclass(TorqueControlState, data_fields=["integral"], meta_fields=[])


def init_torque_control_state(n_motors: int, dtype=jnp.float64) -> TorqueControlState:
    """Zero integral."""
    return TorqueControlState(jnp.zeros((n_motors,), dtype))


def torque_control_step(c: MotorCoefficients, gains: TorqueControlGains, state: TorqueControlState, tau_d, tau_hat,
                        thetadot, dt):
    """One period of eq. 4 on the motor side.

    Args:
      c: the controller's coefficients (m,) (nominal or identified).
      gains: :class:`TorqueControlGains`.
      state: :class:`TorqueControlState` of the previous period.
      tau_d, tau_hat: desired and estimated motor torques (m,) N m.
      thetadot: estimated motor velocities (m,) rad/s.
      dt: control period, s.

    Returns:
      ``(V, new_state)``: the saturated command (m,) in the voltage unit and the new state.
    """
    tau_d, tau_hat, thetadot = jnp.asarray(tau_d), jnp.asarray(tau_hat), jnp.asarray(thetadot)
    err = tau_hat - tau_d
    ff = friction_voltage(c, thetadot, gains.k_s)
    ki_pos = gains.ki > 0
    i_max = jnp.where(ki_pos, gains.integral_limit / jnp.where(ki_pos, gains.ki, 1.0), 0.0)

    def command(integral):
        return c.kt * (tau_d - gains.kp * err - gains.ki * integral) + ff

    v_keep = command(state.integral)
    cand = jnp.clip(state.integral + err * dt, -i_max, i_max)
    v_cand = command(cand)
    winds_up = (jnp.abs(v_keep) > gains.v_max) & (jnp.abs(v_cand) > jnp.abs(v_keep))
    integral = jnp.where(winds_up, state.integral, cand)
    V = jnp.clip(command(integral), -gains.v_max, gains.v_max)
    return V, TorqueControlState(integral)
