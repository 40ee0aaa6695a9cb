"""External (contact) wrench estimation from the F/T sensors (paper §3.2.1, eq. 1-2).

For each sub-tree ``S`` of :mod:`wbc_jax.estimation.subtrees` the Newton-Euler equations of
all its links, summed, read ``A_S x_S = b_S``:

* ``b_S = sum_{i in S} (I_i a_i + v_i x* I_i v_i) - sum_{sensors on the border} w_s``, with
  gravity entering as a base acceleration, and every wrench as ``[force; torque]`` about a
  reference point ``p_S`` (the sub-tree root-body origin), world axes;
* ``A_S`` stacks one block per contact on ``S``: ``A_w = [[I, 0], [S(r), I]]`` (full wrench),
  ``A_f = [[I], [S(r)]]`` (pure force), ``A_n = [[n], [r x n]]`` (force along a known normal),
  ``r = p_contact - p_S`` (the paper's ``A_w, A_f, A_n``);
* ``x_S = A_S^+ b_S`` (Moore-Penrose: the minimum-norm least-squares solution), or the
  weighted minimum-norm ``W^-1/2 (A W^-1/2)^+ b``.

A sub-tree is *under-determined* when the rank of ``A_S`` is below its number of unknowns
(more than six unknowns, or contacts that cannot be told apart); its estimate is then the
minimum-norm solution and ``underdetermined`` flags it. ``residuals`` is ``|A x - b|`` per
sub-tree (a model or sensor inconsistency shows there).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax.dynamics import _stages as S
from wbc_jax.dynamics.rigid_body import _qacc
from wbc_jax.errors import ShapeError
from wbc_jax.estimation.measurements import check_ft_measurements
from wbc_jax.estimation.subtrees import subtree_partition
from wbc_jax.spatial.rotation import skew

KINDS = {"wrench": 6, "force": 3, "force_norm": 1}


@dataclasses.dataclass(frozen=True)
class Contact:
    """A contact whose wrench is unknown.

    Args:
      link: a body or frame name of the robot.
      position: (3,) contact point in that link's frame.
      kind: ``"wrench"`` (force and torque, 6 unknowns), ``"force"`` (3) or ``"force_norm"``
        (1: the force is ``lambda * normal``).
      normal: (3,) in the link frame, required for ``"force_norm"``.
    """

    link: str
    position: tuple
    kind: str = "wrench"
    normal: tuple | None = None

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Contact kind must be one of {list(KINDS)}, got {self.kind!r}")
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ShapeError(f"Contact position must be 3 finite numbers, got {self.position!r}")
        object.__setattr__(self, "position", tuple(pos))
        if self.kind == "force_norm":
            if self.normal is None:
                raise ValueError(f"a 'force_norm' contact on {self.link!r} needs a normal")
            n = np.asarray(self.normal, dtype=float)
            if n.shape != (3,) or not np.linalg.norm(n) > 1e-9:
                raise ShapeError(f"Contact normal must be a non-zero 3-vector, got {self.normal!r}")
            object.__setattr__(self, "normal", tuple(n / np.linalg.norm(n)))

    @property
    def n_unknowns(self) -> int:
        return KINDS[self.kind]


@dataclasses.dataclass(frozen=True)
class ExternalWrenchEstimate:
    wrenches: jax.Array  # (n_contacts, 6) [force; torque] at each contact point, world axes
    residuals: jax.Array  # (n_subtrees,) |A x - b|
    underdetermined: jax.Array  # (n_subtrees,) bool
    valid: jax.Array  # bool: inputs finite (False -> wrenches are zeros)
    subtree_of_contact: tuple  # static: sub-tree index of each contact
    subtree_names: tuple  # static


jax.tree_util.register_dataclass(ExternalWrenchEstimate,
                                 data_fields=["wrenches", "residuals", "underdetermined", "valid"],
                                 meta_fields=["subtree_of_contact", "subtree_names"])


@dataclasses.dataclass(frozen=True)
class _Resolved:
    body: int
    pos: np.ndarray  # in body frame
    normal: np.ndarray | None  # in body frame


def resolve_contacts(robot, contacts):
    """Host: contact -> (body id, point and normal in the body frame)."""
    info = robot.info
    out = []
    for c in contacts:
        if not isinstance(c, Contact):
            raise TypeError(f"contacts must be wbc_jax.estimation.Contact, got {type(c).__name__}")
        fid = robot.frame_id(c.link)
        R = info.frame_rot[fid]
        pos = info.frame_pos[fid] + R @ np.asarray(c.position)
        nrm = None if c.normal is None else R @ np.asarray(c.normal)
        out.append(_Resolved(int(info.frame_body[fid]), pos, nrm))
    return out


def body_wrenches(robot, st, qacc):
    """Net wrench (rate of momentum, gravity included) of every body: (nbody, 6)
    ``[force; torque about ref]`` with ``ref = st.ref`` (the origin of the dynamics stages' frame), world axes."""
    dtype = st.dtype
    g = robot.mjx_model.opt.gravity.astype(dtype)
    cacc = S.bias_accelerations(robot, st, qacc) + jnp.concatenate([jnp.zeros(3, dtype), -g])

    def one(c, a, v):
        return S.inert_mul(c, a) + S.force_cross(v, S.inert_mul(c, v))

    f = jax.vmap(one)(st.cinert, cacc, st.cvel)  # MJX order [torque; force]
    return jnp.concatenate([f[:, 3:], f[:, :3]], -1)


def shift(w, from_point, to_point):
    """Move ``[force; torque]`` (..., 6) from one reference point to another."""
    f = w[..., :3]
    return jnp.concatenate([f, w[..., 3:] + jnp.cross(from_point - to_point, f)], -1)


def ft_parent_on_child_world(robot, st, ft, ref):
    """(n_ft, 6) the wrench the parent side exerts on the child side, about ``ref``, world axes."""
    rows = []
    for k, s in enumerate(robot.ft_sensors):
        pos, rot, _ = S.point_kinematics(robot, st, robot.frame_id(s.frame))
        w = s.sign * ft[k]  # URDF convention -> parent-on-child, sensor axes
        w_world = jnp.concatenate([rot @ w[:3], rot @ w[3:]])
        rows.append(shift(w_world, pos, ref))
    if not rows:
        return jnp.zeros((0, 6), st.dtype)
    return jnp.stack(rows)


def _contact_world(st, rc: _Resolved, dtype):
    p = st.xpos[rc.body] + st.xmat[rc.body] @ jnp.asarray(rc.pos, dtype)
    n = None if rc.normal is None else st.xmat[rc.body] @ jnp.asarray(rc.normal, dtype)
    return p, n


def _columns(kind, r, n, dtype):
    eye, zero = jnp.eye(3, dtype=dtype), jnp.zeros((3, 3), dtype)
    if kind == "wrench":
        return jnp.block([[eye, zero], [skew(r), eye]])
    if kind == "force":
        return jnp.concatenate([eye, skew(r)], 0)
    return jnp.concatenate([n, jnp.cross(r, n)])[:, None]


def _to_wrench(kind, x, n):
    z3 = jnp.zeros(3, x.dtype)
    if kind == "wrench":
        return x
    if kind == "force":
        return jnp.concatenate([x, z3])
    return jnp.concatenate([x[0] * n, z3])


def estimate_external_wrenches(robot, state, accelerations, ft_measurements, contacts, weights=None,
                               rcond: float = 1e-10) -> ExternalWrenchEstimate:
    """Estimate the contact wrenches (see the module docstring).

    Args:
      accelerations: (nv,) mixed ``nudot`` (from the true state or :func:`kinematics_from_imu`).
      ft_measurements: (n_ft, 6) rows in ``robot.ft_sensor_names`` order, URDF convention.
      contacts: a sequence of :class:`Contact` (static).
      weights: optional sequence, one positive weight per contact (scalar or one per unknown):
        the weighted minimum-norm solution minimizes ``sum_k w_k |x_k|^2`` among the
        least-squares solutions.
    """
    part = subtree_partition(robot)
    ft = check_ft_measurements(robot, ft_measurements)
    contacts = tuple(contacts)
    res = resolve_contacts(robot, contacts)
    st = S.stages(robot, state)
    dtype = st.dtype
    ft = ft.astype(dtype)
    valid = jnp.all(jnp.isfinite(ft)) & jnp.all(jnp.isfinite(jnp.asarray(accelerations)))
    qacc = _qacc(robot, st, accelerations)
    ref = st.ref
    fb = body_wrenches(robot, st, qacc)
    w_ft = ft_parent_on_child_world(robot, st, ft, ref)
    if weights is not None and len(weights) != len(contacts):
        raise ShapeError(f"weights must have one entry per contact ({len(contacts)}), got {len(weights)}")

    sub_of_contact = tuple(int(part.body_subtree[rc.body]) for rc in res)
    wrenches = [None] * len(contacts)
    residuals, under = [], []
    for k in range(part.n):
        members = part.members(k)
        p_S = st.xpos[int(part.roots[k])]
        total = jnp.sum(fb[members], 0)
        # border: + parent-on-child where S is the child side, - where S is the parent side
        sign = (part.ft_child_side == k).astype(float) - (part.ft_parent_side == k).astype(float)
        border = jnp.asarray(sign, dtype) @ w_ft if len(sign) else jnp.zeros(6, dtype)
        b = shift(total - border, ref, p_S)
        idx = [i for i, s in enumerate(sub_of_contact) if s == k]
        if not idx:
            residuals.append(jnp.linalg.norm(b))
            under.append(jnp.array(False))
            continue
        cols, normals, scales = [], [], []
        for i in idx:
            p, n = _contact_world(st, res[i], dtype)
            normals.append(n)
            cols.append(_columns(contacts[i].kind, p - p_S, n, dtype))
            nk = contacts[i].n_unknowns
            wk = 1.0 if weights is None else np.broadcast_to(np.asarray(weights[i], float), (nk,))
            scales.append(np.broadcast_to(1.0 / np.sqrt(wk), (nk,)))
        A = jnp.concatenate(cols, 1)
        D = jnp.asarray(np.concatenate(scales), dtype)
        U, sv, Vt = jnp.linalg.svd(A * D[None, :], full_matrices=False)
        keep = sv > rcond * jnp.maximum(sv[0], 1e-30)
        inv = jnp.where(keep, 1.0 / jnp.where(keep, sv, 1.0), 0.0)
        x = D * (Vt.T @ (inv * (U.T @ b)))
        rank = jnp.sum(keep)
        under.append(rank < A.shape[1])
        residuals.append(jnp.linalg.norm(A @ x - b))
        off = 0
        for i, n in zip(idx, normals):
            nk = contacts[i].n_unknowns
            w = _to_wrench(contacts[i].kind, x[off:off + nk], n)
            wrenches[i] = w  # already [force; torque at the contact point]
            off += nk
    W = jnp.stack(wrenches) if wrenches else jnp.zeros((0, 6), dtype)
    W = jnp.where(valid, W, 0.0)
    return ExternalWrenchEstimate(W, jnp.stack(residuals), jnp.stack(under), valid, sub_of_contact, part.names)
