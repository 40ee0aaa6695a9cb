"""Inertial regressor: ``inverse_dynamics(robot, state, nudot) == Y @ pi.ravel()``.

Each body's Newton-Euler wrench ``f_i = I_i a_i + v_i x* I_i v_i`` (in the frame ``C`` of
:mod:`wbc_jax.dynamics._stages`, gravity as a base acceleration) is linear in its parameters; its 6x10 block is
obtained exactly with ``jax.jacfwd`` of that single-body expression, then projected on the
motion subspaces of the joints that support the body. Rows are generalized forces in the
mixed representation; columns are grouped by body in ``robot.body_names`` order, each group
``[m, m c, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.rigid_body import _qacc


def regressor(robot, state, accelerations):
    """(nv, 10 * n_bodies) ``Y`` such that ``Y @ robot.inertial_params.ravel()`` is inverse dynamics."""
    st = S.stages(robot, state)
    qacc = _qacc(robot, st, accelerations)
    dtype = st.dtype
    cacc = S.bias_accelerations(robot, st, qacc) + jnp.concatenate([jnp.zeros(3, dtype), -S.gravity(robot, dtype)])

    def wrench(p, xpos, xmat, a, v):
        c = S.cinert_body(p, xpos, xmat, st.ref)
        return S.inert_mul(c, a) + S.force_cross(v, S.inert_mul(c, v))

    p0 = jnp.zeros((10,), dtype)
    A = jax.vmap(jax.jacfwd(wrench), in_axes=(None, 0, 0, 0, 0))(p0, st.xpos[1:], st.xmat[1:], cacc[1:], st.cvel[1:])
    anc = jnp.asarray(robot.info.dof_ancestors[1:], dtype)  # (nb, nv)
    return jnp.einsum("ik,kc,icp->kip", anc, st.cdof, A).reshape(robot.nv, -1)
