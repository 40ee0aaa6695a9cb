"""``Robot``: an MJX model plus the static metadata every algorithm needs.

Conventions (the one place they are written down):

* Generalized velocity ``nu = [v_B (3); omega_B (3); qdot (n)]`` in the **mixed**
  representation: ``v_B`` is the linear velocity of the base-frame origin and ``omega_B`` the
  base angular velocity, both in world axes (iDynTree's ``MIXED``). Generalized forces are
  its dual: ``[force at the base origin (3); torque about the base origin (3); joint torques]``,
  world axes. A fixed-base robot has no base block.
* MuJoCo's free joint differs only in the angular part: ``qvel[3:6] = R_B^T omega_B`` (body
  axes). :meth:`wbc_jax.RobotState.to_mujoco` / ``from_mujoco`` convert; since
  ``d/dt(R^T) omega = 0`` the conversion adds no acceleration term
  (``qacc[3:6] = R_B^T omegadot_B``).
* Joint coordinates are ordered as ``robot.joint_names`` (MuJoCo's joint order of the model).
* Frame quantities: ``[linear; angular]``, the linear part at the frame origin, world axes.
* Wrenches ``[force; torque]``; an external wrench "at frame F" acts at F's origin, world axes.
* Inertial parameters: one 10-vector per body
  ``[m, m c_x, m c_y, m c_z, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]``, CoM ``c`` and inertia
  about the **body origin**, body axes. The dynamics functions read them from
  ``robot.inertial_params`` (a traced array), not from the MJX model, so
  ``jax.grad`` with respect to them works, including for bodies with equal principal moments.
* Rigid-body quantities (mass matrix, bias forces, inverse dynamics) exclude joint damping,
  friction loss and armature: those are plant/actuation properties, kept in ``robot.mj_model``
  for simulation (and modelled by :mod:`wbc_jax` actuation code).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax.errors import NoFloatingBaseError, UnknownNameError


@dataclasses.dataclass(frozen=True)
class FTSensor:
    """A six-axis force/torque sensor between two bodies.

    ``reading = sign * [mujoco force; mujoco torque]`` gives the wrench with the URDF's
    ``measure_direction`` (``child_to_parent``: exerted by the child side on the parent
    side), expressed at the sensor frame ``frame`` (origin and axes). MuJoCo reports the
    wrench exerted by the parent side on the child side, hence ``sign = -1`` for
    ``child_to_parent``.
    """

    name: str
    frame: str  # site name of the normalized sensor frame
    parent_body: str
    child_body: str
    joint: str
    urdf_frame: str  # "sensor" | "child" | "parent", as written in the URDF
    measure_direction: str
    force_adr: int  # address of the 3 force values in mjData.sensordata
    torque_adr: int

    @property
    def sign(self) -> float:
        return -1.0 if self.measure_direction == "child_to_parent" else 1.0


@dataclasses.dataclass(frozen=True, eq=False)
class RobotInfo:
    """Static (hashable by identity) metadata of a robot. Not traced."""

    name: str
    source: str
    mj_model: Any
    floating_base: bool
    joint_names: tuple
    body_names: tuple  # bodies 1..nbody-1 (the rows of inertial_params)
    frame_names: tuple
    frame_body: np.ndarray  # (nframes,) MuJoCo body id of each frame
    frame_pos: np.ndarray  # (nframes, 3) frame origin in its body
    frame_rot: np.ndarray  # (nframes, 3, 3) frame axes in its body
    ft_sensors: tuple
    dof_ancestors: np.ndarray  # (nbody, nv) 1 where dof k moves body i
    root_body: int
    descendants: np.ndarray = None  # (nbody, nbody) D[b, i] = 1 if body i is b or below b
    mjx_treedef: Any = None  # tree structure of the MJX model (its static part)

    def frame_id(self, name: str) -> int:
        try:
            return self._frame_index[name]
        except KeyError:
            raise UnknownNameError("frame", name, self.frame_names) from None

    def __post_init__(self):
        object.__setattr__(self, "_frame_index", {n: i for i, n in enumerate(self.frame_names)})


@dataclasses.dataclass(frozen=True)
class Robot:
    """A robot: the MJX model's arrays and ``inertial_params`` are traced; ``info`` is static.

    The MJX model is stored flattened (``mjx_leaves`` + ``info.mjx_treedef``): flattening an
    ``mjx.Model`` hashes its NumPy metadata (~0.4 ms on a CPU), which would otherwise be paid
    at every call of a jitted function taking the robot as an argument.
    """

    mjx_leaves: tuple
    inertial_params: jax.Array  # (n_bodies, 10)
    info: RobotInfo

    @staticmethod
    def create(mjx_model, inertial_params, info: RobotInfo) -> "Robot":
        leaves, treedef = jax.tree_util.tree_flatten(mjx_model)
        return Robot(tuple(leaves), inertial_params, dataclasses.replace(info, mjx_treedef=treedef))

    @property
    def mjx_model(self):
        """The ``mjx.Model`` (rebuilt from its leaves; cheap, and free under ``jit``)."""
        return jax.tree_util.tree_unflatten(self.info.mjx_treedef, self.mjx_leaves)

    # --- metadata -------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.info.name

    @property
    def mj_model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model this robot was built from (for MuJoCo C simulation)."""
        return self.info.mj_model

    @property
    def joint_names(self) -> tuple:
        return self.info.joint_names

    @property
    def frame_names(self) -> tuple:
        return self.info.frame_names

    @property
    def body_names(self) -> tuple:
        return self.info.body_names

    @property
    def ft_sensor_names(self) -> tuple:
        return tuple(s.name for s in self.info.ft_sensors)

    @property
    def ft_sensors(self) -> tuple:
        return self.info.ft_sensors

    @property
    def floating_base(self) -> bool:
        return self.info.floating_base

    @property
    def n_joints(self) -> int:
        return len(self.info.joint_names)

    @property
    def nv(self) -> int:
        """Size of the generalized velocity (6 + n_joints with a floating base)."""
        return self.n_joints + (6 if self.floating_base else 0)

    def joint_index(self, name: str) -> int:
        try:
            return self.info.joint_names.index(name)
        except ValueError:
            raise UnknownNameError("joint", name, self.info.joint_names) from None

    def frame_id(self, name: str) -> int:
        return self.info.frame_id(name)

    def require_floating_base(self, what: str):
        if not self.floating_base:
            raise NoFloatingBaseError(f"{what} needs a free-floating base; robot {self.name!r} has a fixed base")

    # --- inertial parameters ----------------------------------------------------------
    def inertial_parameters(self) -> jax.Array:
        """(n_bodies, 10) ``[m, m c, I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]`` about the body origin."""
        return self.inertial_params

    def with_inertial_parameters(self, pi) -> "Robot":
        """A robot whose dynamics use ``pi`` (n_bodies, 10); gradients flow through it."""
        pi = jnp.asarray(pi)
        if pi.shape != self.inertial_params.shape:
            from wbc_jax.errors import ShapeError

            raise ShapeError(f"inertial parameters must have shape {self.inertial_params.shape}, got {pi.shape}")
        return dataclasses.replace(self, inertial_params=pi)

    def astype(self, dtype) -> "Robot":
        """The same robot with every floating-point array cast to ``dtype``."""

        def cast(x):
            if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
                return x.astype(dtype)
            return x

        return jax.tree_util.tree_map(cast, self)

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, {self.n_joints} joints, {len(self.body_names)} bodies, "
                f"{len(self.frame_names)} frames, F/T sensors {list(self.ft_sensor_names)})")


jax.tree_util.register_dataclass(Robot, data_fields=["mjx_leaves", "inertial_params"], meta_fields=["info"])


def inertial_parameters_from_mujoco(m: mujoco.MjModel) -> np.ndarray:
    """(nbody - 1, 10) parameters of a compiled MuJoCo model, about each body origin."""
    out = np.zeros((m.nbody - 1, 10))
    for b in range(1, m.nbody):
        mass, c = m.body_mass[b], m.body_ipos[b]
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_iquat[b])
        R = R.reshape(3, 3)
        Ic = R @ np.diag(m.body_inertia[b]) @ R.T
        Io = Ic + mass * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
        out[b - 1] = [mass, *(mass * c), Io[0, 0], Io[0, 1], Io[0, 2], Io[1, 1], Io[1, 2], Io[2, 2]]
    return out


def mujoco_inertials_from_parameters(pi: np.ndarray):
    """Inverse of :func:`inertial_parameters_from_mujoco`: (mass, ipos, iquat, inertia) per body.

    Host-side (uses an eigendecomposition); for writing parameters into a simulator model.
    """
    pi = np.asarray(pi, dtype=float)
    out = []
    for p in pi:
        m, h = p[0], p[1:4]
        Io = np.array([[p[4], p[5], p[6]], [p[5], p[7], p[8]], [p[6], p[8], p[9]]])
        c = h / m if m > 0 else np.zeros(3)
        Ic = Io - m * (np.dot(c, c) * np.eye(3) - np.outer(c, c))
        w, V = np.linalg.eigh(Ic)
        if np.linalg.det(V) < 0:
            V[:, 0] = -V[:, 0]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, V.reshape(-1))
        out.append((m, c, q, w))
    return out
