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
    # MJX's ``jac`` with the supporting-dof mask built once on the host instead of by a
    # scan over the tree at every call.
    pos, _, b = S.point_kinematics(robot, st, fid)
    cdof = st.d.cdof
    offset = pos - st.d.subtree_com[robot.info.root_body]
    mask = jnp.asarray(robot.info.dof_ancestors[b], cdof.dtype)
    jacp = (cdof[:, 3:] + jnp.cross(cdof[:, :3], offset)) * mask[:, None]
    jacr = cdof[:, :3] * mask[:, None]
    J = jnp.concatenate([jacp.T, jacr.T], 0)
    return S.to_mixed_cols(st.R_base, J) if robot.floating_base else J


def frame_jacobian(robot, state, frame: str):
    """(6, nv) ``J_F`` with ``[v_F; omega_F] = J_F nu``."""
    return _frame_jacobian(robot, S.stages(robot, state, velocity=False), robot.frame_id(frame))


def _frame_bias_acceleration(robot, st, fid: int):
    pos, _, b = S.point_kinematics(robot, st, fid)
    ref = st.d.subtree_com[robot.info.root_body]
    anc = jnp.asarray(robot.info.dof_ancestors[b], st.qvel.dtype)
    cacc = anc @ (st.d.cdof_dot * st.qvel[:, None])
    cvel = st.d.cvel[b]
    r = pos - ref
    w = cvel[:3]
    v_p = cvel[3:] + jnp.cross(w, r)
    a_p = cacc[3:] + jnp.cross(cacc[:3], r) + jnp.cross(w, v_p)
    return jnp.concatenate([a_p, cacc[:3]])


def frame_bias_acceleration(robot, state, frame: str):
    """(6,) ``Jdot_F nu``: the frame's classical acceleration ``[a_F; alpha_F]`` at ``nudot = 0``."""
    return _frame_bias_acceleration(robot, S.stages(robot, state), robot.frame_id(frame))
