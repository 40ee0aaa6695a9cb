"""The quantities a whole-body controller needs at every step, from one pass of the stages."""

from __future__ import annotations

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.centroidal import _com, _shift_rows
from wbc_jax.dynamics.frames import _frame_bias_acceleration, _frame_jacobian
from wbc_jax.dynamics.rigid_body import _mass_matrix, _rne


def whole_body_bundle(robot, state, frames=None):
    """``dict(M, h, J: {frame: (6, nv)}, A_G)`` computed with shared kinematics.

    ``frames``: the frames whose Jacobians are computed; default: the frames of the robot
    description's foot contacts (e.g. the soles), none for a robot without a description."""
    if frames is None:
        frames = tuple(c.frame for c in robot.contacts_of_kind("foot"))
    st = S.stages(robot, state)
    M = _mass_matrix(robot, st)
    out = {"M": M, "h": _rne(robot, st), "J": {f: _frame_jacobian(robot, st, robot.frame_id(f)) for f in frames}}
    if robot.floating_base:
        out["A_G"] = _shift_rows(robot, st, _com(robot, st), M[:6])
    return out


def controller_quantities(robot, state, frames):
    """Everything the whole-body controller reads from the model, from one pass of the stages:
    ``dict(M, h, com, momentum, A_G, J: {frame: (6, nv)}, Jdot_nu: {frame: (6,)},
    pose: {frame: (position (3,), rotation (3, 3))})``."""
    robot.require_floating_base("controller_quantities")
    st = S.stages(robot, state)
    M = _mass_matrix(robot, st)
    com = _com(robot, st)
    A = _shift_rows(robot, st, com, M[:6])
    out = {"M": M, "h": _rne(robot, st), "com": com, "A_G": A, "momentum": A @ state.generalized_velocity(),
           "J": {}, "Jdot_nu": {}, "pose": {}}
    for f in frames:
        fid = robot.frame_id(f)
        pos, rot, _ = S.point_kinematics(robot, st, fid)
        out["J"][f] = _frame_jacobian(robot, st, fid)
        out["Jdot_nu"][f] = _frame_bias_acceleration(robot, st, fid)
        out["pose"][f] = (pos, rot)
    return out
