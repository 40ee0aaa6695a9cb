"""A batched, differentiable dense QP solver in pure JAX (primal-dual interior point).

Problem::

    minimize    1/2 x^T H x + g^T x
    subject to  A x = b           (p rows)
                C x <= d          (m rows; d_i = +inf switches row i off)

for one problem per call, ``x`` of size ``n``; batch with ``jax.vmap``, compile with
``jax.jit``. Sized for the whole-body controllers of this package (``n`` about 50-100,
``p`` about 20-60, ``m`` about 80-150), float64 or float32. Two-sided rows
``l <= C x <= u`` are stacked into one-sided ones by :func:`two_sided`.

Why a solver of our own
-----------------------
Two JAX QP libraries from PyPI were tried on TSID-sized problems (``n = 50``, ``p = 18``,
``m = 98``, 20 random strictly convex feasible problems, float64, reference ``proxsuite``
with ``eps_abs = 1e-12``; ``scripts/qp_library_eval.py``, numbers in
``README_SECTION_qp.md``):

* ``qpax`` 0.1.4 (primal-dual interior point, differentiable; one author): accurate
  (max error 1.8e-12) and jit/vmap-able, but it iterates in a data-dependent
  ``lax.while_loop`` (a batch runs until its slowest problem stops), its ``converged`` flag
  stayed 0 on all 20 problems at ``solver_tol = 1e-9`` (so it cannot tell a solved problem
  from a failed one at the accuracy asked here), it has no infeasibility status (an
  infeasible problem returned a non-finite ``x``), it warm-starts only its relaxed
  (smoothed) variant, and it took 2.5x the time of this module under ``vmap`` on the CPU.
* ``jaxopt`` 0.8.5 (``OSQP``: ADMM with implicit differentiation, warm start through
  ``init_params``): ADMM is slow to reach 1e-6 on these problems (1000 iterations: 55 %
  converged, max error 2.2e-4; 10000: all converged, 7.8e-9, but 40x the time of this
  module), reported no infeasibility on an infeasible problem, and the package states that
  it is no longer maintained.

Neither gives, at the same time, a fixed amount of work per control step, a warm start, a
status that tells solved, infeasible and not-yet-converged apart, and finite outputs on
every input, so this module implements a compact interior-point method for these
problems.

Algorithm
---------
1. **Bad input**: a non-finite entry in ``H, g, A, b, C`` or a NaN in ``d`` gives
   ``status = BAD_INPUT``; the solve proceeds on the inputs with those entries replaced by 0
   (so nothing downstream can become NaN) and the result is the documented fallback.
2. **Scaling**: every row of ``A`` and ``C`` is normalized to unit Euclidean norm; the cost
   is divided by the mean of ``|diag H|``.
3. **Equalities** are eliminated: ``x = x0 + Z w`` with a caller's null-space basis ``Z``
   (``nullspace=(x0, Z)``, ``r`` columns: ``r``-dimensional iterations), or else
   ``x = x0 + P w`` with ``x0 = A^+ b`` and the projector
   ``P = I - A^+ A`` on the null space of ``A`` (``A^+ = A^T (A A^T + eps I)^-1``, one
   Cholesky factorization, one step of iterative refinement). Contradictory equalities leave
   a residual ``A x0 - b`` (the least-squares one): ``status = INFEASIBLE``. Redundant
   (consistent) equalities are handled by the regularization. The reduced problem in ``w``
   has the Hessian ``P H P + (I - P)`` (positive definite when ``H`` is positive definite on
   the null space of ``A``), the inequalities ``(C P) w <= d - C x0`` and no equality.
4. **Mehrotra predictor-corrector** on the reduced problem with slacks ``s`` and multipliers
   ``z``: per iteration one Cholesky factorization of ``Q + G^T diag(z/s) G`` (``n x n``) and
   two pairs of triangular solves. Rows that bound one entry of ``w`` each
   (``reduced_bounds``: the torque limits of the TSID in its torque parametrization) enter
   through their diagonal coefficients only: elementwise products and a diagonal term of
   ``G^T diag(z/s) G``. A **fixed** number of iterations ``iters`` (static): no
   data-dependent Python control flow, the same work for every problem of a batch; once a
   problem has converged past the status test below (residuals under ``1e-3 tol``, mean
   complementarity under ``1e-5 tol`` absolute) its iterate is frozen (a zero step), and a
   step that would be non-finite (the factorization breaking down as ``z/s`` grows) is not
   taken. The last iterate that passed the status test is kept: should the final one fail
   it (near a degenerate solution, driving the complementarity toward the freezing test can
   cost dual accuracy as ``z/s`` grows), that one is returned.
5. **Warm start** (``warm=QPWarmStart(x, z)``, e.g. the previous control step's solution
   carried in a ``lax.scan``): ``w`` from ``x``, ``s = max(h - G w, theta)``,
   ``z = max(z, theta)`` with ``theta = 1e-3`` (in scaled units, so that the start stays
   inside the cone). Cold start: the CVXOPT-style initial point from one least-squares solve.
6. **Status** (int32): ``SOLVED`` when the scaled primal residual, dual residual and mean
   complementarity are below ``tol`` (default ``1e-8`` in float64, ``1e-4`` in float32),
   each relative to its own scale in the scaled reduced problem: each row's primal residual
   to ``1 + max(|h_i|, s_i)`` (its own right-hand side or slack), the dual residual to
   ``1 +`` its largest gradient term (linear cost or ``G^T z``), the mean complementarity
   ``s^T z / m`` to ``max(1, |objective|)``;
   ``INFEASIBLE`` when the equalities are contradictory or the final multipliers give a
   Farkas certificate of the inequalities (``z >= 0``, ``||G^T z|| <= c ||z||_1`` with
   ``c = max(1e-6, 10 tol)``,
   ``(d - C x0)^T z < 0``: the dual iterates diverge along that direction on an infeasible
   problem); ``MAX_ITER`` otherwise; ``BAD_INPUT`` as above (it takes precedence).
7. **Fallback** (any status but ``SOLVED``): ``x`` is the last iterate with its non-finite
   entries replaced by zero and ``ok = False``; callers choose their own safe action from
   the status (:mod:`wbc_jax.control.qp_tsid` sends a gravity-compensation torque).
8. **Gradients**: ``jax.grad`` through :func:`solve_qp` differentiates the solution ``x``
   implicitly through the KKT conditions at the solution (custom VJP): with the active
   inequalities ``C_a`` (``z_i > s_i``) the symmetric system
   ``[[H, A^T, C_a^T], [A, -dI, 0], [C_a, 0, -dI]] v = [xbar; 0; 0]`` (``d`` a 1e-12
   regularization, relative) gives ``gbar = -v_x``, ``bbar = v_y``, ``dbar_a = v_z``,
   ``Hbar = -sym(v_x x^T)``, ``Abar = -(y v_x^T + v_y x^T)``, ``Cbar = -(z v_x^T + v_z x^T)``.
   Cotangents of the other outputs (multipliers, residuals, status) are ignored. The
   gradient is that of the solution map where the active set is locally constant (almost
   everywhere); it is zero where ``status != SOLVED``.

Cost per problem and iteration: about ``m n^2`` (forming ``G^T D G``) ``+ n^3 / 3``
(Cholesky) ``+ 4 n^2`` flops, plus ``O((n + p) n^2)`` once for the elimination; ``m``
counts the general rows only (bound rows add ``O(n)``): for the two-foot iCub TSID
(``n = 32``) 34 of its 98 rows, the 64 torque-limit rows being bounds.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve

from wbc_jax._precision import full_float32_matmuls
from wbc_jax.errors import ShapeError

__all__ = ["SOLVED", "MAX_ITER", "INFEASIBLE", "BAD_INPUT", "STATUS_NAMES", "QPResult", "QPWarmStart", "solve_qp",
           "two_sided", "default_tol", "cold_start", "cho_solve_columns"]

SOLVED, MAX_ITER, INFEASIBLE, BAD_INPUT = 0, 1, 2, 3
STATUS_NAMES = {SOLVED: "solved", MAX_ITER: "max_iterations", INFEASIBLE: "infeasible", BAD_INPUT: "bad_input"}


class QPWarmStart(NamedTuple):
    """A start point: x (n,) primal, z (m,) inequality multipliers (>= 0)."""

    x: Any
    z: Any


class QPResult(NamedTuple):
    """x: (n,) solution (the fallback unless ``ok``). y: (p,) equality multipliers. z: (m,)
    inequality multipliers (>= 0). status: int32 () (:data:`STATUS_NAMES`). ok: bool ()
    ``status == SOLVED``. primal_residual: () ``max(|A x - b|, max(C x - d, 0))`` (original
    units). dual_residual: () ``max|H x + g + A^T y + C^T z|``. gap: () ``max(z * (d - C x))``
    over the finite rows (original units)."""

    x: Any
    y: Any
    z: Any
    status: Any
    ok: Any
    primal_residual: Any
    dual_residual: Any
    gap: Any

    @property
    def warm(self) -> QPWarmStart:
        return QPWarmStart(self.x, self.z)


def default_tol(dtype) -> float:
    """Convergence tolerance of the scaled residuals: 1e-8 (float64), 1e-4 (float32)."""
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-4


def two_sided(C, lower, upper):
    """``(C2, d2)`` for ``lower <= C x <= upper``: ``[C; -C] x <= [upper; -lower]`` (infinite
    bounds give rows that are switched off)."""
    return jnp.concatenate([C, -C], 0), jnp.concatenate([upper, -lower], 0)


def cold_start(n: int, m: int, dtype=None) -> QPWarmStart:
    """A "no warm start" marker of the right shapes (``z = 0`` selects the cold start)."""
    dtype = jnp.result_type(float) if dtype is None else dtype
    return QPWarmStart(jnp.zeros(n, dtype), jnp.zeros(m, dtype))


def _check(H, g, A, b, C, d):
    n = g.shape[0] if g.ndim == 1 else -1
    if H.shape != (n, n):
        raise ShapeError(f"solve_qp: H must have shape (n, n) and g (n,), got H {H.shape}, g {g.shape}")
    if A.ndim != 2 or A.shape[1] != n or b.shape != (A.shape[0],):
        raise ShapeError(f"solve_qp: A must have shape (p, {n}) and b (p,), got A {A.shape}, b {b.shape}")
    if C.ndim != 2 or C.shape[1] != n or d.shape != (C.shape[0],):
        raise ShapeError(f"solve_qp: C must have shape (m, {n}) and d (m,), got C {C.shape}, d {d.shape}")


def cho_solve_columns(L, R):
    """``(L L^T)^-1 R`` for a matrix ``R``. On the CPU, column by column: XLA's CPU triangular
    solve with a matrix right-hand side in float64 can be one to two orders of magnitude
    slower than the vector solves; elsewhere (cuBLAS) one batched solve."""
    def cols(L, R):
        return jnp.stack([cho_solve((L, True), R[:, j]) for j in range(R.shape[1])], 1)

    def whole(L, R):
        return cho_solve((L, True), R)

    return jax.lax.platform_dependent(L, R, cpu=cols, default=whole)


def _rownorm(M):
    r = jnp.sqrt(jnp.sum(M * M, axis=1))
    return jnp.where(r > 0, r, 1.0)


class _Rows(NamedTuple):
    """The inequality rows ``G w <= h`` of the reduced problem: ``a`` (2n,) the coefficients
    of the bound rows ``a_j w_j <= h_j``, ``a_{n+j} w_j <= h_{n+j}`` (``j < n``; empty when
    the problem has none) followed by the general rows ``G`` (m_g, n). Products with the
    bound rows are elementwise, and their part of ``G^T D G`` is diagonal."""

    a: Any
    G: Any

    @property
    def m(self) -> int:
        return self.a.shape[0] + self.G.shape[0]

    def matvec(self, w):  # G w
        if self.a.shape[0] == 0:
            return self.G @ w
        return jnp.concatenate([self.a * jnp.tile(w, 2), self.G @ w])

    def rmatvec(self, z):  # G^T z
        nb = self.a.shape[0]
        if nb == 0:
            return self.G.T @ z
        az = self.a * z[:nb]
        return az[:nb // 2] + az[nb // 2:] + self.G.T @ z[nb:]

    def gram(self, r):  # G^T diag(r) G
        nb = self.a.shape[0]
        K = (self.G.T * r[nb:]) @ self.G
        if nb == 0:
            return K
        ar = self.a * self.a * r[:nb]
        return K + jnp.diag(ar[:nb // 2] + ar[nb // 2:])


def _ipm(Q, c, G, h, tol):
    """Mehrotra predictor-corrector for min 1/2 w'Qw + c'w s.t. G w + s = h, s >= 0
    (``G`` a dense (m, n) matrix or :class:`_Rows`)."""
    dtype = Q.dtype
    if not isinstance(G, _Rows):
        G = _Rows(jnp.zeros(0, dtype), G)
    m = G.m

    def residuals(w, s, z):
        Qw, gz = Q @ w, G.rmatvec(z)
        rd = Qw + c + gz
        rp = G.matvec(w) + s - h
        mu = jnp.sum(s * z) / max(m, 1)
        return rd, rp, mu, Qw, gz

    def test(w, s, res, tol=tol, mu_tol=tol, relative=True):
        rd, rp, mu, Qw, gz = res
        cn = 1.0 + jnp.maximum(jnp.max(jnp.abs(c), initial=0.0), jnp.max(jnp.abs(gz), initial=0.0))
        # The status asks for the complementarity relative to the objective's magnitude (as
        # the residuals are to theirs): an absolute bound would ask, with large multipliers,
        # for slacks below what the Newton system resolves (z / s beyond 1e15 in float64),
        # and the iterations would stop, by rounding, just above or below it. The iterations
        # themselves go on to the absolute bound (or the first non-finite step).
        mu_scale = jnp.maximum(1.0, jnp.abs(0.5 * w @ Qw + c @ w)) if relative else 1.0
        # Each row's primal residual against its own scale: a global one (1 + max |h|) lets a
        # row with a huge bound (a 5e4 N m effort limit) loosen the test of every other row.
        primal = jnp.all(jnp.abs(rp) <= tol * (1.0 + jnp.maximum(jnp.abs(h), s)))
        return primal & (jnp.max(jnp.abs(rd), initial=0.0) <= tol * cn) & (mu <= mu_tol * mu_scale)

    def converged(w, s, z, tol=tol, mu_tol=tol, relative=True):
        return test(w, s, residuals(w, s, z), tol, mu_tol, relative)

    def max_step(v, dv):
        ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))

    def body(carry, _):
        w, s, z, done, best = carry
        res = residuals(w, s, z)
        rd, rp, mu = res[:3]
        # the last iterate that passes the status test: pushing the complementarity further
        # toward the freezing test can, near degenerate solutions, lose dual accuracy (the
        # Newton system ill-conditioned as z / s grows), and the final iterate then fails
        passes = test(w, s, res)
        best = jax.tree_util.tree_map(lambda new, old: jnp.where(passes, new, old), (w, s, z, passes), best)
        ratio = z / s
        K = Q + G.gram(ratio)
        L = jnp.linalg.cholesky(K)

        def direction(rc):
            dw = cho_solve((L, True), -rd + G.rmatvec((rc - z * rp) / s))
            ds = -rp - G.matvec(dw)
            dz = (-rc - z * ds) / s
            return dw, ds, dz

        dw, ds, dz = direction(s * z)
        a = jnp.minimum(max_step(s, ds), max_step(z, dz))
        mu_aff = jnp.sum((s + a * ds) * (z + a * dz)) / max(m, 1)
        sigma = jnp.clip(mu_aff / jnp.where(mu > 0, mu, 1.0), 0.0, 1.0) ** 3
        dw, ds, dz = direction(s * z + ds * dz - sigma * mu)
        a = 0.99 * jnp.minimum(max_step(s, ds), max_step(z, dz))
        good = jnp.isfinite(a) & jnp.all(jnp.isfinite(dw)) & jnp.all(jnp.isfinite(ds)) & jnp.all(jnp.isfinite(dz))
        a = jnp.where(done | ~good, 0.0, a)
        dw, ds, dz = (jnp.where(good, v, 0.0) for v in (dw, ds, dz))
        w, s, z = w + a * dw, s + a * ds, z + a * dz
        s, z = jnp.maximum(s, jnp.finfo(dtype).tiny), jnp.maximum(z, jnp.finfo(dtype).tiny)
        done = done | converged(w, s, z, 1e-3 * tol, 1e-5 * tol, relative=False)
        return (w, s, z, done, best), None

    return body, converged


@full_float32_matmuls
def _forward(H, g, A, b, C, d, warm, iters, tol, nullspace=None, reduced_bounds=False):
    dtype = jnp.result_type(H, g, A, b, C, d)
    H, g, A, b, C, d = (x.astype(dtype) for x in (H, g, A, b, C, d))
    n, p, m = g.shape[0], A.shape[0], C.shape[0]
    finite = (jnp.all(jnp.isfinite(H)) & jnp.all(jnp.isfinite(g)) & jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(b))
              & jnp.all(jnp.isfinite(C)) & ~jnp.any(jnp.isnan(d)) & ~jnp.any(d == -jnp.inf))
    clean = lambda x: jnp.where(jnp.isfinite(x), x, 0.0)  # noqa: E731
    H, g, A, b, C = (clean(x) for x in (H, g, A, b, C))
    H = 0.5 * (H + H.T)
    on = jnp.isfinite(d) & (d > -jnp.inf)  # rows switched on
    d = jnp.where(on, d, 0.0)
    C = jnp.where(on[:, None], C, 0.0)

    # scaling
    sigma = 1.0 / jnp.maximum(jnp.mean(jnp.abs(jnp.diag(H))), jnp.finfo(dtype).tiny ** 0.5)
    rA, rC = _rownorm(A), _rownorm(C)
    As, bs = A / rA[:, None], b / rA
    Cs, ds = C / rC[:, None], d / rC
    d = jnp.where(on, d, 1.0)
    ds = jnp.where(on, ds, 1.0)  # switched-off rows: 0 x <= 1
    Hs, gs = sigma * H, sigma * g
    eye = jnp.eye(n, dtype=dtype)

    # equality elimination
    eps = 10 * jnp.finfo(dtype).eps * max(p, 1)
    AAt = As @ As.T + eps * jnp.eye(p, dtype=dtype)
    LA = jnp.linalg.cholesky(AAt)
    xw = jnp.where(jnp.isfinite(warm.x), warm.x.astype(dtype), 0.0)
    if nullspace is None:
        pinv_apply = lambda r: As.T @ cho_solve((LA, True), r)  # noqa: E731
        x0 = pinv_apply(bs)
        x0 = x0 + pinv_apply(bs - As @ x0)
        AtA = As.T @ cho_solve_columns(LA, As)
        P = eye - AtA
        P = P - AtA @ P  # one refinement step of the projector
        P = 0.5 * (P + P.T)
        alpha = jnp.maximum(jnp.mean(jnp.abs(jnp.diag(Hs))), 1.0)
        Q = P @ Hs @ P + alpha * (eye - P)
        w_warm = P @ (xw - x0)
    else:  # x = x0 + Z w, Z (n, r) a basis of the null space of A given by the caller
        x0, P = (jnp.where(jnp.isfinite(v), v, 0.0).astype(dtype) for v in nullspace)
        x0, P = jax.lax.stop_gradient(x0), jax.lax.stop_gradient(P)
        Q = P.T @ Hs @ P
        LZ = jnp.linalg.cholesky(P.T @ P + jnp.finfo(dtype).eps * jnp.eye(P.shape[1], dtype=dtype))
        w_warm = cho_solve((LZ, True), P.T @ (xw - x0))
    eq_res = jnp.max(jnp.abs(As @ x0 - bs), initial=0.0)
    eq_tol = 1e3 * tol * (1.0 + jnp.max(jnp.abs(bs), initial=0.0))
    eq_ok = eq_res <= eq_tol

    Q = 0.5 * (Q + Q.T)
    c = P.T @ (Hs @ x0 + gs)
    h = ds - Cs @ x0
    if reduced_bounds:  # the first 2r rows bound w: only their diagonal coefficients are kept
        r = P.shape[1]
        a = jnp.sum(Cs[:2 * r] * jnp.concatenate([P, P], 1).T, axis=1)
        G = _Rows(a, Cs[2 * r:] @ P)
    else:
        G = _Rows(jnp.zeros(0, dtype), Cs @ P)

    # start point
    zw = warm.z.astype(dtype) * sigma * rC  # scaled multipliers
    use_warm = jnp.any(zw > 0) & jnp.all(jnp.isfinite(warm.x)) & jnp.all(jnp.isfinite(zw))
    theta = 1e-3
    # cold: (Q + G'G) w = -c + G'h, s = h - G w shifted, z = G w - h shifted
    Lc = jnp.linalg.cholesky(Q + G.gram(jnp.ones(m, dtype)))
    w_c = cho_solve((Lc, True), -c + G.rmatvec(h))
    r = h - G.matvec(w_c)
    s_c = jnp.where(jnp.min(r) <= 0, r + 1.0 - jnp.min(r), r)
    zc = -r
    z_c = jnp.where(jnp.min(zc) <= 0, zc + 1.0 - jnp.min(zc), zc)
    w_init = jnp.where(use_warm, w_warm, w_c)
    s_init = jnp.where(use_warm, jnp.maximum(h - G.matvec(w_warm), theta), s_c)
    z_init = jnp.where(use_warm, jnp.maximum(zw, theta), z_c)

    body, conv = _ipm(Q, c, G, h, tol)
    no_best = (w_init, s_init, z_init, jnp.array(False))
    (w, s, z, _, best), _ = jax.lax.scan(body, (w_init, s_init, z_init, jnp.array(False), no_best), None,
                                         length=iters)
    done = conv(w, s, z)
    fall_back = ~done & best[3]  # the final iterate fails the test, an earlier one passed it
    w, s, z = (jnp.where(fall_back, b, v) for b, v in zip(best[:3], (w, s, z)))
    done = done | fall_back

    # back to the original problem
    x = x0 + P @ w
    z_orig = jnp.where(on, z / (sigma * rC), 0.0)
    grad_l = H @ x + g + C.T @ z_orig
    y = -cho_solve((LA, True), As @ grad_l) / rA
    # certificate of infeasibility of the inequalities
    zn = z / jnp.maximum(jnp.max(z, initial=0.0), jnp.finfo(dtype).tiny)
    ctol = max(1e-6, 10 * tol)
    cert = (jnp.max(jnp.abs(G.rmatvec(zn)), initial=0.0) <= ctol * jnp.maximum(1.0, jnp.sum(zn))) & \
        (jnp.dot(h, zn) < -ctol * jnp.maximum(1.0, jnp.sum(zn)))
    cert = cert & (m > 0)
    status = jnp.where(~finite, BAD_INPUT, jnp.where(~eq_ok | cert, INFEASIBLE, jnp.where(done, SOLVED, MAX_ITER)))
    status = status.astype(jnp.int32)
    ok = status == SOLVED
    x = jnp.where(jnp.isfinite(x), x, 0.0)
    y = jnp.where(jnp.isfinite(y), y, 0.0)
    z_orig = jnp.where(jnp.isfinite(z_orig), z_orig, 0.0)
    viol = jnp.where(on, C @ x - jnp.where(on, d, 0.0), 0.0)
    pres = jnp.maximum(jnp.max(jnp.abs(A @ x - b), initial=0.0), jnp.max(jnp.maximum(viol, 0.0), initial=0.0))
    dres = jnp.max(jnp.abs(H @ x + g + A.T @ y + C.T @ z_orig), initial=0.0)
    gap = jnp.max(jnp.where(on, z_orig * jnp.abs(viol), 0.0), initial=0.0)
    return QPResult(x, y, z_orig, status, ok, pres, dres, gap)


def _backward_solve(H, A, C, d, res, xbar):
    n, p, m = H.shape[0], A.shape[0], C.shape[0]
    dtype = H.dtype
    x, z = res.x, res.z
    on = jnp.isfinite(d)
    slack = jnp.where(on, jnp.where(on, d, 0.0) - C @ x, jnp.inf)
    act = on & (z > slack) & (z > 0)
    Ca = jnp.where(act[:, None], C, 0.0)
    scale = jnp.maximum(jnp.max(jnp.abs(H)), 1.0)
    delta = 1e-12 * scale if dtype == jnp.float64 else 1e-6 * scale
    K = jnp.block([[H + delta * jnp.eye(n, dtype=dtype), A.T, Ca.T],
                   [A, -delta * jnp.eye(p, dtype=dtype), jnp.zeros((p, m), dtype)],
                   [Ca, jnp.zeros((m, p), dtype), jnp.diag(jnp.where(act, -delta, 1.0))]])
    rhs = jnp.concatenate([xbar, jnp.zeros(p + m, dtype)])
    v = jnp.linalg.solve(K, rhs)
    v = v + jnp.linalg.solve(K, rhs - K @ v)  # one step of iterative refinement
    vx, vy, vz = v[:n], v[n:n + p], jnp.where(act, v[n + p:], 0.0)
    return vx, vy, vz, act


def solve_qp(H, g, A, b, C, d, warm: QPWarmStart | None = None, *, iters: int = 30, tol: float | None = None,
             nullspace=None, reduced_bounds: bool = False) -> QPResult:
    """Solve ``min 1/2 x'Hx + g'x  s.t.  A x = b,  C x <= d`` (see the module doc).

    H: (n, n) symmetric, positive definite on the null space of ``A``. g: (n,). A: (p, n),
    b: (p,) (``p`` may be 0). C: (m, n), d: (m,) (``+inf`` entries switch a row off; ``m`` may
    be 0). warm: optional :class:`QPWarmStart` (e.g. ``previous_result.warm``; one with
    ``z = 0`` means a cold start). iters: static number of interior-point iterations.
    tol: convergence tolerance (default :func:`default_tol`). Differentiable in
    ``H, g, A, b, C, d`` (implicit differentiation of ``x``).
    nullspace: optional ``(x0 (n,), Z (n, r))`` with ``A x0 = b`` and ``Z`` a basis of the null
    space of ``A`` (``A Z = 0``, full column rank): the interior-point iterations then run on
    ``r`` variables instead of ``n`` (:mod:`wbc_jax.control.qp_tsid` builds one from the
    constrained dynamics, ``r = n_joints``). Contradictory equalities are still detected
    from ``A x0 - b``; gradients still come from ``H, g, A, b, C, d`` (``x0``, ``Z`` get none).
    reduced_bounds: static; with ``nullspace``, a promise that the first ``2 r`` rows of ``C``
    bound the reduced variable one entry at a time: ``C_j Z`` and ``C_{r+j} Z`` are
    multiples of ``e_j`` (``j < r``; e.g. the torque limits ``[T; -T]`` of
    :mod:`wbc_jax.control.qp_tsid`, where ``T Z = I``). The iterations then keep only the
    diagonal coefficients of those rows (elementwise products, a diagonal part of
    ``G^T D G``: the cost of an iteration is that of the other rows). The returned
    residuals are still computed from ``C`` itself, so a broken promise shows there.
    """
    H, g, A, b, C, d = (jnp.asarray(v) for v in (H, g, A, b, C, d))
    H, g, A, b, C, d = (v.astype(jnp.result_type(float)) if not jnp.issubdtype(v.dtype, jnp.floating) else v
                        for v in (H, g, A, b, C, d))
    _check(H, g, A, b, C, d)
    dtype = jnp.result_type(H, g, A, b, C, d)
    if warm is None:
        warm = cold_start(g.shape[0], C.shape[0], dtype)
    tol = default_tol(dtype) if tol is None else float(tol)
    if nullspace is not None:
        x0, Z = (jnp.asarray(v) for v in nullspace)
        if x0.shape != g.shape or Z.ndim != 2 or Z.shape[0] != g.shape[0]:
            raise ShapeError(f"solve_qp: nullspace must be (x0 ({g.shape[0]},), Z ({g.shape[0]}, r)), got "
                             f"{x0.shape}, {Z.shape}")
        nullspace = (x0, Z)
    reduced_bounds = bool(reduced_bounds)
    if reduced_bounds:
        if nullspace is None:
            raise ValueError("solve_qp: reduced_bounds needs nullspace=(x0, Z): it bounds the reduced variable")
        if C.shape[0] < 2 * nullspace[1].shape[1]:
            raise ShapeError(f"solve_qp: reduced_bounds needs at least 2 r = {2 * nullspace[1].shape[1]} rows "
                             f"of C, got {C.shape[0]}")
    return _solve(H, g, A, b, C, d, QPWarmStart(*warm), nullspace, int(iters), tol, reduced_bounds)


@partial(jax.custom_vjp, nondiff_argnums=(8, 9, 10))
def _solve(H, g, A, b, C, d, warm, nullspace, iters, tol, reduced_bounds):
    return _forward(H, g, A, b, C, d, warm, iters, tol, nullspace, reduced_bounds)


def _solve_fwd(H, g, A, b, C, d, warm, nullspace, iters, tol, reduced_bounds):
    res = _forward(H, g, A, b, C, d, warm, iters, tol, nullspace, reduced_bounds)
    return res, (H, A, C, d, res, warm, nullspace)


@full_float32_matmuls
def _solve_bwd(iters, tol, reduced_bounds, saved, cot):
    H, A, C, d, res, warm, nullspace = saved
    dtype = res.x.dtype
    H = jnp.where(jnp.isfinite(H), H, 0.0).astype(dtype)
    A = jnp.where(jnp.isfinite(A), A, 0.0).astype(dtype)
    C = jnp.where(jnp.isfinite(C), C, 0.0).astype(dtype)
    xbar = jnp.where(res.ok, cot.x, 0.0)
    vx, vy, vz, act = _backward_solve(0.5 * (H + H.T), A, C, d, res, xbar)
    x, y, z = res.x, res.y, res.z
    Hbar = -0.5 * (jnp.outer(vx, x) + jnp.outer(x, vx))
    gbar = -vx
    Abar = -(jnp.outer(y, vx) + jnp.outer(vy, x))
    bbar = vy
    Cbar = -(jnp.outer(z, vx) + jnp.outer(vz, x))
    dbar = jnp.where(act, vz, 0.0)
    zero = lambda t: jax.tree_util.tree_map(jnp.zeros_like, t)  # noqa: E731
    return Hbar, gbar, Abar, bbar, Cbar, dbar, zero(warm), zero(nullspace)


_solve.defvjp(_solve_fwd, _solve_bwd)
