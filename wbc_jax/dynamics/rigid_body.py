"""Mass matrix, bias forces, inverse and forward dynamics (mixed representation).

``M(q) nudot + h(q, nu) = [0; tau] + sum_F J_F^T w_F`` (paper eq. 7) with ``h = C nu + g``.
Built on MJX's ``crb`` and ``rne`` (see :mod:`wbc_jax.dynamics._stages`); joint damping,
friction loss and armature are excluded (they are plant properties).
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp
from mujoco import mjx

from wbc_jax.dynamics import _stages as S
from wbc_jax.errors import ShapeError


def _mass_matrix(robot, st: S.Stages):
    """Composite-rigid-body mass matrix from MJX's ``cinert``/``cdof``.

    Same algorithm as MJX's ``crb`` + ``make_m``, with the composite inertias summed by a
    static descendant matrix instead of a reverse tree scan (whose scatter-add trips an XLA
    GPU layout check under ``vmap`` in jax 0.11), and without armature.
    """
    info = robot.info
    dtype = st.qvel.dtype
    crb = jnp.asarray(info.descendants, dtype) @ st.d._impl.cinert  # (nbody, 10)
    dof_body = info.mj_model.dof_bodyid
    cdof = st.d.cdof
    F = jax.vmap(S.inert_mul)(crb[dof_body], cdof)  # (nv, 6)
    Mc = F @ cdof.T  # Mc[i, j] = cdof_j^T I_c(b(i)) cdof_i
    lower = jnp.asarray(np.tril(info.dof_ancestors[dof_body]), dtype)  # j supports body(i), j <= i
    L = Mc * lower
    M = L + L.T - jnp.diag(jnp.diag(L))
    if robot.floating_base:
        M = S.to_mixed_cols(st.R_base, S.to_mixed_rows(st.R_base, M))
    return M


def _rne(robot, st: S.Stages, qacc=None):
    m = robot.mjx_model
    d = st.d
    if qacc is not None:
        d = d.replace(qacc=qacc)
    tau = mjx.rne(m, d, flg_acc=qacc is not None).qfrc_bias
    return S.to_mixed_rows(st.R_base, tau) if robot.floating_base else tau


def mass_matrix(robot, state):
    """(nv, nv) joint-space inertia matrix M(q), symmetric positive definite."""
    return _mass_matrix(robot, S.stages(robot, state, velocity=False))


def bias_forces(robot, state):
    """(nv,) h(q, nu) = C(q, nu) nu + g(q) of eq. 7."""
    return _rne(robot, S.stages(robot, state))


def generalized_gravity(robot, state):
    """(nv,) g(q): the generalized force that holds the robot still against gravity."""
    z = jnp.zeros_like
    still = state.replace(base_velocity=z(state.base_velocity), joint_velocities=z(state.joint_velocities))
    return _rne(robot, S.stages(robot, still))


def _check_vec(x, n, what):
    x = jnp.asarray(x)
    if x.shape != (n,):
        raise ShapeError(f"{what} must have shape ({n},), got {x.shape}")
    return x


def _qacc(robot, st, accelerations):
    a = _check_vec(accelerations, robot.nv, "accelerations")
    if robot.floating_base:
        a = a.at[3:6].set(st.R_base.T @ a[3:6])
    return a.astype(st.qvel.dtype)


def external_generalized_forces(robot, state, external_wrenches, st=None):
    """(nv,) ``sum_F J_F^T w_F`` for ``{frame: [force; torque]}`` at the frame origins, world axes."""
    from wbc_jax.dynamics.frames import _frame_jacobian

    st = st or S.stages(robot, state, velocity=False)
    total = jnp.zeros((robot.nv,), st.qvel.dtype)
    for name, w in (external_wrenches or {}).items():
        fid = robot.frame_id(name)
        w = jnp.asarray(w)
        if w.shape != (6,):
            raise ShapeError(f"external wrench at {name!r} must have shape (6,) [force; torque], got {w.shape}")
        total = total + _frame_jacobian(robot, st, fid).T @ w
    return total


def inverse_dynamics(robot, state, accelerations, external_wrenches=None):
    """(nv,) generalized forces ``M nudot + h - sum_F J_F^T w_F``.

    With a floating base, the first six entries are the wrench the base would need (zero
    when ``accelerations`` are consistent with the external wrenches).
    """
    st = S.stages(robot, state)
    tau = _rne(robot, st, _qacc(robot, st, accelerations))
    if external_wrenches:
        tau = tau - external_generalized_forces(robot, state, external_wrenches, st)
    return tau


def forward_dynamics(robot, state, joint_torques, external_wrenches=None):
    """(nv,) ``nudot = M^-1 ([0; tau] - h + sum_F J_F^T w_F)`` (Cholesky solve)."""
    st = S.stages(robot, state)
    tau = _check_vec(joint_torques, robot.n_joints, "joint_torques").astype(st.qvel.dtype)
    M = _mass_matrix(robot, st)
    rhs = -_rne(robot, st)
    rhs = rhs.at[robot.nv - robot.n_joints:].add(tau)
    if external_wrenches:
        rhs = rhs + external_generalized_forces(robot, state, external_wrenches, st)
    c = jax.scipy.linalg.cho_factor(M, lower=True)
    return jax.scipy.linalg.cho_solve(c, rhs)
