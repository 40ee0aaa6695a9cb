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
import hashlib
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


def _skew_np(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_to_mat_np(q) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, dtype=float))
    return R.reshape(3, 3)


@dataclasses.dataclass(frozen=True, eq=False)
class TreeLevel:
    """The nodes of one depth of a :class:`KinematicTree`, with the constant parts of their
    local transforms (parent node frame -> node frame).

    A node with a hinge of angle ``t = q - q0`` about the unit axis ``a`` (node axes) at the
    anchor ``c`` (node axes) has ``R_local = R0 Rot(a, t) = R0 + sin(t) R0 K + (1 - cos t) R0 K^2``
    (Rodrigues, ``K = skew(a)``; ``hinge_B = R0 K``, ``hinge_C = R0 K^2``) and
    ``p_local = p0 + R0 c - R_local c``; a slide of displacement ``t`` along ``a`` has
    ``R_local = R0`` and ``p_local = p0 + t R0 a``; a node without a joint has ``(R0, p0)``.
    ``None`` marks a term that no node of this depth has, so that it costs nothing.
    """

    nodes: np.ndarray  # (n,) node ids
    parent_rows: Any  # (n,) row of each node's parent among the previous depth's nodes; None: the world
    R0: np.ndarray  # (n, 3, 3) node axes before its joint, in the parent node's axes
    p0: np.ndarray  # (n, 3) ``p0 + R0 c`` (the joint anchor) in the parent node's frame
    hinge_B: Any  # (n, 3, 3) ``R0 K`` (zero without a hinge) or None
    hinge_C: Any  # (n, 3, 3) ``R0 K^2`` or None
    anchor: Any  # (n, 3) hinge anchor ``c`` in node axes (zero without one) or None if all zero
    slide_dir: Any  # (n, 3) ``R0 a`` of slides (zero otherwise) or None
    q_index: Any  # (n,) index in ``joint_positions`` of the node's joint (0 without one), or None
    free: bool  # the level is the single free-floating base node


@dataclasses.dataclass(frozen=True, eq=False)
class KinematicTree:
    """Static index arrays of the dynamics core (:mod:`wbc_jax.dynamics._stages`).

    The tree has one *node* per joint (a body with several joints is split into a chain of
    nodes, the last one carrying the body's frame) and one node per body without joints;
    node 0 is the world. Nodes are grouped by depth (``levels``): the forward kinematics
    composes all nodes of one depth in one vectorized operation. The concatenation
    ``[world; levels[0].nodes; levels[1].nodes; ...]`` defines the *rows* that
    ``body_rows`` and ``dof_rows`` point into.

    Supported joints: one free joint on the root body (the floating base), hinges and
    slides (any number per body, anchors off the body origin, reference positions ``q0``).
    Ball joints raise :class:`wbc_jax.errors.ModelError`.
    """

    floating: bool
    levels: tuple
    n_rows: int
    body_rows: np.ndarray  # (nbody,) row of each body's frame
    dof_rows: np.ndarray  # (n_joint_dofs,) row of the node of each joint dof (dofs after the base)
    dof_axis: np.ndarray  # (n_joint_dofs, 3) joint axis in its node's axes
    dof_anchor: Any  # (n_joint_dofs, 3) hinge anchor in its node's axes, or None if all zero
    dof_is_hinge: np.ndarray  # (n_joint_dofs,) bool (else slide)
    velocity_before: np.ndarray  # (nv, nv) P[k, j] = 1 if dof j moves the parent of dof k's node
    joint_ref: np.ndarray  # (n_joints,) reference positions ``q0`` of the joint coordinates

    @staticmethod
    def from_mujoco(m: mujoco.MjModel, name: str = "robot") -> "KinematicTree":
        from wbc_jax.errors import ModelError

        J = mujoco.mjtJoint
        floating = m.njnt > 0 and int(m.jnt_type[0]) == int(J.mjJNT_FREE)
        nq0 = 7 if floating else 0
        # nodes: (parent node, body, joint or -1)
        node_parent, node_joint, body_last = [-1], [-1], np.zeros(m.nbody, dtype=int)
        first_of_body = {}  # first node of each body -> body (it carries the body's offset)
        for b in range(1, m.nbody):
            first_of_body[len(node_parent)] = b
            joints = list(range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])) if m.body_jntnum[b] else []
            parent = int(body_last[m.body_parentid[b]])
            for j in joints:
                t = int(m.jnt_type[j])
                jname = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
                if t == int(J.mjJNT_FREE) and not (j == 0 and b == 1 and len(joints) == 1):
                    raise ModelError(f"{name}: free joint {jname!r} must be the only joint of the root body")
                if t == int(J.mjJNT_BALL):
                    raise ModelError(f"{name}: joint {jname!r} is a ball joint; the dynamics core supports "
                                     "hinge and slide joints and a free joint on the root body")
            for j in joints or [-1]:
                node_parent.append(parent)
                node_joint.append(j)
                parent = len(node_parent) - 1
            body_last[b] = parent
        nn = len(node_parent)
        depth = np.zeros(nn, dtype=int)
        for n in range(1, nn):
            depth[n] = depth[node_parent[n]] + 1

        row = np.zeros(nn, dtype=int)
        levels, r = [], 1
        for d in range(1, int(depth.max()) + 1 if nn > 1 else 1):
            nodes = np.flatnonzero(depth == d)
            prev = np.flatnonzero(depth == d - 1)
            row[nodes] = r + np.arange(len(nodes))
            r += len(nodes)
            parent_rows = None if d == 1 else np.array([np.flatnonzero(prev == node_parent[n])[0] for n in nodes])
            k = len(nodes)
            R0, p0 = np.tile(np.eye(3), (k, 1, 1)), np.zeros((k, 3))
            hB, hC, anc, sdir = np.zeros((k, 3, 3)), np.zeros((k, 3, 3)), np.zeros((k, 3)), np.zeros((k, 3))
            qi = np.zeros(k, dtype=np.int32)
            has_h = has_s = False
            free = False
            for i, n in enumerate(nodes):
                j = node_joint[n]
                if n in first_of_body:
                    b = first_of_body[n]
                    R0[i], p0[i] = _quat_to_mat_np(m.body_quat[b]), m.body_pos[b]
                if j < 0:
                    continue
                t = int(m.jnt_type[j])
                if t == int(J.mjJNT_FREE):
                    free = True
                    continue
                a = m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])
                qi[i] = m.jnt_qposadr[j] - nq0
                if t == int(J.mjJNT_HINGE):
                    has_h = True
                    K = _skew_np(a)
                    hB[i], hC[i] = R0[i] @ K, R0[i] @ K @ K
                    anc[i] = m.jnt_pos[j]
                    p0[i] = p0[i] + R0[i] @ m.jnt_pos[j]
                else:
                    has_s = True
                    sdir[i] = R0[i] @ a
            if free and k != 1:
                raise ModelError(f"{name}: the free-floating base must be the only body at the top of the tree")
            levels.append(TreeLevel(
                nodes=nodes, parent_rows=parent_rows, R0=R0, p0=p0, hinge_B=hB if has_h else None,
                hinge_C=hC if has_h else None, anchor=anc if np.any(anc) else None, slide_dir=sdir if has_s else None,
                q_index=qi if (has_h or has_s) else None, free=free))

        # joint dofs (one per hinge/slide), in dof order
        jdofs = [(int(m.jnt_dofadr[j]), j) for j in range(m.njnt) if int(m.jnt_type[j]) != int(J.mjJNT_FREE)]
        jdofs.sort()
        node_of_joint = {j: n for n, j in enumerate(node_joint) if j >= 0}
        dof_rows = np.array([row[node_of_joint[j]] for _, j in jdofs], dtype=np.int32)
        axis = np.array([m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j]) for _, j in jdofs]).reshape(-1, 3)
        is_h = np.array([int(m.jnt_type[j]) == int(J.mjJNT_HINGE) for _, j in jdofs], dtype=bool)
        anchor = np.array([m.jnt_pos[j] if h else np.zeros(3) for (_, j), h in zip(jdofs, is_h)]).reshape(-1, 3)

        # dofs moving each node (the base's six move every node below it)
        moves = np.zeros((nn, m.nv))
        for n in range(1, nn):
            moves[n] = moves[node_parent[n]]
            j = node_joint[n]
            if j >= 0:
                moves[n, m.jnt_dofadr[j]:m.jnt_dofadr[j] + (6 if int(m.jnt_type[j]) == int(J.mjJNT_FREE) else 1)] = 1
        before = np.zeros((m.nv, m.nv))
        if floating:
            before[3:6, 0:3] = 1  # base rotation dofs: the base-origin velocity precedes them
        for k, (dof, j) in enumerate(jdofs):
            before[dof] = moves[node_parent[node_of_joint[j]]]
        return KinematicTree(floating=floating, levels=tuple(levels), n_rows=nn, body_rows=row[body_last],
                             dof_rows=dof_rows, dof_axis=axis, dof_anchor=anchor if np.any(anchor) else None,
                             dof_is_hinge=is_h, velocity_before=before, joint_ref=np.array(m.qpos0[nq0:]))


def model_fingerprint(m: mujoco.MjModel) -> str:
    """SHA-256 of a compiled MuJoCo model's binary (MJB) image: equal for equal models."""
    buf = np.zeros(mujoco.mj_sizeModel(m), np.uint8)
    mujoco.mj_saveModel(m, None, buf)
    return hashlib.sha256(buf.tobytes()).hexdigest()


@dataclasses.dataclass(frozen=True)
class ContactInfo:
    """A contact of the robot's description, as the generated model carries it.

    ``name``: the frame of the contact surface (a foot: the site on its sole; a hand: its
    frame); ``kind``: ``"foot"`` or ``"hand"``; ``frame``: the description's frame whose axes
    the contact uses; ``geoms``: the collision geoms of the contact (a foot's sole box, a
    hand's capsules, whose skin senses the contact); ``joints``: the joints that hold their
    posture while the contact is active (a hand's arm)."""

    name: str
    kind: str
    frame: str
    geoms: tuple = ()
    joints: tuple = ()


@dataclasses.dataclass(frozen=True, eq=False)
class RobotInfo:
    """Static metadata of a robot. Not traced.

    Hashed and compared by content (name, source, base and the MuJoCo model's binary image,
    taken when the info is built), not by identity: the same model loaded twice is the same
    static argument, so jitted functions taking a robot do not recompile for it.
    """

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
    tree: Any = None  # KinematicTree, built from mj_model (index arrays of the dynamics core)
    contacts: tuple = ()  # ContactInfo of the robot description, in its order
    joint_groups: tuple = ()  # ((group name, joint names), ...) of the robot description
    couplings: tuple = ()  # ((name, mechanism, joints, motors, ((parameter, value), ...)), ...)
    motor_table: tuple = ()  # ((pattern, stall, viscous, coulomb), ...) nominal motor coefficients
    controller_defaults: tuple = ()  # ((gain, value), ...): the description's [controller] table
    crouch: tuple = ()  # ((joint, rad per rad of crouch), ...): the description's [crouch] table

    def contacts_of_kind(self, kind: str) -> tuple:
        """The :class:`ContactInfo` of ``kind`` (``"foot"`` or ``"hand"``), in description order."""
        return tuple(c for c in self.contacts if c.kind == kind)

    def frame_id(self, name: str) -> int:
        try:
            return self._frame_index[name]
        except KeyError:
            raise UnknownNameError("frame", name, self.frame_names) from None

    def __post_init__(self):
        object.__setattr__(self, "_frame_index", {n: i for i, n in enumerate(self.frame_names)})
        if self.mj_model is not None and not isinstance(self.tree, KinematicTree):
            object.__setattr__(self, "tree", KinematicTree.from_mujoco(self.mj_model, self.name))
        fp = model_fingerprint(self.mj_model) if self.mj_model is not None else None
        object.__setattr__(self, "_key", (self.name, self.source, self.floating_base, fp))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        if self is other:
            return True
        if not isinstance(other, RobotInfo) or self._key != other._key or self._key[3] is None:
            return False
        return self.mjx_treedef == other.mjx_treedef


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
    def contacts(self) -> tuple:
        """The :class:`ContactInfo` of the robot's description (empty without one)."""
        return self.info.contacts

    def contacts_of_kind(self, kind: str) -> tuple:
        return self.info.contacts_of_kind(kind)

    @property
    def couplings(self) -> tuple:
        """The coupled transmissions of the robot's description, ``((name, mechanism, joints,
        motors, {parameter: value}), ...)`` (:func:`wbc_jax.actuation.robot_transmission`)."""
        return tuple((n, mech, j, m, dict(p)) for n, mech, j, m, p in self.info.couplings)

    @property
    def motor_table(self) -> tuple:
        """The nominal motor table of the robot's description (:func:`wbc_jax.actuation.nominal_coefficients`)."""
        return self.info.motor_table

    @property
    def controller_defaults(self) -> dict:
        """``{gain: value}``: the whole-body controller's defaults of the robot's description
        (its ``[controller]`` table; :func:`wbc_jax.control.controller.default_params`)."""
        return dict(self.info.controller_defaults)

    @property
    def crouch(self) -> dict:
        """``{joint: factor}``: how far each joint moves per radian of a crouch from the home
        posture (the description's ``[crouch]`` table; empty without one)."""
        return dict(self.info.crouch)

    def contact_joint_masks(self, kind: str) -> np.ndarray:
        """(n_contacts, n) bool: for each contact of ``kind`` (description order), the joints
        that hold their posture while it is active (a hand contact's arm)."""
        return np.array([[j in c.joints for j in self.joint_names] for c in self.contacts_of_kind(kind)],
                        bool).reshape(-1, self.n_joints)

    def joint_group(self, name: str) -> tuple:
        """The joints of the description's group ``name`` that the model has."""
        for g, joints in self.info.joint_groups:
            if g == name:
                return joints
        raise UnknownNameError("joint group", name, [g for g, _ in self.info.joint_groups])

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
