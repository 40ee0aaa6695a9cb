"""Prioritized task-space inverse dynamics: force task first, motion tasks in its null space
(Nori et al. 2015, eq. 7-11; Del Prete 2013).

Conventions: :mod:`wbc_jax.robot.robot` (mixed velocity ``nu = [v_B; omega_B; qdot]``,
generalized forces ``[base force; base torque; joint torques]``). Contact ``k`` contributes
six rows of ``Jc`` (``[linear; angular]`` of its frame, world axes, linear part at the frame
origin: :func:`wbc_jax.dynamics.frame_jacobian`) and its wrench ``f_k = [force; torque]`` acts
at that origin in world axes, so that ``Jc^T f`` is its generalized force (the convention of
``external_wrenches`` in :func:`wbc_jax.dynamics.forward_dynamics`). Distributed wrenches
expressed in contact axes at another point are converted with
:func:`wbc_jax.control.wrenches_to_world`.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from wbc_jax.errors import ShapeError

__all__ = ["TSIDResult", "prioritized_tsid", "pinv", "default_rcond", "default_rtol"]


# ----------------------------------------------------------------------------------------
# small numerical helpers (shared with wbc_jax.control.distribution)
# ----------------------------------------------------------------------------------------
def _float(x):
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _expect(name, x, shape):
    if x.shape != tuple(shape):
        raise ShapeError(f"{name} must have shape {tuple(shape)} (batch with jax.vmap), got {x.shape}")


def _finite(*xs):
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in xs]))


def _clean(x):
    """``x`` with non-finite entries replaced by 0 (so a bad input cannot create NaN downstream)."""
    return jnp.where(jnp.isfinite(x), x, jnp.zeros_like(x))


def default_rcond(dtype) -> float:
    """Relative singular-value cut-off of the pseudo-inverses: ``eps ** (2/3)`` (about 3.7e-11
    in float64, 2.4e-5 in float32)."""
    return float(jnp.finfo(dtype).eps) ** (2.0 / 3.0)


def default_rtol(dtype) -> float:
    """Relative tolerance on constraint residuals for the ``ok`` flags: ``10 sqrt(eps)``
    (about 1.5e-7 in float64, 3.5e-3 in float32)."""
    return 10.0 * float(jnp.finfo(dtype).eps) ** 0.5


#: Largest matrix side handed to the SVD directly. cuSOLVER's batched Jacobi SVD, which is
#: what a vmapped ``jnp.linalg.svd`` lowers to on an NVIDIA GPU, takes matrices up to 32 x 32;
#: a larger one is decomposed one batch member after another (on an H100 a vmapped 18 x 50
#: SVD costs 560 us per robot at batch 512, the 6 x 12 one 0.4 us).
SMALL_SVD = 32

#: Default ``unroll`` of :func:`householder_qr`'s two ``lax.fori_loop`` s, read when a function
#: is traced (set it before the first call of a jitted controller): 1 keeps them loops (short
#: compilation), 0 or ``True`` unrolls them into straight-line code (no per-iteration loop
#: overhead on the GPU, a longer compilation), ``k`` unrolls ``k`` iterations at a time.
HOUSEHOLDER_UNROLL = 1


def householder_qr(x, unroll=None):
    """Thin QR ``x = Q R`` of ``x`` (m, k), ``m >= k``: ``Q`` (m, k) with orthonormal columns,
    ``R`` (k, k) upper triangular, by ``k`` Householder reflections in a ``lax.fori_loop``.

    Only matrix products and elementwise operations, so that ``vmap`` batches it on every
    backend (a vmapped LAPACK/cuSOLVER QR need not be). A column that is already zero below
    the diagonal gets no reflection, so rank-deficient ``x`` is fine. Not meant to be
    differentiated (:func:`pinv` has its own derivative rule). ``unroll``: that of the loops
    (default :data:`HOUSEHOLDER_UNROLL`).
    """
    unroll = HOUSEHOLDER_UNROLL if unroll is None else unroll
    unroll = True if unroll is not True and int(unroll) == 0 else unroll  # 0: fully unrolled
    m, k = x.shape
    if m < k:
        raise ShapeError(f"householder_qr: x must have at least as many rows as columns, got {x.shape}")
    rows = jnp.arange(m)

    def reduce(j, carry):
        R, V = carry
        col = jnp.where(rows >= j, R[:, j], 0.0)
        alpha = col[j]
        norm = jnp.sqrt(jnp.sum(col * col))
        v = col + jnp.where(alpha >= 0, norm, -norm) * (rows == j)
        vn2 = jnp.sum(v * v)
        pos = vn2 > 0
        v = jnp.where(pos, v / jnp.sqrt(jnp.where(pos, vn2, 1.0)), 0.0)
        R = R - 2.0 * jnp.outer(v, v @ R)
        return R, V.at[:, j].set(v)

    R, V = jax.lax.fori_loop(0, k, reduce, (x, jnp.zeros((m, k), x.dtype)), unroll=unroll)

    def accumulate(i, Q):  # Q = H_0 H_1 ... H_{k-1} [I_k; 0], the last reflection first
        v = V[:, k - 1 - i]
        return Q - 2.0 * jnp.outer(v, v @ Q)

    Q = jax.lax.fori_loop(0, k, accumulate, jnp.eye(m, k, dtype=x.dtype), unroll=unroll)
    return Q, jnp.triu(R[:k])


def thin_svd_by_qr(a, unroll=None):
    """``u, s, vh`` of ``a`` (r, n), thin, by reducing ``a`` to its min(r, n)-square triangular
    factor with :func:`householder_qr` first: an orthogonal transformation, which leaves the
    singular values as they are, so that the SVD proper is of the small side only. ``unroll``:
    that of the QR's loops (default :data:`HOUSEHOLDER_UNROLL`)."""
    r, n = a.shape
    if r <= n:  # a^T = Q R, a = R^T Q^T = u s (Q w)^T with R^T = u s w^T
        Q, R = householder_qr(a.T, unroll)
        u, s, wh = jnp.linalg.svd(R.T, full_matrices=False)
        return u, s, (Q @ wh.T).T
    Q, R = householder_qr(a, unroll)  # a = Q R = (Q u) s vh
    u, s, vh = jnp.linalg.svd(R, full_matrices=False)
    return Q @ u, s, vh


def _lapack_svd(x):
    """The CPU's thin SVD. float32: LAPACK's ``gesvd`` (``SvdAlgorithm.QR``), not the
    divide-and-conquer ``gesdd`` that ``jnp.linalg.svd`` calls: on finite, well-scaled 32 x 50
    posture-level matrices of closed-loop steps, float32 ``gesdd`` returned NaN singular vectors
    (about one control step in a few hundred; ``tests/data/gesdd_nan_*.npy``), where ``gesvd``
    is finite and costs about as much at these sizes. float64: ``gesdd``."""
    if x.dtype == jnp.float32:
        return tuple(jax.lax.linalg.svd(x, full_matrices=False, algorithm=jax.lax.linalg.SvdAlgorithm.QR))
    return tuple(jnp.linalg.svd(x, full_matrices=False))


def _thin_svd(a):
    """``u, s, vh`` of ``a`` (r, n), thin. On the CPU (LAPACK, one matrix after another
    anyway): :func:`_lapack_svd`. Elsewhere (GPU): ``jnp.linalg.svd`` for matrices of at most
    :data:`SMALL_SVD` a side, and for a larger one :func:`thin_svd_by_qr`, so that a vmapped
    controller stays batched; on the CPU that detour would cost a quarter of the closed loop's
    speed."""
    r, n = a.shape
    if min(r, n) == 0:
        return jnp.linalg.svd(a, full_matrices=False)
    if max(r, n) <= SMALL_SVD:
        gpu = lambda x: tuple(jnp.linalg.svd(x, full_matrices=False))  # noqa: E731
    else:
        unroll = HOUSEHOLDER_UNROLL  # read now: a fresh branch function, so no cached trace keeps an old value
        gpu = lambda x: thin_svd_by_qr(x, unroll)  # noqa: E731
    return jax.lax.platform_dependent(a, cpu=_lapack_svd, default=gpu)


@jax.custom_jvp
def pinv(a, cutoff):
    """(n, r) Moore-Penrose pseudo-inverse of ``a`` (r, n) by a thin SVD, singular values
    ``<= cutoff`` () treated as zero.

    The cut-off is absolute so that the caller can make it relative to the norm of an
    *unprojected* matrix: a projected task ``P = A N`` whose rows are (numerically) in the span
    of higher priorities has all singular values at rounding level, and a threshold relative
    to ``max sigma(P)`` would invert that noise. Derivative: the Golub-Pereyra formula
    (valid where the rank is locally constant), not the SVD's, so repeated or zero singular
    values give no NaN; ``cutoff`` is not differentiated. Off the CPU, a matrix with a side
    above :data:`SMALL_SVD` is reduced by a Householder QR before its SVD
    (:func:`thin_svd_by_qr`), which keeps a vmapped controller batched on the GPU.
    """
    return pinv_from_svd(*_thin_svd(a), cutoff)


def pinv_from_svd(u, s, vh, cutoff):
    """The pseudo-inverse ``V diag(1/s) U^T`` of a thin SVD, singular values not above
    ``cutoff`` discarded (what :func:`pinv` returns from its SVD)."""
    keep = s > cutoff
    s_inv = jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0)
    return (vh.T * s_inv) @ u.T


def _pinv_tangent(a, p, pa, a_dot):
    """Golub-Pereyra derivative of ``p = a^+`` along ``a_dot``, given ``pa = a^+ a``."""
    ap = a @ p
    return (-p @ a_dot @ p + (p @ p.T) @ a_dot.T @ (jnp.eye(a.shape[0], dtype=a.dtype) - ap)
            + (jnp.eye(a.shape[1], dtype=a.dtype) - pa) @ a_dot.T @ (p.T @ p))


@pinv.defjvp
def _pinv_jvp(primals, tangents):
    a, cutoff = primals
    a_dot, _ = tangents
    p = pinv(a, cutoff)
    return p, _pinv_tangent(a, p, p @ a, a_dot)


@jax.custom_jvp
def pinv_and_projector(a, cutoff):
    """``(a^+, a^+ a)``: the pseudo-inverse of :func:`pinv` and the orthogonal projector onto
    the row space of ``a`` (n, n), both from one SVD.

    The projector is formed as ``V_k V_k^T`` from the kept right singular vectors, not as the
    product ``a^+ a``: the product carries the rounding error of ``a^+`` times the condition
    number of ``a`` (about ``1e-4`` in float32 for the iCub's contact constraints, whose
    condition number is near 800), and a null-space projector ``I - a^+ a`` that far from
    idempotent hands spurious directions of that size to the next priority level, which then
    inverts them (the GPU's batched products round differently from the CPU's and made 10 %
    of float32 control steps fail their residual test). ``V_k V_k^T`` is a projector to
    rounding level whatever the conditioning. Derivative: that of ``a^+`` (Golub-Pereyra) and
    ``d(a^+ a) = d(a^+) a + a^+ da``, valid where the rank is locally constant.
    """
    u, s, vh = _thin_svd(a)
    keep = s > cutoff
    vk = vh * keep[:, None].astype(vh.dtype)
    return pinv_from_svd(u, s, vh, cutoff), vk.T @ vk


@pinv_and_projector.defjvp
def _pinv_and_projector_jvp(primals, tangents):
    a, cutoff = primals
    a_dot, _ = tangents
    p, proj = pinv_and_projector(a, cutoff)
    p_dot = _pinv_tangent(a, p, proj, a_dot)
    return (p, proj), (p_dot, p_dot @ a + p @ a_dot)


def _fro(a):
    """Frobenius norm, with a finite gradient at 0 (double where)."""
    n2 = jnp.sum(a * a)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


class TSIDResult(NamedTuple):
    """tau: (n,) joint torques. nudot: (nv,) generalized acceleration. f: (6m,) contact wrenches
    (world axes, at the contact frames; zero for inactive contacts). ok: () bool."""

    tau: Any
    nudot: Any
    f: Any
    ok: Any


def prioritized_tsid(M, h, Jc, Jc_dot_nu, f_star, tasks: Sequence, contact_active, n_joints: int, *,
                     rtol=None, rcond=None) -> TSIDResult:
    """Joint torques of the prioritized problem of eq. 8 with the motion tasks of eq. 9-11.

    Args:
      M: (nv, nv) mass matrix. h: (nv,) bias forces (eq. 7).
      Jc: (6m, nv) contact Jacobians, six rows per contact. Jc_dot_nu: (6m,) ``Jdot_c nu``.
      f_star: (6m,) desired contact wrenches (same convention as ``Jc``).
      tasks: a Python list (static length, possibly empty) of ``(J_i (r_i, nv), rhs_i (r_i,))``
        with ``rhs_i = xddot_i* - Jdot_i nu`` (eq. 9), highest priority first; the postural
        task of section 4.1 is ``J = [0 I]``, ``rhs = qddot_j*`` (eq. 12).
      contact_active: (m,) bool. An inactive contact has no constraint and zero wrench.
      n_joints: static ``n``; the first ``nv - n`` coordinates are the (floating) base.
      rtol: relative tolerance on the hard-constraint residual for ``ok`` (default
        :func:`default_rtol`). rcond: relative singular-value cut-off of every
        pseudo-inverse (default :func:`default_rcond`, ``eps ** (2/3)``).

    The problem. Decision variables ``x = (nudot, f)``, ``nx = nv + 6m``, solved
    lexicographically:

    0. hard: the base rows of eq. 8b, ``M_b nudot + h_b - Jc_b^T f = 0`` (``M_b = M[:6]``,
       ``Jc_b = Jc[:, :6]``); eq. 8c, ``Jc_k nudot + Jdot_k nu = 0`` for each active contact;
       ``f_k = 0`` for each inactive one;
    1. ``min ||f - f*||`` over the active contacts (the force task, eq. 8a);
    2. ``min ||J_i nudot - rhs_i||`` for each task in order, in the null space of all above;

    then ``tau = (M nudot + h - Jc^T f)[nv - n:]``, the joint rows of eq. 8b: those rows
    contain ``S^T tau`` with one free torque each, so they never constrain ``(nudot, f)`` and
    only define the torque afterwards.

    Algorithm (null-space projection with pseudo-inverses, Siciliano-Slotine recursion):
    ``x = A_0^+ b_0``, ``N = I - A_0^+ A_0``; then for each level ``(A, b)``:
    ``P = A N``, ``x <- x + P^+ (b - A x)``, ``N <- N - P^+ P``, each projector ``A^+ A``
    formed from its SVD's kept right singular vectors (:func:`pinv_and_projector`), so that
    ``N`` stays a projector to rounding level however ill-conditioned the levels above are.
    Every ``^+`` is an SVD
    pseudo-inverse (:func:`pinv`) discarding the singular values below ``rcond`` times the
    Frobenius norm of the level's *unprojected* matrix ``A``: the directions of a task that
    higher priorities already fix (e.g. a CoM task below the force task: the CoM acceleration
    is fixed by the contact forces) project to rounding noise, which must not be inverted.
    With exact pseudo-inverses each update lies in the null space of all higher levels, so
    their optimal values are kept, and the result is the lexicographic optimum; among equally
    optimal solutions it is the minimum-Euclidean-norm ``x`` (each update lies in the row
    space of its projected level). Fixed shapes, no data-dependent branching: ``jax.vmap``
    over a batch of robots gives the same result as single calls.

    Relation to the paper's eq. 10-11. The paper solves the same prioritized problem (same
    hard constraints, the force task at the top, the motion tasks below) but first eliminates
    the base: solving the base rows of eq. 8b for ``nudot_b`` gives
    ``nudot = S-bar qddot_j + U^T M_b^-1 (Jc_b^T f - h_b)`` with
    ``S-bar = [-M_bj^T M_b^-1, I]^T``, so the remaining variables are joint accelerations, the
    contact constraint becomes the top task of the recursion (``J_N = J_c``, ``xddot_N = 0``)
    with projectors ``N_p(i)`` on the joint space, and the torque of eq. 10 is evaluated with
    a hybrid-dynamics algorithm. Here the base rows are kept as equality constraints on the
    full ``(nudot, f)``: the feasible set and the lexicographic optimum are the same (when a
    level's optimum is not unique the tie-breaking may differ; with both feet as contacts and
    the full postural task of section 4.1 it is unique), at the price of larger (but still
    small, dense) matrices. When ``f*`` is compatible with the constraints (the generic case:
    ``f*`` from eq. 16 with two feet) the force task is met exactly, ``f = f*``.

    Cost: with ``R = (nv - n + 6m) + 6m + sum_i r_i`` rows over all levels, about
    ``4 nx^2 R`` flops for the projections (``A N`` and ``P^+ P``) plus one thin SVD per level,
    ``O(r_i^2 nx)`` each (``O(nx^3)`` at most), plus ``O(nv^2)`` for the torque. For the iCub
    (``nv = 38``, two feet, the 32-row postural task: ``nx = 50``, ``R = 62``) that is about
    1-2 Mflop. The paper's form works with ``n``-dimensional joint-space projectors and
    evaluates eq. 10 with a hybrid-dynamics algorithm, which is cheaper on one CPU core; the
    dense form here trades flops for a few large matrix products, which batch well.

    ``ok = False`` when any input is non-finite or the hard constraints cannot be met (residual
    above ``rtol (1 + max|b_0| + max|A_0| max|x|)``, e.g. two copies of a contact with
    contradictory ``Jdot nu``). Then the **fallback** is returned: ``nudot = 0``, ``f = 0``,
    ``tau = h[nv - n:]`` (non-finite entries replaced by 0), i.e. the output of the torque
    formula at zero acceleration and zero contact force: the torque that balances gravity and
    the velocity-dependent forces on the joints. It is finite, never NaN.
    """
    M, h, Jc, Jdn, f_star = _float(M), _float(h), _float(Jc), _float(Jc_dot_nu), _float(f_star)
    contact_active = jnp.asarray(contact_active)
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ShapeError(f"M must have shape (nv, nv), got {M.shape}")
    nv = M.shape[0]
    n_joints = int(n_joints)
    nb = nv - n_joints
    if not 0 <= nb <= nv:
        raise ShapeError(f"n_joints={n_joints} does not fit nv={nv}")
    _expect("h", h, (nv,))
    if Jc.ndim != 2 or Jc.shape[1] != nv or Jc.shape[0] % 6 != 0:
        raise ShapeError(f"Jc must have shape (6m, {nv}), got {Jc.shape}")
    k = Jc.shape[0]
    m = k // 6
    _expect("Jc_dot_nu", Jdn, (k,))
    _expect("f_star", f_star, (k,))
    _expect("contact_active", contact_active, (m,))
    task_list = []
    for i, task in enumerate(tasks):
        try:
            J, rhs = task
        except (TypeError, ValueError):
            raise ShapeError(f"task {i} must be a pair (J (r, nv), rhs (r,))") from None
        J, rhs = _float(J), _float(rhs)
        if J.ndim != 2 or J.shape[1] != nv:
            raise ShapeError(f"task {i}: J must have shape (r, {nv}), got {J.shape}")
        _expect(f"task {i}: rhs", rhs, (J.shape[0],))
        task_list.append((J, rhs))

    arrays = [M, h, Jc, Jdn, f_star] + [a for t in task_list for a in t]
    dtype = jnp.result_type(*arrays)
    finite = _finite(*arrays)
    M, h, Jc, Jdn, f_star = (_clean(a.astype(dtype)) for a in (M, h, Jc, Jdn, f_star))
    task_list = [(_clean(J.astype(dtype)), _clean(r.astype(dtype))) for J, r in task_list]
    rtol = default_rtol(dtype) if rtol is None else rtol
    rcond = default_rcond(dtype) if rcond is None else rcond
    nx = nv + k
    on = jnp.repeat(contact_active.astype(bool), 6)  # (k,)
    d = on.astype(dtype)

    # level 0: hard constraints, (nb + k) rows
    rows, rhss = [], []
    if nb:
        rows.append(jnp.concatenate([M[:nb], -Jc[:, :nb].T], 1))
        rhss.append(-h[:nb])
    if k:
        eye_k = jnp.eye(k, dtype=dtype)
        contact_rows = jnp.concatenate([Jc, jnp.zeros((k, k), dtype)], 1)
        zero_force_rows = jnp.concatenate([jnp.zeros((k, nv), dtype), eye_k], 1)
        rows.append(jnp.where(on[:, None], contact_rows, zero_force_rows))
        rhss.append(jnp.where(on, -Jdn, 0.0))
    levels = []
    if k:  # level 1: the force task on the active contacts
        levels.append((jnp.concatenate([jnp.zeros((k, nv), dtype), jnp.diag(d)], 1), d * f_star))
    for J, rhs in task_list:  # levels 2...: motion tasks
        if J.shape[0]:
            levels.append((jnp.concatenate([J, jnp.zeros((J.shape[0], k), dtype)], 1), rhs))

    eye = jnp.eye(nx, dtype=dtype)
    if rows:
        A0, b0 = jnp.concatenate(rows, 0), jnp.concatenate(rhss, 0)
        A0p, R0 = pinv_and_projector(A0, jax.lax.stop_gradient(rcond * _fro(A0)))
        x = A0p @ b0
        N = eye - R0
    else:
        x, N = jnp.zeros(nx, dtype), eye
    for i, (A, b) in enumerate(levels):
        P = A @ N
        if i + 1 < len(levels):
            Pp, RP = pinv_and_projector(P, jax.lax.stop_gradient(rcond * _fro(A)))
            N = N - RP
        else:
            Pp = pinv(P, jax.lax.stop_gradient(rcond * _fro(A)))
        x = x + Pp @ (b - A @ x)

    nudot, f = x[:nv], d * x[nv:]
    if rows:
        res = A0 @ jnp.concatenate([nudot, f]) - b0
        tol = rtol * (1.0 + jnp.max(jnp.abs(b0)) + jnp.max(jnp.abs(A0)) * jnp.max(jnp.abs(x)))
        hard_ok = jnp.max(jnp.abs(res)) <= tol
    else:
        hard_ok = jnp.array(True)
    ok = finite & hard_ok & jnp.all(jnp.isfinite(x))
    tau = (M @ nudot + h - Jc.T @ f)[nb:]
    tau = jnp.where(ok, tau, h[nb:])
    nudot = jnp.where(ok, nudot, 0.0)
    f = jnp.where(ok, f, 0.0)
    return TSIDResult(tau, nudot, f, ok)
