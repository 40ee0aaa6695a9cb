"""Centroidal-momentum rate reference (Nori et al. 2015, eq. 13) and the CoM reference of eq. 18.

Names: ``H = [P; L_G]`` (6,) is the centroidal momentum, linear momentum ``P = m cdot`` first,
then the angular momentum about the centre of mass ``G``, world axes
(:func:`wbc_jax.dynamics.centroidal_momentum`). ``com`` is the CoM position ``x_com`` (3,).

Eq. 13::

    Hdot* = Hdot^d - K_d^h (H - H^d) - [K_p^com (x_com - x_com^d); 0],
    H^d = [m xdot_com^d; 0],   Hdot^d = [m xddot_com^d; 0].

The desired angular momentum is zero (the paper "reduces" it), so the angular part of
``Hdot*`` is ``-K_d^h[3:] L_G``. With diagonal gains the linear part is the CoM PD law
``m xddot^d - K_d^h[:3] m (cdot - xdot^d) - K_p^com (x - x^d)``: note that ``K_p^com``
multiplies the position error directly (units N/m) while ``K_d^h`` multiplies a momentum
error (units 1/s), exactly as written in eq. 13.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.errors import ShapeError

__all__ = ["MomentumGains", "momentum_rate_reference", "com_sinusoid"]


def _gain(name, x, k, dtype):
    x = jnp.asarray(x, dtype=dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.ndim == 0:
        x = jnp.broadcast_to(x, (k,))
    elif x.shape[-1] != k:
        raise ShapeError(f"MomentumGains: {name} must be a scalar or have shape ({k},) (diagonal of the gain "
                         f"matrix), with optional leading batch axes; got shape {x.shape}")
    return x


@dataclasses.dataclass(frozen=True)
class MomentumGains:
    """Diagonal gains of eq. 13 (a pytree: both fields are traced arrays, so gains can be
    batched with ``vmap`` or differentiated).

    kp_com: (3,) diagonal of ``K_p^com`` (N/m), acting on the CoM position error.
    kd_momentum: (6,) diagonal of ``K_d^h`` (1/s), acting on the momentum error ``H - H^d``
      (linear rows first, then angular).

    Build with :meth:`create`, which validates shapes once on the host. A batch of gains is a
    ``MomentumGains`` whose fields have leading axes (``create`` accepts them, or stack
    single gains with ``jax.tree.map(jnp.stack, ...)``).
    """

    kp_com: jax.Array
    kd_momentum: jax.Array

    @staticmethod
    def create(kp_com, kd_momentum, dtype=None) -> "MomentumGains":
        """Gains from scalars (isotropic) or diagonals ``kp_com`` (3,), ``kd_momentum`` (6,).

        Leading batch axes are allowed (e.g. (B, 3) and (B, 6)); a scalar or unbatched gain is
        broadcast to the common batch shape. Raises :class:`wbc_jax.errors.ShapeError` naming
        the gain on a wrong shape, and :class:`wbc_jax.control.ControlError` for a concrete
        negative or non-finite gain.
        """
        from wbc_jax.control import ControlError

        if dtype is None:
            dtype = jnp.result_type(float)
        kp = _gain("kp_com", kp_com, 3, dtype)
        kd = _gain("kd_momentum", kd_momentum, 6, dtype)
        try:
            batch = np.broadcast_shapes(kp.shape[:-1], kd.shape[:-1])
        except ValueError:
            raise ShapeError(f"MomentumGains: the batch axes of kp_com {kp.shape} and kd_momentum {kd.shape} "
                             "do not broadcast") from None
        kp, kd = jnp.broadcast_to(kp, batch + (3,)), jnp.broadcast_to(kd, batch + (6,))
        for name, g in (("kp_com", kp), ("kd_momentum", kd)):
            if not isinstance(g, jax.core.Tracer):
                gn = np.asarray(g)
                if not np.all(np.isfinite(gn)) or np.any(gn < 0):
                    raise ControlError(f"MomentumGains: {name} must be finite and >= 0, got {gn.tolist()}")
        return MomentumGains(kp, kd)


jax.tree_util.register_dataclass(MomentumGains, data_fields=["kp_com", "kd_momentum"], meta_fields=[])


def _vec(name, x, n):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.shape != (n,):
        raise ShapeError(f"{name} must have shape ({n},) (batch with jax.vmap), got {x.shape}")
    return x


def momentum_rate_reference(mass, com, momentum, com_des, com_vel_des, com_acc_des, gains: MomentumGains):
    """(6,) ``Hdot*_com`` of eq. 13, ``[force; torque about the CoM]``, world axes.

    mass: () total mass ``m``. com: (3,) ``x_com``. momentum: (6,) ``H_com = [P; L_G]``.
    com_des, com_vel_des, com_acc_des: (3,) ``x_com^d, xdot_com^d, xddot_com^d``.
    gains: :class:`MomentumGains` (unbatched; ``vmap`` over a batch).
    """
    mass = jnp.asarray(mass)
    if mass.shape != ():
        raise ShapeError(f"mass must be a scalar, got shape {mass.shape}")
    com, momentum = _vec("com", com, 3), _vec("momentum", momentum, 6)
    xd, vd, ad = _vec("com_des", com_des, 3), _vec("com_vel_des", com_vel_des, 3), _vec("com_acc_des", com_acc_des, 3)
    kp, kd = jnp.asarray(gains.kp_com), jnp.asarray(gains.kd_momentum)
    if kp.shape != (3,) or kd.shape != (6,):
        raise ShapeError(f"momentum_rate_reference takes unbatched gains (kp_com (3,), kd_momentum (6,)); got "
                         f"{kp.shape}, {kd.shape} (vmap over a batch of gains)")
    z3 = jnp.zeros(3, com.dtype)
    H_des = jnp.concatenate([mass * vd, z3])
    Hdot_des = jnp.concatenate([mass * ad, z3])
    return Hdot_des - kd * (momentum - H_des) - jnp.concatenate([kp * (com - xd), z3])


def com_sinusoid(t, x0, amplitude, frequency_hz, axis):
    """The CoM reference of eq. 18 and its derivatives: ``(x_d, xdot_d, xddot_d)``, each (3,).

    ``x_d(t) = x0 + n A sin(2 pi f t)`` with ``n`` the unit vector of ``axis``: a static Python
    int (0, 1, 2 for the world x, y, z axis) or a (3,) direction (normalized here; a zero
    vector gives a constant reference). The paper uses the robot transverse axis,
    ``A = 0.02`` m, ``f = 0.15`` Hz. ``t``, ``amplitude``, ``frequency_hz``: scalars (traced).
    """
    x0 = _vec("x0", x0, 3)
    if isinstance(axis, (int, np.integer)) and not isinstance(axis, bool):
        if axis not in (0, 1, 2):
            raise ShapeError(f"com_sinusoid: axis must be 0, 1, 2 or a (3,) vector, got {axis}")
        n = jnp.zeros(3, x0.dtype).at[int(axis)].set(1.0)
    else:
        a = _vec("axis", axis, 3).astype(x0.dtype)
        n2 = jnp.sum(a * a)
        ok = n2 > 0
        n = jnp.where(ok, a / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    w = 2.0 * jnp.pi * jnp.asarray(frequency_hz, x0.dtype)
    A = jnp.asarray(amplitude, x0.dtype)
    t = jnp.asarray(t, x0.dtype)
    s, c = jnp.sin(w * t), jnp.cos(w * t)
    return x0 + n * (A * s), n * (A * w * c), n * (-A * w * w * s)
