"""Measurement regressors and base inertial parameters (paper §3.3.1; Ayusawa et al. 2014).

Every measurement this module knows is linear in the inertial parameters ``pi`` (n_bodies, 10)
of :attr:`wbc_jax.Robot.inertial_params` (per body ``[m, m c_x, m c_y, m c_z, I_xx, I_xy,
I_xz, I_yy, I_yz, I_zz]``, CoM and inertia about the body origin, body axes; SI units):
``y = Y(q, nu, nudot) pi.ravel()``. The measurement *blocks* are

============== ===================== =============================================================
block          rows                  what it is
============== ===================== =============================================================
``base_wrench`` 6                    the first six entries of :func:`wbc_jax.dynamics.inverse_dynamics`:
                                     ``[force (N); torque about the base origin (N m)]``, world axes (the
                                     wrench a pole or the contacts exert on the robot, Ayusawa's
                                     under-actuated base-link equation)
``joint_torques`` n                  the remaining entries (N m or N), ``robot.joint_names`` order
``ft``          6 n_ft               :func:`wbc_jax.estimation.predict_ft` without contacts: each
                                     sensor's ``[force; torque]`` in its frame and URDF sign,
                                     rows sensor by sensor in ``robot.ft_sensor_names`` order
============== ===================== =============================================================

and the named measurement sets (:data:`MEASUREMENT_SETS`) are

* ``"inverse_dynamics"`` (a): base wrench + joint torques, full floating-base inverse dynamics;
* ``"ft"`` (b): the six F/T sensor wrenches, the iCub's real measurement (each sensor sees the
  sub-tree beyond it; the iCub has no joint-torque sensors);
* ``"base_wrench"`` (c): the base wrench only;
* ``"estimator"``: (a) and (b) together. The §3.2 estimators
  (:func:`wbc_jax.estimation.estimate_external_wrenches`, ``estimate_joint_torques``) use the
  parameters only through the Newton-Euler sums of each F/T sub-tree (6-D, at its root) and
  their projections on the joints inside it; the sub-tree sums are differences of F/T rows
  and of the base wrench, and a joint's in-sub-tree projection is its inverse-dynamics row
  minus projections of the F/T rows beyond it. Two parameter sets with the same base
  parameters of this set therefore give identical estimates (tested), while sharing only
  the (b) base parameters keeps the contact wrenches on the limbs' sub-trees identical but
  not the joint torques (tested too).

The inverse-dynamics rows come from :func:`wbc_jax.dynamics.regressor`, the F/T rows from its
base-wrench rows (each body's own wrench regressor, summed over the bodies beyond each sensor
and moved to the sensor frame, :func:`ft_regressor`), checked against the derivative of
:func:`wbc_jax.estimation.predict_ft`.

Base parameters
---------------
:func:`base_parameters` stacks ``Y`` at many random states (:func:`random_states`) of a
*condition*: ``"floating"`` (random base pose, velocity and acceleration: a free-floating or
balancing robot) or ``"fixed"`` (base held at one pose, zero base velocity and acceleration:
the iCub on its pole, where gravity is a fixed vector in base axes and fewer combinations
are excited). Columns are scaled by a typical size of each parameter (``m_b``, ``m_b l``,
``m_b l^2`` with the reference mass ``m_b`` of the body and ``l = 0.1 m``), then a QR
factorization with column pivoting picks ``r`` independent columns ``idx`` (the rank ``r`` is
where the pivots drop below ``rtol`` times the first; the gap between the last kept and the
first dropped pivot is recorded, about 1e-2 against 1e-15 on the iCub) and
``K = argmin ||Y - Y[:, idx] K||`` is solved. Then

* ``pi_b = K @ pi.ravel()`` are the base parameters, ``Y pi = Y[:, idx] pi_b`` for every
  state of the condition, and ``K[:, idx] = I``: base parameter ``k`` is the standard
  parameter ``idx[k]`` plus a fixed combination of the dependent ones
  (:meth:`BaseParameters.describe` prints it);
* :meth:`BaseParameters.representative` maps ``pi_b`` back to a full set: the one closest to
  a reference (e.g. CAD) in the metric of the column scales, ``pi = pi_ref + S^2 K^T (K S^2
  K^T)^-1 (pi_b - K pi_ref)``, or with the dependent parameters at zero when no reference is
  given;
* :meth:`BaseParameters.null_space` spans the changes of ``pi`` no measurement of the set sees.

On iCubGazeboV2_5 (39 bodies, 390 parameters) this gives, floating: 234 for (a), 172 for (b),
234 for (c) (the base-link equation identifies everything the whole-body one does, as
Ayusawa et al. show), 294 for the estimator set; fixed on a pole: 221, 172, 221, 281
(computed, not hard-wired: :func:`base_parameters` recomputes them for any model; the tests
pin these numbers).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from wbc_jax import RobotState
from wbc_jax import dynamics as D
from wbc_jax import estimation as E
from wbc_jax.errors import WbcError

__all__ = ["BLOCKS", "MEASUREMENT_SETS", "PARAMETER_NAMES", "IdentificationError", "resolve_blocks", "block_rows",
           "parameter_names", "parameter_scales", "ft_regressor", "ft_regressor_autodiff", "measurement_regressor",
           "measurement_offset", "stacked_regressor", "batched_regressor", "random_states", "row_selection",
           "available_blocks", "joint_limits",
           "iterate_chunks", "BaseParameters", "base_parameters", "LENGTH_SCALE"]

BLOCKS = ("base_wrench", "joint_torques", "ft")
MEASUREMENT_SETS = {
    "inverse_dynamics": ("base_wrench", "joint_torques"),
    "ft": ("ft",),
    "base_wrench": ("base_wrench",),
    "estimator": ("base_wrench", "joint_torques", "ft"),
}
PARAMETER_NAMES = ("m", "mcx", "mcy", "mcz", "Ixx", "Ixy", "Ixz", "Iyy", "Iyz", "Izz")
LENGTH_SCALE = 0.1  # m: the size of an iCub link, for the scale of first and second moments
CHUNK = 64  # samples per compiled regressor call (the last chunk is padded: one compilation)


class IdentificationError(WbcError, ValueError):
    """Identification cannot proceed: unknown measurement set, rank-deficient data, bad arguments."""


def resolve_blocks(measurement) -> tuple:
    """Canonical block tuple (in :data:`BLOCKS` order) of a set name or a sequence of block names."""
    if isinstance(measurement, str):
        if measurement in MEASUREMENT_SETS:
            return MEASUREMENT_SETS[measurement]
        if measurement in BLOCKS:
            return (measurement,)
        raise IdentificationError(f"unknown measurement set {measurement!r}; the sets are {list(MEASUREMENT_SETS)} "
                                  f"and the blocks {list(BLOCKS)}")
    blocks = tuple(measurement)
    bad = [b for b in blocks if b not in BLOCKS]
    if bad or not blocks:
        raise IdentificationError(f"measurement blocks must be a non-empty subset of {list(BLOCKS)}, got {blocks}")
    return tuple(b for b in BLOCKS if b in blocks)


def block_rows(robot, blocks) -> dict:
    """``{block: slice}`` of the rows of :func:`measurement_regressor` for ``blocks``."""
    sizes = {"base_wrench": 6, "joint_torques": robot.n_joints, "ft": 6 * len(robot.ft_sensors)}
    out, k = {}, 0
    for b in resolve_blocks(blocks):
        out[b] = slice(k, k + sizes[b])
        k += sizes[b]
    return out


def parameter_names(robot) -> tuple:
    """``("root_link.m", "root_link.mcx", ...)``: names of the flattened (10 n_bodies,) parameters."""
    return tuple(f"{b}.{p}" for b in robot.body_names for p in PARAMETER_NAMES)


def parameter_scales(reference, length=LENGTH_SCALE) -> np.ndarray:
    """(10 n_bodies,) typical sizes ``[m, m l (3), m l^2 (6)]`` per body from reference masses
    (floored at 0.01 kg), for column scaling and the metric of :meth:`BaseParameters.representative`."""
    ref = np.asarray(reference, np.float64).reshape(-1, 10)
    m = np.maximum(np.abs(ref[:, 0]), 0.01)
    per = np.array([1.0] + [length] * 3 + [length ** 2] * 6)
    return (m[:, None] * per[None, :]).reshape(-1)


# --- regressors -----------------------------------------------------------------------------------

def ft_regressor(robot, state, accelerations):
    """(6 n_ft, 10 n_bodies) ``Y_ft`` with ``predict_ft(robot(pi), state, nudot).ravel() = Y_ft pi.ravel()``
    (no contacts).

    Floating base: from the base-wrench rows of :func:`wbc_jax.dynamics.regressor`. Those six
    rows are the sum over *all* bodies of each body's Newton-Euler wrench (gravity included)
    ``[force; torque about the base origin]``, world axes, so the columns of body ``i`` are that
    body's own wrench regressor. A sensor's reading is the sum of the wrenches of the bodies
    beyond it (the sub-tree of its child link, :func:`wbc_jax.estimation.subtree_partition`),
    moved to the sensor origin, in sensor axes, with the URDF sign: a masked sum and a 6x6
    transform of those columns (about 30 times cheaper than differentiating the F/T model).
    Fixed base: :func:`ft_regressor_autodiff`. The tests check both against each other and
    against :func:`wbc_jax.estimation.predict_ft`.
    """
    if not robot.floating_base:
        return ft_regressor_autodiff(robot, state, accelerations)
    Yb = D.regressor(robot, state, accelerations)[:6]  # (6, p): per-body [force; torque about p_B], world
    part = E.subtree_partition(robot)
    p_B = jnp.asarray(state.base_position, Yb.dtype)
    rows = []
    for k, sensor in enumerate(robot.ft_sensors):
        mask = jnp.asarray(np.repeat(part.descendants[int(part.ft_child_body[k])][1:], 10), Yb.dtype)
        f, tau = Yb[:3] * mask, Yb[3:] * mask
        H = D.frame_pose(robot, state, sensor.frame).astype(Yb.dtype)
        R, p = H[:3, :3], H[:3, 3]
        d = p_B - p  # torque about the sensor origin: tau + (p_B - p) x f
        tau_s = tau + jnp.stack([d[1] * f[2] - d[2] * f[1], d[2] * f[0] - d[0] * f[2], d[0] * f[1] - d[1] * f[0]])
        rows.append(sensor.sign * jnp.concatenate([R.T @ f, R.T @ tau_s], 0))
    return jnp.concatenate(rows, 0)


def ft_regressor_autodiff(robot, state, accelerations):
    """The F/T regressor by reverse-mode differentiation of :func:`wbc_jax.estimation.predict_ft`
    with respect to ``pi`` (exact, the model is linear in ``pi``; any base)."""
    nb = len(robot.body_names)

    def f(p):
        return E.predict_ft(robot.with_inertial_parameters(p.reshape(nb, 10)), state, accelerations).reshape(-1)

    return jax.jacrev(f)(robot.inertial_params.reshape(-1))


def measurement_regressor(robot, state, accelerations, blocks):
    """(rows, 10 n_bodies) regressor of one sample for ``blocks`` (a set name or block names,
    static), rows as in :func:`block_rows`. Pure; ``vmap`` over samples."""
    blocks = resolve_blocks(blocks)
    rows = []
    if "base_wrench" in blocks or "joint_torques" in blocks:
        if "base_wrench" in blocks:
            robot.require_floating_base("the base_wrench measurement")
        Y = D.regressor(robot, state, accelerations)
        nb = robot.nv - robot.n_joints
        if "base_wrench" in blocks:
            rows.append(Y[:nb])
        if "joint_torques" in blocks:
            rows.append(Y[nb:])
    if "ft" in blocks:
        rows.append(ft_regressor(robot, state, accelerations))
    return jnp.concatenate(rows, 0)


def measurement_offset(robot, state, accelerations, blocks, contacts=(), contact_wrenches=None):
    """(rows,) the part of the measurements that does not depend on ``pi``: the effect of known
    external wrenches ``contact_wrenches`` (n_contacts, 6) ``[force; torque]`` at the
    :class:`wbc_jax.estimation.Contact` points, world axes (zero without contacts), so that
    ``y = Y pi + offset``. Contacts must be frame origins here (``position = (0, 0, 0)``)."""
    blocks = resolve_blocks(blocks)
    contacts = tuple(contacts)
    dtype = jnp.result_type(robot.inertial_params, accelerations)
    n_rows = sum(s.stop - s.start for s in block_rows(robot, blocks).values())
    if not contacts:
        return jnp.zeros((n_rows,), dtype)
    zero = robot.with_inertial_parameters(jnp.zeros_like(robot.inertial_params))
    rows = []
    if "base_wrench" in blocks or "joint_torques" in blocks:
        ext = {c.link: w for c, w in zip(contacts, contact_wrenches)}
        tau = D.inverse_dynamics(zero, state, accelerations, ext)
        nb = robot.nv - robot.n_joints
        if "base_wrench" in blocks:
            rows.append(tau[:nb])
        if "joint_torques" in blocks:
            rows.append(tau[nb:])
    if "ft" in blocks:
        rows.append(E.predict_ft(zero, state, accelerations, contacts, contact_wrenches).reshape(-1))
    return jnp.concatenate(rows, 0).astype(dtype)


@functools.lru_cache(maxsize=None)
def batched_regressor(blocks):
    """``jit(vmap)`` of :func:`measurement_regressor` over samples: ``f(robot, states, nudot)`` ->
    (c, rows, 10 n_bodies); one compiled function per block tuple, shared by every caller."""
    blocks = resolve_blocks(blocks)
    return jax.jit(jax.vmap(lambda r, s, a: measurement_regressor(r, s, a, blocks), in_axes=(None, 0, 0)))


def _take(tree, sl):
    return jax.tree_util.tree_map(lambda x: x[sl], tree)


def _pad(tree, n):
    return jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], n - x.shape[0], 0)], 0), tree)


def iterate_chunks(states, accelerations, chunk=CHUNK):
    """Yield ``(states, accelerations, n_valid)`` chunks of exactly ``chunk`` samples (the last
    padded with copies of the last sample), so that a jitted function compiles once."""
    T = accelerations.shape[0]
    for i in range(0, T, chunk):
        s, a = _take(states, slice(i, i + chunk)), accelerations[i:i + chunk]
        k = a.shape[0]
        if k < chunk:
            s, a = _pad(s, chunk), _pad(a, chunk)
        yield s, a, k


def stacked_regressor(robot, states, accelerations, blocks, chunk=CHUNK) -> np.ndarray:
    """(T, rows, 10 n_bodies) regressors of a batch of samples (host array; memory grows with T:
    for large datasets use :func:`identification.inertial.regressor_statistics`)."""
    f = batched_regressor(resolve_blocks(blocks))
    out = []
    for s, a, k in iterate_chunks(states, accelerations, chunk):
        out.append(np.asarray(f(robot, s, a))[:k])
    return np.concatenate(out, 0)


# --- random states ----------------------------------------------------------------------------------

def joint_limits(robot) -> tuple:
    """(lower, upper) (n,) joint limits of the model in ``robot.joint_names`` order (rad or m;
    +-pi for an unlimited hinge)."""
    import mujoco

    m = robot.mj_model
    lo, hi = [], []
    for name in robot.joint_names:
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        if m.jnt_limited[j]:
            lo.append(m.jnt_range[j, 0]), hi.append(m.jnt_range[j, 1])
        else:
            lo.append(-np.pi), hi.append(np.pi)
    return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def random_states(robot, n, seed=0, condition="floating", base_pose=None, dtype=jnp.float64):
    """``(states, accelerations)``: ``n`` random samples (batched :class:`wbc_jax.RobotState`
    and (n, nv) mixed ``nudot``): joints uniform within their limits, joint velocities and
    accelerations standard normal (rad/s, rad/s^2); ``"floating"``: random base position,
    uniform random orientation, standard-normal base velocity and acceleration; ``"fixed"``:
    the base at ``base_pose = (position (3,), quaternion wxyz (4,))`` (default: the model's
    initial pose) with zero base velocity and acceleration."""
    if condition not in ("floating", "fixed"):
        raise IdentificationError(f"condition must be 'floating' or 'fixed', got {condition!r}")
    rng = np.random.default_rng(seed)
    lo, hi = joint_limits(robot)
    nj = robot.n_joints
    q = rng.uniform(lo, hi, size=(n, nj))
    qd, qdd = rng.normal(size=(n, nj)), rng.normal(size=(n, nj))
    if condition == "floating":
        pos = rng.normal(size=(n, 3))
        quat = rng.normal(size=(n, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        v, a = rng.normal(size=(n, 6)), rng.normal(size=(n, 6))
    else:
        p0, q0 = _default_pose(robot) if base_pose is None else base_pose
        pos = np.broadcast_to(np.asarray(p0, np.float64), (n, 3))
        quat = np.broadcast_to(np.asarray(q0, np.float64) / np.linalg.norm(q0), (n, 4))
        v, a = np.zeros((n, 6)), np.zeros((n, 6))
    c = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    states = RobotState(c(pos), c(quat), c(q), c(v), c(qd))
    acc = c(np.concatenate([a, qdd], 1)) if robot.floating_base else c(qdd)
    return states, acc


def _default_pose(robot):
    m = robot.mj_model
    if robot.floating_base:
        return np.asarray(m.qpos0[:3]), np.asarray(m.qpos0[3:7])
    return np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])


# --- base parameters ----------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True, eq=False)
class BaseParameters:
    """Identifiable combinations ``pi_b = K pi.ravel()`` of one robot, measurement set and
    condition (see the module doc). Host-side (NumPy) arrays; :meth:`project` also works on
    JAX arrays inside ``jit``.

    Attributes:
      robot_name, body_names: the robot.
      blocks: the measurement blocks. condition: ``"floating"`` or ``"fixed"``.
      base_pose: the fixed base pose ``(position, quaternion)`` (``None`` if floating).
      independent: (r,) indices of the chosen standard parameters in the flattened vector.
      K: (r, 10 n_bodies) the projection.
      scales: (10 n_bodies,) the parameter scales used (:func:`parameter_scales`).
      pivots: (10 n_bodies,) ``|R_ii| / |R_00|`` of the pivoted QR of the scaled stack.
      rtol: the rank threshold on the pivots. n_states: the random states stacked.
      ft_sensors: the F/T sensors measured (``None``: all of the robot's).
    """

    robot_name: str
    body_names: tuple
    blocks: tuple
    condition: str
    base_pose: tuple | None
    independent: np.ndarray
    K: np.ndarray
    scales: np.ndarray
    pivots: np.ndarray
    rtol: float
    n_states: int
    ft_sensors: tuple | None = None

    @property
    def n_base(self) -> int:
        return int(self.K.shape[0])

    @property
    def n_parameters(self) -> int:
        return int(self.K.shape[1])

    @property
    def gap(self) -> tuple:
        """(last kept pivot, first dropped pivot), relative to the first: the rank decision's margin."""
        r = self.n_base
        nxt = float(self.pivots[r]) if r < len(self.pivots) else 0.0
        return float(self.pivots[r - 1]), nxt

    def names(self) -> tuple:
        """Name of each base parameter: the standard parameter it is built on."""
        all_names = tuple(f"{b}.{p}" for b in self.body_names for p in PARAMETER_NAMES)
        return tuple(all_names[i] for i in self.independent)

    def describe(self, k: int, tol: float = 1e-9, max_terms: int = 8) -> str:
        """Human-readable ``"r_foot.m + 0.1 r_ankle_2.mcx - ..."`` for base parameter ``k``."""
        all_names = tuple(f"{b}.{p}" for b in self.body_names for p in PARAMETER_NAMES)
        row = self.K[k]
        nz = np.flatnonzero(np.abs(row) * self.scales > tol * np.max(np.abs(row) * self.scales))
        nz = sorted(nz, key=lambda j: (j != self.independent[k], -abs(row[j]) * self.scales[j]))
        terms = [f"{row[j]:+.6g} {all_names[j]}" for j in nz[:max_terms]]
        more = f" ... ({len(nz) - max_terms} more terms)" if len(nz) > max_terms else ""
        return " ".join(terms) + more

    def project(self, pi):
        """``pi_b`` (r,) of parameters ``pi`` (n_bodies, 10) or (10 n_bodies,); NumPy or JAX."""
        xp = jnp if isinstance(pi, jax.Array) else np
        flat = xp.reshape(pi, (-1,))
        return xp.asarray(self.K, dtype=flat.dtype) @ flat

    def representative(self, pi_b, reference=None) -> np.ndarray:
        """(n_bodies, 10) full parameters with base parameters ``pi_b``: the closest to
        ``reference`` (n_bodies, 10) in the scaled metric ``sum ((pi - pi_ref) / scales)^2``, or
        (no reference) the independent parameters set to ``pi_b`` and the others to zero."""
        pi_b = np.asarray(pi_b, np.float64)
        if pi_b.shape != (self.n_base,):
            raise IdentificationError(f"pi_b must have shape ({self.n_base},), got {pi_b.shape}")
        p = self.n_parameters
        if reference is None:
            out = np.zeros(p)
            out[self.independent] = pi_b
            return out.reshape(-1, 10)
        ref = np.asarray(reference, np.float64).reshape(-1)
        S2 = self.scales ** 2
        A = (self.K * S2) @ self.K.T
        corr = S2 * (self.K.T @ np.linalg.solve(A, pi_b - self.K @ ref))
        return (ref + corr).reshape(-1, 10)

    def null_space(self) -> np.ndarray:
        """(10 n_bodies, 10 n_bodies - r) orthonormal basis (in scaled coordinates mapped back) of
        the parameter changes that leave every measurement of the set unchanged: ``K @ N = 0``."""
        Ks = self.K * self.scales[None, :]
        _, s, Vt = np.linalg.svd(Ks)
        N = Vt[self.n_base:].T
        return N * self.scales[:, None]


def _rows_per_state(robot, blocks):
    return sum(s.stop - s.start for s in block_rows(robot, blocks).values())


_CACHE: dict = {}
_STACKS: dict = {}


def available_blocks(robot) -> tuple:
    """The blocks a robot model has: ``base_wrench`` needs a floating base, ``ft`` F/T sensors."""
    return tuple(b for b in BLOCKS if (b != "base_wrench" or robot.floating_base) and (b != "ft" or robot.ft_sensors))


def _random_stack(robot, condition, pose_key, n_states, seed):
    """(n_states, rows of all available blocks, p) regressors at random states (cached)."""
    key = (robot.info, condition, pose_key, n_states, seed)
    if key not in _STACKS:
        pose = None if pose_key is None else (np.asarray(pose_key[0]), np.asarray(pose_key[1]))
        states, acc = random_states(robot, n_states, seed, condition, pose)
        _STACKS[key] = stacked_regressor(robot, states, acc, available_blocks(robot))
    return _STACKS[key]


def row_selection(robot, blocks, ft_sensors=None) -> np.ndarray:
    """Indices, into the rows of :func:`measurement_regressor` for ``blocks``, of the rows kept
    when only the F/T sensors ``ft_sensors`` (names; default all) are measured."""
    rows = block_rows(robot, blocks)
    keep = []
    for b, sl in rows.items():
        idx = np.arange(sl.start, sl.stop)
        if b == "ft" and ft_sensors is not None:
            unknown = sorted(set(ft_sensors) - set(robot.ft_sensor_names))
            if unknown:
                raise IdentificationError(f"unknown F/T sensors {unknown}; the robot has {list(robot.ft_sensor_names)}")
            mask = np.repeat(np.isin(robot.ft_sensor_names, list(ft_sensors)), 6)
            idx = idx[mask]
        keep.append(idx)
    return np.concatenate(keep)


def _compute_base_parameters(robot, blocks, condition, pose_key, n_states, seed, rtol, ft_sensors) -> BaseParameters:
    Yall = _random_stack(robot, condition, pose_key, n_states, seed)
    all_blocks = available_blocks(robot)
    offset = block_rows(robot, all_blocks)
    sel = []
    for b, sl in block_rows(robot, blocks).items():
        local = row_selection(robot, (b,), ft_sensors)
        sel.append(offset[b].start + local)
    sel = np.concatenate(sel)
    Y = Yall[:, sel].reshape(-1, Yall.shape[-1])
    scales = parameter_scales(np.asarray(robot.inertial_params))
    Ys = Y * scales[None, :]
    # compress the rows first (Ys = Q0 R0: same column relations, a square problem), then pivot
    R0 = np.linalg.qr(Ys, mode="r") if Ys.shape[0] > Ys.shape[1] else Ys
    _, R, piv = scipy.linalg.qr(R0, mode="economic", pivoting=True)
    d = np.abs(np.diag(R))
    pivots = np.zeros(Ys.shape[1])
    pivots[:d.size] = d / d[0]
    r = int(np.sum(pivots > rtol))
    idx = np.sort(piv[:r])
    Ks, *_ = np.linalg.lstsq(R0[:, idx], R0, rcond=None)  # scaled: Ys = Ys[:, idx] Ks
    Ks[np.abs(Ks) < 1e-11] = 0.0
    Ks[:, idx] = np.eye(r)  # exact by construction (lstsq leaves rounding there)
    K = Ks / scales[None, :] * scales[idx][:, None]
    pose = None if pose_key is None else (np.asarray(pose_key[0]), np.asarray(pose_key[1]))
    return BaseParameters(robot.name, tuple(robot.body_names), blocks, condition, pose, idx, K, scales, pivots,
                          rtol, n_states, None if ft_sensors is None else tuple(ft_sensors))


def base_parameters(robot, measurement="estimator", condition="floating", base_pose=None, n_states=None, seed=0,
                    rtol=1e-8, ft_sensors=None) -> BaseParameters:
    """The base parameters of ``robot`` for a measurement set (see the module doc).

    Args:
      measurement: a name of :data:`MEASUREMENT_SETS` or a sequence of :data:`BLOCKS`.
      condition: ``"floating"`` or ``"fixed"`` (base at ``base_pose``, see :func:`random_states`).
      n_states: random states to stack (default: enough for three times as many rows as
        parameters with the smallest block, at least 64); the regressors of all blocks at these
        states are computed once per robot model, condition and pose and shared by the sets.
      rtol: rank threshold on the pivots of the scaled QR.
      ft_sensors: names of the F/T sensors measured (default: all of the robot's).

    The random states are drawn with ``seed``; the result is cached per robot model, set,
    condition and pose. The column scales use ``robot.inertial_params`` as reference masses.
    """
    blocks = resolve_blocks(measurement)
    if condition not in ("floating", "fixed"):
        raise IdentificationError(f"condition must be 'floating' or 'fixed', got {condition!r}")
    missing = [b for b in blocks if b not in available_blocks(robot)]
    if missing:
        raise IdentificationError(f"robot {robot.name!r} has no {missing} measurement (a base wrench needs a floating "
                                  f"base, F/T rows need F/T sensors)")
    p = 10 * len(robot.body_names)
    if n_states is None:  # enough for three times as many rows as parameters with the smallest block
        n_states = max(64, int(math.ceil(3 * p / min(_rows_per_state(robot, (b,)) for b in available_blocks(robot)))))
    pose_key = None
    if condition == "fixed":
        p0, q0 = _default_pose(robot) if base_pose is None else base_pose
        pose_key = (tuple(np.asarray(p0, float).round(12)), tuple(np.asarray(q0, float).round(12)))
    masses = tuple(np.asarray(robot.inertial_params[:, 0]).round(9))
    if ft_sensors is not None:
        ft_sensors = tuple(s for s in robot.ft_sensor_names if s in set(ft_sensors))
        if ft_sensors == tuple(robot.ft_sensor_names):
            ft_sensors = None
    key = (robot.info, masses, blocks, condition, pose_key, int(n_states), int(seed), float(rtol), ft_sensors)
    if key not in _CACHE:
        _CACHE[key] = _compute_base_parameters(robot, blocks, condition, pose_key, int(n_states), int(seed),
                                               float(rtol), ft_sensors)
    return _CACHE[key]
