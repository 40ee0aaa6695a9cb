"""Tests of wbc_jax.contacts: closed forms, identities, independent references, gradients.

References used: the paper's closed forms (eq. A1-A9, Appendix B), numpy re-implementations
written independently of the library (segment distances, crossing-number inside test,
Lawson-Hanson non-negative least squares for the contact-wrench cone), MuJoCo's own world
poses for the sole geometry, and finite differences (``check_grads``, both modes).
"""

import itertools
import re

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from jax.test_util import check_grads

from tests.conftest import assert_rel
from wbc_jax import contacts
from wbc_jax.errors import ModelError, ShapeError, UnknownNameError


# ----------------------------------------------------------------------------------------
# independent numpy helpers
# ----------------------------------------------------------------------------------------
def np_nnls(A, b, tol=1e-13, max_iter=500):
    """Lawson-Hanson non-negative least squares: min |A x - b|, x >= 0. Returns (x, residual)."""
    n = A.shape[1]
    P = np.zeros(n, bool)
    x = np.zeros(n)
    w = A.T @ (b - A @ x)
    it = 0
    while (~P).any() and np.max(np.where(P, -np.inf, w)) > tol and it < max_iter:
        P[np.argmax(np.where(P, -np.inf, w))] = True
        while True:
            it += 1
            s = np.zeros(n)
            s[P] = np.linalg.lstsq(A[:, P], b, rcond=None)[0]
            if np.all(s[P] > 0) or it >= max_iter:
                break
            mask = P & (s <= 0)
            alpha = np.min(x[mask] / (x[mask] - s[mask]))
            x = x + alpha * (s - x)
            P &= x > tol
        x = s
        w = A.T @ (b - A @ x)
    return x, np.linalg.norm(A @ x - b)


def np_signed_distance(vertices, p):
    """Signed distance by a crossing-number inside test and brute-force segment distances."""
    v = np.asarray(vertices, float)
    k = len(v)
    inside = False
    dmin = np.inf
    for i in range(k):
        a, b = v[i], v[(i + 1) % k]
        if (a[1] > p[1]) != (b[1] > p[1]):
            x_cross = a[0] + (p[1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
            if p[0] < x_cross:
                inside = not inside
        ab = b - a
        t = np.clip(np.dot(p - a, ab) / np.dot(ab, ab), 0, 1)
        dmin = min(dmin, np.linalg.norm(p - (a + t * ab)))
    return dmin if inside else -dmin


def np_signed_distance_many(vertices, pts):
    """Vectorized :func:`np_signed_distance` over points (n, 2)."""
    v = np.asarray(vertices, float)
    inside = np.zeros(len(pts), bool)
    dmin = np.full(len(pts), np.inf)
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        crosses = (a[1] > pts[:, 1]) != (b[1] > pts[:, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            x_cross = a[0] + (pts[:, 1] - a[1]) * (b[0] - a[0]) / (b[1] - a[1])
        inside ^= crosses & (pts[:, 0] < x_cross)
        ab = b - a
        t = np.clip((pts - a) @ ab / (ab @ ab), 0, 1)
        dmin = np.minimum(dmin, np.linalg.norm(pts - (a + t[:, None] * ab), axis=1))
    return np.where(inside, dmin, -dmin)


def random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, q)
    return R.reshape(3, 3)


def random_convex_polygon(rng, n_points=12, scale=0.1):
    return contacts.convex_hull(scale * rng.normal(size=(n_points, 2)))


SQUARE = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])


def force_at(point3, force):
    """Wrench [f; p x f] of a force applied at a point, torque about the origin."""
    return np.concatenate([force, np.cross(point3, force)])


def all_finite(tree):
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree)
               if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating))


# ----------------------------------------------------------------------------------------
# surfaces: constructors, validation, pytree, the iCub soles
# ----------------------------------------------------------------------------------------
def test_rectangle_vertices_dtype_and_pose():
    s = contacts.rectangle(0.2, 0.1, centre=(0.03, -0.01), mu=0.7)
    assert s.kind == "rectangle" and s.n_vertices == 4
    assert_rel(s.vertices, np.array([[-0.07, -0.06], [0.13, -0.06], [0.13, 0.04], [-0.07, 0.04]]), 1e-14)
    assert s.vertices.dtype == jnp.float64 and float(s.mu) == pytest.approx(0.7)
    s32 = contacts.rectangle(0.2, 0.1, dtype=jnp.float32)
    assert s32.vertices.dtype == jnp.float32 and s32.rotation.dtype == jnp.float32
    R, o = random_rotation(np.random.default_rng(0)), np.array([0.1, -0.2, 0.3])
    sw = s.at(R, o)
    assert_rel(sw.normal, R[:, 2], 1e-14)
    assert_rel(sw.point_to_world(jnp.array([0.1, 0.2])), o + R[:, 0] * 0.1 + R[:, 1] * 0.2, 1e-14)
    assert_rel(sw.vertices, s.vertices, 0)


@pytest.mark.parametrize("vertices, exc, words", [
    ([[0, 0], [2, 0], [1, 0.3], [2, 2], [0, 2]], ModelError, "not convex"),
    ([[0, 0], [0, 1], [1, 1], [1, 0]], ModelError, "clockwise"),
    ([[0, 0], [1, 0], [2, 0], [2, 1], [0, 1]], ModelError, "collinear"),
    ([[0, 0], [1, 0], [1, 0], [1, 1]], ModelError, "coincide"),
    ([[np.cos(a), np.sin(a)] for a in 4 * np.pi * np.arange(5) / 5], ModelError, "self-intersecting"),
    ([[0, 0], [1, 0], [np.nan, 1]], ModelError, "finite"),
    ([[0, 0, 0], [1, 0, 0], [1, 1, 0]], ShapeError, "(k, 2)"),
    ([[0, 0], [1, 0]], ShapeError, "at least 3"),
])
def test_polygon_validation_errors(vertices, exc, words):
    with pytest.raises(exc, match=re.escape(words)):
        contacts.polygon_surface(vertices)


def test_constructor_errors():
    with pytest.raises(ModelError, match="length and width"):
        contacts.rectangle(-0.1, 0.05)
    with pytest.raises(ShapeError, match="centre"):
        contacts.rectangle(0.1, 0.05, centre=(0, 0, 0))
    with pytest.raises(ModelError, match="rotation"):
        contacts.rectangle(0.1, 0.05, rotation=2 * np.eye(3))
    with pytest.raises(ShapeError, match="rotation"):
        contacts.rectangle(0.1, 0.05, rotation=np.eye(2))
    with pytest.raises(ShapeError, match="origin"):
        contacts.rectangle(0.1, 0.05).at(np.eye(3), np.zeros(2))
    with pytest.raises(ModelError, match="friction"):
        contacts.rectangle(0.1, 0.05, mu=-0.1)
    with pytest.raises(ModelError, match="non-zero"):
        contacts.point_contact([0, 0, 0], [0, 0, 0])
    with pytest.raises(ShapeError, match="n_facets"):
        contacts.friction_pyramid(0.5, 2)
    with pytest.raises(ModelError, match="rectangular"):
        contacts.surface_wrench_cone(contacts.polygon_surface([[0, 0], [1, 0], [0, 1]]))
    with pytest.raises(ModelError, match="collinear"):
        contacts.convex_hull([[0, 0], [1, 1], [2, 2]])
    with pytest.raises(ShapeError, match="concrete"):
        jax.jit(lambda v: contacts.polygon_surface(v).mu)(jnp.eye(3)[:, :2])


@pytest.mark.parametrize("call, words", [
    (lambda: contacts.cop(jnp.zeros(5)), "wrench must have shape (6,)"),
    (lambda: jax.jit(contacts.zmp)(jnp.zeros((2, 6))), "wrench must have shape (6,)"),
    (lambda: contacts.polygon_signed_distance(SQUARE, jnp.zeros(3)), "point must have shape (2,)"),
    (lambda: contacts.polygon_signed_distance(jnp.zeros((4, 3)), jnp.zeros(2)), "vertices must have shape (n, 2)"),
    (lambda: contacts.chebyshev_centre(SQUARE[:2]), "at least 3"),
    (lambda: contacts.global_cop(jnp.zeros((2, 6)), jnp.zeros((3, 3)), jnp.zeros(3), jnp.ones(3)), "points_W"),
    (lambda: contacts.wrench_world_to_surface(contacts.rectangle(0.2, 0.1), jnp.zeros(3)), "wrench_W"),
    (lambda: contacts.friction_cone_margin(jnp.zeros(2), 0.5), "force must have shape (3,)"),
    (lambda: contacts.rectangle_wrench_cone(0.2, 0.1, 0.5, centre=(0, 0, 0)), "centre"),
    (lambda: contacts.point_contact_is_stable(contacts.point_contact(np.zeros(3), [0, 0, 1.0]), jnp.zeros(6)), "force_W"),
])
def test_wrong_shapes_raise_shape_error(call, words):
    with pytest.raises(ShapeError, match=re.escape(words)):
        call()


def test_surface_is_a_pytree_that_stacks_and_vmaps():
    rng = np.random.default_rng(1)
    surfs = [contacts.rectangle(0.2, 0.1, mu=0.5 + 0.1 * i).at(random_rotation(rng), rng.normal(size=3)) for i in range(3)]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *surfs)
    assert stacked.kind == "rectangle" and stacked.vertices.shape == (3, 4, 2)
    leaves, treedef = jax.tree_util.tree_flatten(surfs[0])
    assert len(leaves) == 4 and jax.tree_util.tree_unflatten(treedef, leaves).kind == "rectangle"
    w = rng.normal(size=(3, 6)) + np.array([0, 0, 5, 0, 0, 0])
    out = jax.jit(jax.vmap(contacts.contact_is_stable))(stacked, w)
    for i in range(3):
        ref = contacts.contact_is_stable(surfs[i], w[i])
        assert bool(out.stable[i]) == bool(ref.stable)
        assert_rel(out.cop_margin[i], ref.cop_margin, 1e-12)
        assert_rel(out.friction_margin[i], ref.friction_margin, 1e-12)


def test_no_retracing_under_jit_vmap():
    traces = []

    def f(surface, w):
        traces.append(1)
        return contacts.contact_is_stable(surface, w).cop_margin

    g = jax.jit(jax.vmap(f, in_axes=(None, 0)))
    s = contacts.rectangle(0.2, 0.1)
    rng = np.random.default_rng(2)
    for _ in range(3):
        g(s, jnp.asarray(rng.normal(size=(8, 6))))
    g(contacts.rectangle(0.3, 0.1, mu=0.2), jnp.asarray(rng.normal(size=(8, 6))))  # same structure
    assert len(traces) == 1


@pytest.mark.parametrize("side", ["left", "right"])
def test_sole_surface_matches_mujoco_world_geometry(icub, side):
    m = icub.mj_model
    s = contacts.sole_surface(icub, side)
    assert s.kind == "rectangle"
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{side[0]}_sole_box")
    st = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, f"{side[0]}_sole_contact")
    assert float(s.mu) == pytest.approx(m.geom_friction[g, 0])
    rng = np.random.default_rng(3)
    d = mujoco.MjData(m)
    for trial in range(2):  # home configuration, then a random one: the sole is rigid on the foot
        if trial:
            d.qpos[7:] += 0.3 * rng.normal(size=m.nq - 7)
        mujoco.mj_forward(m, d)
        Rg, pg = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
        Rs, ps = d.site_xmat[st].reshape(3, 3), d.site_xpos[st]
        corners = np.array(list(itertools.product([-1, 1], repeat=3))) * m.geom_size[g]
        in_site = (pg + corners @ Rg.T - ps) @ Rs
        bottom = in_site[np.abs(in_site[:, 2]) < 1e-9]
        assert len(bottom) == 4 and np.all(in_site[:, 2] > -1e-9)  # the box is on the +z side
        got = sorted(map(tuple, np.round(np.asarray(s.vertices), 9)))
        want = sorted(map(tuple, np.round(bottom[:, :2], 9)))
        assert_rel(np.array(got), np.array(want), 1e-7)
    # at home the robot stands: the sole normal is the world vertical
    mujoco.mj_resetData(m, d)
    mujoco.mj_forward(m, d)
    assert d.site_xmat[st].reshape(3, 3)[2, 2] == pytest.approx(1.0, abs=1e-9)
    # the iCub foot: about 19.5 cm by 9.5 cm
    assert_rel(np.ptp(np.asarray(s.vertices), axis=0), 2 * m.geom_size[g, :2], 1e-9)


def test_sole_surface_unknown_side(icub):
    with pytest.raises(UnknownNameError, match="sole side"):
        contacts.sole_surface(icub, "middle")


# ----------------------------------------------------------------------------------------
# CoP, ZMP, Poinsot axis (sections 2.1-2.2, Appendix A, B.1)
# ----------------------------------------------------------------------------------------
def test_cop_of_a_force_at_a_known_point():
    rng = np.random.default_rng(4)
    for _ in range(5):
        p = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
        vertical = force_at(p, np.array([0, 0, rng.uniform(1, 100)]))
        slanted = force_at(p, np.array([*rng.normal(size=2), rng.uniform(1, 100)]))
        for w in (vertical, slanted):  # tangential forces at the plane do not move the CoP
            point, ok = contacts.cop(w)
            assert bool(ok)
            assert_rel(point, p[:2], 1e-12)
            assert bool(contacts.cop_exists(w))
        R, o = random_rotation(rng), rng.normal(size=3)
        s = contacts.rectangle(0.2, 0.1).at(R, o)
        # the same force in world axes, torque about the world origin
        f_W = R @ slanted[:3]
        p_W = o + R @ p
        pw, ok = contacts.cop_world(s, force_at(p_W, f_W), reference_point_W=np.zeros(3))
        assert bool(ok)
        assert_rel(pw, p_W, 1e-12)


def test_cop_is_the_pressure_weighted_mean_and_the_zmp():
    """Eq. A8-A9: for a pressure field on the surface the ZMP (= CoP) is its barycentre,
    inside the convex hull; shear forces at the contact points do not change it."""
    rng = np.random.default_rng(5)
    s = contacts.rectangle(0.2, 0.1, centre=(0.03, 0.0))
    lo, hi = np.asarray(s.vertices).min(0), np.asarray(s.vertices).max(0)
    pts = rng.uniform(lo, hi, size=(50, 2))
    pressure = rng.exponential(size=50)
    shear = 0.3 * rng.normal(size=(50, 2)) * pressure[:, None]
    w = np.zeros(6)
    for p, pz, sh in zip(pts, pressure, shear):
        w += force_at(np.array([*p, 0.0]), np.array([*sh, pz]))
    bary = pressure @ pts / pressure.sum()
    c, ok = contacts.cop(w)
    z, zok = contacts.zmp(w)
    assert bool(ok) and bool(zok)
    assert_rel(c, bary, 1e-12)
    assert_rel(z, c, 0)
    assert float(contacts.polygon_signed_distance(s.vertices, c)) > 0
    # a pulling wrench has a ZMP but no CoP of a unilateral contact
    assert bool(contacts.zmp(-w)[1]) and not bool(contacts.cop(-w)[1])


def test_cop_existence_and_poinsot_intersection():
    """App. A.2: the CoP exists iff f is orthogonal to mu; it then lies on the Poinsot axis."""
    rng = np.random.default_rng(6)
    p = np.array([0.02, -0.01, 0.0])
    w = force_at(p, np.array([0.3, -0.2, 20.0]))
    assert bool(contacts.cop_exists(w))
    axis = contacts.poinsot_axis(w)
    lam = -axis.point[2] / axis.direction[2]  # where the axis meets z = 0
    assert_rel(axis.point + lam * axis.direction, p, 1e-12)
    assert_rel(contacts.cop(w)[0], p[:2], 1e-12)
    # a normal torque (yaw friction) makes f and mu non-orthogonal: no CoP in the strict sense
    w_yaw = w + np.array([0, 0, 0, 0, 0, 0.5])
    assert not bool(contacts.cop_exists(w_yaw))
    assert_rel(contacts.cop(w_yaw)[0], p[:2], 1e-12)  # the ZMP is unchanged
    assert not bool(contacts.cop_exists(np.array([0, 0, 0, 1.0, 0, 0])))  # pure couple
    for _ in range(5):
        f, n = rng.normal(size=3), rng.normal(size=3)
        mu_orth = np.cross(f, n)
        assert bool(contacts.cop_exists(np.concatenate([f, mu_orth])))
        assert not bool(contacts.cop_exists(np.concatenate([f, mu_orth + 0.1 * f])))


def test_poinsot_axis_of_a_pure_force():
    rng = np.random.default_rng(7)
    for _ in range(5):
        f, p = rng.normal(size=3), rng.normal(size=3)
        axis = contacts.poinsot_axis(force_at(p, f))
        u = f / np.linalg.norm(f)
        assert bool(axis.valid)
        assert_rel(axis.point, p - np.dot(p, u) * u, 1e-12)  # foot of the perpendicular
        assert_rel(axis.direction, u, 1e-12)
        assert_rel(axis.lambda_f, np.linalg.norm(f), 1e-12)
        assert abs(float(axis.lambda_mu)) < 1e-12 and float(contacts.minimum_torque(force_at(p, f))) < 1e-12


def test_poinsot_axis_is_the_locus_of_minimum_torque():
    """Eq. A2-A5: on the axis the torque is parallel to f with norm |f.mu|/|f|; elsewhere larger."""
    rng = np.random.default_rng(8)
    for _ in range(5):
        w = rng.normal(size=6)
        f = w[:3]
        axis = contacts.poinsot_axis(w)
        for lam in (-1.0, 0.0, 2.5):
            q = np.asarray(axis.point + lam * axis.direction)
            tau_q = np.asarray(contacts.shift_wrench(w, q))[3:]
            assert_rel(np.cross(tau_q, f), np.zeros(3), 1e-12, atol_scale=1.0)
            assert_rel(np.linalg.norm(tau_q), abs(np.dot(f, w[3:])) / np.linalg.norm(f), 1e-12)
            assert_rel(tau_q, axis.lambda_mu * axis.direction, 1e-12)
        tmin = float(contacts.minimum_torque(w))
        for _ in range(10):
            tau = np.asarray(contacts.shift_wrench(w, rng.normal(size=3)))[3:]
            assert np.linalg.norm(tau) >= tmin - 1e-12


def test_zmp_on_plane_equals_surface_cop():
    rng = np.random.default_rng(9)
    for _ in range(5):
        R, o = random_rotation(rng), rng.normal(size=3)
        s = contacts.rectangle(0.2, 0.1).at(R, o)
        w_W = rng.normal(size=6) + np.concatenate([5 * R[:, 2], np.zeros(3)])
        p_cop, ok = contacts.cop_world(s, w_W)
        p_zmp, zok = contacts.zmp_on_plane(w_W, o, 3.0 * R[:, 2])  # any normal length
        assert bool(ok) and bool(zok)
        assert_rel(p_zmp, p_cop, 1e-12)
        tau = np.asarray(contacts.shift_wrench(w_W, np.asarray(p_zmp) - o))[3:]  # torque at the ZMP
        assert_rel(np.cross(tau, R[:, 2]), np.zeros(3), 1e-12, atol_scale=1.0)  # normal only
        assert abs(np.dot(np.asarray(p_zmp) - o, R[:, 2])) < 1e-12


# ----------------------------------------------------------------------------------------
# FRI, global CoP, Appendix B counterexample
# ----------------------------------------------------------------------------------------
def test_fri_equals_cop_for_a_static_balanced_body():
    rng = np.random.default_rng(10)
    s = contacts.rectangle(0.2, 0.1).at(random_rotation(rng), rng.normal(size=3))
    for _ in range(5):
        w_c = force_at(np.array([*rng.uniform(-0.05, 0.05, 2), 0]), np.array([*rng.normal(size=2), 30.0]))
        w_0 = -w_c  # static body: w_c + w_0 = 0 (section 2.2.1)
        assert_rel(contacts.fri(w_0)[0], contacts.cop(w_c)[0], 1e-12)
        assert bool(contacts.fri(w_0)[1])
        w0_W = np.asarray(contacts.wrench_surface_to_world(s, w_0))
        assert_rel(contacts.fri_world(s, w0_W)[0], s.point_to_world(contacts.cop(w_c)[0]), 1e-12)
    assert not bool(contacts.fri(np.array([0, 0, 10.0, 0, 0, 0]))[1])  # body pulled off the plane


def test_appendix_b_counterexample_global_cop_vs_local_fri():
    """Appendix B.2: two feet at x = -l, +l; the GCoP stays at 0 for every tau while the local
    FRIs are -/+ tau (h + l) / (m l g / 2) and leave feet of width 2h when tau > m g l / 6."""
    mass, g, l = 30.0, 9.81, 0.2
    h = l / 2
    tau_star = mass * g * l / 6
    feet = [contacts.rectangle(2 * h, 0.1, mu=2.0, origin=[x, 0, 0]) for x in (+l, -l)]  # right, left
    hull = contacts.convex_hull(np.concatenate([np.asarray(f.vertices) + np.asarray(f.origin)[:2] for f in feet]))
    for tau in (0.5 * tau_star, 0.99 * tau_star, 1.01 * tau_star, 2 * tau_star):
        # planar (x, up) -> 3D (x, z); a planar torque about the out-of-plane axis is -tau_y
        w_r = np.array([tau / l, 0, mass * g / 2, 0, tau * (1 + h / l), 0])  # (A10)
        w_l = np.array([-tau / l, 0, mass * g / 2, 0, -tau * (1 + h / l), 0])
        fri_r, fri_l = contacts.fri(-w_r)[0], contacts.fri(-w_l)[0]
        assert_rel(fri_r[0], -tau * (h + l) / (mass * l * g / 2), 1e-12)
        assert_rel(fri_l[0], +tau * (h + l) / (mass * l * g / 2), 1e-12)
        gcop, ok = contacts.global_cop(np.stack([w_r, w_l]), np.array([[l, 0, 0], [-l, 0, 0]]), np.zeros(3), [0, 0, 1])
        assert bool(ok)
        assert_rel(gcop, np.zeros(3), 1e-12, atol_scale=1e-9)
        assert float(contacts.polygon_signed_distance(hull, gcop[:2])) > 0  # GCoP always "stable"
        stable = [bool(contacts.contact_is_stable(f, w).stable) for f, w in zip(feet, (w_r, w_l))]
        assert stable == [tau <= tau_star] * 2


def test_global_cop_of_rotated_coplanar_surfaces():
    rng = np.random.default_rng(11)
    R, o = random_rotation(rng), rng.normal(size=3)
    yaw = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    surfs = [contacts.rectangle(0.2, 0.1).at(R, o), contacts.rectangle(0.2, 0.1).at(R @ yaw, o + R @ np.array([0.1, 0.3, 0]))]
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *surfs)
    w = np.stack([force_at(np.array([0.01, 0.02, 0]), np.array([1, 2, 40.0])),
                  force_at(np.array([-0.03, 0.01, 0]), np.array([-1, 0.5, 20.0]))])
    p, ok = contacts.global_cop_surfaces(stacked, w)
    assert bool(ok)
    # independent: the pressure barycentre of the two (pure-force) contacts in world coordinates
    cops = [np.asarray(s.point_to_world(contacts.cop(wi)[0])) for s, wi in zip(surfs, w)]
    fz = np.array([40.0, 20.0])
    assert_rel(p, (fz[0] * cops[0] + fz[1] * cops[1]) / fz.sum(), 1e-12)
    # with a single loaded contact the global CoP is that contact's CoP
    p1, _ = contacts.global_cop_surfaces(stacked, np.stack([w[0], np.zeros(6)]))
    assert_rel(p1, cops[0], 1e-12)


# ----------------------------------------------------------------------------------------
# polygons
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("point, expected", [
    ((0.0, 0.0), 1.0), ((0.5, 0.2), 0.5), ((-0.9, 0.3), 0.1), ((1.0, 0.0), 0.0), ((1.0, 1.0), 0.0),
    ((2.0, 0.0), -1.0), ((0.3, -3.0), -2.0), ((2.0, 3.0), -np.sqrt(5.0)), ((-4.0, -5.0), -5.0),
])
def test_signed_distance_of_a_square_is_exact(point, expected):
    d = contacts.polygon_signed_distance(SQUARE, jnp.array(point))
    assert float(d) == pytest.approx(expected, abs=1e-15)
    assert bool(contacts.point_in_polygon(SQUARE, jnp.array(point))) == (expected >= 0)


def test_signed_distance_random_polygons_against_numpy():
    rng = np.random.default_rng(12)
    f = jax.jit(jax.vmap(contacts.polygon_signed_distance, in_axes=(None, 0)))
    for _ in range(4):
        poly = random_convex_polygon(rng)
        pts = 0.2 * rng.normal(size=(200, 2))
        got = np.asarray(f(jnp.asarray(poly), jnp.asarray(pts)))
        want = np.array([np_signed_distance(poly, p) for p in pts])
        assert_rel(got, want, 1e-12)
        assert_rel(np_signed_distance_many(poly, pts), want, 1e-12)
        assert (got > 0).any() and (got < 0).any()


def test_chebyshev_centre_of_rectangles_is_exact():
    for L, W, c in [(0.2, 0.1, (0.0, 0.0)), (0.1, 0.3, (0.03, -0.02)), (1.0, 1.0, (5.0, 2.0)),
                    (0.195, 0.0949551, (0.0315, 0.00399))]:
        s = contacts.rectangle(L, W, centre=c)
        centre, radius = contacts.chebyshev_centre(s.vertices)
        assert_rel(centre, np.array(c), 1e-13, atol_scale=1e-3)
        assert_rel(radius, min(L, W) / 2, 1e-13)


def test_chebyshev_centre_triangle_hexagon_random():
    A, B, Cv = np.array([0.0, 0.0]), np.array([3.0, 0.0]), np.array([0.5, 2.0])
    a, b, c = np.linalg.norm(B - Cv), np.linalg.norm(Cv - A), np.linalg.norm(A - B)
    area = 0.5 * abs((B - A)[0] * (Cv - A)[1] - (B - A)[1] * (Cv - A)[0])
    cheb = jax.jit(contacts.chebyshev_centre)
    centre, radius = cheb(np.stack([A, B, Cv]))
    assert_rel(centre, (a * A + b * B + c * Cv) / (a + b + c), 1e-13)  # incentre
    assert_rel(radius, area / (0.5 * (a + b + c)), 1e-13)
    hexagon = np.stack([[np.cos(t), np.sin(t)] for t in np.arange(6) * np.pi / 3]) + 0.5
    centre, radius = cheb(hexagon)
    assert_rel(centre, np.array([0.5, 0.5]), 1e-13)
    assert_rel(radius, np.sqrt(3) / 2, 1e-13)
    rng = np.random.default_rng(13)
    for _ in range(3):
        # 8 points on an ellipse: a convex octagon every time (one compilation)
        angles = np.sort(rng.uniform(0, 2 * np.pi, 8))
        a = rng.uniform(0, np.pi)
        affine = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]) @ np.diag(rng.uniform(0.05, 0.2, 2))
        poly = contacts.validate_convex_polygon(np.stack([np.cos(angles), np.sin(angles)], 1) @ affine.T + rng.normal(size=2))
        centre, radius = cheb(poly)
        assert_rel(contacts.polygon_signed_distance(poly, centre), radius, 1e-12)  # inscribed
        grid = np.stack(np.meshgrid(*[np.linspace(poly[:, i].min(), poly[:, i].max(), 200) for i in range(2)]),
                        -1).reshape(-1, 2)
        best = np.max(np_signed_distance_many(poly, grid))
        assert best <= float(radius) + 1e-12 and best >= 0.97 * float(radius)  # largest


# ----------------------------------------------------------------------------------------
# friction cones and the contact-wrench cone
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [3, 4, 6, 8])
@pytest.mark.parametrize("inscribed", [True, False])
def test_friction_pyramid_classifies_forces_near_the_facets(n, inscribed):
    mu, fz = 0.6, 10.0
    Cm = np.asarray(contacts.friction_pyramid(mu, n, inscribed))
    mu_f = mu * np.cos(np.pi / n) if inscribed else mu
    for k in range(n):
        phi = 2 * np.pi * k / n
        for s, inside in ((1 - 1e-6, True), (1 + 1e-6, False)):
            f = np.array([s * mu_f * fz * np.cos(phi), s * mu_f * fz * np.sin(phi), fz])
            assert bool(np.all(Cm @ f <= 0)) == inside
            assert (float(contacts.friction_pyramid_margin(f, mu, n, inscribed)) > 0) == inside
    G = np.asarray(contacts.friction_pyramid_generators(mu, n, inscribed))
    radius = np.linalg.norm(G[:2], axis=0)
    assert_rel(radius, np.full(n, mu if inscribed else mu / np.cos(np.pi / n)), 1e-14)
    CG = Cm @ G
    assert np.all(CG <= 1e-12) and np.all(np.sum(np.abs(CG) < 1e-12, axis=0) == 2)  # edges
    if inscribed:  # sound: every force the pyramid accepts is in the Coulomb cone
        rng = np.random.default_rng(14)
        f = rng.normal(size=(2000, 3)) + np.array([0, 0, 1.5])
        acc = np.all(f @ Cm.T <= 0, axis=1)
        assert acc.sum() > 100
        assert np.all(np.asarray(jax.vmap(contacts.friction_cone_margin, (0, None))(f[acc], mu)) >= -1e-12)
    assert not np.all(Cm @ np.array([0, 0, -1.0]) <= 0)  # pulling is rejected


def test_friction_cone_margin_and_surface_pyramid_world():
    mu = 0.5
    assert float(contacts.friction_cone_margin(jnp.array([3.0, 4.0, 20.0]), mu)) == pytest.approx(5.0)
    rng = np.random.default_rng(15)
    R = random_rotation(rng)
    s = contacts.rectangle(0.2, 0.1, mu=mu).at(R, np.zeros(3))
    f_S = np.array([0.2, -0.1, 1.0])
    assert_rel(contacts.surface_friction_pyramid(s, 6, world=True) @ (R @ f_S), contacts.surface_friction_pyramid(s, 6) @ f_S,
               1e-12)


def _cwc_generators_np(length, width, centre, mu_f):
    """Independent span of the rectangle CWC: 4 corners x 4 pyramid edges."""
    cols = []
    for sx, sy in itertools.product((-1, 1), repeat=2):
        p = np.array([centre[0] + sx * length / 2, centre[1] + sy * width / 2, 0.0])
        for ex, ey in itertools.product((-1, 1), repeat=2):
            g = np.array([ex * mu_f, ey * mu_f, 1.0])
            cols.append(np.concatenate([g, np.cross(p, g)]))
    return np.array(cols).T


@pytest.mark.parametrize("centre", [(0.0, 0.0), (0.03, -0.01)])
def test_contact_wrench_cone_agrees_with_corner_forces(centre):
    """A wrench is in the CWC iff it is a sum of corner forces in the friction pyramid
    (checked with an independent NNLS on random wrenches, both classes populated)."""
    length, width, mu = 0.2, 0.1, 0.8
    mu_f = mu / np.sqrt(2)
    Cm = np.asarray(contacts.rectangle_wrench_cone(length, width, mu, centre))
    G = _cwc_generators_np(length, width, centre, mu_f)
    rng = np.random.default_rng(16)
    assert np.all(Cm @ G <= 1e-12)  # every generator is in the cone (by construction)
    n_in = n_out = 0
    for _ in range(600):
        lam = rng.exponential(size=16) * (rng.uniform(size=16) < 0.5)
        w = G @ lam + 0.15 * rng.normal(size=6) * np.array([1, 1, 1, 0.1, 0.1, 0.1]) * (1 + lam.sum())
        margin = np.max(Cm @ w) / np.linalg.norm(w)
        if abs(margin) < 1e-6:
            continue  # too close to the border to classify numerically
        _, res = np_nnls(G, w)
        in_span = res < 1e-9 * np.linalg.norm(w)
        assert in_span == (margin < 0), (w, margin, res)
        n_in += in_span
        n_out += not in_span
    assert n_in > 50 and n_out > 50
    # each of the 16 facets is supporting: it contains >= 5 independent generators
    for row in Cm:
        on = G[:, np.abs(row @ G) < 1e-12]
        assert np.linalg.matrix_rank(on) == 5


def test_surface_wrench_cone_world_and_generators():
    rng = np.random.default_rng(17)
    R, o = random_rotation(rng), rng.normal(size=3)
    s = contacts.rectangle(0.2, 0.1, centre=(0.02, 0.01), mu=0.6).at(R, o)
    C_S = np.asarray(contacts.surface_wrench_cone(s))
    assert_rel(C_S, contacts.rectangle_wrench_cone(0.2, 0.1, 0.6, (0.02, 0.01)), 1e-13)
    w_S = rng.normal(size=6)
    w_W = np.asarray(contacts.wrench_surface_to_world(s, w_S))
    assert_rel(contacts.surface_wrench_cone(s, world=True) @ w_W, C_S @ w_S, 1e-12)
    G = np.asarray(contacts.wrench_cone_generators(s.vertices, s.mu, 4))
    assert G.shape == (6, 16)
    assert np.all(C_S @ G <= 1e-12)
    assert_rel(np.sort(G, axis=1), np.sort(_cwc_generators_np(0.2, 0.1, (0.02, 0.01), 0.6 / np.sqrt(2)), axis=1),
               1e-13)


# ----------------------------------------------------------------------------------------
# contact stability
# ----------------------------------------------------------------------------------------
def test_contact_is_stable_cases():
    s = contacts.rectangle(0.2, 0.1, mu=0.5)
    ok = contacts.contact_is_stable(s, force_at(np.array([0.05, 0.02, 0]), np.array([1, 1, 20.0])))
    assert bool(ok.stable) and bool(ok.unilateral) and bool(ok.cop_inside) and bool(ok.friction_ok)
    assert_rel(ok.cop_margin, 0.03, 1e-12)
    assert_rel(ok.friction_margin, 10 - np.sqrt(2), 1e-12)
    tipping = contacts.contact_is_stable(s, force_at(np.array([0.12, 0.0, 0]), np.array([0, 0, 20.0])))
    assert not bool(tipping.stable) and not bool(tipping.cop_inside) and bool(tipping.friction_ok)
    assert_rel(tipping.cop_margin, -0.02, 1e-12)
    slipping = contacts.contact_is_stable(s, np.array([15.0, 0, 20, 0, 0, 0]))
    assert not bool(slipping.stable) and bool(slipping.cop_inside) and not bool(slipping.friction_ok)
    pulling = contacts.contact_is_stable(s, np.array([0, 0, -20.0, 0, 0, 0]))
    assert not bool(pulling.stable) and not bool(pulling.unilateral) and not bool(pulling.friction_ok)
    # inscribed 4-pyramid is stricter than the cone: |f_t| = 0.4 f_z passes the cone only
    f = np.array([8.0, 0, 20, 0, 0, 0])
    assert bool(contacts.contact_is_stable(s, f).friction_ok) and not bool(contacts.contact_is_stable(s, f, n_facets=4).friction_ok)
    # the world variant agrees
    rng = np.random.default_rng(18)
    sw = s.at(random_rotation(rng), rng.normal(size=3))
    w_S = force_at(np.array([0.05, 0.02, 0]), np.array([1, 1, 20.0]))
    ref = contacts.contact_is_stable(sw, w_S)
    out = contacts.contact_is_stable_world(sw, contacts.wrench_surface_to_world(sw, w_S))
    assert bool(out.stable) == bool(ref.stable)
    assert_rel(out.cop, ref.cop, 1e-12)


def test_point_contact():
    rng = np.random.default_rng(19)
    n = rng.normal(size=3)
    pc = contacts.point_contact([0.1, 0.2, 0.3], n, mu=0.4)
    assert_rel(pc.normal, n / np.linalg.norm(n), 1e-14)
    B = np.asarray(contacts.tangent_basis(pc.normal))
    assert_rel(B.T @ B, np.eye(3), 1e-14)
    assert np.linalg.det(B) == pytest.approx(1.0) and np.allclose(B[:, 2], pc.normal)
    t = B[:, 0]
    inside = 10 * pc.normal + 3.9 * t
    outside = 10 * pc.normal + 4.1 * t
    assert bool(contacts.point_contact_is_stable(pc, inside).stable)
    assert not bool(contacts.point_contact_is_stable(pc, outside).stable)
    assert not bool(contacts.point_contact_is_stable(pc, -inside).stable)
    Cw = np.asarray(contacts.point_contact_friction_pyramid(pc, 8))
    assert np.all(Cw @ (10 * pc.normal + 0.3 * t) <= 0) and not np.all(Cw @ outside <= 0)


# ----------------------------------------------------------------------------------------
# batches, jit, float32
# ----------------------------------------------------------------------------------------
def test_random_batches_under_vmap_and_jit():
    rng = np.random.default_rng(20)
    w = rng.normal(size=(256, 6)) + np.array([0, 0, 3, 0, 0, 0])
    z, ok = jax.jit(jax.vmap(contacts.zmp))(w)
    assert_rel(z, np.stack([-w[:, 4] / w[:, 2], w[:, 3] / w[:, 2]], 1), 1e-12)
    assert bool(jnp.all(ok))
    ax = jax.jit(jax.vmap(contacts.poinsot_axis))(w)
    f, m = w[:, :3], w[:, 3:]
    assert_rel(ax.point, np.cross(f, m) / np.sum(f * f, 1, keepdims=True), 1e-12)  # eq. A1
    assert_rel(ax.lambda_mu, np.sum(f * m, 1) / np.linalg.norm(f, axis=1), 1e-12)
    s = contacts.rectangle(0.2, 0.1, mu=0.7)
    st = jax.jit(jax.vmap(contacts.contact_is_stable, in_axes=(None, 0)))(s, w)
    want_cop = np.stack([-w[:, 4] / w[:, 2], w[:, 3] / w[:, 2]], 1)
    want_in = np.array([np_signed_distance(np.asarray(s.vertices), p) >= 0 for p in want_cop])
    want_fr = 0.7 * w[:, 2] - np.linalg.norm(w[:, :2], axis=1) >= 0
    assert np.array_equal(np.asarray(st.stable), want_in & want_fr & (w[:, 2] > 0))
    assert want_in.any() and (~want_in).any() and want_fr.any() and (~want_fr).any()


def test_float32_inputs_give_float32_outputs():
    s64 = contacts.rectangle(0.2, 0.1, centre=(0.01, 0.0), mu=0.5)
    s32 = contacts.rectangle(0.2, 0.1, centre=(0.01, 0.0), mu=0.5, dtype=jnp.float32)
    w = np.array([1.0, -2.0, 30.0, 0.3, -0.5, 0.1])
    w32 = jnp.asarray(w, jnp.float32)
    pairs = [
        (contacts.cop(w32)[0], contacts.cop(w)[0]),
        (contacts.poinsot_axis(w32).point, contacts.poinsot_axis(w).point),
        (contacts.contact_is_stable(s32, w32).cop_margin, contacts.contact_is_stable(s64, w).cop_margin),
        (contacts.chebyshev_centre(s32.vertices)[0], contacts.chebyshev_centre(s64.vertices)[0]),
        (contacts.surface_wrench_cone(s32), contacts.surface_wrench_cone(s64)),
        (contacts.friction_pyramid(jnp.float32(0.5), 6), contacts.friction_pyramid(0.5, 6)),
        (contacts.cop_world(s32, w32)[0], contacts.cop_world(s64, w)[0]),
    ]
    for a, b in pairs:
        assert a.dtype == jnp.float32 and b.dtype == jnp.float64
        assert_rel(a, b, 1e-5, atol_scale=1e-6)


# ----------------------------------------------------------------------------------------
# gradients: finite differences on smooth functions, finite at the degenerate points
# ----------------------------------------------------------------------------------------
@pytest.mark.slow
def test_check_grads_smooth_functions():
    """Forward and reverse mode against central differences (functions jitted: one compile each)."""
    rng = np.random.default_rng(21)
    R, o = random_rotation(rng), rng.normal(size=3)
    s = contacts.rectangle(0.2, 0.1, mu=0.6).at(R, o)
    w = rng.normal(size=6) + np.array([0, 0, 8.0, 0, 0, 0])
    w_W = np.asarray(contacts.wrench_surface_to_world(s, w))
    tri = np.array([[0.0, 0.0], [3.0, 0.0], [0.5, 2.0]])

    def check(f, *args):
        check_grads(jax.jit(f), args, order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6, eps=1e-6)

    check(lambda x: contacts.zmp(x)[0], w)
    check(lambda x: contacts.poinsot_axis(x).point, w)
    check(contacts.minimum_torque, w)
    check(lambda x, Rm, p: contacts.cop_world(s.at(Rm, p), x)[0], w_W, R, o)
    check(lambda x: contacts.fri_world(s, x)[0], -w_W)
    check(lambda x: contacts.zmp_on_plane(x, o, R[:, 2] + 0.1)[0], w_W)
    check(lambda x: contacts.global_cop(x, np.array([[0.1, 0, 0], [-0.1, 0.05, 0]]), np.zeros(3), [0, 0, 1])[0],
          np.stack([w, w[::-1] + 3]))
    for p in ([0.02, 0.01], [0.3, 0.01], [0.3, 0.2]):  # inside; outside near an edge; near a corner
        check(contacts.polygon_signed_distance, np.asarray(s.vertices), np.array(p))
    check(lambda v: jnp.concatenate([contacts.chebyshev_centre(v)[0], contacts.chebyshev_centre(v)[1][None]]), tri)
    check(contacts.friction_cone_margin, np.array([1.0, -2.0, 9.0]), 0.6)
    check(lambda L, W, c: contacts.rectangle_wrench_cone(L, W, 0.7, c) @ w, 0.2, 0.1, np.array([0.02, 0.01]))
    check(lambda x: contacts.contact_is_stable(s, x).cop_margin, w + np.array([0, 0, 0, 0.2, 0.1, 0]))
    check(contacts.tangent_basis, np.array([0.1, 0.3, 1.0]))


def _grad_finite(fn, x):
    g = jax.jit(jax.grad(lambda y: jnp.sum(jnp.asarray(fn(y), dtype=jnp.float64))))(jnp.asarray(x, jnp.float64))
    return bool(jnp.all(jnp.isfinite(g)))


Z6 = np.zeros(6)
IN_PLANE = np.array([3.0, 1.0, 0.0, 0.2, -0.1, 0.3])  # force parallel to the plane
COUPLE = np.array([0.0, 0.0, 0.0, 1.0, 2.0, 0.0])  # zero force, non-zero torque


@pytest.mark.parametrize("name, fn, x, valid", [
    ("zmp fz=0", lambda w: contacts.zmp(w), IN_PLANE, lambda out: out[1]),
    ("cop fz=0", lambda w: contacts.cop(w), IN_PLANE, lambda out: out[1]),
    ("cop zero", lambda w: contacts.cop(w), Z6, lambda out: out[1]),
    ("cop_world zero", lambda w: contacts.cop_world(contacts.rectangle(0.2, 0.1), w), Z6, lambda out: out[1]),
    ("fri zero", lambda w: contacts.fri(w), Z6, lambda out: out[1]),
    ("fri in-plane", lambda w: contacts.fri_world(contacts.rectangle(0.2, 0.1), w), IN_PLANE, lambda out: out[1]),
    ("poinsot couple", lambda w: contacts.poinsot_axis(w), COUPLE, lambda out: out.valid),
    ("poinsot zero", lambda w: contacts.poinsot_axis(w), Z6, lambda out: out.valid),
    ("zmp_on_plane in-plane", lambda w: contacts.zmp_on_plane(w, np.zeros(3), [0, 0, 1.0]), IN_PLANE, lambda out: out[1]),
    ("zmp_on_plane zero normal", lambda n: contacts.zmp_on_plane(np.array([0, 0, 5.0, 1, 0, 0]), np.zeros(3), n[:3]),
     Z6, lambda out: out[1]),
    ("global_cop zero", lambda w: contacts.global_cop(jnp.stack([w, w]), np.eye(3)[:2], np.zeros(3), [0, 0, 1.0]), Z6,
     lambda out: out[1]),
    ("stability zero", lambda w: contacts.contact_is_stable(contacts.rectangle(0.2, 0.1), w), Z6, lambda out: out.unilateral),
    ("point contact zero", lambda w: contacts.point_contact_is_stable(contacts.point_contact(np.zeros(3), [0, 0, 1.0]), w[:3]),
     Z6, lambda out: out.unilateral),
])
def test_degenerate_cases_flag_and_have_finite_gradients(name, fn, x, valid):
    out = fn(jnp.asarray(x))
    assert not bool(valid(out)), name
    assert all_finite(out), name

    def scalar(y):
        leaves = [leaf for leaf in jax.tree_util.tree_leaves(fn(y)) if jnp.issubdtype(leaf.dtype, jnp.floating)]
        return sum(jnp.sum(leaf) for leaf in leaves)

    g = jax.grad(scalar)(jnp.asarray(x, jnp.float64))
    assert bool(jnp.all(jnp.isfinite(g))), (name, g)


@pytest.mark.parametrize("name, fn, x", [
    ("minimum_torque f=0", contacts.minimum_torque, COUPLE),
    ("minimum_torque zero", contacts.minimum_torque, Z6),
    ("signed distance at a vertex", lambda p: contacts.polygon_signed_distance(SQUARE, p[:2]), np.array([1.0, 1.0])),
    ("signed distance on an edge", lambda p: contacts.polygon_signed_distance(SQUARE, p[:2]), np.array([1.0, 0.3])),
    ("signed distance, zero-length edge", lambda p: contacts.polygon_signed_distance(
        jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), p), np.array([2.0, 2.0])),
    ("friction margin, f_t = 0", lambda f: contacts.friction_cone_margin(f, 0.5), np.array([0.0, 0.0, 3.0])),
    ("friction margin, f = 0", lambda f: contacts.friction_cone_margin(f, 0.5), np.zeros(3)),
    ("tangent basis, zero normal", contacts.tangent_basis, np.zeros(3)),
    ("traced zero normal", jax.jit(lambda n: contacts.point_contact(np.zeros(3), n).normal), np.zeros(3)),
    ("surface zmp with zero force", lambda w: contacts.zmp(w)[0], Z6),
    ("chebyshev, repeated vertex", lambda v: jnp.concatenate([*contacts.chebyshev_centre(v.reshape(5, 2))[:1],
                                                             contacts.chebyshev_centre(v.reshape(5, 2))[1][None]]),
     np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]).ravel()),
])
def test_guards_give_finite_values_and_gradients(name, fn, x):
    out = fn(jnp.asarray(x))
    assert all_finite(out), name
    assert _grad_finite(fn, x), name


def test_degenerate_values_are_the_documented_fallbacks():
    assert_rel(contacts.minimum_torque(COUPLE), np.sqrt(5.0), 1e-14)  # a couple: same torque everywhere
    assert float(contacts.minimum_torque(Z6)) == 0.0
    assert_rel(contacts.zmp(IN_PLANE)[0], np.zeros(2), 0)
    assert_rel(contacts.poinsot_axis(COUPLE).direction, np.zeros(3), 0)
    assert_rel(contacts.tangent_basis(jnp.zeros(3)), np.eye(3), 0)
    assert float(contacts.polygon_signed_distance(jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]),
                                           jnp.array([0.25, 0.25]))) == pytest.approx(0.25)
    square_dup = jnp.array([[-1.0, -1.0], [1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) + 2.0
    centre, radius = contacts.chebyshev_centre(square_dup)  # the zero-length edge is ignored
    assert_rel(centre, np.array([2.0, 2.0]), 1e-14)
    assert_rel(radius, 1.0, 1e-14)
