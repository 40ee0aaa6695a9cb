"""Centre of mass and centroidal momentum (Orin, Goswami and Lee 2013), at the CoM, world axes.

With a floating base the first six rows of the mixed mass matrix map ``nu`` to the total
momentum ``[P; L_B]`` with the angular part about the base origin; shifting it to the CoM
gives the centroidal momentum matrix ``A_G = X_GB M[:6]`` with
``X_GB = [[I, 0], [-skew(c - p_B), I]]``. The same shift of the base rows of the Newton-Euler
equations gives ``Adot_G nu = X_GB h[:6] + [m g; 0]`` (paper eq. 15's bias term).
"""

from __future__ import annotations

import jax.numpy as jnp

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.rigid_body import _mass_matrix, _rne
from wbc_jax.spatial.rotation import skew


def total_mass(robot):
    """Scalar: sum of the body masses of ``robot.inertial_params``."""
    return jnp.sum(robot.inertial_params[:, 0])


def _com(robot, st):
    pi = robot.inertial_params.astype(st.dtype)
    xpos, xmat = st.xpos[1:], st.xmat[1:]
    first = pi[:, :1] * xpos + S.mat3_vec(xmat, pi[:, 1:4])
    return jnp.sum(first, 0) / jnp.sum(pi[:, 0])


def com_position(robot, state):
    """(3,) world position of the centre of mass."""
    return _com(robot, S.stages(robot, state, velocity=False))


def _shift(robot, st, c):
    """(6, 6) ``X_GB = [[1, 0], [-skew(c - p_B), 1]]``: momentum about the base origin -> about ``c``."""
    o = st.xpos[robot.info.root_body]
    eye = jnp.eye(3, dtype=c.dtype)
    zero = jnp.zeros((3, 3), c.dtype)
    return jnp.block([[eye, zero], [-skew(c - o), eye]])


def _shift_rows(robot, st, c, X):
    """``X_GB @ X`` for (6, n) rows ``X = [X_lin; X_ang]``, element-wise:
    ``[X_lin; X_ang - (c - p_B) x X_lin]`` (column by column)."""
    r = c - st.xpos[robot.info.root_body]
    lin, ang = X[:3], X[3:6]
    x, y, z = lin[0:1], lin[1:2], lin[2:3]
    rx = jnp.concatenate([r[1] * z - r[2] * y, r[2] * x - r[0] * z, r[0] * y - r[1] * x], 0)
    return jnp.concatenate([lin, ang - rx], 0)


def _cmm(robot, st):
    robot.require_floating_base("the centroidal momentum matrix")
    c = _com(robot, st)
    return _shift_rows(robot, st, c, _mass_matrix(robot, st)[:6]), c


def centroidal_momentum_matrix(robot, state):
    """(6, nv) ``A_G``: ``[P; L_G] = A_G nu`` (linear momentum; angular momentum about the CoM)."""
    return _cmm(robot, S.stages(robot, state, velocity=False))[0]


def centroidal_momentum(robot, state):
    """(6,) ``[P; L_G]``."""
    return centroidal_momentum_matrix(robot, state) @ state.generalized_velocity()


def com_jacobian(robot, state):
    """(3, nv) ``J_com`` with ``cdot = J_com nu``."""
    robot.require_floating_base("com_jacobian")
    return centroidal_momentum_matrix(robot, state)[:3] / total_mass(robot)


def _centroidal_bias(robot, st):
    robot.require_floating_base("centroidal_bias")
    c = _com(robot, st)
    h = _rne(robot, st)
    g = S.gravity(robot, c.dtype)
    return _shift(robot, st, c) @ h[:6] + jnp.concatenate([total_mass(robot).astype(c.dtype) * g, jnp.zeros(3, c.dtype)])


def centroidal_bias(robot, state):
    """(6,) ``Adot_G nu``: rate of change of the centroidal momentum at ``nudot = 0``."""
    return _centroidal_bias(robot, S.stages(robot, state))
