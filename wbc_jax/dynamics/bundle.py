"""The quantities a whole-body controller needs at every step, from one pass of the stages."""

from __future__ import annotations

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.centroidal import _com, _shift
from wbc_jax.dynamics.frames import _frame_jacobian
from wbc_jax.dynamics.rigid_body import _mass_matrix, _rne


def whole_body_bundle(robot, state, frames=("l_sole", "r_sole")):
    """``dict(M, h, J: {frame: (6, nv)}, A_G)`` computed with shared kinematics."""
    st = S.stages(robot, state)
    M = _mass_matrix(robot, st)
    out = {"M": M, "h": _rne(robot, st), "J": {f: _frame_jacobian(robot, st, robot.frame_id(f)) for f in frames}}
    if robot.floating_base:
        out["A_G"] = _shift(robot, st, _com(robot, st)) @ M[:6]
    return out
