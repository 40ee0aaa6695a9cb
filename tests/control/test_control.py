"""Tests of wbc_jax.control: momentum reference (eq. 13, 18), force distribution (eq. 15-17),
prioritized TSID (eq. 8-11) and the task FSM (section 4.2).

References: closed forms written out by hand, numpy KKT solves of eq. 16 and a sequential
(lexicographic) KKT solve of the TSID problem written independently of the library's
null-space recursion, MuJoCo C's site poses, the library's forward dynamics and centroidal
momentum (the controller's torques must reproduce its accelerations and the commanded
momentum rate), and finite differences. Every jitted function is compiled once per file.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from tests.conftest import assert_rel, mj_data_at, random_state
from wbc_jax import contacts
from wbc_jax import dynamics
from wbc_jax.control import (S1, S2, S3, S4, S5, ControlError, MomentumGains, active_tasks, centroidal_wrench_map,
                             check_task_set, com_sinusoid, contact_mask, distribute_forces, foot_contact_frames,
                             fsm_step, momentum_rate_reference, prioritized_tsid, wrenches_to_world)
from wbc_jax.control.tsid import (SMALL_SVD, default_rcond, default_rtol, householder_qr, pinv, pinv_and_projector,
                                  pinv_from_svd, thin_svd_by_qr)
from wbc_jax.errors import ShapeError, UnknownNameError

FEET = ("r_sole_contact", "l_sole_contact")  # eq. 14 order: right foot, left foot
SIDES = ("right", "left")
G = np.array([0.0, 0.0, -9.81])
N_TRACES = {}


def _count(name):
    N_TRACES[name] = N_TRACES.get(name, 0) + 1


# ----------------------------------------------------------------------------------------
# jitted building blocks (compiled once per file)
# ----------------------------------------------------------------------------------------
def _dyn(robot, state):
    """Every model quantity the controller needs, for one robot, from one pass of the
    dynamics stages (as ``tests.conftest._evaluate``; the public wrappers are checked against
    these internals in the dynamics tests). The foot frames use the public function."""
    from wbc_jax.dynamics import _stages as S, centroidal as CE, frames as F, rigid_body as RB

    _count("dyn")
    st = S.stages(robot, state)
    ids = [robot.frame_id(f) for f in FEET]
    frames = [foot_contact_frames(robot, state, s) for s in SIDES]
    A_G, com = CE._cmm(robot, st)
    return dict(
        M=RB._mass_matrix(robot, st), h=RB._rne(robot, st),
        Jc=jnp.concatenate([F._frame_jacobian(robot, st, i) for i in ids]),
        Jdn=jnp.concatenate([F._frame_bias_acceleration(robot, st, i) for i in ids]),
        frame_pos=jnp.stack([S.point_kinematics(robot, st, i)[0] for i in ids]),
        points=jnp.stack([p for p, _ in frames]), rots=jnp.stack([R for _, R in frames]),
        com=com, mass=dynamics.total_mass(robot), H=A_G @ state.generalized_velocity(), A_G=A_G,
        Hdot_bias=CE._centroidal_bias(robot, st),
    )


def _fd(robot, state, tau, f):
    return dynamics.forward_dynamics(robot, state, tau, {FEET[0]: f[:6], FEET[1]: f[6:]})


dyn = jax.jit(_dyn)
fd = jax.jit(_fd)


def _controller(q, gains, com_des, qdd_star, active, weights, f0):
    """One control step: eq. 13 -> eq. 16 -> eq. 8-11 with the postural task (eq. 12)."""
    _count("controller")
    nj = q["M"].shape[0] - 6
    z3 = jnp.zeros(3, q["com"].dtype)
    hdot = momentum_rate_reference(q["mass"], q["com"], q["H"], com_des, z3, z3, gains)
    C = centroidal_wrench_map(q["com"], q["points"], q["rots"])
    fg = jnp.concatenate([q["mass"] * jnp.asarray(G), z3])
    dist = distribute_forces(C, hdot, fg, weights, f0, active)
    fw = wrenches_to_world(dist.f, q["points"], q["rots"], q["frame_pos"])
    posture = (jnp.concatenate([jnp.zeros((nj, 6)), jnp.eye(nj)], 1), qdd_star)
    res = prioritized_tsid(q["M"], q["h"], q["Jc"], q["Jdn"], fw, [posture], active, nj)
    return dict(hdot=hdot, C=C, fg=fg, dist=dist, f_star=fw, res=res)


controller = jax.jit(_controller)
controller_batch = jax.jit(jax.vmap(_controller))


def _tsid3(M, h, Jc, Jdn, f_star, J1, r1, J2, r2, J3, r3, active):
    _count("tsid3")
    return prioritized_tsid(M, h, Jc, Jdn, f_star, [(J1, r1), (J2, r2), (J3, r3)], active, M.shape[0] - 6)


tsid3 = jax.jit(_tsid3)


def _dist(C, hdot, fg, w, f0, active, E, e, eq_active):
    _count("dist")
    return distribute_forces(C, hdot, fg, w, f0, active, equality=(E, e, eq_active))


dist_eq = jax.jit(_dist)
tsid1 = jax.jit(prioritized_tsid, static_argnums=(7,))
dist_plain = jax.jit(distribute_forces)
fsm_batch = jax.jit(jax.vmap(fsm_step))


@pytest.fixture(scope="module")
def icub_states(icub):
    rng = np.random.default_rng(7)
    out = []
    for _ in range(4):
        s = random_state(icub, rng)
        out.append((s, {k: np.asarray(v) for k, v in dyn(icub, s).items()}))
    return out


def default_inputs(q, rng, active=(True, True)):
    gains = MomentumGains.create(rng.uniform(10, 50, 3), rng.uniform(1, 10, 6))
    w = np.tile([1.0, 1.0, 1.0, 10.0, 10.0, 10.0], 2)
    return dict(gains=gains, com_des=q["com"] + 0.02 * rng.normal(size=3), qdd_star=rng.normal(size=32),
                active=np.array(active), weights=w, f0=np.zeros(12))


# ----------------------------------------------------------------------------------------
# independent numpy references
# ----------------------------------------------------------------------------------------
def np_kkt_distribution(C, b, w, f0, active, E=None, e=None):
    """min (f - f0)^T W (f - f0) over the active entries s.t. C f = b, E f = e (KKT, numpy)."""
    act = np.repeat(active, 6)
    A, rhs = C[:, act], b
    if E is not None:
        A, rhs = np.vstack([A, E[:, act]]), np.concatenate([b, e])
    W = np.diag(w[act])
    n, r = act.sum(), A.shape[0]
    K = np.block([[W, A.T], [A, np.zeros((r, r))]])
    sol = np.linalg.solve(K, np.concatenate([W @ f0[act], rhs]))
    f = np.zeros(len(w))
    f[act] = sol[:n]
    return f


def np_lexicographic(levels, hard):
    """Sequential KKT: min ||A_i x - b_i|| for each level in order, keeping every higher
    level's optimal values (and the hard equalities) as constraints; then the min-norm x."""
    Gm, g = hard
    x = None
    for A, b in levels:
        n, r = A.shape[1], Gm.shape[0]
        K = np.block([[A.T @ A, Gm.T], [Gm, np.zeros((r, r))]])
        x = np.linalg.lstsq(K, np.concatenate([A.T @ b, g]), rcond=None)[0][:n]
        Gm, g = np.vstack([Gm, A]), np.concatenate([g, A @ x])
    n, r = Gm.shape[1], Gm.shape[0]
    K = np.block([[np.eye(n), Gm.T], [Gm, np.zeros((r, r))]])
    return np.linalg.lstsq(K, np.concatenate([np.zeros(n), g]), rcond=None)[0][:n]


def np_tsid(q, f_star, tasks, active):
    """The TSID problem with only the active contacts' wrenches as variables."""
    M, h, Jc, Jdn = q["M"], q["h"], q["Jc"], q["Jdn"]
    nv = M.shape[0]
    act = np.repeat(active, 6)
    Ja, Jda = Jc[act], Jdn[act]
    k = Ja.shape[0]
    hard = (np.vstack([np.hstack([M[:6], -Ja[:, :6].T]), np.hstack([Ja, np.zeros((k, k))])]),
            np.concatenate([-h[:6], -Jda]))
    levels = [(np.hstack([np.zeros((k, nv)), np.eye(k)]), f_star[act])]
    levels += [(np.hstack([J, np.zeros((J.shape[0], k))]), r) for J, r in tasks]
    x = np_lexicographic(levels, hard)
    f = np.zeros(Jc.shape[0])
    f[act] = x[nv:]
    return x[:nv], f


# ----------------------------------------------------------------------------------------
# eq. 13 and eq. 18
# ----------------------------------------------------------------------------------------
def test_momentum_rate_reference_closed_form():
    m = 32.5
    x, xd = np.array([0.1, -0.2, 0.5]), np.array([0.12, -0.25, 0.45])
    vd, ad = np.array([0.3, -0.1, 0.2]), np.array([-1.0, 2.0, 0.5])
    H = np.array([5.0, -3.0, 2.0, 0.4, -0.7, 0.9])
    kp, kd = np.array([40.0, 50.0, 60.0]), np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    out = momentum_rate_reference(m, x, H, xd, vd, ad, MomentumGains.create(kp, kd))
    expected = [m * ad[i] - kd[i] * (H[i] - m * vd[i]) - kp[i] * (x[i] - xd[i]) for i in range(3)]
    expected += [-kd[3 + i] * H[3 + i] for i in range(3)]
    assert_rel(out, np.array(expected), 1e-14)
    # perfect tracking with zero angular momentum: Hdot* = Hdot^d = [m xddot^d; 0]
    out = momentum_rate_reference(m, xd, np.concatenate([m * vd, np.zeros(3)]), xd, vd, ad,
                                  MomentumGains.create(kp, kd))
    assert_rel(out, np.concatenate([m * ad, np.zeros(3)]), 1e-14)
    # scalar gains are isotropic
    g = MomentumGains.create(7.0, 3.0)
    np.testing.assert_array_equal(g.kp_com, np.full(3, 7.0))
    np.testing.assert_array_equal(g.kd_momentum, np.full(6, 3.0))


def test_com_sinusoid_eq18():
    x0, A, f = np.array([0.01, -0.02, 0.53]), 0.02, 0.15
    for t in (0.0, 0.7, 2.3):
        x, v, a = com_sinusoid(t, x0, A, f, 1)
        w = 2 * np.pi * f
        assert_rel(x, x0 + np.array([0, A * np.sin(w * t), 0]), 1e-15)
        assert_rel(v, np.array([0, A * w * np.cos(w * t), 0]), 1e-14)
        assert_rel(a, np.array([0, -A * w * w * np.sin(w * t), 0]), 1e-14)
        # derivatives by forward-mode differentiation of the position
        _, dx = jax.jvp(lambda s: com_sinusoid(s, x0, A, f, 1)[0], (t,), (1.0,))
        _, dv = jax.jvp(lambda s: com_sinusoid(s, x0, A, f, 1)[1], (t,), (1.0,))
        assert_rel(dx, v, 1e-13)
        assert_rel(dv, a, 1e-13)
    n = np.array([0.0, 3.0, 4.0])
    x, _, _ = com_sinusoid(0.5, x0, A, f, n)
    assert_rel(x, x0 + n / 5 * A * np.sin(2 * np.pi * f * 0.5), 1e-15)
    x, v, a = com_sinusoid(0.5, x0, A, f, np.zeros(3))
    assert np.all(np.isfinite(np.stack([x, v, a]))) and np.allclose(x, x0)
    with pytest.raises(ShapeError, match="axis"):
        com_sinusoid(0.0, x0, A, f, 3)


def test_gains_validation():
    with pytest.raises(ShapeError, match="kp_com.*\\(2,\\)"):
        MomentumGains.create(np.ones(2), 1.0)
    with pytest.raises(ShapeError, match="kd_momentum"):
        MomentumGains.create(1.0, np.ones(3))
    with pytest.raises(ShapeError, match="batch axes"):
        MomentumGains.create(np.ones((2, 3)), np.ones((3, 6)))
    with pytest.raises(ControlError, match="kp_com"):
        MomentumGains.create(-1.0, 1.0)
    with pytest.raises(ControlError, match="kd_momentum"):
        MomentumGains.create(1.0, np.nan)
    g = MomentumGains.create(np.ones((4, 3)), 2.0)  # a batch; scalars broadcast to it
    assert g.kp_com.shape == (4, 3) and g.kd_momentum.shape == (4, 6)
    with pytest.raises(ShapeError, match="unbatched"):
        momentum_rate_reference(1.0, np.zeros(3), np.zeros(6), np.zeros(3), np.zeros(3), np.zeros(3), g)
    with pytest.raises(ShapeError, match="momentum"):
        momentum_rate_reference(1.0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3),
                                MomentumGains.create(1.0, 1.0))
    # gains are a pytree of traced arrays: jit does not retrace for new values
    f = jax.jit(lambda g: momentum_rate_reference(2.0, jnp.ones(3), jnp.ones(6), jnp.zeros(3), jnp.zeros(3),
                                                   jnp.zeros(3), g))
    assert_rel(f(MomentumGains.create(1.0, 0.0)), np.array([-1.0, -1, -1, 0, 0, 0]), 1e-15)
    assert_rel(f(MomentumGains.create(0.0, 1.0)), -np.ones(6), 1e-15)
    assert f._cache_size() == 1


# ----------------------------------------------------------------------------------------
# eq. 15-17
# ----------------------------------------------------------------------------------------
def _random_contacts(rng, m):
    points = rng.normal(size=(m, 3))
    rots = np.stack([np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(m)])
    rots *= np.sign(np.linalg.det(rots))[:, None, None]
    return rng.normal(size=3), points, rots


def test_centroidal_wrench_map_is_the_total_wrench_about_the_com():
    rng = np.random.default_rng(0)
    com, points, rots = _random_contacts(rng, 3)
    C = np.asarray(centroidal_wrench_map(com, points, rots))
    f = rng.normal(size=18)
    force, torque = np.zeros(3), np.zeros(3)
    for k in range(3):
        fw, mw = rots[k] @ f[6 * k:6 * k + 3], rots[k] @ f[6 * k + 3:6 * k + 6]
        force += fw
        torque += mw + np.cross(points[k] - com, fw)
    assert_rel(C @ f, np.concatenate([force, torque]), 1e-14)
    # wrenches_to_world then shifting to the com gives the same total wrench
    ref = rng.normal(size=(3, 3))
    W = np.asarray(wrenches_to_world(f, points, rots, ref)).reshape(3, 6)
    total = sum(np.concatenate([w[:3], w[3:] + np.cross(ref[k] - com, w[:3])]) for k, w in enumerate(W))
    assert_rel(total, C @ f, 1e-14)
    with pytest.raises(ShapeError, match="rotations"):
        centroidal_wrench_map(com, points, rots[:2])


@pytest.mark.parametrize("active, eq_active", [
    ((True, True, True, True), (False,) * 6),
    ((True, True, True, True), (True,) * 6),
    ((True, False, True, True), (False,) * 6),
    ((False, True, True, True), (True, True, True, False, False, False)),
])
def test_distribution_equals_kkt_solution(active, eq_active):
    rng = np.random.default_rng(abs(hash((active, eq_active))) % 2**32)
    m = 4
    com, points, rots = _random_contacts(rng, m)
    C = np.asarray(centroidal_wrench_map(com, points, rots))
    fg = np.concatenate([30.0 * G, np.zeros(3)])
    hdot = rng.normal(size=6) * 10
    w = rng.uniform(0.5, 5.0, 6 * m)
    f0 = rng.normal(size=6 * m)
    active, eq_active = np.array(active), np.array(eq_active)
    # regulated wrench on contact 1 (an arm): w_1 = w_d on the active rows
    E = np.hstack([np.zeros((6, 6)), np.eye(6), np.zeros((6, 12))])
    e = rng.normal(size=6) * 5
    res = dist_eq(C, hdot, fg, w, f0, active, E, e, eq_active)
    assert bool(res.ok)
    f = np.asarray(res.f)
    assert_rel(C @ f + fg, hdot, 1e-12)
    assert np.all(f[~np.repeat(active, 6)] == 0.0)
    if eq_active.any():
        assert_rel(f[6:12][eq_active], e[eq_active], 1e-12)
    ref = np_kkt_distribution(C, hdot - fg, w, f0, active, E[eq_active], e[eq_active])
    assert_rel(f, ref, 1e-10)
    assert float(res.residual) < 1e-10
    if not eq_active.any():  # eq. 17 written out
        act = np.repeat(active, 6)
        Ca, Wi = C[:, act], np.diag(1 / w[act])
        Cp = Wi @ Ca.T @ np.linalg.inv(Ca @ Wi @ Ca.T)
        assert_rel(f[act], Cp @ (hdot - fg) + (np.eye(act.sum()) - Cp @ Ca) @ f0[act], 1e-10)


def test_distribution_singular_cases_are_flagged_and_finite():
    n_compiled = dist_eq._cache_size()
    rng = np.random.default_rng(3)
    com, points, rots = _random_contacts(rng, 2)
    C = np.asarray(centroidal_wrench_map(com, points, rots))
    fg, hdot, w, f0 = np.concatenate([30 * G, np.zeros(3)]), rng.normal(size=6), np.ones(12), np.zeros(12)
    both = np.array([True, True])
    assert bool(dist_plain(C, hdot, fg, w, f0, both).ok)
    cases = {
        "no active contact": (C, hdot, w, both * False),
        "rank-deficient C": (np.vstack([C[:3], np.zeros((3, 12))]), hdot, w, both),
        "non-finite hdot": (C, np.where(np.arange(6) == 2, np.nan, hdot), w, both),
        "non-finite C": (np.where(np.eye(6, 12) > 0, np.inf, C), hdot, w, both),
        "zero weight": (C, hdot, np.where(np.arange(12) == 4, 0.0, w), both),
    }
    for name, (Cx, hx, wx, ax) in cases.items():
        res = dist_plain(Cx, hx, fg, wx, f0, ax)
        assert not bool(res.ok), name
        assert np.all(np.isfinite(res.f)) and np.isfinite(res.residual), name
        assert np.all(np.asarray(res.f)[~np.repeat(ax, 6)] == 0), name
    # no active contact: f = 0 and the residual is the whole momentum rate mismatch
    res = dist_plain(C, hdot, fg, w, f0, both * False)
    assert np.all(np.asarray(res.f) == 0)
    assert_rel(res.residual, np.linalg.norm(hdot - fg), 1e-12)
    # contradictory equality: contact 0 alone must give the momentum rate AND a fixed wrench
    E, e = np.hstack([np.eye(6), np.zeros((6, 6))]), np.ones(6)
    res = dist_eq(C, hdot, fg, w, f0, np.array([True, False]), E, e, np.ones(6, bool))
    assert not bool(res.ok) and float(res.residual) > 1.0 and np.all(np.isfinite(res.f))
    assert dist_eq._cache_size() <= n_compiled + 1  # one compilation for this contact count
    # rank-deficient fallback is the least-squares solution: the feasible rows are met
    res = dist_plain(np.vstack([C[:3], np.zeros((3, 12))]), hdot, fg, w, f0, both)
    assert_rel(C[:3] @ np.asarray(res.f), (hdot - fg)[:3], 1e-12)
    with pytest.raises(ShapeError, match="weights"):
        distribute_forces(C, hdot, fg, w[:6], f0, both)
    with pytest.raises(ShapeError, match="active"):
        distribute_forces(C, hdot, fg, w, f0, np.ones(3, bool))


def test_distribution_gradients():
    rng = np.random.default_rng(4)
    com, points, rots = _random_contacts(rng, 2)
    fg, w, f0 = np.concatenate([30 * G, np.zeros(3)]), rng.uniform(1, 2, 12), rng.normal(size=12)
    both = np.array([True, True])

    def f(hdot, c):
        return distribute_forces(centroidal_wrench_map(c, points, rots), hdot, fg, w, f0, both).f

    check_grads(jax.jit(f), (rng.normal(size=6), com), order=1, modes=("fwd", "rev"))
    # no active contact: finite gradients of the fallback and of the residual
    g = jax.grad(lambda hd: distribute_forces(centroidal_wrench_map(com, points, rots), hd, fg, w, f0, ~both).residual)
    assert np.all(np.isfinite(g(np.concatenate([-30 * G, np.zeros(3)]))))


def test_icub_feet_wrenches_have_cop_at_the_inscribed_circle_centre(icub, icub_states):
    """Closed form of eq. 16 with f0 = 0 and the same block weights diag(a I, b I) on both
    feet: if the demanded wrench has zero moment about the midpoint p of the two centres,
    i.e. ``Hdot*_ang = (p - x_com) x (Hdot*_lin - m g)``, the multiplier's torque part
    vanishes and each foot gets ``[R_k^T (Hdot*_lin - m g) / 2; 0]``: zero torque at the
    centre of its inscribed circle, so its CoP is that centre (and the normal torque is zero)."""
    sole = {s: contacts.sole_surface(icub, s) for s in SIDES}
    for s, q in icub_states:
        d = mj_data_at(icub, s)
        for k, (side, site) in enumerate(zip(SIDES, FEET)):  # the centre from MuJoCo's site pose
            sid = icub.mj_model.site(site).id
            R, p = d.site_xmat[sid].reshape(3, 3), d.site_xpos[sid]
            c, _ = contacts.chebyshev_centre(sole[side].vertices)
            assert_rel(q["points"][k], p + R[:, :2] @ np.asarray(c), 1e-12)
            assert_rel(q["rots"][k], R, 1e-12)
        normals = q["rots"][:, :, 2]
        b_lin = 300.0 * normals.sum(0) / np.linalg.norm(normals.sum(0))  # pushes on both soles
        mg = q["mass"] * G
        mid = q["points"].mean(0)
        hdot = np.concatenate([b_lin + mg, np.cross(mid - q["com"], b_lin)])
        C = np.asarray(centroidal_wrench_map(q["com"], q["points"], q["rots"]))
        w = np.tile([2.0, 2.0, 2.0, 7.0, 7.0, 7.0], 2)
        res = dist_plain(C, hdot, np.concatenate([mg, np.zeros(3)]), w, np.zeros(12), np.array([True, True]))
        assert bool(res.ok)
        f = np.asarray(res.f).reshape(2, 6)
        for k, side in enumerate(SIDES):
            assert np.max(np.abs(f[k, 3:])) < 1e-9 * np.linalg.norm(b_lin)
            assert_rel(f[k, :3], q["rots"][k].T @ b_lin / 2, 1e-11)
            surface = sole[side].at(q["rots"][k], q["frame_pos"][k])
            Ww = np.concatenate([q["rots"][k] @ f[k, :3], q["rots"][k] @ f[k, 3:]])
            cop, valid = contacts.cop_world(surface, Ww, reference_point_W=q["points"][k])
            assert bool(valid)
            assert_rel(cop, q["points"][k], 1e-10)


# ----------------------------------------------------------------------------------------
# eq. 8-11
# ----------------------------------------------------------------------------------------
def test_tsid_matches_lexicographic_kkt_and_forward_dynamics(icub, icub_states):
    rng = np.random.default_rng(11)
    for i, (s, q) in enumerate(icub_states):
        active = (True, True) if i < 2 else ((True, False) if i == 2 else (False, True))
        inp = default_inputs(q, rng, active)
        out = controller(q, **inp)
        res, dist = out["res"], out["dist"]
        assert bool(res.ok) and bool(dist.ok)
        tau, nudot, f = (np.asarray(x) for x in (res.tau, res.nudot, res.f))
        f_star = np.asarray(out["f_star"])
        act = np.repeat(inp["active"], 6)
        M, h, Jc, Jdn = q["M"], q["h"], q["Jc"], q["Jdn"]
        # hard constraints (eq. 8b base rows, eq. 8c) to 1e-8, relative to the size of the terms
        base = (M @ nudot + h - Jc.T @ f)[:6]
        scale = max(np.abs(M @ nudot).max(), np.abs(h).max(), np.abs(Jc.T @ f).max())
        assert np.abs(base).max() <= 1e-8 * scale
        assert np.abs((Jc @ nudot + Jdn)[act]).max() <= 1e-8 * max(1.0, np.abs(Jdn).max())
        assert np.all(f[~act] == 0)
        # the force task is met exactly: f = f* on the active contacts
        assert_rel(f[act], f_star[act], 1e-10)
        # an independent lexicographic solve of the same problem
        nj = icub.n_joints
        posture = (np.hstack([np.zeros((nj, 6)), np.eye(nj)]), inp["qdd_star"])
        nudot_ref, f_ref = np_tsid(q, f_star, [posture], inp["active"])
        assert_rel(nudot, nudot_ref, 1e-6)
        assert_rel(f, f_ref, 1e-6)
        # torques: the joint rows of eq. 8b, and they reproduce nudot through forward dynamics
        assert_rel(tau, (M @ nudot + h - Jc.T @ f)[6:], 1e-12)
        assert_rel(fd(icub, s, tau, f), nudot, 1e-8)
        # the commanded momentum rate is realized: A_G nudot + Adot_G nu = C f* + f_g = Hdot*
        assert_rel(q["A_G"] @ nudot + q["Hdot_bias"], out["hdot"], 1e-8)
    assert N_TRACES["controller"] == 1


def test_tsid_four_levels_against_kkt(icub, icub_states):
    """Force task, a CoM task, a random 4-row task, then the postural task.

    The CoM task has no freedom left below the force task (the CoM acceleration is fixed by
    the contact forces, eq. 15): its projected matrix is pure rounding noise and must be
    discarded, not inverted; the random task is then met exactly and the posture in the
    least-squares sense."""
    rng = np.random.default_rng(12)
    nj = icub.n_joints
    for s, q in icub_states[:2]:
        active = np.array([True, True])
        J_com, r_com = q["A_G"][:3] / q["mass"], rng.normal(size=3)
        J_rnd, r_rnd = rng.normal(size=(4, 38)), rng.normal(size=4)
        J_post, r_post = np.hstack([np.zeros((nj, 6)), np.eye(nj)]), rng.normal(size=nj)
        f_star = rng.normal(size=12) * 30
        res = tsid3(q["M"], q["h"], q["Jc"], q["Jdn"], f_star, J_com, r_com, J_rnd, r_rnd, J_post, r_post, active)
        assert bool(res.ok)
        tasks = [(J_com, r_com), (J_rnd, r_rnd), (J_post, r_post)]
        nudot_ref, f_ref = np_tsid(q, f_star, tasks, active)
        assert_rel(res.nudot, nudot_ref, 1e-6)
        assert_rel(res.f, f_ref, 1e-6)
        nudot, f = np.asarray(res.nudot), np.asarray(res.f)
        assert_rel(f, f_star, 1e-10)
        assert_rel(J_rnd @ nudot, r_rnd, 1e-8)
        # the CoM acceleration is the one the forces give: m cddot = sum f + m g
        assert_rel(q["A_G"][:3] @ nudot + q["Hdot_bias"][:3], f[:3] + f[6:9] + q["mass"] * G, 1e-8)
        assert_rel(fd(icub, s, res.tau, res.f), res.nudot, 1e-8)
    assert N_TRACES["tsid3"] == 1


def _synthetic(rng, nj=8, m=2):
    nv = 6 + nj
    L = rng.normal(size=(nv, nv))
    return dict(M=L @ L.T + nv * np.eye(nv), h=rng.normal(size=nv) * 10, Jc=rng.normal(size=(6 * m, nv)),
                Jdn=rng.normal(size=6 * m)), rng.normal(size=6 * m) * 10, (rng.normal(size=(3, nv)), rng.normal(size=3))


def test_tsid_force_task_in_least_squares_and_gradients():
    """Too few joints for the requested wrenches (8 joints, two 6D contacts): the force task
    is a genuine least-squares level; compare with the KKT reference and check the
    derivatives (through the pseudo-inverses' Golub-Pereyra JVP) by finite differences."""
    rng = np.random.default_rng(21)
    q, f_star, task = _synthetic(rng)
    active = np.array([True, True])
    res = tsid1(q["M"], q["h"], q["Jc"], q["Jdn"], f_star, [task], active, 8)
    assert bool(res.ok)
    nudot_ref, f_ref = np_tsid(q, f_star, [task], active)
    assert_rel(res.nudot, nudot_ref, 1e-8)
    assert_rel(res.f, f_ref, 1e-8)
    assert np.linalg.norm(np.asarray(res.f) - f_star) > 1e-3 * np.linalg.norm(f_star)  # not achievable
    assert np.abs(q["Jc"] @ np.asarray(res.nudot) + q["Jdn"]).max() < 1e-10

    def tau(M, Jc, f_star, rhs):
        return tsid1(M, q["h"], Jc, q["Jdn"], f_star, [(task[0], rhs)], active, 8).tau

    check_grads(tau, (q["M"], q["Jc"], f_star, task[1]), order=1, modes=("fwd", "rev"), atol=1e-5, rtol=1e-5)
    # degenerate levels (an inactive contact: zero rows, zero singular values) keep gradients finite
    for act in (np.array([True, False]), np.array([False, False])):
        g = jax.grad(lambda M, fs: jnp.sum(tsid1(M, q["h"], q["Jc"], q["Jdn"], fs, [task], act, 8).tau ** 2),
                     argnums=(0, 1))(q["M"], f_star)
        assert all(np.all(np.isfinite(x)) for x in g)


pinv_jit = jax.jit(pinv)


@jax.jit
def pinv_by_qr(a, cutoff):
    """The pseudo-inverse the GPU computes for a matrix with a side above SMALL_SVD."""
    return pinv_from_svd(*thin_svd_by_qr(a), cutoff)


@pytest.mark.parametrize("shape, rank", [((18, 50), 18), ((50, 18), 18), ((32, 62), 20), ((62, 40), 25),
                                         ((6, 12), 6)])
@pytest.mark.parametrize("fn", [pinv_jit, pinv_by_qr], ids=["pinv", "by_qr"])
def test_pseudo_inverses_against_numpy(shape, rank, fn):
    """The controller's pseudo-inverse (LAPACK SVD on the CPU) and the Householder-QR-then-SVD
    one of the GPU equal numpy's to rounding, rank-deficient matrices included, in float64
    and in float32 with the default cut-off; a cut-off between singular values discards
    exactly those below it."""
    rng = np.random.default_rng(sum(shape) + rank)
    a = rng.normal(size=(shape[0], rank)) @ rng.normal(size=(rank, shape[1]))
    s = np.linalg.svd(a, compute_uv=False)
    assert np.sum(s > 1e-8 * s[0]) == rank
    assert_rel(fn(a, 1e-8 * s[0]), np.linalg.pinv(a, rcond=1e-8), 1e-10)
    p32 = fn(jnp.asarray(a, jnp.float32), jnp.float32(default_rcond(jnp.float32) * s[0]))
    assert p32.dtype == jnp.float32
    assert_rel(p32, np.linalg.pinv(a, rcond=1e-8), 2e-4 * s[0] / s[rank - 1])
    cut = 0.5 * (s[rank // 2] + s[rank // 2 + 1])
    U, S, Vt = np.linalg.svd(a, full_matrices=False)
    keep = S > cut
    assert_rel(fn(a, cut), (Vt[keep].T / S[keep]) @ U[:, keep].T, 1e-10)


def test_householder_qr():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(50, 18))
    x[:, 4] = 0.0  # a zero column: no reflection, R keeps a zero diagonal entry
    x[:, 7] = x[:, 2] - 3.0 * x[:, 5]  # rank deficient
    Q, R = jax.jit(householder_qr)(x)
    assert Q.shape == (50, 18) and R.shape == (18, 18)
    assert_rel(Q @ R, x, 1e-13)
    assert_rel(Q.T @ Q, np.eye(18), 1e-14)
    assert np.all(np.tril(np.asarray(R), -1) == 0)
    # full column rank: the thin QR is unique up to column signs, so it matches numpy's
    y = rng.normal(size=(62, 32))
    Qy, Ry = jax.jit(householder_qr)(y)
    Qn, Rn = np.linalg.qr(y)
    sign = np.sign(np.diag(Ry)) * np.sign(np.diag(Rn))
    assert_rel(Qy, Qn * sign, 1e-12)
    assert_rel(Ry, Rn * sign[:, None], 1e-12)
    with pytest.raises(ShapeError, match="at least as many rows"):
        householder_qr(x.T)
    # unrolled loops: the same reflections
    for unroll in (True, 4):
        Qu, Ru = jax.jit(lambda a, u=unroll: householder_qr(a, unroll=u))(x)
        assert_rel(Qu, Q, 1e-13)
        assert_rel(Ru, R, 1e-13)


def _scan_unrolls(jaxpr, found):
    """The ``unroll`` of every ``scan`` in ``jaxpr`` and its sub-jaxprs (both platform branches)."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "scan":
            found.append(eqn.params["unroll"])
        for v in eqn.params.values():
            for sub in v if isinstance(v, (list, tuple)) else [v]:
                sub = getattr(sub, "jaxpr", sub)
                if hasattr(sub, "eqns"):
                    _scan_unrolls(sub, found)
    return found


def test_householder_unroll_setting_reaches_every_new_trace(monkeypatch):
    """``HOUSEHOLDER_UNROLL`` is read each time ``pinv`` is traced, also after an earlier trace of
    the same shapes with another value (the GPU branch's QR loops: 18 reflections here)."""
    from wbc_jax.control import tsid

    a = jnp.asarray(np.random.default_rng(0).normal(size=(18, 50)))
    seen = []
    for unroll, expect in ((1, 1), (True, 18), (4, 4), (0, 18), (1, 1)):
        monkeypatch.setattr(tsid, "HOUSEHOLDER_UNROLL", unroll)
        found = _scan_unrolls(jax.make_jaxpr(lambda x: pinv(x, 1e-9))(a).jaxpr, [])
        assert found and set(found) == {expect}, (unroll, found)
        seen.append(expect)
    assert seen == [1, 18, 4, 18, 1]


def test_null_space_projector_is_a_projector_to_rounding_level_in_float32():
    """The TSID recursion's projectors ``a^+ a`` come from the SVD's kept right singular vectors
    (:func:`pinv_and_projector`). In float32, for matrices as ill-conditioned as the iCub's
    contact constraints (condition number about 800) and beyond, ``I - a^+ a`` annihilates the
    rows of ``a`` and is idempotent to a few eps whatever the conditioning (the product
    ``a^+ a`` grows a cond x eps error, which the next level inverts); the pseudo-inverse is
    :func:`pinv`'s; the derivative matches finite differences."""
    rng = np.random.default_rng(5)
    eps = float(np.finfo(np.float32).eps)
    f, g = jax.jit(pinv_and_projector), jax.jit(pinv)
    for cond, rank in ((1e2, 18), (1e3, 18), (1e4, 18), (1e3, 12)):
        u, _ = np.linalg.qr(rng.normal(size=(18, 18)))
        v, _ = np.linalg.qr(rng.normal(size=(50, 18)))
        s = np.geomspace(30.0, 30.0 / cond, 18)
        s[rank:] = 0.0
        a32 = jnp.asarray((u * s) @ v.T, jnp.float32)
        a = np.asarray(a32, np.float64)
        cut = jnp.float32(default_rcond(jnp.float32) * np.linalg.norm(a))
        p, proj = f(a32, cut)
        assert p.dtype == proj.dtype == jnp.float32
        P = np.asarray(proj, np.float64)
        null = np.eye(50) - P
        assert np.abs(null @ null - null).max() < 8 * eps, cond
        assert np.abs(a @ null).max() < 8 * eps * s[0], cond
        ref = np.linalg.pinv(a, rcond=float(cut) / s[0]) @ a  # float64 projector of the same matrix
        assert np.abs(P - ref).max() < 2 * cond * eps, cond
        np.testing.assert_array_equal(np.asarray(p), np.asarray(g(a32, cut)))
    a = rng.normal(size=(8, 20))
    check_grads(lambda x: pinv_and_projector(x, 1e-9), (a,), order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6)


@pytest.mark.slow
def test_float32_tsid_meets_its_hard_constraints_at_icub_states(icub, icub_states):
    """The float32 controller (what the GPU sweeps run) passes its own residual test at the
    iCub states and agrees with the float64 solution to float32 accuracy."""
    rng = np.random.default_rng(12)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    for i, (s, q) in enumerate(icub_states):
        active = (True, True) if i < 2 else ((True, False) if i == 2 else (False, True))
        inp = default_inputs(q, rng, active)
        out = controller(q, **inp)
        nj = icub.n_joints
        Jq = np.hstack([np.zeros((nj, 6)), np.eye(nj)])
        args = [q["M"], q["h"], q["Jc"], q["Jdn"], out["f_star"]]
        r64 = prioritized_tsid(*args, [(Jq, inp["qdd_star"])], inp["active"], nj)
        r32 = prioritized_tsid(*map(f32, args), [(f32(Jq), f32(inp["qdd_star"]))], inp["active"], nj)
        assert bool(r64.ok) and bool(r32.ok), i
        assert r32.tau.dtype == jnp.float32
        tol = default_rtol(jnp.float32)
        for a, b in ((r32.tau, r64.tau), (r32.nudot, r64.nudot), (r32.f, r64.f)):
            b = np.asarray(b)
            assert np.abs(np.asarray(a, np.float64) - b).max() <= tol * (1.0 + np.abs(b).max()), i


def _decompositions(jaxpr, platform, found):
    """(primitive name, operand shape) of every matrix decomposition that ``jaxpr`` runs on
    ``platform``, sub-jaxprs (loops, custom derivatives) included; of a
    ``lax.platform_dependent`` choice only the branch that ``platform`` takes."""
    for eqn in jaxpr.eqns:
        if eqn.primitive.name in ("svd", "eigh", "qr", "geqrf", "householder_product", "lu"):
            found.append((eqn.primitive.name, tuple(eqn.invars[0].aval.shape)))
        params = dict(eqn.params)
        if params.get("branches_platforms"):
            pairs = zip(params.pop("branches"), params["branches_platforms"])
            params["branches"] = next(b for b, ps in pairs if ps is None or platform in ps)
        for v in params.values():
            for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    _decompositions(inner, platform, found)
    return found


@pytest.mark.parametrize("n_contacts", [2, 4])
def test_batched_tsid_decomposes_only_gpu_batchable_matrices_on_the_gpu(icub, icub_states, n_contacts):
    """A vmapped TSID step of the iCub (two feet: x has 38 + 12 entries; four contacts: 62)
    holds, on the GPU, only SVDs of at most SMALL_SVD x SMALL_SVD (the sizes cuSOLVER
    decomposes in batch) and no other decomposition; on the CPU the SVDs of the full
    matrices (LAPACK). Both paths equal numpy's pseudo-inverse (test above)."""
    _, q = icub_states[0]
    nj, k = icub.n_joints, 6 * n_contacts
    rng = np.random.default_rng(n_contacts)
    Jc = np.vstack([q["Jc"]] + [rng.normal(size=(6, 38))] * (n_contacts - 2))
    args = (q["M"], q["h"], Jc, rng.normal(size=k), rng.normal(size=k) * 30,
            [(np.hstack([np.zeros((nj, 6)), np.eye(nj)]), rng.normal(size=nj))], np.ones(n_contacts, bool))
    batched = jax.tree.map(lambda a: jnp.stack([a, a]), args)
    jaxpr = jax.make_jaxpr(jax.vmap(lambda *a: prioritized_tsid(*a, nj)))(*batched).jaxpr
    nx, n0 = 38 + k, 6 + k
    levels = [(n0, nx), (k, nx), (nj, nx)]  # hard constraints, force task, posture
    gpu, cpu = _decompositions(jaxpr, "cuda", []), _decompositions(jaxpr, "cpu", [])
    assert [shape for name, shape in gpu if name == "svd"] == [(2, min(r, c), min(r, c)) for r, c in levels], gpu
    assert {name for name, _ in gpu} == {"svd"} and all(max(shape[1:]) <= SMALL_SVD for _, shape in gpu)
    assert cpu == [("svd", (2,) + lv) for lv in levels], cpu


def test_batched_control_equals_single_calls(icub_states):
    """vmap over robots with different states, gains, references and active contacts."""
    rng = np.random.default_rng(5)
    qs = [q for _, q in icub_states]
    actives = [(True, True), (True, False), (False, True), (True, True)]
    inps = [default_inputs(q, rng, a) for q, a in zip(qs, actives)]
    stack = lambda *xs: jax.tree.map(lambda *a: jnp.stack(a), *xs)  # noqa: E731
    batch = controller_batch(stack(*qs), **stack(*inps))
    assert batch["res"].tau.shape == (4, 32)
    for i, (q, inp) in enumerate(zip(qs, inps)):
        single = controller(q, **inp)
        for key in ("tau", "nudot", "f"):
            assert_rel(getattr(batch["res"], key)[i], getattr(single["res"], key), 1e-9)
        assert_rel(batch["dist"].f[i], single["dist"].f, 1e-10)
        assert bool(batch["res"].ok[i]) and bool(single["res"].ok)
    assert len(np.unique(np.asarray(stack(*inps)["gains"].kp_com), axis=0)) == 4  # different gains


def test_tsid_bad_input_gives_flag_and_finite_fallback(icub, icub_states):
    _, q = icub_states[0]
    rng = np.random.default_rng(6)
    inp = default_inputs(q, rng)
    good = controller(q, **inp)
    assert bool(good["res"].ok)
    bad_h = dict(q, h=np.where(np.arange(38) == 10, np.nan, q["h"]))
    bad_M = dict(q, M=np.where(np.eye(38) > 0, np.inf, q["M"]))
    for name, qb, ib in [("nan h", bad_h, inp), ("inf M", bad_M, inp),
                         ("nan posture", q, dict(inp, qdd_star=np.full(32, np.nan)))]:
        res = controller(qb, **ib)["res"]
        assert not bool(res.ok), name
        for x in (res.tau, res.nudot, res.f):
            assert np.all(np.isfinite(x)), name
        assert np.all(np.asarray(res.nudot) == 0) and np.all(np.asarray(res.f) == 0), name
        # fallback: tau = h_j (gravity and velocity terms of the joints), non-finite entries -> 0
        hj = np.asarray(qb["h"])[6:]
        np.testing.assert_array_equal(res.tau, np.where(np.isfinite(hj), hj, 0.0))
    # a hard constraint that cannot be met: the same contact twice with contradictory Jdot nu
    M, h, Jc, Jdn = q["M"], q["h"], q["Jc"], q["Jdn"]
    Jc2, Jdn2 = np.vstack([Jc[:6], Jc[:6]]), np.concatenate([Jdn[:6], Jdn[:6] + 1.0])
    post = [(np.hstack([np.zeros((32, 6)), np.eye(32)]), np.zeros(32))]
    res = tsid1(M, h, Jc2, Jdn2, np.zeros(12), post, np.array([True, True]), 32)
    assert not bool(res.ok) and np.all(np.isfinite(res.tau))
    np.testing.assert_array_equal(res.tau, h[6:])
    # ... while a consistent duplicate is fine (rank-deficient but compatible constraints)
    res = tsid1(M, h, Jc2, np.concatenate([Jdn[:6], Jdn[:6]]), np.zeros(12), post, np.array([True, True]), 32)
    assert bool(res.ok)
    assert np.abs(Jc[:6] @ np.asarray(res.nudot) + Jdn[:6]).max() < 1e-8
    with pytest.raises(ShapeError, match="Jc_dot_nu"):
        prioritized_tsid(M, h, Jc, Jdn[:6], np.zeros(12), post, np.array([True, True]), 32)
    with pytest.raises(ShapeError, match="task 0"):
        prioritized_tsid(M, h, Jc, Jdn, np.zeros(12), [(np.eye(3), np.zeros(3))], np.array([True, True]), 32)


# ----------------------------------------------------------------------------------------
# section 4.2
# ----------------------------------------------------------------------------------------
def _np_fsm(s, timer, ra, la):
    if s == S1:
        return S2 if timer else S1
    if s == S2:
        return S5 if (ra and la) else S3 if ra else S4 if la else S2
    if s == S3:
        return S5 if la else S3
    if s == S4:
        return S5 if ra else S4
    return S5


def test_fsm_every_edge_single_and_batched():
    combos = list(itertools.product((S1, S2, S3, S4, S5), (False, True), (False, True), (False, True)))
    st = np.array([c[0] for c in combos], np.int32)
    t = np.array([2.0 if c[1] else 0.5 for c in combos])
    ra, la = np.array([c[2] for c in combos]), np.array([c[3] for c in combos])
    expected = np.array([_np_fsm(*c) for c in combos])
    nxt = fsm_batch(st, t, np.full(len(combos), 1.0), ra, la)
    np.testing.assert_array_equal(nxt, expected)
    assert nxt.dtype == jnp.int32
    for i in (0, 13, 22, 31, 39):
        assert int(fsm_step(st[i], t[i], 1.0, ra[i], la[i])) == expected[i]
    # the named edges of section 4.2
    assert int(fsm_step(S1, 1.0, 1.0, False, False)) == S2  # t >= t_switch
    assert int(fsm_step(S1, 0.99, 1.0, True, True)) == S1
    assert [int(fsm_step(S2, 5.0, 1.0, a, b)) for a, b in [(1, 0), (0, 1), (1, 1), (0, 0)]] == [S3, S4, S5, S2]
    assert int(fsm_step(S3, 5.0, 1.0, False, True)) == S5 and int(fsm_step(S4, 5.0, 1.0, True, False)) == S5
    # a batched rollout of mixed robots, step after step
    s = jnp.array([S1, S1, S2, S3, S4], jnp.int32)
    ra_seq = np.array([[0, 0, 0, 0, 1], [0, 1, 0, 0, 1], [1, 1, 0, 1, 1]], bool)
    la_seq = np.array([[0, 0, 1, 0, 0], [0, 0, 0, 1, 0], [0, 1, 1, 1, 1]], bool)
    times = (0.5, 1.5, 2.5)
    ref = [int(x) for x in s]
    for t_k, r_k, l_k in zip(times, ra_seq, la_seq):
        s = fsm_batch(s, jnp.full(5, t_k), jnp.ones(5), r_k, l_k)
        ref = [_np_fsm(a, t_k >= 1.0, b, c) for a, b, c in zip(ref, r_k, l_k)]
        np.testing.assert_array_equal(s, ref)
    assert list(np.asarray(s)) == [S3, S5, S4, S5, S5]


def test_active_tasks_per_state():
    table = {S1: (0, 0, 0, 1), S2: (1, 0, 0, 1), S3: (1, 1, 0, 1), S4: (1, 0, 1, 1), S5: (1, 1, 1, 1)}
    a = jax.vmap(active_tasks)(jnp.arange(1, 6))
    for s, (feet, ra, la, post) in table.items():
        got = tuple(bool(x[s - 1]) for x in a)
        assert got == (bool(feet), bool(ra), bool(la), bool(post)), s
        np.testing.assert_array_equal(contact_mask(s), [ra, la, feet, feet])


def test_check_task_set(icub):
    full = {"right_foot": "r_sole_contact", "left_foot": "l_sole_contact",
            "right_arm": "r_forearm", "left_arm": "l_forearm"}
    assert check_task_set(full, icub) == ("r_forearm", "l_forearm", "r_sole_contact", "l_sole_contact")
    feet = {"right_foot": "r_sole_contact", "left_foot": "l_sole_contact"}
    assert check_task_set(feet, icub, states=(S1, S2)) == (None, None, "r_sole_contact", "l_sole_contact")
    with pytest.raises(ControlError, match="S3.*T_w\\^ra.*right_arm"):
        check_task_set(feet, icub)
    with pytest.raises(ControlError, match="S4.*left_arm"):
        check_task_set(dict(feet, right_arm="r_forearm"), states=(S3, S4))
    with pytest.raises(ControlError, match="S2.*left_foot"):
        check_task_set({"right_foot": "r_sole_contact"}, states=(S2,))
    with pytest.raises(ControlError, match="unknown contact role"):
        check_task_set(dict(full, nose="head"))
    with pytest.raises(ControlError, match="state 6"):
        check_task_set(full, states=(6,))
    with pytest.raises(ControlError, match="more than one"):
        check_task_set(dict(full, left_arm="r_forearm"))
    with pytest.raises(UnknownNameError, match="r_elbow_contact"):
        check_task_set(dict(full, right_arm="r_elbow_contact"), icub)
    with pytest.raises(ControlError, match="31 rows"):
        check_task_set(full, icub, posture_joints=31)
    with pytest.raises(UnknownNameError, match="sole side"):
        foot_contact_frames(icub, None, "middle")


@pytest.mark.parametrize("name", ["a", "b"])
def test_cpu_float32_pseudo_inverse_is_finite_where_lapack_gesdd_gave_nan(name):
    """Two 32 x 50 float32 posture-level matrices ``P = A N`` of closed-loop steps of the iCub
    (double support, motor actuation, F/T noise of 1.7 N; ``b`` from the crouched posture of
    ``--knee-bend 0.4``), on which LAPACK's divide-and-conquer ``sgesdd`` (``jnp.linalg.svd``)
    returned NaN singular vectors on this CPU and the step fell back to its gravity torque. The
    TSID's SVD (``sgesvd`` on the CPU) gives ``pinv`` and ``pinv_and_projector`` equal to numpy's
    float64 ones, with the TSID's own cut-off, to float32 accuracy."""
    from pathlib import Path

    a = np.load(Path(__file__).parent / "data" / f"gesdd_nan_posture_{name}.npy")
    assert a.shape == (32, 50) and a.dtype == np.float32 and np.all(np.isfinite(a))
    cutoff = default_rcond(jnp.float32) * np.sqrt(32.0)  # rcond * ||[0 I]||_F, as the TSID's posture level
    u, s, vh = np.linalg.svd(a.astype(np.float64), full_matrices=False)
    k = s > cutoff
    assert k.sum() == 20 and s[k].min() > 1e3 * s[~k].max()  # a clear rank: the reference is well defined
    ref_p, ref_proj = (vh[k].T / s[k]) @ u[:, k].T, vh[k].T @ vh[k]
    p, proj = jax.jit(pinv_and_projector)(jnp.asarray(a), jnp.float32(cutoff))
    p1 = jax.jit(pinv)(jnp.asarray(a), jnp.float32(cutoff))
    for got, ref in ((p, ref_p), (p1, ref_p), (proj, ref_proj)):
        got = np.asarray(got)
        assert got.dtype == np.float32 and np.all(np.isfinite(got))
        np.testing.assert_allclose(got, ref, atol=2e-5 * np.abs(ref).max())
