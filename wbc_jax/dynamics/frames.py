"""Frame poses, Jacobians and bias accelerations (mixed: frame-origin linear velocity and
angular velocity, world axes; rows ``[linear; angular]``)."""

from __future__ import annotations

import jax.numpy as jnp
from wbc_jax.dynamics import _stages as S


def frame_pose(robot, state, frame: str):
    """(4, 4) homogeneous ``W_H_F`` of a frame."""
    st = S.stages(robot, state, velocity=False)
    pos, rot, _ = S.point_kinematics(robot, st, robot.frame_id(frame))
    top = jnp.concatenate([rot, pos[:, None]], 1)
    return jnp.concatenate([top, jnp.array([[0.0, 0.0, 0.0, 1.0]], pos.dtype)], 0)


def _frame_jacobian(robot, st, fid: int):
    """Rows ``[linear; angular]``: a frame on body ``b`` at ``p`` moves with
    ``omega = sum_k A[b, k] S_k^ang nu_k`` and ``v_p = sum_k A[b, k] (S_k^lin + S_k^ang x (p - ref)) nu_k``
    (``S`` is already in mixed coordinates; ``A[b]`` is the static mask of the supporting dofs)."""
    pos, _, b = S.point_kinematics(robot, st, fid)
    cdof = st.cdof
    mask = jnp.asarray(robot.info.dof_ancestors[b], cdof.dtype)[:, None]
    jacp = (cdof[:, 3:] + S.cross(cdof[:, :3], pos - st.ref)) * mask
    jacr = cdof[:, :3] * mask
    return jnp.concatenate([jacp, jacr], 1).T


def frame_jacobian(robot, state, frame: str):
    """(6, nv) ``J_F`` with ``[v_F; omega_F] = J_F nu``."""
    return _frame_jacobian(robot, S.stages(robot, state, velocity=False), robot.frame_id(frame))


def _frame_bias_acceleration(robot, st, fid: int):
    """Classical acceleration of the frame origin at ``nudot = 0``: with the body's spatial bias
    acceleration ``[alpha; a_C] = A[b] (Sdot * nu)`` and velocity ``[omega; v_C]`` in ``C``,
    ``a_p = a_C + alpha x r + omega x v_p`` with ``r = p - ref``, ``v_p = v_C + omega x r``."""
    pos, _, b = S.point_kinematics(robot, st, fid)
    anc = jnp.asarray(robot.info.dof_ancestors[b], st.dtype)
    cacc = jnp.sum(anc[:, None] * (st.cdof_dot * st.nu[:, None]), 0)
    cvel = st.cvel[b]
    r = pos - st.ref
    w = cvel[:3]
    v_p = cvel[3:] + S.cross(w, r)
    a_p = cacc[3:] + S.cross(cacc[:3], r) + S.cross(w, v_p)
    return jnp.concatenate([a_p, cacc[:3]])


def frame_bias_acceleration(robot, state, frame: str):
    """(6,) ``Jdot_F nu``: the frame's classical acceleration ``[a_F; alpha_F]`` at ``nudot = 0``."""
    return _frame_bias_acceleration(robot, S.stages(robot, state), robot.frame_id(frame))
