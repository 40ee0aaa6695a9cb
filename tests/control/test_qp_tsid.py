"""Tests of wbc_jax.control.qp_tsid, the inequality-constrained TSID, on random iCub states.

References: ProxQP (``proxsuite``) on the same QP, the contact-wrench-cone inequalities
checked row by row in the feet frames, the torque limits of the MuJoCo model, central finite
differences. The QPs of the two-foot TSID have the sizes of ``tests/control/test_qp.py`` (50, 18, 98),
and the same reference.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import random_state
from tests.control.test_qp import reference
from wbc_jax.control import qp as QP
from wbc_jax.control import qp_tsid
from wbc_jax.dynamics import controller_quantities, total_mass

proxsuite = pytest.importorskip("proxsuite")

FEET = ("l_sole_contact", "r_sole_contact")
MU = 0.5
N_STATES = 6


@pytest.fixture(scope="module")
def setup(icub):
    return make_setup(icub)


def make_setup(robot):
    """The jitted problem builder and a batch of random states with their inputs."""
    from wbc_jax.contacts import sole_surface

    n = robot.n_joints
    rect = []
    for side in ("left", "right"):
        v = np.asarray(sole_surface(robot, side).vertices)
        rect.append([v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()])
    rect = jnp.asarray(rect)
    tau_max = jnp.asarray(qp_tsid.torque_limits(robot))
    mass = float(total_mass(robot))
    f_grav = jnp.asarray([0, 0, -9.81 * mass, 0, 0, 0.0])

    def build(state, hdot, qdd, mu, f_min, active, jdn_shift, copy_contact, cop_margin, weights=None):
        q = controller_quantities(robot, state, FEET)
        Jc = q.J.reshape(-1, robot.nv)
        Jdn = q.Jdot_nu.reshape(-1)
        # optionally make contact 0 a copy of contact 1 with another Jdot nu (contradictory)
        Jc = jnp.where(copy_contact, jnp.concatenate([Jc[6:], Jc[6:]]), Jc)
        Jdn = jnp.where(copy_contact, jnp.concatenate([Jdn[6:] + jdn_shift, Jdn[6:]]), Jdn)
        points, rots = q.position, q.rotation
        contacts = qp_tsid.QPContacts(Jc=Jc, Jc_dot_nu=Jdn, active=active, kinds=(qp_tsid.SURFACE, qp_tsid.SURFACE),
                                      points=points, rotations=rots, rectangles=rect)
        refs = qp_tsid.QPReferences(com=q.com, f_grav=f_grav, hdot_star=hdot, qdd_star=qdd)
        limits = qp_tsid.QPLimits(tau_max=tau_max, mu=mu, f_min=f_min, cop_margin=cop_margin)
        return qp_tsid.build_qp_tsid(q.M, q.h, contacts, refs, limits, weights), rots

    build_batch = jax.jit(jax.vmap(build))
    rng = np.random.default_rng(42)
    states = [random_state(robot, rng, base_speed=0.5, joint_speed=0.5) for _ in range(N_STATES)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *states)
    inputs = dict(state=stacked, hdot=jnp.asarray(rng.normal(size=(N_STATES, 6)) * 20.0),
                  qdd=jnp.asarray(rng.normal(size=(N_STATES, n))), mu=jnp.full(N_STATES, MU),
                  f_min=jnp.full(N_STATES, 1.0), active=jnp.ones((N_STATES, 2), bool), jdn_shift=jnp.zeros(N_STATES),
                  copy_contact=jnp.zeros(N_STATES, bool), cop_margin=jnp.full(N_STATES, 0.005))
    return dict(robot=robot, build=build, build_batch=build_batch, inputs=inputs, rect=np.asarray(rect),
                tau_max=np.asarray(tau_max), states=states)


def _solve(setup, **changes):
    inp = dict(setup["inputs"], **changes)
    prob, rots = setup["build_batch"](*(inp[k] for k in ("state", "hdot", "qdd", "mu", "f_min", "active",
                                                         "jdn_shift", "copy_contact", "cop_margin")))
    out = solve_tsid_batch(prob)
    return prob, np.asarray(rots), out.qp, out


solve_tsid_batch = jax.jit(jax.vmap(lambda p: qp_tsid.solve_qp_tsid(p, 38)))


def _np(prob, k):
    return [np.asarray(getattr(prob, f)[k]) for f in ("H", "g", "A", "b", "C", "d")]


def test_sizes_are_documented():
    assert qp_tsid.qp_sizes(38, 32, (qp_tsid.SURFACE, qp_tsid.SURFACE)) == dict(n=50, p=18, m=98)
    assert qp_tsid.qp_sizes(38, 32, (qp_tsid.SURFACE, qp_tsid.SURFACE, qp_tsid.POINT, qp_tsid.POINT)) == dict(n=62, p=30, m=108)


@pytest.mark.slow
def test_matches_reference_and_meets_every_constraint(setup):
    prob, rots, res, _ = _solve(setup)
    assert np.all(np.asarray(res.status) == QP.SOLVED)
    rect, tau_max = setup["rect"], setup["tau_max"]
    mu_p = MU * np.cos(np.pi / 4)
    for k in range(N_STATES):
        x_ref = reference(*_np(prob, k))
        x = np.asarray(res.x[k])
        assert np.max(np.abs(x - x_ref)) <= 1e-6 * (1 + np.max(np.abs(x_ref))), k
        tau = np.asarray(prob.T[k]) @ x + np.asarray(prob.t0[k])
        assert np.all(np.abs(tau) <= tau_max + 1e-6)
        for c in range(2):
            R = rots[k, c]
            f, t = R.T @ x[38 + 6 * c:41 + 6 * c], R.T @ x[41 + 6 * c:44 + 6 * c]
            assert f[2] >= 1.0 - 1e-6
            assert abs(f[0]) <= mu_p * f[2] + 1e-6 and abs(f[1]) <= mu_p * f[2] + 1e-6
            cop = np.array([-t[1], t[0]]) / f[2]
            x0, x1, y0, y1 = rect[c]
            assert x0 + 0.005 - 1e-6 <= cop[0] <= x1 - 0.005 + 1e-6
            assert y0 + 0.005 - 1e-6 <= cop[1] <= y1 - 0.005 + 1e-6


@pytest.mark.slow
def test_active_torque_limits_match_reference_and_dense_rows(setup):
    """Torque limits tightened to 90 % of the four largest torques of each state's solution:
    they become active, and the solution (the torque rows treated as bounds on tau, the
    solver's ``reduced_bounds``) equals ProxQP's and that of the same rows treated as dense rows."""
    prob, _, res, out = _solve(setup)
    n = 32
    tau = np.asarray(out.tau)
    d = np.asarray(prob.d).copy()
    tight = np.argsort(-np.abs(tau), axis=1)[:, :4]
    for k in range(N_STATES):
        j = tight[k]
        tm = 0.9 * np.abs(tau[k, j])
        h_j = np.asarray(prob.t0[k])[j]
        d[k, j], d[k, n + j] = tm - h_j, tm + h_j
    prob = prob._replace(d=jnp.asarray(d))
    fast = solve_tsid_batch(prob)
    dense = jax.jit(jax.vmap(lambda p: QP.solve_qp(p.H, p.g, p.A, p.b, p.C, p.d, iters=30,
                                                   nullspace=(p.x0, p.Z))))(prob)
    assert np.all(np.asarray(fast.qp.status) == QP.SOLVED) and np.all(np.asarray(dense.status) == QP.SOLVED)
    n_active = 0
    for k in range(N_STATES):
        x_ref = reference(*_np(prob, k))
        x, scale = np.asarray(fast.qp.x[k]), 1 + np.max(np.abs(x_ref))
        assert np.max(np.abs(x - x_ref)) <= 1e-6 * scale, k
        # two solutions each accurate to the solver's tolerance (1e-8, scaled residuals); one
        # state here ends about 1e-8 (relative) from ProxQP's either way
        assert np.max(np.abs(x - np.asarray(dense.x[k]))) <= 10 * QP.default_tol(np.float64) * scale, k
        t = np.asarray(fast.tau[k])[tight[k]]
        tm = 0.9 * np.abs(tau[k, tight[k]])
        assert np.all(np.abs(t) <= tm + 1e-6), k
        n_active += int(np.sum(np.abs(np.abs(t) - tm) <= 1e-6))
    assert n_active >= N_STATES, n_active


def test_inactive_contact_has_zero_wrench(setup):
    active = jnp.asarray(np.tile([True, False], (N_STATES, 1)))
    prob, _, res, _ = _solve(setup, active=active)
    assert np.all(np.asarray(res.status) == QP.SOLVED)
    x = np.asarray(res.x)
    assert np.max(np.abs(x[:, 44:50])) <= 1e-9
    for k in (0, 1):
        x_ref = reference(*_np(prob, k))
        assert np.max(np.abs(x[k] - x_ref)) <= 1e-6 * (1 + np.max(np.abs(x_ref)))


def _internal_wrench_basis(points, com):
    """Orthonormal basis (12, 6) of the two feet's internal wrenches (world axes, torque about
    each point): zero total force and zero total moment about the CoM, from the physics."""
    rows = []
    for k in range(2):
        r = points[k] - com
        S = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        rows.append(np.block([[np.eye(3), np.zeros((3, 3))], [S, np.eye(3)]]))
    C = np.concatenate(rows, 1)  # total wrench at the CoM
    _, s, vt = np.linalg.svd(C)
    assert s.min() > 1e-3
    return vt[6:].T


@pytest.mark.slow
def test_internal_force_weight_acts_on_the_feet_internal_wrench_only(setup):
    """``internal_force_reg`` adds ``w_i ||N f||_W^2`` (unit contact weights: ``W = I``) with
    ``N`` the projector onto the wrenches of zero total force and moment: its Hessian term is
    ``w_i Q Q^T`` for an independently computed basis ``Q``, one foot down adds nothing, and
    the solved QP's internal wrench shrinks as ``w_i`` grows."""
    robot = setup["robot"]
    inp = setup["inputs"]
    dtype = inp["hdot"].dtype
    build = jax.jit(jax.vmap(setup["build"], in_axes=(0,) * 9 + (None,)))
    args = [inp[k] for k in ("state", "hdot", "qdd", "mu", "f_min", "active", "jdn_shift", "copy_contact",
                             "cop_margin")]
    base = build(*args, qp_tsid.QPTSIDWeights.create(dtype))[0]
    w_i = 0.5
    withi = build(*args, qp_tsid.QPTSIDWeights.create(dtype, internal_force_reg=w_i))[0]
    q = jax.jit(jax.vmap(lambda s: controller_quantities(robot, s, FEET)))(inp["state"])
    P = np.asarray(withi.H - base.H)
    assert np.max(np.abs(P[:, :38])) == 0 and np.max(np.abs(P[:, :, :38])) == 0
    for k in range(N_STATES):
        pts = np.asarray(q.position[k])
        Q = _internal_wrench_basis(pts, np.asarray(q.com[k]))
        np.testing.assert_allclose(P[k, 38:, 38:], w_i * Q @ Q.T, atol=1e-9)
    one = [a if i != 5 else jnp.asarray(np.tile([True, False], (N_STATES, 1))) for i, a in enumerate(args)]
    d1 = build(*one, qp_tsid.QPTSIDWeights.create(dtype, internal_force_reg=w_i))[0].H - build(
        *one, qp_tsid.QPTSIDWeights.create(dtype))[0].H
    assert np.max(np.abs(np.asarray(d1))) <= 1e-9

    internal = []
    for w in (0.0, 1e-2, 1e-1):
        prob = build(*args, qp_tsid.QPTSIDWeights.create(dtype, internal_force_reg=w))[0]
        res = solve_tsid_batch(prob)
        assert np.all(np.asarray(res.qp.status) == QP.SOLVED), w
        f = np.asarray(res.f)
        ks = []
        for k in range(N_STATES):
            pts = np.asarray(q.position[k])
            Q = _internal_wrench_basis(pts, np.asarray(q.com[k]))
            ks.append(np.linalg.norm(Q.T @ f[k]))
        internal.append(np.asarray(ks))
    # (the cones, CoP bounds and f_min keep most of it at these random momentum rates)
    assert np.all(internal[1] < internal[0]) and np.all(internal[2] < internal[1]), internal


def test_iterate_at_iteration_limit_is_used_only_if_every_row_holds():
    """The test that lets an iterate at the iteration limit be used (module doc, fallback):
    each normalized row against ``1 +`` its own bound, so a 5e4 N m effort limit in the same
    problem does not excuse a friction row violated by 1e-3 (a bound relative to the largest
    right-hand side would: 10 tol (1 + 5e4) = 5e-2). Rows switched off (d = inf) are not tested."""
    n = 3
    prob = qp_tsid.QPTSIDProblem(H=jnp.eye(n), g=jnp.zeros(n), A=jnp.array([[0.0, 0.0, 2.0]]), b=jnp.array([2.0]),
                            C=jnp.array([[3.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]]),
                            d=jnp.array([0.0, 5e4, jnp.inf]), T=jnp.eye(n), t0=jnp.zeros(n), tau_max=jnp.ones(n))
    rel = 10 * QP.default_tol(jnp.float64)
    ok = lambda x: bool(qp_tsid._rows_accurate(prob, jnp.asarray(x), rel))  # noqa: E731
    assert ok([0.0, 5e4, 1.0])  # every row holds; the switched-off row 'violated' by 5e4
    assert not ok([1e-3, 0.0, 1.0])  # friction-like row 0: 1e-3 past its bound (normalized: 3 x_0 <= 0)
    assert ok([5e-8, 0.0, 1.0])  # 5e-8 past it: within 10 tol = 1e-7
    assert not ok([0.0, 0.0, 1.001])  # the equality row off by 1e-3


def test_infeasible_task_set_is_reported(setup):
    """A CoP kept 6 cm from every border of a 9.5 cm wide sole, with f_z >= 1 N: no wrench
    satisfies it; ProxQP agrees. The fallback torque is finite and within the limits."""
    prob, _, res, outs = _solve(setup, cop_margin=jnp.full(N_STATES, 0.06))
    st = np.asarray(res.status)
    assert np.all(st == QP.INFEASIBLE), st
    for k in (0, 1):
        H, g, A, b, C, d = _np(prob, k)
        ra, rc = np.linalg.norm(A, axis=1), np.linalg.norm(C, axis=1)
        qp = proxsuite.proxqp.dense.QP(50, 18, 98)
        qp.init(H, g, A / ra[:, None], b / ra, C / rc[:, None], -1e30 * np.ones(98), d / rc)
        qp.solve()
        assert qp.results.info.status == proxsuite.proxqp.PROXQP_PRIMAL_INFEASIBLE
    tau = np.asarray(outs.tau)
    assert not np.any(np.asarray(outs.used))
    assert np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= setup["tau_max"])


def test_contradictory_contacts_are_reported(setup):
    prob, _, res, _ = _solve(setup, copy_contact=jnp.ones(N_STATES, bool), jdn_shift=jnp.ones(N_STATES))
    assert np.all(np.asarray(res.status) == QP.INFEASIBLE)


def test_bad_input_gives_flag_and_finite_fallback_torque(setup):
    qdd = np.asarray(setup["inputs"]["qdd"]).copy()
    qdd[1, 4] = np.nan  # NaN in the postural reference of robot 1
    prob, _, res, outs = _solve(setup, qdd=jnp.asarray(qdd))
    st = np.asarray(res.status)
    assert st[1] == QP.BAD_INPUT and np.all(np.delete(st, 1) == QP.SOLVED)
    assert np.all(np.delete(np.asarray(outs.used), 1))
    out = jax.tree_util.tree_map(lambda a: a[1], outs)
    assert int(out.qp.status) == QP.BAD_INPUT and not bool(out.ok) and not bool(out.used)
    tau = np.asarray(out.tau)
    assert np.all(np.isfinite(tau))
    h_joints = np.asarray(prob.t0[1])  # the joint rows of h (the torque formula at nudot = 0, f = 0)
    np.testing.assert_allclose(tau, np.clip(h_joints, -setup["tau_max"], setup["tau_max"]), atol=1e-9)
    assert np.all(np.asarray(out.nudot) == 0) and np.all(np.asarray(out.f) == 0)


@pytest.mark.slow
def test_torque_gradient_matches_finite_differences(setup):
    """d(w . tau)/d(mu, Hdot*) through the problem construction and the implicit QP gradient."""
    robot = setup["robot"]
    k = 2
    st = setup["states"][k]
    inp = {key: v[k] for key, v in setup["inputs"].items() if key != "state"}
    w = jnp.asarray(np.random.default_rng(3).normal(size=robot.n_joints))
    # a low friction coefficient makes some cone rows active, so mu matters
    mu0 = 0.05

    def loss(mu, hdot):
        prob, _ = setup["build"](st, hdot, inp["qdd"], mu, inp["f_min"], inp["active"], inp["jdn_shift"],
                                 inp["copy_contact"], inp["cop_margin"])
        out = qp_tsid.solve_qp_tsid(prob, robot.nv)
        return jnp.dot(w, out.tau), out.ok

    vg = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True))
    (val, ok), (g_mu, g_h) = vg(jnp.asarray(mu0), inp["hdot"])
    assert bool(ok)
    assert abs(float(g_mu)) > 1e-3  # the friction coefficient is active
    dh = jnp.asarray(np.random.default_rng(4).normal(size=6))
    for eps, (dmu, dhd), exact in ((1e-5, (1.0, 0.0), float(g_mu)), (1e-3, (0.0, 1.0), float(g_h @ dh))):
        (vp, okp), _ = vg(jnp.asarray(mu0 + eps * dmu), inp["hdot"] + eps * dhd * dh)
        (vm, okm), _ = vg(jnp.asarray(mu0 - eps * dmu), inp["hdot"] - eps * dhd * dh)
        assert bool(okp) and bool(okm)
        fd = (float(vp) - float(vm)) / (2 * eps)
        assert abs(exact - fd) <= 1e-4 * (1 + abs(fd)), (exact, fd)



def test_closed_loop_qp_carry_and_sole_rectangles(setup):
    """The controller's initial state holds the posture and, with the QP controller, a cold
    start of the solver's shapes; the sole rectangles relative to the inscribed-circle centres
    contain those centres and match the sole boxes."""
    from wbc_jax.control import Controller, ControllerConfig, ControllerKind, Observation, default_params
    from wbc_jax.control.controller import sole_rectangles
    from wbc_jax.control import sole_polygons

    robot = setup["robot"]
    state = setup["states"][0]
    obs = Observation(state, jnp.zeros(()), jnp.zeros(2, bool))
    params = default_params(robot, np.asarray(state.joint_positions))
    cs = Controller.create(robot).init(params, obs)
    assert cs.warm is None and int(cs.fsm) == 1 and np.array_equal(cs.q_hold, state.joint_positions)
    np.testing.assert_allclose(cs.com0, controller_quantities(robot, state).com, rtol=0, atol=0)
    for arms, (n, m) in ((False, (50, 98)), (True, (62, 108))):
        cs = Controller.create(robot, ControllerConfig(controller=ControllerKind.QP, arms=arms)).init(params, obs)
        assert np.array_equal(cs.q_hold, state.joint_positions)
        assert cs.warm.x.shape == (n,) and cs.warm.z.shape == (m,) and not np.any(np.asarray(cs.warm.z))
    polys, centres = sole_polygons(robot)
    rect = np.asarray(sole_rectangles(robot, jnp.asarray(centres)))
    for k in range(2):
        v = polys[k]
        np.testing.assert_allclose(rect[k] + centres[k][[0, 0, 1, 1]],
                                   [v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()], atol=1e-12)
        assert rect[k, 0] < 0 < rect[k, 1] and rect[k, 2] < 0 < rect[k, 3]


@pytest.mark.parametrize("module, argv, culprit", [
    ("experiments.qp_float32_accuracy", ["--force-reg", "0"], "--force-reg"),
    ("experiments.qp_float32_accuracy", ["--force-reg", "nan"], "--force-reg"),
    ("experiments.qp_float32_accuracy", ["--internal-force-reg", "-1"], "--internal-force-reg"),
    ("experiments.qp_force_reg", ["--values", "1e-3", "-1e-3"], "--values"),
    ("experiments.qp_force_reg", ["--values", "0"], "--values"),  # w_f = 0: no regularization left
    ("experiments.qp_force_reg", ["--weight", "internal_force_reg", "--values", "0", "inf"], "--values"),
    ("experiments.qp_force_reg", ["--duration", "0.5"], "--duration"),
])
def test_force_weight_studies_refuse_bad_values_before_computing(module, argv, culprit, capsys):
    import importlib

    with pytest.raises(SystemExit) as e:
        importlib.import_module(module).main(argv + ["--out", "/nonexistent/never-written"])
    assert e.value.code == 2 and culprit in capsys.readouterr().err


def test_qp_weight_options_reach_the_controller_parameters():
    """``--qp-weight NAME=VALUE`` of the closed-loop experiments: the named fields change, the
    others keep their defaults, in the parameters' dtype; the analytic controller has none."""
    import argparse

    from experiments import double_support

    e = double_support.setup("iCubGazeboV2_5", duration=1.5, controller="qp")
    args = argparse.Namespace(controller="qp", qp_weight=["internal_force_reg=1e-2", "force_reg=2e-4"])
    e2, w = double_support.apply_qp_weights(e, args)
    defaults = qp_tsid.QPTSIDWeights()
    assert w == dict({f: float(getattr(defaults, f)) for f in w}, internal_force_reg=1e-2, force_reg=2e-4)
    qw = e2["params"].qp_weights
    assert float(qw.internal_force_reg) == 1e-2 and float(qw.posture) == float(defaults.posture)
    assert qw.force_reg.dtype == e["params"].q_des.dtype
    assert e["params"].qp_weights.internal_force_reg == 0  # the input left alone
    assert double_support.apply_qp_weights(e, argparse.Namespace(controller="analytic", qp_weight=[]))[1] is None
    with pytest.raises(ValueError, match="given twice"):
        double_support.qp_weights_from_args(argparse.Namespace(controller="qp", qp_weight=["force_reg=1", "force_reg=2"]))
    with pytest.raises(ValueError, match="not a number"):
        double_support.qp_weights_from_args(argparse.Namespace(controller="qp", qp_weight=["posture=fast"]))
