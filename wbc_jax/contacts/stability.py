"""CoP, Poinsot axis, ZMP, FRI, global CoP and the stability test of a planar contact.

Paper: Nori et al. 2015, sections 2.1-2.3 and appendices A and B. Wrenches are
``[force; torque]`` (6,). Unless a name says ``_world``, a wrench is in a contact-surface
frame ``S`` (axes of ``S``, torque about its origin; the contact plane is ``z = 0`` and the
normal ``+z`` points into the body), see :mod:`wbc_jax.contacts.surfaces`.

What is what
------------
* Poinsot (central) axis of a wrench (eq. A1, A4): the line where the wrench reduces to a
  force plus a torque parallel to it; on it the torque norm is minimal (eq. A5).
* CoP exists iff the net force is orthogonal to the net torque (App. A.2), and the valid
  CoPs are then the points of the Poinsot axis.
* ZMP, zero *tipping*-moment point (eq. A6-A7): the point of a plane about which the
  torque is normal to the plane. For a planar contact it is the CoP (section 2.2.2, after
  Sardain and Bessonnet): it is where the Poinsot axis of the *pressure* wrench meets the
  plane, and, for a unilateral contact, a convex combination of the contact points (A8-A9).
* FRI of a body (section 2.2.3): the zero-tipping-moment point, on the contact plane, of
  ``-w_0``, where ``w_0 = [f_0; mu_0]`` is the sum of all non-contact wrenches on the body
  (gravity, inertial and joint forces). The contact is stable iff it can balance ``-w_0``:
  then ``w_c = -w_0`` and the FRI is the contact's CoP. Unlike the CoP, the FRI can leave
  the support polygon, and does so when the body starts to rotate.

Degenerate inputs (no normal force, a force in the plane, a zero force or normal) return
finite values with a ``valid = False`` flag; the divisions are guarded with the
double-``where`` so that gradients are finite as well. ``eps`` is an absolute threshold on
the force (N) below which a quantity is declared undefined.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

from wbc_jax.contacts._safe import as_float, expect_shape, safe_divide, safe_norm, safe_normalize
from wbc_jax.contacts.cones import friction_cone_margin, friction_pyramid_margin, tangent_basis
from wbc_jax.contacts.polygon import polygon_signed_distance
from wbc_jax.contacts.surfaces import ContactSurface, PointContact, wrench_world_to_surface

__all__ = [
    "DEFAULT_EPS",
    "PoinsotAxis",
    "ContactStability",
    "PointContactStability",
    "poinsot_axis",
    "minimum_torque",
    "cop_exists",
    "zmp",
    "zmp_on_plane",
    "cop",
    "cop_world",
    "fri",
    "fri_world",
    "global_cop",
    "global_cop_surfaces",
    "contact_is_stable",
    "contact_is_stable_world",
    "point_contact_is_stable",
]

DEFAULT_EPS = 1e-9


def _wrench(w):
    w = as_float(w)
    expect_shape("wrench", w, (6,))
    return w[:3], w[3:]


# ----------------------------------------------------------------------------------------
# Poinsot axis and CoP existence (Appendix A)
# ----------------------------------------------------------------------------------------
class PoinsotAxis(NamedTuple):
    """The central axis ``{point + lam direction}`` of a wrench (eq. A1, A4).

    point (3,): the axis point closest to the torque's reference point ``A``,
    ``q = f x mu / |f|^2``, relative to ``A``. direction (3,): ``omega = f / |f|``.
    lambda_f (): ``|f|``. lambda_mu (): ``f . mu / |f|``, the torque along the axis (its
    absolute value is the minimum torque norm, eq. A5). valid: ``|f| > eps``; otherwise
    (a pure couple) everything is 0.
    """

    point: Any
    direction: Any
    lambda_f: Any
    lambda_mu: Any
    valid: Any


def poinsot_axis(wrench, eps=DEFAULT_EPS) -> PoinsotAxis:
    """Poinsot axis of ``wrench`` (6,) = ``[f; mu]`` with ``mu`` about a point ``A`` (eq. A1, A4).

    Any axes; the returned point is relative to ``A`` in the same axes.
    """
    f, mu = _wrench(wrench)
    nf, _ = safe_norm(f)
    ok = nf > eps
    point = safe_divide(jnp.cross(f, mu), nf * nf, ok)
    direction = safe_divide(f, nf, ok)
    lambda_mu = safe_divide(jnp.dot(f, mu), nf, ok)
    return PoinsotAxis(point, direction, jnp.where(ok, nf, 0.0), lambda_mu, ok)


def minimum_torque(wrench, eps=DEFAULT_EPS):
    """Minimum over all points of the torque norm () of ``wrench`` (6,) (eq. A3, A5).

    ``|f . mu| / |f|`` (the torque on the Poinsot axis); for a pure couple (``|f| <= eps``)
    the torque is the same everywhere and this is ``|mu|``. Finite gradients at ``f = 0`` and
    ``mu = 0``.
    """
    _, mu = _wrench(wrench)
    axis = poinsot_axis(wrench, eps)
    return jnp.where(axis.valid, jnp.abs(axis.lambda_mu), safe_norm(mu)[0])


def cop_exists(wrench, rtol=1e-6, eps=DEFAULT_EPS):
    """Whether a CoP exists for ``wrench`` (6,) (App. A.2): a non-zero force (``|f| > eps``)
    orthogonal to the torque, ``|f . mu| <= rtol |f| |mu|``. Returns a bool ()."""
    f, mu = _wrench(wrench)
    nf, nm = safe_norm(f)[0], safe_norm(mu)[0]
    return (nf > eps) & (jnp.abs(jnp.dot(f, mu)) <= rtol * nf * nm)


# ----------------------------------------------------------------------------------------
# ZMP / CoP / FRI (sections 2.2.2-2.2.3, Appendix B.1)
# ----------------------------------------------------------------------------------------
def zmp(wrench, eps=DEFAULT_EPS):
    """Zero tipping moment point (2,) on the plane ``z = 0`` of the wrench's frame (eq. A7).

    ``[-mu_y / f_z, mu_x / f_z]`` for ``wrench`` (6,) with torque about the frame origin.
    Returns ``(point, valid)``, ``valid = |f_z| > eps``; the point is 0 when not valid.
    """
    f, mu = _wrench(wrench)
    ok = jnp.abs(f[2]) > eps
    return safe_divide(jnp.stack([-mu[1], mu[0]]), f[2], ok), ok


def _plane_zmp(f, tau, normal, eps):
    n, n_ok = safe_normalize(normal, jnp.zeros_like(normal))
    fn = jnp.dot(n, f)
    ok = n_ok & (jnp.abs(fn) > eps)
    return safe_divide(jnp.cross(n, tau), fn, ok), fn, n_ok


def zmp_on_plane(wrench, plane_point, plane_normal, eps=DEFAULT_EPS):
    """Zero tipping moment point (3,) on an arbitrary plane, world coordinates (eq. A6-A7).

    wrench (6,): world axes, torque about ``plane_point`` (3,). plane_normal (3,) need not be
    unit. The point is ``plane_point + n x tau / (n . f)``: there the torque is along ``n``.
    Returns ``(point, valid)``; ``valid`` needs ``|n . f| > eps`` and a non-zero normal.
    """
    f, tau = _wrench(wrench)
    p0 = as_float(plane_point)
    r, fn, n_ok = _plane_zmp(f, tau, as_float(plane_normal), eps)
    return p0 + r, n_ok & (jnp.abs(fn) > eps)


def cop(wrench, eps=DEFAULT_EPS):
    """CoP (2,) of a planar unilateral contact from its surface-frame wrench (6,).

    The CoP of the contact's pressure field: the ZMP of the contact wrench (section 2.2.2,
    eq. A7-A9), equal to the intersection of the Poinsot axis with the plane whenever a CoP
    exists (:func:`cop_exists`). Tangential forces and the normal torque do not move it.
    Returns ``(point, valid)`` with ``valid = f_z > eps``: a unilateral contact pushes.
    """
    f, _ = _wrench(wrench)
    point, _ = zmp(wrench, eps)
    return point, f[2] > eps


def cop_world(surface: ContactSurface, wrench_W, reference_point_W=None, eps=DEFAULT_EPS):
    """CoP (3,), world coordinates, of a world-axes contact wrench (6,) on ``surface``.

    The torque is about ``reference_point_W`` (3,), by default about the surface origin.
    Returns ``(point, valid)``; see :func:`cop`.
    """
    p, ok = cop(wrench_world_to_surface(surface, wrench_W, reference_point_W), eps)
    return surface.point_to_world(p), ok


def fri(wrench0, eps=DEFAULT_EPS):
    """Foot rotation indicator (2,) of a body on the plane ``z = 0`` of frame ``S`` (sec. 2.2.3).

    wrench0 (6,): ``w_0 = [f_0; mu_0]``, the resultant of all non-contact wrenches on the body
    (surface frame, torque about its origin). The FRI is the zero tipping moment point of
    ``-w_0``, i.e. the CoP the contact would need to hold the body still. Returns
    ``(point, valid)``, ``valid = -f_0z > eps`` (the contact would have to push).
    """
    f0, _ = _wrench(wrench0)
    point, _ = zmp(-as_float(wrench0), eps)
    return point, -f0[2] > eps


def fri_world(surface: ContactSurface, wrench0_W, reference_point_W=None, eps=DEFAULT_EPS):
    """FRI (3,), world coordinates, from a world-axes non-contact wrench ``w_0`` (6,) (torque
    about ``reference_point_W``, default the surface origin). Returns ``(point, valid)``."""
    p, ok = fri(wrench_world_to_surface(surface, wrench0_W, reference_point_W), eps)
    return surface.point_to_world(p), ok


def global_cop(wrenches_W, points_W, plane_point, plane_normal, eps=DEFAULT_EPS):
    """Global CoP (3,) of several coplanar contacts (section 2.3.1), world coordinates.

    wrenches_W (m, 6): contact wrenches, world axes, wrench ``i`` with its torque about
    ``points_W[i]`` (m, 3) (e.g. each contact frame's origin). The wrenches are summed about
    ``plane_point`` (3,) and the ZMP of the sum on the plane is returned (eq. A7). Returns
    ``(point, valid)``, ``valid``: total normal force ``> eps`` (along ``plane_normal``).
    Appendix B shows this point may lie in the support hull while each contact tips.
    """
    w, p = as_float(wrenches_W), as_float(points_W)
    expect_shape("wrenches_W", w, (None, 6))
    expect_shape("points_W", p, (w.shape[0], 3))
    p0 = as_float(plane_point)
    f, tau = w[:, :3], w[:, 3:]
    F = jnp.sum(f, axis=0)
    T = jnp.sum(tau + jnp.cross(p - p0, f), axis=0)  # tau about p0 = tau_i - (p0 - p_i) x f_i
    r, fn, n_ok = _plane_zmp(F, T, as_float(plane_normal), eps)
    return p0 + r, n_ok & (fn > eps)


def global_cop_surfaces(surfaces: ContactSurface, wrenches_S, eps=DEFAULT_EPS):
    """Global CoP (3,) of coplanar contacts given as a stacked :class:`ContactSurface` (leading
    axis m, e.g. ``jax.tree.map(lambda *x: jnp.stack(x), left, right)``) and their
    surface-frame wrenches (m, 6). The plane is that of the first surface. Returns
    ``(point, valid)``; see :func:`global_cop`."""
    w = as_float(wrenches_S)
    R = surfaces.rotation  # (m, 3, 3)
    expect_shape("surfaces.rotation (stacked)", R, (None, 3, 3))
    expect_shape("wrenches_S", w, (R.shape[0], 6))
    f_W = jnp.einsum("mij,mj->mi", R, w[:, :3])
    tau_W = jnp.einsum("mij,mj->mi", R, w[:, 3:])
    return global_cop(jnp.concatenate([f_W, tau_W], axis=1), surfaces.origin, surfaces.origin[0],
                      R[0, :, 2], eps)


# ----------------------------------------------------------------------------------------
# stability of one contact (sections 2.2.1, 2.2.3)
# ----------------------------------------------------------------------------------------
class ContactStability(NamedTuple):
    """Result of :func:`contact_is_stable`. Booleans () and margins (), positive = inside.

    stable: all three conditions. unilateral: ``f_z > eps``. cop_inside: the CoP (= FRI of the
    body when ``w_c = -w_0``) lies in the support polygon. friction_ok: the force lies in the
    friction cone (or pyramid). cop (2,): the CoP in the surface frame (0 when undefined).
    cop_margin: signed distance of the CoP to the polygon border (m). friction_margin:
    ``mu f_z - |f_t|`` (cone) or ``-max(C f)`` (pyramid), in N. normal_force: ``f_z``.
    """

    stable: Any
    unilateral: Any
    cop_inside: Any
    friction_ok: Any
    cop: Any
    cop_margin: Any
    friction_margin: Any
    normal_force: Any


def contact_is_stable(surface: ContactSurface, wrench, *, n_facets=None, inscribed: bool = True,
                      eps=DEFAULT_EPS) -> ContactStability:
    """Stability of a planar unilateral contact under the contact wrench ``wrench`` (6,)
    (surface frame, torque about the surface origin) (sections 2.2.1 and 2.2.3).

    Stable iff the contact pushes (``f_z > eps``), its CoP lies in the support polygon and
    the force is inside the friction cone: the exact Coulomb cone by default, or the
    ``n_facets`` pyramid (static int; ``inscribed`` as in
    :func:`wbc_jax.contacts.cones.friction_pyramid`). To test a body subject to a non-contact
    wrench ``w_0``, pass ``-w_0`` (then the CoP tested is the body's FRI). The normal torque
    is not tested here; for a rectangle use the contact-wrench cone
    (:func:`wbc_jax.contacts.cones.surface_wrench_cone`).
    """
    f, _ = _wrench(wrench)
    point, ok = cop(wrench, eps)
    margin = polygon_signed_distance(surface.vertices, point)
    if n_facets is None:
        fmargin = friction_cone_margin(f, surface.mu)
    else:
        fmargin = friction_pyramid_margin(f, surface.mu, n_facets, inscribed)
    cop_inside = ok & (margin >= 0)
    friction_ok = ok & (fmargin >= 0)
    return ContactStability(ok & cop_inside & friction_ok, ok, cop_inside, friction_ok, point, margin,
                            fmargin, f[2])


def contact_is_stable_world(surface: ContactSurface, wrench_W, reference_point_W=None, **kwargs) -> ContactStability:
    """:func:`contact_is_stable` for a world-axes wrench (6,) with its torque about
    ``reference_point_W`` (3,) (default: the surface origin). ``cop`` is in the surface frame."""
    return contact_is_stable(surface, wrench_world_to_surface(surface, wrench_W, reference_point_W), **kwargs)


class PointContactStability(NamedTuple):
    """Result of :func:`point_contact_is_stable`: stable, unilateral, friction_ok (bool ()),
    normal_force (), friction_margin () (N, positive inside)."""

    stable: Any
    unilateral: Any
    friction_ok: Any
    normal_force: Any
    friction_margin: Any


def point_contact_is_stable(contact: PointContact, force_W, *, n_facets=None, inscribed: bool = True,
                            eps=DEFAULT_EPS) -> PointContactStability:
    """Stability of a point contact under the world-axes force ``force_W`` (3,): the force
    pushes along the normal (``> eps``) and lies in the friction cone (exact, or the
    ``n_facets`` pyramid about the axes of :func:`wbc_jax.contacts.cones.tangent_basis`)."""
    fw = as_float(force_W)
    expect_shape("force_W", fw, (3,))
    f = tangent_basis(contact.normal).T @ fw
    if n_facets is None:
        fmargin = friction_cone_margin(f, contact.mu)
    else:
        fmargin = friction_pyramid_margin(f, contact.mu, n_facets, inscribed)
    uni = f[2] > eps
    fok = uni & (fmargin >= 0)
    return PointContactStability(uni & fok, uni, fok, f[2], fmargin)
