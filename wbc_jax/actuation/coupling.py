"""Joint/motor transmission, with coupled groups such as the iCub's torso (Nori et al. 2015, eq. 5-6).

For a group of joints driven through a differential, the joint velocities ``qdot`` and
the motor velocities ``thetadot`` (output side of the gearboxes) are related by
``qdot = T thetadot`` (eq. 5) and, by equality of powers ``qdot^T tau_q = thetadot^T
tau_theta``, the torques by ``tau_q = T^-T tau_theta``, i.e. ``tau_theta = T^T tau_q`` and
``thetadot = T^-1 qdot`` (eq. 6 and the line after it). Eq. 3 and 4 hold on the motor side.

**The three-motor differential of eq. 5** (the iCub torso). The paper's joint vector is
``q = (torso_yaw, torso_roll, torso_pitch)`` and its motor vector ``theta = (0B4M0, 0B3M0,
0B3M1)`` (the names of the motor boards/channels in the paper; they are the motor names used
in logs and parameter files). With the pulley radii ``r``, ``R`` (the iCub's: 0.022 m,
0.04 m)::

        | r/R  r/(2R)  r/(2R) |            | R/r   0   0 |
    T = |  0    0.5     0.5   |,   T^-T =  | -1    1   1 |            (eq. 5, eq. 6)
        |  0   -0.5     0.5   |            |  0   -1   1 |

so ``tau_yaw = (R/r) tau_0B4M0``, ``tau_roll = -tau_0B4M0 + tau_0B3M0 + tau_0B3M1``,
``tau_pitch = -tau_0B3M0 + tau_0B3M1``. The iCub's own software orders the torso part as
(yaw, roll, pitch), the order of eq. 5. The joint signs are those of the model's joints
(the icub-models URDFs follow the robot's joint conventions, the ones the firmware's
coupling is written for); the robot model lists the torso joints in the order
``torso_pitch, torso_roll, torso_yaw``, which only changes where the rows sit.

**Ordering.** A :class:`Transmission` maps the robot's joint vector (``joint_names`` order,
length n) to a motor vector of the same length: motor ``i`` sits in the slot of joint
``i``. An uncoupled joint's motor carries the joint's name; in a coupled group, the
group's k-th motor takes the slot of the group's k-th joint. For the iCub:
``torso_yaw -> 0B4M0``, ``torso_roll -> 0B3M0``, ``torso_pitch -> 0B3M1``.

The groups of a robot, and their joint and motor names, come from its description
(``[[couplings]]``, :attr:`wbc_jax.Robot.couplings`): :func:`robot_transmission`.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.errors import ShapeError, UnknownNameError, WbcError

__all__ = ["torso_coupling", "CoupledGroup", "differential_group", "Transmission", "robot_transmission",
           "CouplingError", "MECHANISMS"]


class CouplingError(WbcError, ValueError):
    """A coupled group is only partly present, or joint/motor names collide."""


def torso_coupling(r, R, dtype=None):
    """``T`` (3, 3) of eq. 5, ``qdot = T thetadot`` with ``q = (yaw, roll, pitch)``,
    ``theta = (0B4M0, 0B3M0, 0B3M1)``; ``r``, ``R`` in m (traced: differentiable)."""
    if dtype is not None:  # float64 asked without x64: float32, what JAX gives, without its warning
        dtype = jax.dtypes.canonicalize_dtype(dtype)
    r, R = jnp.asarray(r, dtype), jnp.asarray(R, dtype)
    a = r / R
    one, z = jnp.ones_like(a), jnp.zeros_like(a)
    return jnp.stack([jnp.stack([a, a / 2, a / 2]),
                      jnp.stack([z, 0.5 * one, 0.5 * one]),
                      jnp.stack([z, -0.5 * one, 0.5 * one])])


@dataclasses.dataclass(frozen=True)
class CoupledGroup:
    """Joints driven together: ``qdot[joints] = matrix @ thetadot[motors]`` (static, hashable)."""

    name: str
    joints: tuple
    motors: tuple
    matrix: tuple  # tuple of row tuples, (len(joints), len(motors))
    parameters: tuple = ()  # ((name, value), ...) the matrix was built from, for the record

    def __post_init__(self):
        M = np.asarray(self.matrix, dtype=float)
        if M.shape != (len(self.joints), len(self.motors)) or len(self.joints) != len(self.motors):
            raise ShapeError(f"coupled group {self.name!r}: matrix must be square ({len(self.joints)} joints, "
                             f"{len(self.motors)} motors), got shape {M.shape}")
        if abs(np.linalg.det(M)) < 1e-12:
            raise ShapeError(f"coupled group {self.name!r}: the transmission matrix is singular")

    def as_dict(self) -> dict:
        return {"joints": list(self.joints), "motors": list(self.motors),
                "matrix": [list(map(float, row)) for row in self.matrix],
                **{k: float(v) for k, v in self.parameters}}


#: Coupling mechanisms a description's ``[[couplings]]`` may name, with their parameters.
MECHANISMS = {"differential3": ("r", "R")}  # eq. 5: three joints, three motors, pulleys r and R (m)


def differential_group(name: str, joints, motors, r, R) -> CoupledGroup:
    """The three-motor differential of eq. 5 as a :class:`CoupledGroup`: ``joints`` in the
    order of ``q`` of eq. 5 (yaw, roll, pitch), ``motors`` in the order of ``theta``."""
    T = np.asarray(torso_coupling(float(r), float(R), jnp.float64))
    return CoupledGroup(name, tuple(joints), tuple(motors), tuple(map(tuple, T.tolist())),
                        (("r", float(r)), ("R", float(R))))


@dataclasses.dataclass(frozen=True)
class Transmission:
    """``qdot = T thetadot`` for the whole robot (n joints, n motors; ordering in the module doc).

    ``T`` and ``T_inv`` (n, n) are traced arrays; names and groups are static. All maps take
    arrays with optional leading batch axes.
    """

    T: jax.Array  # (n, n) rows: joints (joint_names), columns: motors (motor_names)
    T_inv: jax.Array  # (n, n)
    joint_names: tuple
    motor_names: tuple
    groups: tuple = ()
    nominal_table: tuple = ()  # the robot's nominal motor table (wbc_jax.actuation.nominal_coefficients)

    @staticmethod
    def create(joint_names, groups=(), dtype=jnp.float64, nominal_table=()) -> "Transmission":
        """A transmission over ``joint_names`` with the coupled ``groups``; every joint of a group
        must be in ``joint_names`` (:class:`CouplingError` otherwise). ``nominal_table``: the
        rows of the robot's nominal motor coefficients (``[[motors]]`` of its description)."""
        joint_names = tuple(joint_names)
        if len(set(joint_names)) != len(joint_names):
            dup = sorted({j for j in joint_names if joint_names.count(j) > 1})
            raise CouplingError(f"duplicate joint names {dup}")
        n = len(joint_names)
        motors = list(joint_names)
        T = np.eye(n)
        Tinv = np.eye(n)
        seen = set()
        for g in groups:
            missing = [j for j in g.joints if j not in joint_names]
            if missing:
                raise CouplingError(f"coupled group {g.name!r} needs joints {list(g.joints)}; missing {missing}")
            if seen & set(g.joints):
                raise CouplingError(f"joints {sorted(seen & set(g.joints))} are in more than one coupled group")
            seen |= set(g.joints)
            idx = [joint_names.index(j) for j in g.joints]
            G = np.asarray(g.matrix, dtype=np.float64)
            Ginv = np.linalg.inv(G)
            for a, ia in enumerate(idx):
                motors[ia] = g.motors[a]
                for b, ib in enumerate(idx):
                    T[ia, ib] = G[a, b]
                    Tinv[ia, ib] = Ginv[a, b]
        if len(set(motors)) != n:
            raise CouplingError(f"motor names collide with joint names: {motors}")
        return Transmission(jnp.asarray(T, dtype), jnp.asarray(Tinv, dtype), joint_names, tuple(motors),
                            tuple(groups), tuple(nominal_table))

    # --- maps --------------------------------------------------------------------------
    def _check(self, x, what):
        if x.shape[-1:] != (len(self.joint_names),):
            raise ShapeError(f"{what} must have shape (..., {len(self.joint_names)}), got {x.shape}")

    def motor_velocity(self, qdot):
        """``thetadot = T^-1 qdot`` (..., n) rad/s."""
        qdot = jnp.asarray(qdot)
        self._check(qdot, "joint velocities")
        return qdot @ self.T_inv.T.astype(qdot.dtype)

    def joint_velocity(self, thetadot):
        """``qdot = T thetadot`` (..., n) rad/s (eq. 5)."""
        thetadot = jnp.asarray(thetadot)
        self._check(thetadot, "motor velocities")
        return thetadot @ self.T.T.astype(thetadot.dtype)

    def motor_torque(self, tau_q):
        """``tau_theta = T^T tau_q`` (..., n) N m."""
        tau_q = jnp.asarray(tau_q)
        self._check(tau_q, "joint torques")
        return tau_q @ self.T.astype(tau_q.dtype)

    def joint_torque(self, tau_theta):
        """``tau_q = T^-T tau_theta`` (..., n) N m (eq. 6)."""
        tau_theta = jnp.asarray(tau_theta)
        self._check(tau_theta, "motor torques")
        return tau_theta @ self.T_inv.astype(tau_theta.dtype)

    # --- names ---------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.joint_names)

    def motor_index(self, name: str) -> int:
        try:
            return self.motor_names.index(name)
        except ValueError:
            raise UnknownNameError("motor", name, self.motor_names) from None

    def group_of_motor(self, name: str):
        """The :class:`CoupledGroup` driving ``name``, or ``None`` for an uncoupled joint's motor."""
        for g in self.groups:
            if name in g.motors:
                return g
        self.motor_index(name)
        return None

    def joints_of_motor(self, name: str) -> tuple:
        """The joints whose measurements are needed to express motor ``name``'s torque/velocity."""
        g = self.group_of_motor(name)
        return tuple(g.joints) if g is not None else (name,)

    def restrict(self, joint_names) -> "Transmission":
        """The transmission of a subset of the joints (in the given order); a coupled group must be
        all in or all out (:class:`CouplingError` naming the missing joints)."""
        joint_names = tuple(joint_names)
        unknown = [j for j in joint_names if j not in self.joint_names]
        if unknown:
            raise UnknownNameError("joint", unknown[0], self.joint_names)
        groups = []
        for g in self.groups:
            present = [j for j in g.joints if j in joint_names]
            if present and len(present) != len(g.joints):
                raise CouplingError(f"joints {present} are coupled with {[j for j in g.joints if j not in present]} "
                                    f"(group {g.name!r}, motors {list(g.motors)}): log or select all of "
                                    f"{list(g.joints)}")
            if present:
                groups.append(g)
        return Transmission.create(joint_names, groups, self.T.dtype, self.nominal_table)

    def astype(self, dtype) -> "Transmission":
        return dataclasses.replace(self, T=self.T.astype(dtype), T_inv=self.T_inv.astype(dtype))


jax.tree_util.register_dataclass(Transmission, data_fields=["T", "T_inv"],
                                 meta_fields=["joint_names", "motor_names", "groups", "nominal_table"])


def robot_transmission(joint_names_or_robot, couplings=None, dtype=jnp.float64, overrides=None,
                       nominal_table=None) -> Transmission:
    """The transmission of a robot: the coupled groups of its description (``[[couplings]]``,
    :attr:`wbc_jax.Robot.couplings`) whose joints it has, identity elsewhere.

    Accepts a ``Robot`` (its couplings and nominal motor table) or a sequence of joint names
    with ``couplings`` (``((name, mechanism, joints, motors, {parameter: value}), ...)``) and
    ``nominal_table``. ``overrides``: ``{group: {parameter: value}}`` (e.g. other pulley radii).
    A robot with only some of a group's joints (e.g. some of them locked) raises
    :class:`CouplingError`."""
    robot = joint_names_or_robot if hasattr(joint_names_or_robot, "joint_names") else None
    names = tuple(robot.joint_names if robot is not None else joint_names_or_robot)
    if couplings is None:
        couplings = robot.couplings if robot is not None else ()
    if nominal_table is None:
        nominal_table = robot.motor_table if robot is not None else ()
    groups = []
    for gname, mechanism, joints, motors, params in couplings:
        present = [j for j in joints if j in names]
        if not present:
            continue
        if len(present) != len(joints):
            raise CouplingError(f"the coupled group {gname!r} couples {list(joints)}; the robot has only {present}")
        if mechanism not in MECHANISMS:
            raise CouplingError(f"coupled group {gname!r}: unknown mechanism {mechanism!r}; known {list(MECHANISMS)}")
        p = dict(params, **(overrides or {}).get(gname, {}))
        groups.append(differential_group(gname, joints, motors, *(p[k] for k in MECHANISMS[mechanism])))
    return Transmission.create(names, tuple(groups), dtype, nominal_table)
