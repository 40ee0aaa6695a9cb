"""Internal wrenches and joint torques (paper §3.2.2), and the F/T sensor model.

With the contact wrenches known (estimated), the wrench that the parent exerts on body ``b``
through its joint follows from Newton-Euler on the part of ``b``'s sub-tree at and below
``b`` (``D_b``)::

    w_parent->b = sum_{i in D_b} (I_i a_i + v_i x* I_i v_i) - sum_{contacts on D_b} w_c
                  + sum_{F/T sensors leaving D_b} w_s(parent->child)

so every joint torque uses the nearest F/T measurement downstream instead of the model of
the links beyond it (the sensors are "relocated" to every joint). Projecting on the joint
axis gives the torque. The F/T *model* runs the same sums over the whole tree below a
sensor, with known external wrenches, to predict its reading.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.rigid_body import _qacc
from wbc_jax.errors import ShapeError
from wbc_jax.estimation.external import (body_wrenches, estimate_external_wrenches, ft_parent_on_child_world,
                                         resolve_contacts, shift)
from wbc_jax.estimation.measurements import check_ft_measurements
from wbc_jax.estimation.subtrees import subtree_partition


def _contact_wrenches_at_ref(robot, st, contacts, wrenches, ref):
    res = resolve_contacts(robot, contacts)
    dtype = st.dtype
    out = []
    for rc, w in zip(res, wrenches):
        p = st.xpos[rc.body] + st.xmat[rc.body] @ jnp.asarray(rc.pos, dtype)
        out.append(shift(w.astype(dtype), p, ref))
    return res, (jnp.stack(out) if out else jnp.zeros((0, 6), dtype))


def _check_wrenches(contacts, wrenches):
    wrenches = jnp.asarray(wrenches)
    if wrenches.shape != (len(contacts), 6):
        raise ShapeError(f"contact wrenches must have shape ({len(contacts)}, 6), got {wrenches.shape}")
    return wrenches


def internal_wrenches(robot, state, accelerations, ft_measurements, contacts, contact_wrenches):
    """(nbody - 1, 6) wrench the parent exerts on each body (rows in ``robot.body_names``
    order), ``[force; torque about the body origin]``, world axes: "virtual F/T sensors" at
    every joint, using the measured F/T wrenches to cut the tree (see the module docstring).

    For the child body of an F/T sensor this reproduces the (parent-on-child) measurement.
    """
    part = subtree_partition(robot)
    ft = check_ft_measurements(robot, ft_measurements)
    contact_wrenches = _check_wrenches(contacts, contact_wrenches)
    st = S.stages(robot, state)
    ref = st.ref
    fb = body_wrenches(robot, st, _qacc(robot, st, accelerations))
    res, wc = _contact_wrenches_at_ref(robot, st, contacts, contact_wrenches, ref)
    w_ft = ft_parent_on_child_world(robot, st, ft.astype(fb.dtype), ref)
    nb = robot.mj_model.nbody
    same = part.body_subtree[:, None] == part.body_subtree[None, :]
    Dm = part.descendants * same  # D_b: below b, same sub-tree
    C = np.array([[Dm[b, rc.body] for rc in res] for b in range(nb)]).reshape(nb, len(res))
    F = np.array([[Dm[b, pb] for pb in part.ft_parent_body] for b in range(nb)]).reshape(nb, len(part.ft_parent_body))
    W = jnp.asarray(Dm, fb.dtype) @ fb - jnp.asarray(C, fb.dtype) @ wc + jnp.asarray(F, fb.dtype) @ w_ft
    # bodies that are F/T children: the sensor itself
    return shift(W[1:], ref, st.xpos[1:])


def _project(robot, st, W_body_origin):
    """Joint torques (n,) from parent-on-body wrenches about body origins (nbody - 1, 6)."""
    ref = st.ref
    W = shift(W_body_origin, st.xpos[1:], ref)
    m = robot.mj_model
    dof_body = np.asarray(m.dof_bodyid)
    start = 6 if robot.floating_base else 0
    rows = W[dof_body[start:] - 1]  # (n, 6)
    cdof = st.cdof[start:]
    return jnp.sum(cdof[:, :3] * rows[:, 3:], -1) + jnp.sum(cdof[:, 3:] * rows[:, :3], -1)


def estimate_joint_torques(robot, state, accelerations, ft_measurements, contacts, weights=None):
    """(n,) joint torques in ``robot.joint_names`` order: contact wrenches estimated by
    :func:`estimate_external_wrenches`, then Newton-Euler through each sub-tree.

    This is the *total* torque transmitted by each joint (motor torque plus joint friction and
    damping), the quantity a torque controller regulates.
    """
    est = estimate_external_wrenches(robot, state, accelerations, ft_measurements, contacts, weights)
    W = internal_wrenches(robot, state, accelerations, ft_measurements, contacts, est.wrenches)
    return _project(robot, S.stages(robot, state), W)


def predict_ft(robot, state, accelerations, contacts=(), contact_wrenches=None, offsets=None, noise_std=None,
               key=None):
    """(n_ft, 6) F/T readings the model predicts (URDF convention, sensor frames).

    Args:
      contacts, contact_wrenches: known external wrenches, (n_contacts, 6) ``[force; torque]``
        at each contact point, world axes.
      offsets: (n_ft, 6) additive sensor offsets (bias).
      noise_std: scalar or (6,) or (n_ft, 6) standard deviation of additive Gaussian noise
        (needs ``key``).
    """
    part = subtree_partition(robot)
    contacts = tuple(contacts)
    cw = jnp.zeros((0, 6)) if contact_wrenches is None else _check_wrenches(contacts, contact_wrenches)
    st = S.stages(robot, state)
    dtype = st.dtype
    ref = st.ref
    fb = body_wrenches(robot, st, _qacc(robot, st, accelerations))
    res, wc = _contact_wrenches_at_ref(robot, st, contacts, cw, ref)
    rows = []
    for k, s in enumerate(robot.ft_sensors):
        c = int(part.ft_child_body[k])
        D = part.descendants[c]
        inside = jnp.asarray([D[rc.body] for rc in res], dtype)
        w = jnp.asarray(D, dtype) @ fb - (inside @ wc if len(res) else 0.0)  # parent on child, about ref
        pos, rot, _ = S.point_kinematics(robot, st, robot.frame_id(s.frame))
        w = shift(w, ref, pos)
        rows.append(s.sign * jnp.concatenate([rot.T @ w[:3], rot.T @ w[3:]]))
    out = jnp.stack(rows)
    if offsets is not None:
        offsets = jnp.asarray(offsets, dtype)
        if offsets.shape != out.shape:
            raise ShapeError(f"offsets must have shape {out.shape}, got {offsets.shape}")
        out = out + offsets
    if noise_std is not None:
        if key is None:
            raise ValueError("noise_std needs a PRNG key")
        out = out + jnp.broadcast_to(jnp.asarray(noise_std, dtype), out.shape) * jax.random.normal(key, out.shape, dtype)
    return out
