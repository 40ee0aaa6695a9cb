"""Task-space inverse dynamics with inequality constraints, as one QP per control step.

The paper's controller (Nori et al. 2015, eq. 8-17; :mod:`wbc_jax.control.tsid`) keeps the
contacts stable only through its choice of ``f0`` and ``W`` (section 4.3); here friction
cones, centres of pressure, unilaterality and torque limits are hard constraints of a QP
solved by :func:`wbc_jax.control.qp.solve_qp` (batched, warm-started, differentiable).

Formulation
-----------
Contacts ``k = 1..m``: six rows of ``Jc`` each (``[linear; angular]`` at the contact point,
world axes, the convention of :func:`wbc_jax.control.prioritized_tsid`) and a wrench
``f_k = [force; torque about the point]`` in world axes. A contact is a *surface* (a foot:
a rectangle in its contact frame ``R_k``, whose z axis is the surface normal into the
robot) or a *point* (an arm on a table: force only, normal ``n_k`` given in world axes).

Decision variables: ``nudot`` (nv), the contact wrenches ``f`` (6m) and ``tau`` (n). The
joint rows of the dynamics (eq. 8b), ``tau = (M nudot + h - Jc^T f)[nv - n:]``, define
``tau`` as an affine function of ``(nudot, f)``; it is substituted, so the QP variable is
``x = (nudot, f)`` of size ``nx = nv + 6m`` and ``tau`` is recovered exactly from it.

Equalities (``6 + 6m`` rows, always full row rank for a floating base):

* eq. 8b, base rows: ``M_b nudot + h_b = Jc_b^T f``;
* eq. 8c for every active contact: ``Jc_k nudot + Jdot_k nu = 0`` (a point contact: the
  three linear rows, and ``torque_k = 0``);
* an inactive contact (traced mask): ``f_k = 0`` (the same rows, switched by ``jnp.where``:
  no Python branching, fixed shapes).

Inequalities ``C x <= d`` (an inactive contact's rows are switched off):

* torque limits ``|tau_j| <= tau_max_j`` (``2 n`` rows; from the model's actuator ranges,
  :func:`torque_limits`; ``inf`` for an unactuated joint switches the rows off);
* every surface contact: the contact-wrench cone of its rectangle
  (:func:`wbc_jax.contacts.rectangle_wrench_cone`, 16 rows: the inscribed friction pyramid
  ``|f_x|, |f_y| <= mu cos(pi/4) f_z``, the CoP inside the rectangle shrunk by ``cop_margin``
  on every side, the yaw-torque bounds), and unilaterality ``f_z >= f_min`` (17 rows); a
  margin larger than half the rectangle's width asks for the impossible and makes the QP
  infeasible (reported as such, with ``f_min > 0``);
* every point contact: the inscribed pyramid on its force (4 rows) and ``f_n >= f_min``;
* optional (``joint_acc_bounds``): ``lo <= qddot <= hi`` (``2 n`` rows), e.g. from
  :func:`joint_limit_acceleration_bounds`.

``mu``, ``f_min``, ``cop_margin`` and every weight are traced values.

Cost (weighted tasks, :class:`QPTSIDWeights`):

* momentum rate (eq. 13 reference ``Hdot*``): ``w_h ||C f + f_g - Hdot*||^2`` with ``C`` the
  centroidal wrench map (eq. 15) of the contact points;
* regulated arm wrenches (section 4.4, ``w = w_d``): ``w_arm ||f_k - w_d,k||^2`` on the
  active point contacts;
* posture (eq. 12): ``w_q ||qddot - qddot*||^2``;
* frame tasks: ``w_j ||J_j nudot - rhs_j||^2`` for any extra ``(J_j, rhs_j, w_j)``;
* the paper's force regularization ``w_f ||f_k||_{W_k}^2`` (``W_k`` in contact axes, ``f0 = 0``)
  and ``w_nu ||nudot||^2`` (these make the Hessian positive definite);
* optional, ``w_i ||N_s f||_W^2`` (``internal_force_reg``, default 0): ``N_s`` the orthogonal
  projector onto the null space of the centroidal map of the active surface contacts (their
  internal wrench: with both feet down, the 6 directions of ``f`` that neither move the
  momentum nor load the arms). It pins the load split between the feet without ``w_f``'s pull
  of the total wrench toward zero (a CoM sag) and of load onto regulated arms; with one foot
  down ``N_s = 0``.

Sizes with the iCub (nv = 38, n = 32): two feet: ``nx = 50``, ``p = 18``, ``m_ineq = 98``
(plus 64 with joint-acceleration bounds); four contacts (feet and two arm points):
``nx = 62``, ``p = 30``, ``m_ineq = 108``.

Solving: :func:`solve_qp_tsid` passes :func:`wbc_jax.control.qp.solve_qp` a basis of the
null space of the equalities built from the constrained dynamics parametrized by the joint
torques (``x = x0 + Z tau``: Cholesky factorizations of ``M`` and of the contact Schur
complement ``D Jc M^-1 Jc^T D + (I - D)``), so the interior-point iterations work on ``n``
variables (32 for the iCub) instead of ``nx``; since ``T Z = I`` (``T`` the torque rows of
eq. 8b), the torque limits are bounds on those variables (``reduced_bounds``), which cost
the iterations ``O(n)`` instead of ``O(n^2)`` per row.

Safe fallback: when the QP is not solved (``status`` of :mod:`wbc_jax.control.qp`: bad
input, infeasible, or iteration limit with a constraint row violated by more than ``10 tol``
relative to ``1 +`` its own bound (rows normalized),
``tol`` of :func:`wbc_jax.control.qp.default_tol`: 1e-7 in float64, 1e-3 in float32),
``ok = False`` and the torque is ``clip(h_j, -tau_max, tau_max)`` with ``nudot = 0``, ``f = 0``
(the output of the torque formula at zero acceleration and contact force, as in
:func:`wbc_jax.control.prioritized_tsid`), non-finite entries of ``h`` replaced by 0: finite,
never NaN. An iterate at the iteration limit whose residuals are small is used (``ok``
stays ``False``, ``used`` is ``True``).
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from wbc_jax._precision import full_float32_matmuls
from wbc_jax.control import qp as QP
from wbc_jax.control.distribution import centroidal_wrench_map
from wbc_jax.contacts import rectangle_wrench_cone, pyramid_mu
from wbc_jax.errors import ShapeError

__all__ = ["ContactKind", "QPContacts", "QPReferences", "QPLimits", "QPTSIDWeights", "QPTSIDResult",
           "QPTSIDProblem", "qp_tsid", "build_qp_tsid", "solve_qp_tsid",
           "torque_limits", "joint_limit_acceleration_bounds",
           "qp_sizes", "SURFACE", "POINT"]

class ContactKind(str, enum.Enum):
    """A QP-TSID contact: a support *surface* (a foot's rectangle: wrench cone, CoP) or a
    *point* (a hand on a table: force only)."""

    SURFACE = "surface"
    POINT = "point"


SURFACE, POINT = ContactKind.SURFACE, ContactKind.POINT


@dataclasses.dataclass(frozen=True)
class QPContacts:
    """The contacts of one QP-TSID problem (``m`` contacts; a registered pytree, ``kinds``
    static).

    ``Jc`` (6m, nv), ``Jc_dot_nu`` (6m,): the contact points' Jacobians and bias accelerations
    (``[linear; angular]``, world axes). ``active`` (m,) bool (traced). ``kinds``: a
    :class:`ContactKind` per contact. ``points`` (m, 3) the contact points (world);
    ``rotations`` (m, 3, 3) the contact axes ``R_k`` (z: the surface normal, into the robot; a
    point contact's normal is ``R_k[:, 2]``). ``rectangles`` (m, 4) ``(x_min, x_max, y_min,
    y_max)`` of each surface contact's support rectangle in its contact axes, relative to the
    contact point (ignored for points). ``weights`` (6m,) the diagonal of ``W_k`` in contact
    axes (``None``: ones). ``wrench_des`` (6m,) the desired wrenches ``w_d`` of the point
    contacts (world axes; surface entries ignored; ``None``: zero).
    """

    Jc: Any
    Jc_dot_nu: Any
    active: Any
    kinds: tuple
    points: Any
    rotations: Any
    rectangles: Any
    weights: Any = None
    wrench_des: Any = None


@dataclasses.dataclass(frozen=True)
class QPReferences:
    """The task references of one QP-TSID problem (a registered pytree).

    ``com`` (3,). ``f_grav`` (6,) the gravity wrench on the robot at its CoM, ``[m g; 0]`` with
    ``g`` the gravity *vector* (``robot.mjx_model.opt.gravity``, e.g. ``(0, 0, -9.81)``): its
    third entry is ``-m 9.81``. ``hdot_star`` (6,) the momentum-rate reference (eq. 13).
    ``qdd_star`` (n,) the postural reference (eq. 12); its length is the number of joints.
    """

    com: Any
    f_grav: Any
    hdot_star: Any
    qdd_star: Any


@dataclasses.dataclass(frozen=True)
class QPLimits:
    """The hard limits of one QP-TSID problem (a registered pytree; every field traced).

    ``tau_max`` (n,) joint torque limits (``inf``: unlimited; :func:`torque_limits`). ``mu``
    () the friction coefficient. ``f_min`` () the minimum normal force of an active contact.
    ``cop_margin`` () the distance the CoP keeps from the rectangle borders.
    ``joint_acc_bounds``: optional ``(lo (n,), hi (n,))`` on ``qddot``
    (:func:`joint_limit_acceleration_bounds`).
    """

    tau_max: Any
    mu: Any
    f_min: Any = 0.0
    cop_margin: Any = 0.0
    joint_acc_bounds: Any = None


for _cls, _static in ((QPContacts, ["kinds"]), (QPReferences, []), (QPLimits, [])):
    jax.tree_util.register_dataclass(_cls, data_fields=[f.name for f in dataclasses.fields(_cls)
                                                        if f.name not in _static], meta_fields=_static)


@dataclasses.dataclass(frozen=True)
class QPTSIDWeights:
    """Traced weights of the QP-TSID cost (a pytree; every field a scalar array)."""

    momentum: Any = 1.0  # w_h, per (N)^2 and (N m)^2
    arm_force: Any = 1.0  # w_arm
    posture: Any = 1e-2  # w_q, per (rad/s^2)^2
    # w_f, times the contact weights W_k. With both feet down it alone fixes the internal force
    # between them (unless w_i > 0): float32 torques differ from float64 ones by 12.5 % (median)
    # at 1e-4 and by 1.3 % at 1e-3, but 1e-3 pulls load onto regulated arms (about
    # w_f f_foot / w_arm: 10 % of the 2 N arm force) and lowers the CoM (README, QP section,
    # experiments.qp_force_reg).
    force_reg: Any = 1e-4
    # w_i: weights only the feet's internal wrench (the part of the active surface contacts'
    # wrenches in the null space of their centroidal map), so, unlike w_f, it leaves the total
    # contact wrench and the arm forces alone; 0 (the paper's cost) by default.
    internal_force_reg: Any = 0.0
    nudot_reg: Any = 1e-6  # w_nu

    @staticmethod
    def check(name: str, value) -> float:
        """``value`` as a float if it is a valid value of the weight ``name``; ``ValueError``
        naming it otherwise: an unknown field, or a value that is not finite, is negative, or is
        zero for any weight but ``internal_force_reg`` (whose default is 0; the others keep the
        cost positive definite or are the tasks themselves)."""
        names = [f.name for f in dataclasses.fields(QPTSIDWeights)]
        if name not in names:
            raise ValueError(f"unknown weight {name!r}; known: {', '.join(names)}")
        v = float(value)
        zero_ok = name == "internal_force_reg"
        if not np.isfinite(v) or v < 0 or (v == 0 and not zero_ok):
            raise ValueError(f"{name} must be finite and {'>= 0' if zero_ok else '> 0'}, got {value}")
        return v

    @staticmethod
    def create(dtype=None, **kw) -> "QPTSIDWeights":
        dtype = jnp.result_type(float) if dtype is None else dtype
        w = QPTSIDWeights(**kw)
        return QPTSIDWeights(**{f.name: jnp.asarray(getattr(w, f.name), dtype) for f in dataclasses.fields(w)})


jax.tree_util.register_dataclass(QPTSIDWeights, data_fields=[f.name for f in dataclasses.fields(QPTSIDWeights)],
                                 meta_fields=[])


class QPTSIDResult(NamedTuple):
    """tau: (n,) joint torques (the fallback unless ``used``). nudot: (nv,). f: (6m,) contact
    wrenches (world axes, at the contact points). ok: () bool, the QP was solved. used: ()
    bool, the QP's solution was used (``ok``, or an accurate iterate at the iteration limit).
    qp: the :class:`wbc_jax.control.qp.QPResult` (status, residuals, multipliers; ``qp.warm``
    warm-starts the next step)."""

    tau: Any
    nudot: Any
    f: Any
    ok: Any
    used: Any
    qp: Any


def torque_limits(robot) -> np.ndarray:
    """(n,) joint torque limits (N m) from the model's actuator control ranges times their
    gears (``inf`` for a joint without a limited actuator), in ``robot.joint_names`` order."""
    import mujoco

    m = robot.mj_model
    out = np.full(robot.n_joints, np.inf)
    for j, name in enumerate(robot.joint_names):
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        for a in range(m.nu):
            if m.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT and m.actuator_trnid[a, 0] == jid:
                gear = abs(float(m.actuator_gear[a, 0]))
                if m.actuator_ctrllimited[a]:
                    out[j] = gear * float(np.max(np.abs(m.actuator_ctrlrange[a])))
                if m.actuator_forcelimited[a]:
                    out[j] = min(out[j], float(np.max(np.abs(m.actuator_forcerange[a]))))
    return out


def joint_limit_acceleration_bounds(q, qdot, q_min, q_max, horizon):
    """``(lo, hi)`` (n,) joint-acceleration bounds that stop each joint at its limit within
    ``horizon`` seconds under constant acceleration: ``qddot <= 2 (q_max - q - qdot T) / T^2``
    and the mirror bound (infinite limits give infinite bounds). ``lo <= hi`` is enforced
    (a joint already outside its range gets ``lo = hi``)."""
    T = jnp.asarray(horizon)
    hi = 2.0 * (q_max - q - qdot * T) / (T * T)
    lo = 2.0 * (q_min - q - qdot * T) / (T * T)
    lo = jnp.minimum(lo, hi)
    return lo, hi


def qp_sizes(nv: int, n_joints: int, kinds: Sequence[str], joint_acc_bounds: bool = False) -> dict:
    """Static sizes ``dict(n, p, m)`` of the QP for contacts of ``kinds``."""
    nc = len(kinds)
    m = 2 * n_joints + sum(17 if k == SURFACE else 5 for k in kinds) + (2 * n_joints if joint_acc_bounds else 0)
    return dict(n=nv + 6 * nc, p=(nv - n_joints) + 6 * nc, m=m)


def _blockdiag2(R):
    Z = jnp.zeros_like(R)
    return jnp.concatenate([jnp.concatenate([R, Z], 1), jnp.concatenate([Z, R], 1)], 0)


class QPTSIDProblem(NamedTuple):
    """The QP of :func:`qp_tsid` (``min 1/2 x'Hx + g'x, A x = b, C x <= d``, ``x = (nudot, f)``)
    and the torque map ``tau = T x + t0``; ``tau_max`` (n,) for the fallback."""

    H: Any
    g: Any
    A: Any
    b: Any
    C: Any
    d: Any
    T: Any
    t0: Any
    tau_max: Any
    x0: Any = None  # (nx,) the constrained dynamics' solution at tau = 0
    Z: Any = None  # (nx, n) its derivative with respect to tau: a basis of the null space of A


@full_float32_matmuls
def qp_tsid(M, h, contacts: QPContacts, refs: QPReferences, limits: QPLimits, weights: QPTSIDWeights | None = None,
            tasks: Sequence = (), *, warm: QP.QPWarmStart | None = None, iters: int = 30) -> QPTSIDResult:
    """Joint torques of the inequality-constrained TSID (module doc), for one robot.

    The arguments are those of :func:`build_qp_tsid`, plus ``warm`` (an optional
    :class:`wbc_jax.control.qp.QPWarmStart`, e.g. the previous step's ``result.qp.warm``) and
    ``iters`` (static interior-point iterations).
    """
    prob = build_qp_tsid(M, h, contacts, refs, limits, weights, tasks)
    return solve_qp_tsid(prob, jnp.asarray(M).shape[0], warm=warm, iters=iters)


def _rows_accurate(prob: QPTSIDProblem, x, rel):
    """Whether every constraint row holds at ``x`` to ``rel`` relative to its own bound: rows
    normalized, ``|A_i x - b_i| <= rel (1 + |b_i|)`` and ``C_i x - d_i <= rel (1 + |d_i|)`` over
    the rows switched on (finite ``d_i``)."""
    rA, rC = QP._rownorm(prob.A), QP._rownorm(prob.C)
    on = jnp.isfinite(prob.d)
    d = jnp.where(on, prob.d, 0.0) / rC
    b = prob.b / rA
    eq = jnp.abs(prob.A @ x / rA - b) <= rel * (1.0 + jnp.abs(b))
    ineq = (prob.C @ x / rC - d <= rel * (1.0 + jnp.abs(d))) | ~on
    return jnp.all(eq) & jnp.all(ineq)


@full_float32_matmuls
def solve_qp_tsid(prob: QPTSIDProblem, nv: int, warm=None, iters: int = 30) -> QPTSIDResult:
    """Solve a :class:`QPTSIDProblem` and apply the fallback of the module doc."""
    ns = None if prob.Z is None else (prob.x0, prob.Z)
    # the first 2 n rows of C are the torque limits [T; -T], and T Z = I: bounds on tau itself
    res = QP.solve_qp(prob.H, prob.g, prob.A, prob.b, prob.C, prob.d, warm, iters=iters, nullspace=ns,
                      reduced_bounds=ns is not None)
    clean = lambda a: jnp.where(jnp.isfinite(a), a, 0.0)  # noqa: E731
    x = res.x
    used = res.ok | ((res.status == QP.MAX_ITER) & _rows_accurate(prob, x, 10 * QP.default_tol(x.dtype)))
    nudot, f = x[:nv], x[nv:]
    tau = prob.T @ x + prob.t0
    tm = prob.tau_max
    lim = jnp.isfinite(tm)
    fallback = jnp.clip(clean(prob.t0), jnp.where(lim, -tm, -jnp.inf), jnp.where(lim, tm, jnp.inf))
    used = used & jnp.all(jnp.isfinite(tau))
    tau = jnp.where(used, tau, fallback)
    nudot = jnp.where(used, nudot, 0.0)
    f = jnp.where(used, f, 0.0)
    return QPTSIDResult(tau, nudot, f, res.ok, used, res)


@full_float32_matmuls
def build_qp_tsid(M, h, contacts: QPContacts, refs: QPReferences, limits: QPLimits,
                  weights: QPTSIDWeights | None = None, tasks: Sequence = ()) -> QPTSIDProblem:
    """The QP of the inequality-constrained TSID (module doc), for one robot.

    Args:
      M: (nv, nv). h: (nv,).
      contacts: :class:`QPContacts` (Jacobians, activity, kinds, geometry, weights).
      refs: :class:`QPReferences` (CoM, gravity wrench, ``Hdot*``, ``qddot*``).
      limits: :class:`QPLimits` (torques, friction, minimum normal force, CoP margin, joint
        accelerations).
      weights: :class:`QPTSIDWeights` (default ones of :meth:`QPTSIDWeights.create`).
      tasks: extra ``(J (r, nv), rhs (r,), weight ())`` motion tasks.
    """
    if not isinstance(contacts, QPContacts) or not isinstance(refs, QPReferences) or not isinstance(limits, QPLimits):
        raise ShapeError(f"qp_tsid: contacts, refs and limits must be QPContacts, QPReferences and QPLimits, got "
                         f"{type(contacts).__name__}, {type(refs).__name__}, {type(limits).__name__}")
    Jc, Jc_dot_nu, active, kinds = contacts.Jc, contacts.Jc_dot_nu, contacts.active, contacts.kinds
    points, rotations, rectangles = contacts.points, contacts.rotations, contacts.rectangles
    contact_weights, wrench_des = contacts.weights, contacts.wrench_des
    com, f_grav, hdot_star, qdd_star = refs.com, refs.f_grav, refs.hdot_star, refs.qdd_star
    tau_max, mu, f_min, cop_margin = limits.tau_max, limits.mu, limits.f_min, limits.cop_margin
    joint_acc_bounds = limits.joint_acc_bounds
    n_joints = jnp.shape(qdd_star)[-1]
    M, h, Jc, Jdn = (jnp.asarray(a) for a in (M, h, Jc, Jc_dot_nu))
    dtype = jnp.result_type(M, h, Jc, Jdn)
    nv = M.shape[0]
    n = int(n_joints)
    nb = nv - n
    kinds = tuple(kinds)
    nc = len(kinds)
    if M.shape != (nv, nv) or h.shape != (nv,) or Jc.shape != (6 * nc, nv) or Jdn.shape != (6 * nc,):
        raise ShapeError(f"qp_tsid: M {M.shape}, h {h.shape}, Jc {Jc.shape}, Jc_dot_nu {Jdn.shape} do not fit nv={nv} "
                         f"and {nc} contacts")
    for k in kinds:
        if k not in (SURFACE, POINT):
            raise ShapeError(f"qp_tsid: contact kind must be one of {[c.value for c in ContactKind]}, got {k!r}")
    kinds = tuple(ContactKind(k) for k in kinds)
    if weights is None:
        weights = QPTSIDWeights.create(dtype)
    cast = lambda a: jnp.asarray(a).astype(dtype)  # noqa: E731
    points, rotations, rectangles = cast(points), cast(rotations), cast(rectangles)
    com, f_grav, hdot_star, qdd_star, tau_max = cast(com), cast(f_grav), cast(hdot_star), cast(qdd_star), cast(tau_max)
    mu, f_min, cop_margin = cast(mu), cast(f_min), cast(cop_margin)
    active = jnp.asarray(active).astype(bool)
    cw = jnp.ones(6 * nc, dtype) if contact_weights is None else cast(contact_weights)
    wd = jnp.zeros(6 * nc, dtype) if wrench_des is None else cast(wrench_des)
    nx = nv + 6 * nc
    clean = lambda a: jnp.where(jnp.isfinite(a), a, 0.0)  # noqa: E731

    # ---- equalities
    rows, rhs = [M[:nb], -Jc[:, :nb].T], -h[:nb]
    A = [jnp.concatenate(rows, 1)]
    b = [rhs]
    eye6 = jnp.eye(6, dtype=dtype)
    for k, kind in enumerate(kinds):
        kin = jnp.concatenate([Jc[6 * k:6 * k + 6], jnp.zeros((6, 6 * nc), dtype)], 1)
        zero_f = jnp.zeros((6, nx), dtype).at[:, nv + 6 * k:nv + 6 * k + 6].set(eye6)
        on_rows = jnp.full(6, active[k])
        if kind == POINT:
            on_rows = on_rows & jnp.asarray([True, True, True, False, False, False])
        A.append(jnp.where(on_rows[:, None], kin, zero_f))
        b.append(jnp.where(on_rows, -Jdn[6 * k:6 * k + 6], 0.0))
    A, b = jnp.concatenate(A, 0), jnp.concatenate(b, 0)

    # the null space of the equalities, parametrized by the joint torques: for a given tau the
    # constrained dynamics M nudot + h = S^T tau + Jc^T D f, D Jc nudot = -D Jdot nu, (I - D) f = 0
    # (D the mask of the constrained rows) have one solution x0 + Z tau (Cholesky of M and of
    # the Schur complement D Jc M^-1 Jc^T D + (I - D)); contradictory contacts make the Schur
    # complement singular and leave a residual in A x0 = b, reported by the solver.
    on_rows = jnp.concatenate([jnp.full(6, active[k]) & (jnp.asarray([True] * 3 + [kind == SURFACE] * 3))
                               for k, kind in enumerate(kinds)]) if nc else jnp.zeros(0, bool)
    Dm = on_rows.astype(dtype)
    Mc, hc, Jcc, Jdc = clean(M), clean(h), clean(Jc), clean(Jdn)
    LM = jnp.linalg.cholesky(Mc + jnp.finfo(dtype).eps * jnp.trace(Mc) / nv * jnp.eye(nv, dtype=dtype))
    from jax.scipy.linalg import cho_solve

    Mi = lambda r: cho_solve((LM, True), r)  # noqa: E731
    St = jnp.zeros((nv, n), dtype).at[nb:].set(jnp.eye(n, dtype=dtype))
    MiSJ = QP.cho_solve_columns(LM, jnp.concatenate([St, Jcc.T * Dm[None, :]], 1))
    MiS, MiJ, Mih = MiSJ[:, :n], MiSJ[:, n:], Mi(hc)
    Sch = (Dm[:, None] * Jcc) @ MiJ + jnp.diag(1.0 - Dm)
    Sch = Sch + jnp.finfo(dtype).eps * (1.0 + jnp.trace(Sch)) * jnp.eye(6 * nc, dtype=dtype)
    LS = jnp.linalg.cholesky(0.5 * (Sch + Sch.T))
    f0 = cho_solve((LS, True), Dm * (-Jdc + Jcc @ Mih))
    Ft = QP.cho_solve_columns(LS, -(Dm[:, None] * Jcc) @ MiS)
    x_tau0 = jnp.concatenate([-Mih + MiJ @ f0, Dm * f0])
    Z = jnp.concatenate([MiS + MiJ @ Ft, Dm[:, None] * Ft], 0)

    # ---- inequalities
    Tj = jnp.concatenate([M[nb:], -Jc[:, nb:].T], 1)  # tau = Tj x + h_j
    lim = jnp.isfinite(tau_max)
    tm = jnp.where(lim, tau_max, 0.0)
    Cs = [Tj, -Tj]
    ds = [jnp.where(lim, tm - h[nb:], jnp.inf), jnp.where(lim, tm + h[nb:], jnp.inf)]
    mu_p = pyramid_mu(mu, 4, True)
    for k, kind in enumerate(kinds):
        R = rotations[k]
        if kind == SURFACE:
            x0, x1, y0, y1 = (rectangles[k, i] for i in range(4))
            L = x1 - x0 - 2 * cop_margin  # a margin above half the rectangle: infeasible
            W = y1 - y0 - 2 * cop_margin
            cone = rectangle_wrench_cone(L, W, mu, jnp.stack([0.5 * (x0 + x1), 0.5 * (y0 + y1)])).astype(dtype)
            cone = jnp.concatenate([cone, jnp.asarray([[0, 0, -1, 0, 0, 0]], dtype)], 0)  # f_z >= f_min
            dk = jnp.concatenate([jnp.zeros(16, dtype), -f_min[None]])
            local = cone @ _blockdiag2(R.T)  # acts on the world-axes wrench
        else:
            nrm = R[:, 2]
            t1, t2 = R[:, 0], R[:, 1]
            fr = jnp.stack([t1 - mu_p * nrm, -t1 - mu_p * nrm, t2 - mu_p * nrm, -t2 - mu_p * nrm, -nrm])
            local = jnp.concatenate([fr, jnp.zeros((5, 3), dtype)], 1)
            dk = jnp.concatenate([jnp.zeros(4, dtype), -f_min[None]])
        Ck = jnp.zeros((local.shape[0], nx), dtype).at[:, nv + 6 * k:nv + 6 * k + 6].set(local)
        Cs.append(Ck)
        ds.append(jnp.where(active[k], dk, jnp.inf))
    if joint_acc_bounds is not None:
        lo, hi = cast(joint_acc_bounds[0]), cast(joint_acc_bounds[1])
        S = jnp.zeros((n, nx), dtype).at[:, nb:nv].set(jnp.eye(n, dtype=dtype))
        Cs += [S, -S]
        ds += [jnp.where(jnp.isfinite(hi), hi, jnp.inf), jnp.where(jnp.isfinite(lo), -lo, jnp.inf)]
    C, d = jnp.concatenate(Cs, 0), jnp.concatenate(ds, 0)

    # ---- cost
    Cmap = centroidal_wrench_map(com, points, jnp.broadcast_to(jnp.eye(3, dtype=dtype), (nc, 3, 3)))
    Jh = jnp.concatenate([jnp.zeros((6, nv), dtype), Cmap], 1)
    rh = hdot_star - f_grav
    Hm = weights.momentum * Jh.T @ Jh
    gm = -weights.momentum * Jh.T @ rh
    Sq = jnp.zeros((n, nx), dtype).at[:, nb:nv].set(jnp.eye(n, dtype=dtype))
    Hq = weights.posture * Sq.T @ Sq
    gq = -weights.posture * Sq.T @ qdd_star
    # force regularization in contact axes, arm wrench task
    reg = jnp.zeros((nx, nx), dtype)
    garm = jnp.zeros(nx, dtype)
    Wall = jnp.zeros((6 * nc, 6 * nc), dtype)
    for k, kind in enumerate(kinds):
        B = _blockdiag2(rotations[k])  # world = B local
        Wk = B @ jnp.diag(cw[6 * k:6 * k + 6]) @ B.T
        Wall = Wall.at[6 * k:6 * k + 6, 6 * k:6 * k + 6].set(Wk)
        blk = weights.force_reg * Wk
        tgt = jnp.zeros(6, dtype)
        if kind == POINT:
            on = active[k].astype(dtype)
            blk = blk + on * weights.arm_force * eye6
            tgt = on * weights.arm_force * wd[6 * k:6 * k + 6]
        sl = slice(nv + 6 * k, nv + 6 * k + 6)
        reg = reg.at[sl, sl].add(blk)
        garm = garm.at[sl].add(-tgt)
    if nc:  # the feet's internal wrench: N_s = I - Cs^T (Cs Cs^T)^-1 Cs on the active surface rows
        surf = jnp.concatenate([jnp.full(6, active[k] & (kind == SURFACE)) for k, kind in enumerate(kinds)]).astype(dtype)
        Cs = Cmap * surf[None, :]
        G = Cs @ Cs.T
        G = G + jnp.finfo(dtype).eps * (1.0 + jnp.trace(G)) * jnp.eye(6, dtype=dtype)  # no surface down: Cs = 0
        Ns = (jnp.eye(6 * nc, dtype=dtype) - Cs.T @ jnp.linalg.solve(G, Cs)) * surf[:, None] * surf[None, :]
        reg = reg.at[nv:, nv:].add(weights.internal_force_reg * Ns.T @ Wall @ Ns)
    Hn = weights.nudot_reg * jnp.zeros((nx, nx), dtype).at[:nv, :nv].set(jnp.eye(nv, dtype=dtype))
    H = Hm + Hq + reg + Hn
    g = gm + gq + garm
    for i, task in enumerate(tasks):
        try:
            J, r, w = task
        except (TypeError, ValueError):
            raise ShapeError(f"qp_tsid: task {i} must be (J (r, nv), rhs (r,), weight)") from None
        J, r, w = cast(J), cast(r), cast(w)
        if J.ndim != 2 or J.shape[1] != nv or r.shape != (J.shape[0],):
            raise ShapeError(f"qp_tsid: task {i}: J must be (r, {nv}) and rhs (r,), got {J.shape}, {r.shape}")
        Jx = jnp.concatenate([J, jnp.zeros((J.shape[0], 6 * nc), dtype)], 1)
        H = H + w * Jx.T @ Jx
        g = g - w * Jx.T @ r

    return QPTSIDProblem(H, g, A, b, C, d, Tj, clean(h[nb:]), tau_max, x_tau0, Z)
