"""Shared evaluation of MJX's smooth stages for one robot state.

MJX computes kinematics (``kinematics``), the motion subspaces in the frame centred at the
root subtree CoM (``com_pos`` -> ``cdof``), velocities (``com_vel`` -> ``cvel``,
``cdof_dot``), the composite-rigid-body mass matrix (``crb``) and Newton-Euler bias forces
(``rne``). We replace MJX's ``cinert`` (body inertias mapped to that frame) by the same
quantity computed from ``robot.inertial_params``, which is linear in them: gradients with
respect to the inertial parameters then flow through ``crb`` and ``rne`` without the
eigen-decomposition MuJoCo's principal-axes storage would need.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from wbc_jax.robot.state import check_state_shapes
from wbc_jax.spatial.rotation import skew


def cinert_body(p, xpos, xmat, ref):
    """MJX ``cinert`` row (10,) of one body with parameters ``p`` (10,), linear in ``p``.

    ``cinert = [I_ref (xx, yy, zz, xy, xz, yz); m (c - ref); m]``, world axes, about ``ref``;
    ``xpos``/``xmat`` are the body origin and axes in the world.
    """
    m, h = p[0], p[1:4]
    Io = jnp.array([[p[4], p[5], p[6]], [p[5], p[7], p[8]], [p[6], p[8], p[9]]])
    hw = xmat @ h
    Iw = xmat @ Io @ xmat.T
    d = xpos - ref
    Sd, Sh = skew(d), skew(hw)
    Ip = Iw + Sh.T @ Sd + Sd.T @ Sh + m * (Sd.T @ Sd)
    return jnp.concatenate([
        jnp.stack([Ip[0, 0], Ip[1, 1], Ip[2, 2], Ip[0, 1], Ip[0, 2], Ip[1, 2]]), hw + m * d, m[None]])


def cinert_from_params(pi, xpos, xmat, ref):
    """MJX ``cinert`` (nbody, 10) from parameters ``pi`` (nbody - 1, 10); world row zero."""
    rows = jax.vmap(cinert_body, in_axes=(0, 0, 0, None))(pi, xpos[1:], xmat[1:], ref)
    return jnp.concatenate([jnp.zeros((1, 10), rows.dtype), rows], 0)


def inert_mul(c, v):
    """Spatial inertia (MJX ``cinert`` layout) times motion ``[angular; linear]`` -> force."""
    inr = jnp.array([[c[0], c[3], c[4]], [c[3], c[1], c[5]], [c[4], c[5], c[2]]])
    pos, mass = c[6:9], c[9]
    return jnp.concatenate([inr @ v[:3] + jnp.cross(pos, v[3:]), mass * v[3:] - jnp.cross(pos, v[:3])])


def force_cross(v, f):
    """Spatial force cross product ``v x* f`` for ``[angular; linear]`` vectors."""
    w, vl = v[:3], v[3:]
    return jnp.concatenate([jnp.cross(w, f[:3]) + jnp.cross(vl, f[3:]), jnp.cross(w, f[3:])])


@dataclasses.dataclass(frozen=True)
class Stages:
    d: object  # mjx.Data after kinematics, com_pos, com_vel, with our cinert
    R_base: jax.Array  # (3, 3) base rotation (identity for a fixed base)
    qvel: jax.Array  # MuJoCo qvel


def position_stages(robot, state):
    """MJX data after ``kinematics`` and ``com_pos``, with ``cinert`` from ``inertial_params``."""
    check_state_shapes(robot, state)
    m = robot.mjx_model
    qpos, qvel = state.to_mujoco(robot)
    dtype = jnp.result_type(qpos, robot.inertial_params)
    d = mjx.make_data(m).replace(qpos=qpos.astype(dtype), qvel=qvel.astype(dtype))
    d = mjx.kinematics(m, d)
    d = mjx.com_pos(m, d)
    ref = d.subtree_com[robot.info.root_body]
    d = d.tree_replace({"_impl.cinert": cinert_from_params(robot.inertial_params.astype(dtype), d.xpos, d.xmat, ref)})
    return d, qvel.astype(dtype)


def stages(robot, state, velocity: bool = True) -> Stages:
    d, qvel = position_stages(robot, state)
    if velocity:
        d = mjx.com_vel(robot.mjx_model, d)
    R = d.xmat[robot.info.root_body] if robot.floating_base else jnp.eye(3, dtype=d.xmat.dtype)
    return Stages(d, R, qvel)


def to_mixed_rows(R, x):
    """Generalized-force rows (nv, ...): MuJoCo -> mixed (angular base rows rotated by R)."""
    return x.at[3:6].set(jnp.tensordot(R, x[3:6], axes=1))


def to_mixed_cols(R, J):
    """Matrix columns over MuJoCo qvel -> over mixed nu: ``J[:, 3:6] @ R^T``."""
    return J.at[:, 3:6].set(J[:, 3:6] @ R.T)


def bias_accelerations(robot, st: Stages, qacc=None):
    """Spatial accelerations ``[alpha; a]`` (nbody, 6) of every body in MJX's ``c`` frame,
    without gravity; ``qacc=None`` gives the velocity-product (bias) part only."""
    contrib = st.d.cdof_dot * st.qvel[:, None]
    if qacc is not None:
        contrib = contrib + st.d.cdof * qacc[:, None]
    anc = jnp.asarray(robot.info.dof_ancestors, contrib.dtype)
    return anc @ contrib


def motion_cross(v, u):
    """Spatial motion cross product ``v x u`` for ``[angular; linear]`` vectors (..., 6)."""
    w, vl = v[..., :3], v[..., 3:]
    uw, ul = u[..., :3], u[..., 3:]
    return jnp.concatenate([jnp.cross(w, uw), jnp.cross(w, ul) + jnp.cross(vl, uw)], -1)


def point_kinematics(robot, st: Stages, frame_id: int):
    """World position (3,), rotation (3, 3) and body id of a frame."""
    info = robot.info
    b = int(info.frame_body[frame_id])
    R_b, p_b = st.d.xmat[b], st.d.xpos[b]
    dtype = p_b.dtype
    pos = p_b + R_b @ jnp.asarray(info.frame_pos[frame_id], dtype)
    rot = R_b @ jnp.asarray(info.frame_rot[frame_id], dtype)
    return pos, rot, b
