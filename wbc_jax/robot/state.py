"""``RobotState``: base pose, joint positions and the mixed-representation velocity."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.errors import ShapeError, StateError
from wbc_jax.spatial.rotation import quat_normalize, quat_to_matrix


@dataclasses.dataclass(frozen=True)
class RobotState:
    """State of a floating-base robot (all arrays; batch with leading axes under ``vmap``).

    Attributes:
      base_position: (3,) world position of the base-frame origin.
      base_quaternion: (4,) base orientation, wxyz. It need not be exactly unit: every
        function uses its normalization; a zero or non-finite quaternion is refused by
        :meth:`validate` (eagerly) and, inside ``jit``, treated as the identity with
        :func:`state_is_valid` reporting ``False``.
      joint_positions: (n,) in ``robot.joint_names`` order.
      base_velocity: (6,) mixed ``[v_B; omega_B]``, both in world axes.
      joint_velocities: (n,).
    """

    base_position: jax.Array
    base_quaternion: jax.Array
    joint_positions: jax.Array
    base_velocity: jax.Array
    joint_velocities: jax.Array

    # --- construction ---------------------------------------------------------------
    @staticmethod
    def zero(robot, dtype=None) -> "RobotState":
        """Zero joint angles and velocities, the model's initial base pose."""
        m = robot.mj_model
        dtype = dtype or robot.inertial_params.dtype
        n = robot.n_joints
        if robot.floating_base:
            bp, bq = m.qpos0[:3], m.qpos0[3:7]
        else:
            bp, bq = np.zeros(3), np.array([1.0, 0, 0, 0])
        return RobotState(jnp.asarray(bp, dtype), jnp.asarray(bq, dtype), jnp.zeros(n, dtype),
                          jnp.zeros(6, dtype), jnp.zeros(n, dtype))

    @staticmethod
    def from_mujoco(robot, qpos, qvel) -> "RobotState":
        """From MuJoCo ``qpos`` (nq,) and ``qvel`` (nv,) of ``robot.mj_model``."""
        qpos, qvel = jnp.asarray(qpos), jnp.asarray(qvel)
        m = robot.mj_model
        if qpos.shape[-1:] != (m.nq,) or qvel.shape[-1:] != (m.nv,):
            raise ShapeError(f"qpos/qvel must have last dimensions ({m.nq},)/({m.nv},); got {qpos.shape}, {qvel.shape}")
        if not robot.floating_base:
            z3 = jnp.zeros(qpos.shape[:-1] + (3,), qpos.dtype)
            return RobotState(z3, jnp.broadcast_to(jnp.array([1.0, 0, 0, 0], qpos.dtype), z3.shape[:-1] + (4,)),
                              qpos, jnp.zeros(qvel.shape[:-1] + (6,), qvel.dtype), qvel)
        R = quat_to_matrix(quat_normalize(qpos[..., 3:7]))
        omega = jnp.einsum("...ij,...j->...i", R, qvel[..., 3:6])
        return RobotState(qpos[..., :3], qpos[..., 3:7], qpos[..., 7:],
                          jnp.concatenate([qvel[..., :3], omega], -1), qvel[..., 6:])

    # --- conversions ----------------------------------------------------------------
    @property
    def base_rotation(self) -> jax.Array:
        """(3, 3) ``W_R_B`` from the normalized quaternion."""
        return quat_to_matrix(quat_normalize(self.base_quaternion))

    def base_velocity_body(self) -> jax.Array:
        """(6,) body representation ``[B_v_B; B_omega_B]`` (base-origin velocity in base axes)."""
        Rt = jnp.swapaxes(self.base_rotation, -1, -2)
        v, w = self.base_velocity[..., :3], self.base_velocity[..., 3:]
        return jnp.concatenate([jnp.einsum("...ij,...j->...i", Rt, v), jnp.einsum("...ij,...j->...i", Rt, w)], -1)

    def generalized_velocity(self) -> jax.Array:
        """(6 + n,) ``nu = [v_B; omega_B; qdot]`` (mixed)."""
        return jnp.concatenate([self.base_velocity, self.joint_velocities], -1)

    def to_mujoco(self, robot=None):
        """``(qpos, qvel)`` of ``robot.mj_model``: quaternion normalized, angular base
        velocity in base axes (``qvel[3:6] = R^T omega``). Fixed base: joints only."""
        if robot is not None and not robot.floating_base:
            return self.joint_positions, self.joint_velocities
        q = quat_normalize(self.base_quaternion)
        wb = self.base_velocity_body()[..., 3:]
        qpos = jnp.concatenate([self.base_position, q, self.joint_positions], -1)
        qvel = jnp.concatenate([self.base_velocity[..., :3], wb, self.joint_velocities], -1)
        return qpos, qvel

    def replace(self, **kw) -> "RobotState":
        return dataclasses.replace(self, **kw)

    # --- validation -----------------------------------------------------------------
    def validate(self, robot) -> "RobotState":
        """Check shapes against ``robot`` (works under ``jit``: shapes are static) and,
        when the values are concrete, refuse a zero or non-finite quaternion."""
        check_state_shapes(robot, self)
        try:
            q = np.asarray(self.base_quaternion)
        except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
            return self  # traced: see state_is_valid for the in-jit flag
        n = np.linalg.norm(q, axis=-1)
        if not np.all(np.isfinite(n)) or np.any(n < 1e-6):
            raise StateError(f"base_quaternion must be a non-zero finite wxyz quaternion, got {q}")
        return self


jax.tree_util.register_dataclass(
    RobotState,
    data_fields=["base_position", "base_quaternion", "joint_positions", "base_velocity", "joint_velocities"],
    meta_fields=[],
)


def check_state_shapes(robot, state):
    if not isinstance(state, RobotState):
        raise ShapeError(f"expected a wbc_jax.RobotState, got {type(state).__name__}")
    n = robot.n_joints
    want = {"base_position": 3, "base_quaternion": 4, "joint_positions": n, "base_velocity": 6, "joint_velocities": n}
    for field, size in want.items():
        x = getattr(state, field)
        shape = jnp.shape(x)
        if len(shape) != 1 or shape[0] != size:
            raise ShapeError(f"RobotState.{field} must have shape ({size},) for robot {robot.name!r} "
                             f"(batch with jax.vmap), got {shape}")
        if not jnp.issubdtype(jnp.result_type(x), jnp.floating):
            raise ShapeError(f"RobotState.{field} must be floating point, got {jnp.result_type(x)}")


def state_is_valid(state) -> jax.Array:
    """Boolean (traceable): finite entries and a non-degenerate quaternion."""
    leaves = jax.tree_util.tree_leaves(state)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    return finite & (jnp.sum(state.base_quaternion ** 2) > 1e-12)
