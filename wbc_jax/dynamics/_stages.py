"""The shared first stage of every dynamics function: kinematics, motion subspaces, body
velocities and body inertias for one robot state, written as a fixed, short sequence of
vectorized array operations (no tree scan, no scatter, no ``mjx.Data``).

Frame and notation
------------------
Every spatial quantity is expressed in one frame ``C``: world axes, origin at the base-frame
origin ``p_B`` at the current instant (the root body's origin for a fixed base), held fixed
in space. Motion vectors are ``[angular; linear velocity of the point at C's origin]`` and
force vectors ``[torque about C's origin; force]`` (MuJoCo's order). Because ``C`` sits at the
base origin, the motion subspaces of the six base coordinates of the **mixed** velocity
``nu = [v_B; omega_B; qdot]`` are the constant columns ``[0; e_i]`` and ``[e_i; 0]``, so every
result below is directly in the mixed representation; nothing is rotated afterwards.

Stages
------
1. *Forward kinematics* (:func:`forward_kinematics`), unrolled in Python over the depths of
   the static :class:`wbc_jax.robot.robot.KinematicTree`: all nodes of one depth are composed
   with their parents in one vectorized operation,
   ``R_n = R_parent R_local``, ``p_n = p_parent + R_parent p_local``, the local transforms
   being affine in ``sin t`` and ``1 - cos t`` of the joint coordinates with constant
   matrices (Rodrigues' formula precomposed with the body's fixed rotation). The
   transcendentals are evaluated once for all joints and every depth is materialized once
   (``_materialize``), so that no fused kernel recomputes a parent chain. Parents are picked
   from the previous depth with static slices and broadcasts (no gather), the depths
   concatenated at the end and the bodies' frames read off with static slices.
2. *Motion subspaces* ``S`` (nv, 6) (MuJoCo's ``cdof``): a hinge of world axis ``a`` through
   the anchor ``c`` gives ``[a; a x (p_B - c)]``, a slide ``[0; a]``.
3. *Velocities*, dense: with ``A`` (nbody, nv) the static ancestor matrix
   (``A[b, k] = 1`` if dof ``k`` moves body ``b``), the body velocities are
   ``V = A (S * nu)``. The derivative of a subspace is ``Sdot_k = V_before(k) x S_k``, with
   ``V_before(k) = P_k (S * nu)`` the velocity of the node the joint is mounted on
   (``P`` = ``KinematicTree.velocity_before``; for the base rotation it is the base-origin
   velocity ``[0; v_B]``). Both products are one matrix product with ``[A; P]``.
4. *Body inertias* about ``p_B`` in world axes, from ``robot.inertial_params`` (MuJoCo's
   ``cinert`` layout ``[I_xx, I_yy, I_zz, I_xy, I_xz, I_yz, m c_C, m]``), linear in the
   parameters, so gradients with respect to them need no eigen-decomposition.

Batched execution
-----------------
The functions are written for one state and batched with ``vmap``. Three habits keep the
batch axis leading (outermost) in every intermediate array, so that each fused kernel reads
and writes whole samples contiguously and the mass matrix, the largest output, is one
element-wise kernel over its (nv, nv) entries: small products (3x3 rotations, cross
products, spatial inertia times motion) are explicit sums of element-wise products (no
batched matrix products of tiny sizes); rows are selected with static slices, never with
a gather; and the products with the static 0/1 tree matrices are ordinary matrix products
with the batched operand on the left (:func:`tree_matmul`), at full float32 precision
(``Precision.HIGHEST``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax.robot.state import check_state_shapes

HIGHEST = jax.lax.Precision.HIGHEST

# Computes its argument once into memory (no fusion across it; a no-op for the values and
# their derivatives).
_materialize = jax.lax.optimization_barrier


# ---------------------------------------------------------------------------------------
# small algebra, element-wise (fusible) forms
# ---------------------------------------------------------------------------------------
def mat3_mul(A, B):
    """(..., 3, 3) @ (..., 3, 3) as a sum of three broadcast products."""
    return A[..., :, 0:1] * B[..., 0:1, :] + A[..., :, 1:2] * B[..., 1:2, :] + A[..., :, 2:3] * B[..., 2:3, :]


def mat3_vec(A, v):
    """(..., 3, 3) @ (..., 3) as a sum of three broadcast products."""
    return A[..., :, 0] * v[..., 0:1] + A[..., :, 1] * v[..., 1:2] + A[..., :, 2] * v[..., 2:3]


def cross(a, b):
    """Cross product of (..., 3) vectors."""
    a0, a1, a2 = a[..., 0:1], a[..., 1:2], a[..., 2:3]
    b0, b1, b2 = b[..., 0:1], b[..., 1:2], b[..., 2:3]
    return jnp.concatenate([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def motion_cross(v, u):
    """Spatial motion cross product ``v x u`` for ``[angular; linear]`` vectors (..., 6)."""
    w, vl = v[..., :3], v[..., 3:]
    return jnp.concatenate([cross(w, u[..., :3]), cross(w, u[..., 3:]) + cross(vl, u[..., :3])], -1)


def force_cross(v, f):
    """Spatial force cross product ``v x* f`` for motion ``[angular; linear]`` and force
    ``[torque; force]`` vectors (..., 6)."""
    w, vl = v[..., :3], v[..., 3:]
    return jnp.concatenate([cross(w, f[..., :3]) + cross(vl, f[..., 3:]), cross(w, f[..., 3:])], -1)


def inert_mul(c, v):
    """Spatial inertia (``cinert`` layout, (..., 10)) times motion ``[angular; linear]`` -> force."""
    w, vl = v[..., :3], v[..., 3:]
    Ixx, Iyy, Izz, Ixy, Ixz, Iyz = (c[..., i:i + 1] for i in range(6))
    h, m = c[..., 6:9], c[..., 9:10]
    Iw = jnp.concatenate([Ixx * w[..., 0:1] + Ixy * w[..., 1:2] + Ixz * w[..., 2:3],
                          Ixy * w[..., 0:1] + Iyy * w[..., 1:2] + Iyz * w[..., 2:3],
                          Ixz * w[..., 0:1] + Iyz * w[..., 1:2] + Izz * w[..., 2:3]], -1)
    return jnp.concatenate([Iw + cross(h, vl), m * vl - cross(h, w)], -1)


def tree_matmul(T, x):
    """Static 0/1 tree matrix ``T`` (r, n) times ``x`` (n, k) -> (r, k), full float32 precision.

    Written as ``(x^T T^T)^T``: the traced operand is the left factor and is contracted over
    its last axis, so that under ``vmap`` the product is one ``(batch * k, n) @ (n, r)`` matrix
    product whose operands and result keep the batch as their leading axis (the other order
    puts the batch in the middle of the result, and every later element-wise stage then
    reads it with a stride of a whole batch).
    """
    return jnp.matmul(x.T, jnp.asarray(T.T, x.dtype), precision=HIGHEST).T


def _runs(idx):
    """Split a static index array into runs ``(start, length, repeat)``: ``repeat`` runs are
    one index repeated, the others consecutive indices."""
    idx = [int(i) for i in idx]
    runs, i = [], 0
    while i < len(idx):
        j = i + 1
        if j < len(idx) and idx[j] == idx[i]:
            while j < len(idx) and idx[j] == idx[i]:
                j += 1
            runs.append((idx[i], j - i, True))
        else:
            while j < len(idx) and idx[j] == idx[j - 1] + 1:
                j += 1
            runs.append((idx[i], j - i, False))
        i = j
    return runs


def _rows(x, idx):
    """``x[idx]`` for a static index array, as slices, broadcasts and one concatenation.

    Not a gather: under ``vmap`` a gather puts the batch axis after the gathered one, which
    forces transposed (strided) reads in every consumer; slices keep the batch leading.
    """
    pieces = [jnp.broadcast_to(x[a:a + 1], (n,) + x.shape[1:]) if rep else x[a:a + n] for a, n, rep in _runs(idx)]
    return pieces[0] if len(pieces) == 1 else jnp.concatenate(pieces, 0)


# ---------------------------------------------------------------------------------------
# body inertias
# ---------------------------------------------------------------------------------------
def cinert_body(p, xpos, xmat, ref):
    """Spatial inertia (..., 10) of bodies with parameters ``p`` (..., 10), linear in ``p``.

    ``p = [m, m c (body axes), I_xx, I_xy, I_xz, I_yy, I_yz, I_zz]`` (inertia about the body
    origin, body axes); ``xpos``/``xmat`` the body origin and axes in the world. Returns MuJoCo's
    ``cinert`` layout about ``ref``, world axes: ``[I_ref (xx, yy, zz, xy, xz, yz); m (c - ref); m]``
    with ``I_ref = R I_o R^T + (2 d.h) 1 - d h^T - h d^T + m (|d|^2 1 - d d^T)``,
    ``h = R (m c)`` and ``d = xpos - ref``.
    """
    m, h_b = p[..., 0:1], p[..., 1:4]
    Io = jnp.stack([jnp.stack([p[..., 4], p[..., 5], p[..., 6]], -1),
                    jnp.stack([p[..., 5], p[..., 7], p[..., 8]], -1),
                    jnp.stack([p[..., 6], p[..., 8], p[..., 9]], -1)], -2)
    h = mat3_vec(xmat, h_b)
    RI = mat3_mul(xmat, Io)

    def row_dot(i, j):  # (R Io R^T)[i, j]
        return (RI[..., i, 0] * xmat[..., j, 0] + RI[..., i, 1] * xmat[..., j, 1] + RI[..., i, 2] * xmat[..., j, 2])[..., None]

    d = xpos - ref
    dh = jnp.sum(d * h, -1, keepdims=True)
    dd = jnp.sum(d * d, -1, keepdims=True)

    def shifted(i, j):
        diag = (2 * dh + m * dd) if i == j else 0.0
        return row_dot(i, j) + diag - d[..., i:i + 1] * h[..., j:j + 1] - h[..., i:i + 1] * d[..., j:j + 1] \
            - m * d[..., i:i + 1] * d[..., j:j + 1]

    pairs = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))
    return jnp.concatenate([shifted(i, j) for i, j in pairs] + [h + m * d, m], -1)


# ---------------------------------------------------------------------------------------
# the stages
# ---------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Stages:
    """Shared quantities of one robot state (rows indexed by MuJoCo body id or dof index).

    Attributes:
      xpos: (nbody, 3) body origins, world (row 0: the world).
      xmat: (nbody, 3, 3) body axes in the world.
      ref: (3,) origin of the frame ``C`` of the spatial quantities (the base origin).
      cdof: (nv, 6) motion subspaces ``S`` in ``C``, mixed base coordinates.
      cinert: (nbody, 10) body inertias about ``ref`` (world row zero).
      nu: (nv,) the mixed generalized velocity.
      cvel: (nbody, 6) body spatial velocities in ``C`` (None for position-only stages).
      cdof_dot: (nv, 6) ``Sdot`` (None for position-only stages).
    """

    xpos: jax.Array
    xmat: jax.Array
    ref: jax.Array
    cdof: jax.Array
    cinert: jax.Array
    nu: jax.Array
    cvel: jax.Array = None
    cdof_dot: jax.Array = None

    @property
    def dtype(self):
        return self.nu.dtype


def forward_kinematics(tree, base_position, base_rotation, joint_positions):
    """World frames of all tree nodes, depth by depth: ``(R, p)`` of shapes (n_rows, 3, 3) and
    (n_rows, 3), rows ordered ``[world; depth 1; depth 2; ...]``.

    ``base_rotation`` (3, 3) and ``base_position`` (3,) set the free-floating base node; they
    are ignored for a fixed base.
    """
    dtype = joint_positions.dtype
    t = joint_positions - jnp.asarray(tree.joint_ref, dtype)  # joint angles / displacements
    # sin t and 1 - cos t = 2 sin^2(t/2), once per joint; the barrier keeps XLA from
    # recomputing the transcendentals inside every fused consumer
    sh, ch = jnp.sin(0.5 * t), jnp.cos(0.5 * t)
    sin_t, one_minus_cos_t = _materialize((2 * sh * ch, 2 * sh * sh))
    R_levels = [jnp.eye(3, dtype=dtype)[None]]
    p_levels = [jnp.zeros((1, 3), dtype)]
    for lev in tree.levels:
        n = len(lev.nodes)
        if lev.free:
            R_levels.append(base_rotation[None].astype(dtype))
            p_levels.append(base_position[None].astype(dtype))
            continue
        # local transforms
        R_loc = jnp.asarray(lev.R0, dtype)
        p_loc = jnp.asarray(lev.p0, dtype)
        if lev.hinge_B is not None:
            s = _rows(sin_t, lev.q_index)[:, None, None]
            c1 = _rows(one_minus_cos_t, lev.q_index)[:, None, None]
            R_loc = R_loc + s * jnp.asarray(lev.hinge_B, dtype) + c1 * jnp.asarray(lev.hinge_C, dtype)
            if lev.anchor is not None:
                p_loc = p_loc - mat3_vec(R_loc, jnp.asarray(lev.anchor, dtype))
        if lev.slide_dir is not None:
            p_loc = p_loc + _rows(t, lev.q_index)[:, None] * jnp.asarray(lev.slide_dir, dtype)
        if lev.parent_rows is None:  # parent is the world
            R_levels.append(jnp.broadcast_to(R_loc, (n, 3, 3)))
            p_levels.append(jnp.broadcast_to(p_loc, (n, 3)))
            continue
        Rp, pp = _rows(R_levels[-1], lev.parent_rows), _rows(p_levels[-1], lev.parent_rows)
        # one materialized array per depth: without the barrier a compiler that fuses each
        # depth into the next recomputes the parents' products (3x per depth, compounding)
        R, p = _materialize((mat3_mul(Rp, R_loc), pp + mat3_vec(Rp, p_loc)))
        R_levels.append(R)
        p_levels.append(p)
    return jnp.concatenate(R_levels, 0), jnp.concatenate(p_levels, 0)


def _motion_subspaces(tree, R_all, p_all, ref, dtype):
    """(nv, 6) ``S``: constant base block (mixed), hinges ``[a; a x (ref - c)]``, slides ``[0; a]``."""
    blocks = []
    if tree.floating:
        blocks.append(jnp.asarray(np.block([[np.zeros((3, 3)), np.eye(3)], [np.eye(3), np.zeros((3, 3))]]), dtype))
    if len(tree.dof_rows):
        Rj = _rows(R_all, tree.dof_rows)
        a = mat3_vec(Rj, jnp.asarray(tree.dof_axis, dtype))
        anchor = _rows(p_all, tree.dof_rows)
        if tree.dof_anchor is not None:
            anchor = anchor + mat3_vec(Rj, jnp.asarray(tree.dof_anchor, dtype))
        hinge = cross(a, ref - anchor)
        if np.all(tree.dof_is_hinge):
            blocks.append(jnp.concatenate([a, hinge], -1))
        else:
            h = jnp.asarray(tree.dof_is_hinge[:, None])
            blocks.append(jnp.concatenate([jnp.where(h, a, 0.0), jnp.where(h, hinge, a)], -1))
    return jnp.concatenate(blocks, 0) if blocks else jnp.zeros((0, 6), dtype)


def stages(robot, state, velocity: bool = True) -> Stages:
    """Kinematics, motion subspaces, body inertias and (``velocity``) velocities of one state."""
    check_state_shapes(robot, state)
    info = robot.info
    tree = info.tree
    dtype = jnp.result_type(state.joint_positions, state.base_position, robot.inertial_params)
    q = state.joint_positions.astype(dtype)
    if tree.floating:
        R_B = state.base_rotation.astype(dtype)
        p_B = state.base_position.astype(dtype)
        nu = jnp.concatenate([state.base_velocity, state.joint_velocities]).astype(dtype)
    else:
        R_B, p_B = jnp.eye(3, dtype=dtype), jnp.zeros(3, dtype)
        nu = state.joint_velocities.astype(dtype)
    R_all, p_all = forward_kinematics(tree, p_B, R_B, q)
    xmat = _rows(R_all, tree.body_rows)
    xpos = _rows(p_all, tree.body_rows)
    ref = xpos[info.root_body]
    cdof = _motion_subspaces(tree, R_all, p_all, ref, dtype)
    pi = robot.inertial_params.astype(dtype)
    cinert = jnp.concatenate([jnp.zeros((1, 10), dtype), cinert_body(pi, xpos[1:], xmat[1:], ref)], 0)
    st = Stages(xpos=xpos, xmat=xmat, ref=ref, cdof=cdof, cinert=cinert, nu=nu)
    if not velocity:
        return st
    nbody = robot.mj_model.nbody
    both = tree_matmul(np.concatenate([info.dof_ancestors, tree.velocity_before], 0), cdof * nu[:, None])
    cvel, v_before = both[:nbody], both[nbody:]
    return dataclasses.replace(st, cvel=cvel, cdof_dot=motion_cross(v_before, cdof))


def gravity(robot, dtype):
    """(3,) gravity acceleration of the model (zero when the model disables gravity)."""
    if robot.mj_model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
        return jnp.zeros(3, dtype)
    return robot.mjx_model.opt.gravity.astype(dtype)


def bias_accelerations(robot, st: Stages, qacc=None):
    """Spatial accelerations ``[alpha; a]`` (nbody, 6) of every body in ``C``, without gravity:
    ``A (Sdot * nu + S * nudot)``; ``qacc=None`` gives the velocity-product (bias) part only.
    ``qacc`` is the mixed ``nudot``."""
    contrib = st.cdof_dot * st.nu[:, None]
    if qacc is not None:
        contrib = contrib + st.cdof * qacc[:, None]
    return tree_matmul(robot.info.dof_ancestors, contrib)


def point_kinematics(robot, st: Stages, frame_id: int):
    """World position (3,), rotation (3, 3) and body id of a frame."""
    info = robot.info
    b = int(info.frame_body[frame_id])
    R_b, p_b = st.xmat[b], st.xpos[b]
    dtype = p_b.dtype
    pos = p_b + mat3_vec(R_b, jnp.asarray(info.frame_pos[frame_id], dtype))
    rot = mat3_mul(R_b, jnp.asarray(info.frame_rot[frame_id], dtype))
    return pos, rot, b
