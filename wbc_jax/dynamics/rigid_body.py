"""Mass matrix, bias forces, inverse and forward dynamics (mixed representation).

``M(q) nudot + h(q, nu) = [0; tau] + sum_F J_F^T w_F`` (paper eq. 7) with ``h = C nu + g``.
Dense formulations over the stages of :mod:`wbc_jax.dynamics._stages` (motion subspaces
``S`` (nv, 6), body inertias ``I_b`` and velocities ``V_b`` in the frame ``C`` at the base
origin, the static ancestor matrix ``A`` (nbody, nv)):

* Mass matrix (composite rigid bodies): the composite inertia seen by dof ``k`` is
  ``Ic_k = sum_b A[b, k] I_b`` (one product with ``A^T``), ``F_k = Ic_k S_k``, and
  ``M[i, j] = F_i . S_j`` when dof ``j`` supports dof ``i``'s body (``j <= i``), mirrored to
  the upper triangle; one element-wise expression over the (nv, nv) output.
* Bias forces / inverse dynamics (Newton-Euler without a tree scan): body accelerations
  ``a = A (Sdot * nu + S * nudot) - [0; g]``, body forces
  ``f_b = I_b a_b + V_b x* (I_b V_b)``, and ``tau_k = S_k . sum_b A[b, k] f_b`` (the
  sub-tree sum and the projection in one product with ``A^T``).

Joint damping, friction loss and armature are excluded (they are plant properties).
"""

from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp

from wbc_jax.dynamics import _stages as S
from wbc_jax.errors import ShapeError


def _pair_dot(X, Y):
    """(n, n) ``X[i] . Y[j]`` for (n, 6) rows, as element-wise products (fusible)."""
    return sum(X[:, None, c] * Y[None, :, c] for c in range(X.shape[-1]))


def _mass_matrix(robot, st: S.Stages):
    """(nv, nv) mixed mass matrix by composite rigid bodies (see the module docstring)."""
    info = robot.info
    dtype = st.dtype
    crb = S.tree_matmul(info.dof_ancestors.T, st.cinert)  # (nv, 10) composite inertia of each dof's sub-tree
    F = S.inert_mul(crb, st.cdof)  # (nv, 6)
    dof_body = info.mj_model.dof_bodyid
    low = np.tril(info.dof_ancestors[dof_body])  # low[i, j] = 1: dof j supports body(i), j <= i
    half = low - 0.5 * np.eye(len(low))  # the diagonal comes from both halves
    return jnp.asarray(half, dtype) * _pair_dot(F, st.cdof) + jnp.asarray(half.T, dtype) * _pair_dot(st.cdof, F)


def _body_forces(robot, st: S.Stages, qacc=None):
    """(nbody, 6) net body forces ``I a + V x* I V`` in ``C``, gravity as a base acceleration."""
    dtype = st.dtype
    g = S.gravity(robot, dtype)
    cacc = S.bias_accelerations(robot, st, qacc) + jnp.concatenate([jnp.zeros(3, dtype), -g])
    return S.inert_mul(st.cinert, cacc) + S.force_cross(st.cvel, S.inert_mul(st.cinert, st.cvel))


def _rne(robot, st: S.Stages, qacc=None):
    """(nv,) ``h`` (``qacc=None``) or ``M qacc + h`` for the mixed ``qacc``."""
    f = _body_forces(robot, st, qacc)
    return jnp.sum(st.cdof * S.tree_matmul(robot.info.dof_ancestors.T, f), -1)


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
    """The mixed ``nudot`` (nv,), checked and cast (the stages are in mixed coordinates)."""
    return _check_vec(accelerations, robot.nv, "accelerations").astype(st.dtype)


def external_generalized_forces(robot, state, external_wrenches, st=None):
    """(nv,) ``sum_F J_F^T w_F`` for ``{frame: [force; torque]}`` at the frame origins, world axes."""
    from wbc_jax.dynamics.frames import _frame_jacobian

    st = st or S.stages(robot, state, velocity=False)
    total = jnp.zeros((robot.nv,), st.dtype)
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
    tau = _check_vec(joint_torques, robot.n_joints, "joint_torques").astype(st.dtype)
    M = _mass_matrix(robot, st)
    rhs = -_rne(robot, st)
    rhs = rhs.at[robot.nv - robot.n_joints:].add(tau)
    if external_wrenches:
        rhs = rhs + external_generalized_forces(robot, state, external_wrenches, st)
    c = jax.scipy.linalg.cho_factor(M, lower=True)
    return jax.scipy.linalg.cho_solve(c, rhs)
