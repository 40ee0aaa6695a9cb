"""Tests of wbc_jax.control.qp, the batched interior-point QP solver.

References: ProxQP (``proxsuite``, dense, run to 1e-12) on random strictly convex problems of
TSID size, Farkas certificates written by hand, central finite differences. Every jitted
function is compiled once per file (module-level ``jax.jit`` of fixed shapes).
"""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

from wbc_jax.control.qp import _ipm, _Rows, BAD_INPUT, INFEASIBLE, SOLVED, QPWarmStart, solve_qp, two_sided
from wbc_jax.errors import ShapeError

proxsuite = pytest.importorskip("proxsuite")

N, P, M = 50, 18, 98


def problem(seed, n=N, p=P, m=M):
    return problem_and_point(seed, n, p, m)[0]


def problem_and_point(seed, n=N, p=P, m=M):
    """A random problem and a point strictly inside its inequalities, on its equalities."""
    r = np.random.default_rng(seed)
    L = r.normal(size=(n, n))
    H = L @ L.T / n + 1e-2 * np.eye(n)
    g = r.normal(size=n)
    A = r.normal(size=(p, n))
    xf = r.normal(size=n)
    C = r.normal(size=(m, n))
    # rows of very different scales, as in the TSID (kg m^2 next to N)
    A *= 10.0 ** r.uniform(-2, 2, size=(p, 1))
    C *= 10.0 ** r.uniform(-2, 2, size=(m, 1))
    return (H, g, A, A @ xf, C, C @ xf + r.uniform(0, 1, size=m)), xf


def reference(H, g, A, b, C, d):
    """ProxQP's solution; rows normalized first (the same feasible set; ProxQP's absolute
    tolerance then means the same on every row)."""
    n, p, m = H.shape[0], A.shape[0], C.shape[0]
    ra, rc = np.linalg.norm(A, axis=1), np.linalg.norm(C, axis=1)
    A, b, C, d = A / ra[:, None], b / ra, C / rc[:, None], d / rc
    qp = proxsuite.proxqp.dense.QP(n, p, m)
    qp.settings.eps_abs, qp.settings.eps_rel, qp.settings.max_iter = 1e-12, 0.0, 100000
    qp.init(H, g, A, b, C, -1e30 * np.ones(m), d)
    qp.solve()
    assert qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
    return np.asarray(qp.results.x)


solve = jax.jit(solve_qp, static_argnames=("iters",))
solve_batch = jax.jit(jax.vmap(solve_qp))


def stack(probs):
    return [jnp.asarray(np.stack([pr[i] for pr in probs])) for i in range(6)]


def test_matches_reference_solver_and_single_calls():
    probs = [problem(s) for s in range(8)]
    res = solve_batch(*stack(probs))
    assert np.all(np.asarray(res.status) == SOLVED)
    for k, pr in enumerate(probs):
        x_ref = reference(*pr)
        err = np.max(np.abs(np.asarray(res.x[k]) - x_ref))
        assert err <= 1e-6 * (1 + np.max(np.abs(x_ref))), (k, err)
        assert float(res.primal_residual[k]) <= 1e-8 * (1 + np.max(np.abs(pr[3])))
    single = solve(*[jnp.asarray(a) for a in probs[3]])
    np.testing.assert_allclose(np.asarray(single.x), np.asarray(res.x[3]), rtol=0, atol=1e-9)


def test_kkt_conditions_at_solution():
    H, g, A, b, C, d = problem(11)
    r = solve(*[jnp.asarray(a) for a in (H, g, A, b, C, d)])
    x, y, z = (np.asarray(v) for v in (r.x, r.y, r.z))
    assert np.all(z >= 0)
    grad = H @ x + g + A.T @ y + C.T @ z
    assert np.max(np.abs(grad)) <= 1e-6 * (1 + np.max(np.abs(g)))
    slack = d - C @ x
    assert np.min(slack) >= -1e-8
    assert np.max(z * slack) <= 1e-6


def test_large_multipliers_are_solved():
    """Active constraints with multipliers near 1e5 (in the solver's scaled units): an absolute
    complementarity bound of 1e-8 would need z/s near 1e17, past where the Cholesky factor of
    the Newton system breaks down, and the problems would end at the iteration limit although
    their iterates are exact. The status test is relative to the objective (module doc, 6).
    Known solution: x = -Ca^T z for H = I, g = 0 and the rows Ca active."""
    rng = np.random.default_rng(0)
    n, ma, mi = 8, 6, 6
    probs, xs = [], []
    for _ in range(6):
        Ca = rng.normal(size=(ma, n))
        Ca /= np.linalg.norm(Ca, axis=1, keepdims=True)
        Ci = rng.normal(size=(mi, n))
        Ci /= np.linalg.norm(Ci, axis=1, keepdims=True)
        z = 1e5 * rng.uniform(0.5, 1.5, ma)
        x = -Ca.T @ z
        C = np.vstack([Ca, Ci])
        d = np.concatenate([Ca @ x, Ci @ x + 1e5 * rng.uniform(0.5, 1.0, mi)])
        probs.append((np.eye(n), np.zeros(n), np.zeros((0, n)), np.zeros(0), C, d))
        xs.append(x)
    res = jax.jit(jax.vmap(solve_qp))(*stack(probs))
    assert np.all(np.asarray(res.status) == SOLVED), np.asarray(res.status)
    for k, x in enumerate(xs):
        assert np.max(np.abs(np.asarray(res.x[k]) - x)) <= 1e-12 * np.max(np.abs(x)), k
        np.testing.assert_allclose(np.asarray(res.z[k, :ma]), -np.linalg.lstsq(probs[k][4][:ma].T, x, rcond=None)[0],
                                   rtol=1e-9)


def test_status_holds_every_row_to_its_own_scale():
    """The status test at a hand-made iterate of min 1/2 w^2 - 2 w s.t. w <= 1, w <= 1e7: ``w``
    past the first bound by 1e-4, dual residual zero, complementarity 1e-12. A primal bound
    relative to the largest right-hand side (1 + 1e7) would pass it; each row against its own
    scale (module doc, 6) does not, and passes once the first row holds."""
    Q, c = jnp.eye(1), jnp.array([-2.0])
    G, h = jnp.ones((2, 1)), jnp.array([1.0, 1e7])
    _, converged = _ipm(Q, c, G, h, 1e-8)

    def at(excess):
        w = jnp.array([1.0 + excess])
        z = jnp.array([1.0 - excess, 1e-20])  # Q w + c + G'z = 0
        s = jnp.array([1e-12, 1e7 - 1.0 - excess])
        return bool(converged(w, s, z))

    assert not at(1e-4)
    assert at(0.0)


def test_two_sided_rows_and_switched_off_rows():
    H, g, A, b, C, d = problem(5)
    r = np.random.default_rng(5)
    C, d = C[:M // 2], d[:M // 2]  # two-sided: M rows again
    lo = C @ reference(H, g, A, b, C, d) - r.uniform(0.1, 1.0, size=M // 2)
    lo[::3] = -np.inf  # one-sided rows inside the two-sided form
    C2, d2 = two_sided(jnp.asarray(C), jnp.asarray(lo), jnp.asarray(d))
    res = solve(jnp.asarray(H), jnp.asarray(g), jnp.asarray(A), jnp.asarray(b), C2, d2)
    assert int(res.status) == SOLVED
    qp = proxsuite.proxqp.dense.QP(N, P, M // 2)
    ra, rc = np.linalg.norm(A, axis=1), np.linalg.norm(C, axis=1)
    qp.settings.eps_abs, qp.settings.eps_rel = 1e-12, 0.0
    qp.init(H, g, A / ra[:, None], b / ra, C / rc[:, None], np.where(np.isfinite(lo), lo / rc, -1e30), d / rc)
    qp.solve()
    assert qp.results.info.status == proxsuite.proxqp.PROXQP_SOLVED
    np.testing.assert_allclose(np.asarray(res.x), qp.results.x, atol=1e-6 * (1 + np.max(np.abs(qp.results.x))))


def bounded_problem(seed):
    """A problem of TSID shape posed with a null-space basis ``x = x0 + Z w`` whose first ``2 r``
    inequality rows bound ``w`` one entry at a time (``C_j = c_j Z^+_j``, so ``C_j Z = c_j e_j``),
    as the torque limits do in the QP-TSID. Half the bounds cut the solution without them
    halfway toward a point strictly inside every row, so the problem stays feasible."""
    (H, g, A, b, C, d), xf = problem_and_point(seed)
    r = np.random.default_rng(seed)
    U, sv, Vt = np.linalg.svd(A)
    Z = Vt[len(sv):].T * r.uniform(0.5, 2.0, size=N - P)  # a basis, not orthonormal
    x0 = np.linalg.lstsq(A, b, rcond=None)[0] + Z @ r.normal(size=N - P)
    Zp = np.linalg.pinv(Z)
    w_opt, w_in = Zp @ (reference(H, g, A, b, C, d) - x0), Zp @ (xf - x0)
    w_mid = 0.5 * (w_opt + w_in)  # strictly inside the general rows
    cut = r.uniform(size=N - P) < 0.5
    edge = w_mid + 0.5 * (w_opt - w_mid)
    hi = np.where(cut & (w_opt > w_mid), edge, np.maximum(w_opt, w_mid) + 1.0)
    lo = np.where(cut & (w_opt <= w_mid), edge, np.minimum(w_opt, w_mid) - 1.0)
    cu, cl = 10.0 ** r.uniform(-2, 2, size=(2, N - P))
    Cb = np.vstack([cu[:, None] * Zp, -cl[:, None] * Zp])
    db = np.concatenate([cu * (hi + Zp @ x0), -cl * (lo + Zp @ x0)])
    return (H, g, A, b, np.vstack([Cb, C]), np.concatenate([db, d])), (x0, Z), (lo, hi)


def test_rows_operator_matches_the_dense_rows():
    r = np.random.default_rng(3)
    n, mg = 6, 5
    a, G = r.normal(size=2 * n), r.normal(size=(mg, n))
    dense = np.vstack([np.diag(a[:n]), np.diag(a[n:]), G])
    rows = _Rows(jnp.asarray(a), jnp.asarray(G))
    w, z = r.normal(size=n), r.normal(size=2 * n + mg)
    assert rows.m == 2 * n + mg
    np.testing.assert_allclose(np.asarray(rows.matvec(w)), dense @ w, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(np.asarray(rows.rmatvec(z)), dense.T @ z, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(np.asarray(rows.gram(jnp.asarray(z * z))), dense.T @ np.diag(z * z) @ dense,
                               rtol=1e-13, atol=1e-13)


solve_ns = jax.jit(solve_qp, static_argnames=("iters", "reduced_bounds"))


def test_reduced_bounds_give_the_dense_solution():
    """The bound rows treated elementwise (``reduced_bounds``) solve the same problem as the
    same rows treated as dense rows, and as ProxQP, with some bounds active."""
    for seed in (20, 21):
        prob, ns, (lo, hi) = bounded_problem(seed)
        args = [jnp.asarray(a) for a in prob]
        ns = tuple(jnp.asarray(v) for v in ns)
        fast = solve_ns(*args, nullspace=ns, reduced_bounds=True)
        dense = solve_ns(*args, nullspace=ns)
        assert int(fast.status) == SOLVED and int(dense.status) == SOLVED
        x_ref = reference(*prob)
        scale = 1 + np.max(np.abs(x_ref))
        assert np.max(np.abs(np.asarray(fast.x) - x_ref)) <= 1e-6 * scale
        assert np.max(np.abs(np.asarray(fast.x) - np.asarray(dense.x))) <= 1e-9 * scale
        np.testing.assert_allclose(np.asarray(fast.z), np.asarray(dense.z), rtol=1e-6, atol=1e-9)
        w = np.linalg.pinv(np.asarray(ns[1])) @ (np.asarray(fast.x) - np.asarray(ns[0]))
        n_active = np.sum(np.isclose(w, hi, atol=1e-7)) + np.sum(np.isclose(w, lo, atol=1e-7))
        assert n_active >= 3, n_active
        assert np.all(w <= hi + 1e-7) and np.all(w >= lo - 1e-7)


def test_last_iterate_that_passed_the_status_test_is_kept():
    """Problem 21 (bounds active): the iterate passes the status test after about 12
    iterations; driving its complementarity on toward the freezing test (module doc, 4) then
    loses dual accuracy (the reduced dual residual grows from 2e-10 to 3e-3 by iteration 30).
    The solver returns the passing iterate: solved, with the dual residual of a solution."""
    prob, ns, _ = bounded_problem(21)
    args = [jnp.asarray(a) for a in prob]
    res = solve_ns(*args, nullspace=tuple(jnp.asarray(v) for v in ns), iters=30)
    assert int(res.status) == SOLVED
    x_ref = reference(*prob)
    assert np.max(np.abs(np.asarray(res.x) - x_ref)) <= 1e-9 * (1 + np.max(np.abs(x_ref)))
    assert float(res.dual_residual) <= 1e-7 * (1 + np.max(np.abs(prob[1])))


def test_reduced_bounds_need_a_null_space_and_enough_rows():
    prob, (x0, Z), _ = bounded_problem(22)
    with pytest.raises(ValueError, match="reduced_bounds needs nullspace"):
        solve_qp(*prob, reduced_bounds=True)
    H, g, A, b, C, d = prob
    with pytest.raises(ShapeError, match="at least 2 r"):
        solve_qp(H, g, A, b, C[:10], d[:10], nullspace=(x0, Z), reduced_bounds=True)


def test_infeasible_inequalities_are_reported():
    H, g, A, b, C, d = problem(2)
    C[1], d[1] = -C[0], -d[0] - 1.0  # c x <= d0 and c x >= d0 + 1
    res = solve(*[jnp.asarray(a) for a in (H, g, A, b, C, d)])
    assert int(res.status) == INFEASIBLE and not bool(res.ok)
    assert np.all(np.isfinite(np.asarray(res.x)))
    # no two rows contradict, three do: x_0 >= 1, x_0 + x_1 <= 0, x_1 >= 0; no equalities
    e = np.eye(N)
    C3 = np.vstack([C[3:], -e[0], e[0] + e[1], -e[1]])
    d3 = np.concatenate([d[3:], [-1.0, 0.0, 0.0]])
    res = solve(*[jnp.asarray(a) for a in (H, g, np.zeros((P, N)), np.zeros(P), C3, d3)])
    assert int(res.status) == INFEASIBLE


def test_contradictory_and_redundant_equalities():
    H, g, A, b, C, d = problem(3)
    A2, b2 = A.copy(), b.copy()
    A2[1], b2[1] = A[0], b[0] + 1.0  # two copies of a row with different right-hand sides
    res = solve(*[jnp.asarray(a) for a in (H, g, A2, b2, C, d)])
    assert int(res.status) == INFEASIBLE
    assert np.all(np.isfinite(np.asarray(res.x)))
    A3, b3 = A.copy(), b.copy()
    A3[1], b3[1] = 2.0 * A[0], 2.0 * b[0]  # a redundant, consistent row
    res = solve(*[jnp.asarray(a) for a in (H, g, A3, b3, C, d)])
    assert int(res.status) == SOLVED
    x_ref = reference(H, g, np.delete(A, 1, 0), np.delete(b, 1), C, d)
    assert np.max(np.abs(np.asarray(res.x) - x_ref)) <= 1e-6 * (1 + np.max(np.abs(x_ref)))


@pytest.mark.parametrize("where", ["H", "g", "b", "C", "d"])
def test_nan_input_gives_flag_and_finite_output(where):
    args = [np.array(a) for a in problem(4)]
    i = "HgAbCd".index(where)
    args[i].flat[3] = np.nan
    res = solve(*[jnp.asarray(a) for a in args])
    assert int(res.status) == BAD_INPUT and not bool(res.ok)
    for v in (res.x, res.y, res.z, res.primal_residual, res.dual_residual):
        assert np.all(np.isfinite(np.asarray(v)))


def test_gradient_matches_finite_differences():
    H, g, A, b, C, d = (jnp.asarray(a) for a in problem(6))
    r = np.random.default_rng(0)
    wts = jnp.asarray(r.normal(size=N))
    dirs = [jnp.asarray(r.normal(size=a.shape)) for a in (H, g, A, b, C, d)]
    dirs[0] = 0.5 * (dirs[0] + dirs[0].T)

    def loss(t):
        args = [a + t * v for a, v in zip((H, g, A, b, C, d), dirs)]
        return jnp.dot(wts, solve_qp(*args).x)

    vg = jax.jit(jax.value_and_grad(loss))
    active = np.sum(np.asarray(solve(H, g, A, b, C, d).z) > 1e-6)
    assert 0 < active < M  # the gradient goes through active and inactive constraints
    _, grad = vg(0.0)
    eps = 1e-5  # the solution is accurate to about 1e-9: finite-difference noise about 1e-4
    fd = (vg(eps)[0] - vg(-eps)[0]) / (2 * eps)
    assert abs(float(grad) - float(fd)) <= 1e-4 * (1 + abs(float(fd))), (float(grad), float(fd))


def test_warm_start_converges_in_few_iterations():
    H, g, A, b, C, d = problem(7)
    r = np.random.default_rng(7)
    prev = solve(*[jnp.asarray(a) for a in (H, g, A, b, C, d)])
    g2 = g + 1e-3 * r.normal(size=N)  # the next control step: a nearby problem
    args = [jnp.asarray(a) for a in (H, g2, A, b, C, d)]
    warm = solve(*args, prev.warm, iters=8)
    cold = solve(*args, iters=8)
    x_ref = reference(H, g2, A, b, C, d)
    err_w = np.max(np.abs(np.asarray(warm.x) - x_ref))
    err_c = np.max(np.abs(np.asarray(cold.x) - x_ref))
    assert err_w <= 1e-6 and err_w < err_c, (err_w, err_c)


def test_float32():
    pr = problem(8)
    res = jax.jit(solve_qp)(*[jnp.asarray(a, jnp.float32) for a in pr])
    x_ref = reference(*pr)
    assert res.x.dtype == jnp.float32
    assert int(res.status) == SOLVED
    assert np.max(np.abs(np.asarray(res.x) - x_ref)) <= 2e-2 * (1 + np.max(np.abs(x_ref)))


def test_shape_errors():
    H, g, A, b, C, d = problem(9, n=4, p=1, m=2)
    with pytest.raises(ShapeError, match="H must have shape"):
        solve_qp(H[:3], g, A, b, C, d)
    with pytest.raises(ShapeError, match="A must have shape"):
        solve_qp(H, g, A[:, :3], b, C, d)
    with pytest.raises(ShapeError, match="C must have shape"):
        solve_qp(H, g, A, b, C, d[:1])
    assert isinstance(QPWarmStart(np.zeros(4), np.zeros(2)), tuple)


def _dot_precisions(jaxpr):
    """The precision of every dot_general in a jaxpr, sub-jaxprs (loops, custom rules) included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn.params["precision"])
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            out += _dot_precisions(sub)
    return out


def test_float32_products_are_full_precision_forward_and_backward():
    """On GPUs the default float32 product is TensorFloat-32 (10-bit mantissa), too coarse for the
    interior point's float32 tolerance; the solver asks for full float32 products explicitly, in
    its solve and in its backward pass, whatever the caller's default."""
    pr = [jnp.asarray(a, jnp.float32) for a in problem(10, n=6, p=2, m=4)]
    loss = lambda g: jnp.sum(solve_qp(pr[0], g, *pr[2:]).x)  # noqa: E731
    with jax.default_matmul_precision("bfloat16"):  # a caller's coarse default must not leak in
        for jaxpr in (jax.make_jaxpr(loss)(pr[1]), jax.make_jaxpr(jax.grad(loss))(pr[1])):
            precisions = _dot_precisions(jaxpr.jaxpr)
            assert precisions and all(p == (jax.lax.Precision.HIGHEST,) * 2 for p in precisions), set(precisions)
