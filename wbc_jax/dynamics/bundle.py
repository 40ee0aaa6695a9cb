"""The quantities a whole-body controller needs at every step, from one pass of the stages."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.centroidal import _com, _shift_rows
from wbc_jax.dynamics.frames import _frame_bias_acceleration, _frame_jacobian
from wbc_jax.dynamics.rigid_body import _mass_matrix, _rne
from wbc_jax.errors import UnknownNameError


@dataclasses.dataclass(frozen=True)
class WholeBodyBundle:
    """The terms of the floating-base equation of motion at one state, from one pass of the
    stages (:func:`whole_body_bundle`; a registered pytree, ``frames`` is static).

    ``M`` (nv, nv) the mass matrix, ``h`` (nv,) the bias forces (Coriolis, centrifugal and
    gravity), ``J`` (k, 6, nv) the Jacobians of the ``k`` frames of ``frames`` stacked in that
    order (mixed representation, rows ``[linear; angular]`` in world axes), ``A_G`` (6, nv) the
    centroidal momentum matrix (``[linear; angular]`` about the CoM), ``None`` for a fixed
    base. One frame's Jacobian by name with :meth:`jacobian`. Under ``vmap`` every array gains
    the batch axes in front.
    """

    M: jax.Array
    h: jax.Array
    J: jax.Array
    A_G: jax.Array | None
    frames: tuple = ()

    def jacobian(self, name: str) -> jax.Array:
        """The Jacobian (..., 6, nv) of frame ``name`` (``UnknownNameError`` if it was not asked
        for); leading batch axes of a batched bundle are kept."""
        if name not in self.frames:
            raise UnknownNameError("frame of this whole-body bundle", name, self.frames)
        return self.J[..., self.frames.index(name), :, :]


jax.tree_util.register_dataclass(WholeBodyBundle, data_fields=["M", "h", "J", "A_G"], meta_fields=["frames"])


def whole_body_bundle(robot, state, frames=None) -> WholeBodyBundle:
    """M, h, the frames' Jacobians and A_G computed with shared kinematics
    (:class:`WholeBodyBundle`).

    ``frames``: the frames whose Jacobians are computed; default: the frames of the robot
    description's foot contacts (e.g. the soles), none for a robot without a description."""
    if frames is None:
        frames = tuple(c.frame for c in robot.contacts_of_kind("foot"))
    frames = tuple(frames)
    st = S.stages(robot, state)
    M = _mass_matrix(robot, st)
    Js = [_frame_jacobian(robot, st, robot.frame_id(f)) for f in frames]
    J = jnp.stack(Js) if Js else jnp.zeros((0, 6, M.shape[0]), M.dtype)
    A_G = _shift_rows(robot, st, _com(robot, st), M[:6]) if robot.floating_base else None
    return WholeBodyBundle(M=M, h=_rne(robot, st), J=J, A_G=A_G, frames=frames)


@dataclasses.dataclass(frozen=True)
class FrameQuantities:
    """One frame's part of :class:`ControllerQuantities`: ``J`` (6, nv) its Jacobian and
    ``Jdot_nu`` (6,) its bias acceleration (mixed representation, ``[linear; angular]``, world
    axes), ``position`` (3,) and ``rotation`` (3, 3) its pose in the world."""

    J: jax.Array
    Jdot_nu: jax.Array
    position: jax.Array
    rotation: jax.Array


@dataclasses.dataclass(frozen=True)
class ControllerQuantities:
    """Everything the whole-body controller reads from the model at one state (a registered
    pytree; ``frames`` is static).

    ``M`` (nv, nv) the mass matrix, ``h`` (nv,) the bias forces, ``com`` (3,) the centre of
    mass, ``A_G`` (6, nv) the centroidal momentum matrix, ``momentum`` (6,) ``A_G nu``
    (``[linear; angular]`` about the CoM). Per frame of ``frames`` (in that order), stacked:
    ``J`` (k, 6, nv), ``Jdot_nu`` (k, 6), ``position`` (k, 3), ``rotation`` (k, 3, 3); one
    frame's by name with :meth:`frame`.
    """

    M: jax.Array
    h: jax.Array
    com: jax.Array
    A_G: jax.Array
    momentum: jax.Array
    J: jax.Array
    Jdot_nu: jax.Array
    position: jax.Array
    rotation: jax.Array
    frames: tuple = ()

    def frame(self, name: str) -> FrameQuantities:
        """The quantities of frame ``name`` (``UnknownNameError`` if it was not asked for)."""
        if name not in self.frames:
            raise UnknownNameError("frame of these controller quantities", name, self.frames)
        k = self.frames.index(name)
        return FrameQuantities(self.J[k], self.Jdot_nu[k], self.position[k], self.rotation[k])


jax.tree_util.register_dataclass(ControllerQuantities, data_fields=[f.name for f in dataclasses.fields(
    ControllerQuantities) if f.name != "frames"], meta_fields=["frames"])


def controller_quantities(robot, state, frames=()) -> ControllerQuantities:
    """Everything the whole-body controller reads from the model (:class:`ControllerQuantities`),
    from one pass of the stages, with the Jacobians, bias accelerations and poses of
    ``frames``."""
    robot.require_floating_base("controller_quantities")
    frames = tuple(frames)
    st = S.stages(robot, state)
    M = _mass_matrix(robot, st)
    com = _com(robot, st)
    A = _shift_rows(robot, st, com, M[:6])
    nv = M.shape[0]
    J, Jdn, pos, rot = [], [], [], []
    for f in frames:
        fid = robot.frame_id(f)
        p, r, _ = S.point_kinematics(robot, st, fid)
        J.append(_frame_jacobian(robot, st, fid))
        Jdn.append(_frame_bias_acceleration(robot, st, fid))
        pos.append(p)
        rot.append(r)
    stack = lambda xs, shape: jnp.stack(xs) if xs else jnp.zeros((0,) + shape, M.dtype)  # noqa: E731
    return ControllerQuantities(M=M, h=_rne(robot, st), com=com, A_G=A, momentum=A @ state.generalized_velocity(),
                                J=stack(J, (6, nv)), Jdot_nu=stack(Jdn, (6,)), position=stack(pos, (3,)),
                                rotation=stack(rot, (3, 3)), frames=frames)
