"""Friction cones, their linearizations, and the contact-wrench cone of a rectangular foot.

Section 2.2.3 (footnote 2): a planar unilateral contact is stable only if the tangential
forces and the normal moment are within what friction can provide. This module gives those
sets as matrices usable by a QP (the force distribution of eq. 16-17):

* the Coulomb cone ``|f_t| <= mu f_n`` and its margin (:func:`friction_cone_margin`);
* its linearization by a pyramid with ``n`` facets, ``C f <= 0`` (:func:`friction_pyramid`),
  *inscribed* (edges on the cone, so every force it accepts is truly feasible) or
  circumscribed (facets tangent to the cone); and the pyramid's edges (generators);
* the contact-wrench cone (CWC) of a rectangular support area: the set of wrenches
  ``[f; tau]`` (about the surface origin, surface axes) that are sums of forces applied at
  the 4 corners, each inside the 4-sided friction pyramid. Closed form after Caron, Pham and
  Nakamura, "Stability of surface contacts for humanoid robots: closed-form formulae of the
  contact wrench cone for rectangular support areas" (ICRA 2015), re-derived here for our
  conventions (see :func:`rectangle_wrench_cone`); and, for any polygon, the CWC's
  generators (its span form).

Pyramid geometry: with ``n`` facets, facet ``k`` has outward direction ``phi_k = 2 pi k / n``
in the tangent plane (so ``n = 4`` gives the axis-aligned facets ``|f_x|, |f_y| <= mu' f_z``)
and the edges lie at ``theta_k = (2 k + 1) pi / n``. Inscribed: edges at radius ``mu``,
facets at ``mu' = mu cos(pi / n)``. Circumscribed: facets at ``mu' = mu``.

All matrices act on quantities in the contact frame (normal = z) unless stated otherwise;
``*_world`` variants multiply by the frame rotation. The pyramid rows are not normalized.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from wbc_jax.contacts._safe import as_float, expect_shape, safe_normalize, safe_sqrt
from wbc_jax.contacts.surfaces import ContactSurface, PointContact
from wbc_jax.errors import ModelError, ShapeError
from wbc_jax.spatial.rotation import skew

__all__ = [
    "friction_cone_margin",
    "pyramid_mu",
    "friction_pyramid",
    "friction_pyramid_generators",
    "friction_pyramid_margin",
    "tangent_basis",
    "surface_friction_pyramid",
    "point_contact_friction_pyramid",
    "rectangle_wrench_cone",
    "surface_wrench_cone",
    "wrench_cone_generators",
]


def _check_facets(n_facets):
    if not isinstance(n_facets, (int, np.integer)) or n_facets < 3:
        raise ShapeError(f"a friction pyramid needs an integer n_facets >= 3, got {n_facets!r}")


def friction_cone_margin(force, mu):
    """Margin () of the Coulomb cone: ``mu f_z - |f_t|`` (> 0 strictly inside).

    force: (3,) in the contact frame (normal = z). The norm of the tangential force is
    guarded, so the gradient is finite at ``f_t = 0`` (a purely normal force).
    """
    f, mu = as_float(force), as_float(mu)
    expect_shape("force", f, (3,))
    return mu * f[2] - safe_sqrt(f[0] * f[0] + f[1] * f[1])


def pyramid_mu(mu, n_facets: int = 4, inscribed: bool = True):
    """Slope () of the pyramid's facets: ``mu cos(pi / n)`` inscribed, ``mu`` circumscribed."""
    _check_facets(n_facets)
    mu = as_float(mu)
    return mu * float(np.cos(np.pi / n_facets)) if inscribed else mu


def friction_pyramid(mu, n_facets: int = 4, inscribed: bool = True):
    """Linearized friction cone ``C f <= 0``, C: (n_facets, 3), force in the contact frame.

    Row ``k``: ``[cos phi_k, sin phi_k, -mu']`` (see the module doc). For ``mu > 0`` the rows
    imply ``f_z >= 0`` (their sum is ``-n mu' f_z``), so unilaterality is included; with
    ``mu = 0`` they only force ``f_t = 0``.
    """
    mu_f = pyramid_mu(mu, n_facets, inscribed)
    phi = 2 * np.pi * np.arange(n_facets) / n_facets
    ones = jnp.ones(n_facets, mu_f.dtype)
    return jnp.stack([jnp.asarray(np.cos(phi), mu_f.dtype), jnp.asarray(np.sin(phi), mu_f.dtype), -mu_f * ones], -1)


def friction_pyramid_generators(mu, n_facets: int = 4, inscribed: bool = True):
    """Edges (3, n_facets) of the pyramid: column ``k`` is ``[rho cos theta_k, rho sin theta_k, 1]``
    with ``rho = mu`` (inscribed) or ``mu / cos(pi / n)``; the pyramid is their conic hull."""
    _check_facets(n_facets)
    mu = as_float(mu)
    rho = mu if inscribed else mu / float(np.cos(np.pi / n_facets))
    theta = (2 * np.arange(n_facets) + 1) * np.pi / n_facets
    return jnp.stack([rho * jnp.asarray(np.cos(theta), mu.dtype), rho * jnp.asarray(np.sin(theta), mu.dtype),
                      jnp.ones(n_facets, mu.dtype)], 0)


def friction_pyramid_margin(force, mu, n_facets: int = 4, inscribed: bool = True):
    """Margin () of the pyramid: ``-max_k (C f)_k`` (> 0 strictly inside). force: (3,)."""
    f = as_float(force)
    expect_shape("force", f, (3,))
    return -jnp.max(friction_pyramid(mu, n_facets, inscribed) @ f)


def tangent_basis(normal):
    """Rotation (3, 3) whose third column is the unit ``normal`` (3,); the first two span the
    tangent plane. Smooth in ``normal`` away from the switch of helper axis; a zero normal
    gives the identity (finite gradients)."""
    nrm = as_float(normal)
    expect_shape("normal", nrm, (3,))
    ez = jnp.array([0.0, 0.0, 1.0], nrm.dtype)
    n, _ = safe_normalize(nrm, ez)
    helper = jnp.where(jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], n.dtype), jnp.array([0.0, 1.0, 0.0], n.dtype))
    t1, _ = safe_normalize(helper - jnp.dot(helper, n) * n, jnp.array([1.0, 0.0, 0.0], n.dtype))
    t2 = jnp.cross(n, t1)
    return jnp.stack([t1, t2, n], axis=-1)


def surface_friction_pyramid(surface: ContactSurface, n_facets: int = 4, inscribed: bool = True,
                             world: bool = False):
    """Pyramid (n_facets, 3) of a surface's friction ``mu`` for the net force; in surface axes,
    or acting on a world-axes force if ``world`` (``C_S W_R_S^T``)."""
    C = friction_pyramid(surface.mu, n_facets, inscribed)
    return C @ surface.rotation.T if world else C


def point_contact_friction_pyramid(contact: PointContact, n_facets: int = 4, inscribed: bool = True):
    """Pyramid (n_facets, 3) of a point contact, acting on a **world-axes** force; its tangent
    axes are those of :func:`tangent_basis` of the normal."""
    return friction_pyramid(contact.mu, n_facets, inscribed) @ tangent_basis(contact.normal).T


def rectangle_wrench_cone(length, width, mu, centre=(0.0, 0.0), inscribed: bool = True):
    """Contact-wrench cone ``C w <= 0`` of a rectangle, C: (16, 6), ``w = [f; tau]`` (6,) in the
    surface frame, torque about the surface origin.

    The rectangle has ``length`` (x) by ``width`` (y), centred at ``centre`` (2,); every corner
    carries a force in the 4-sided pyramid ``|f_x|, |f_y| <= mu' f_z`` with
    ``mu' = pyramid_mu(mu, 4, inscribed)``. With half sizes ``X = length / 2``,
    ``Y = width / 2`` and the torque ``tau`` about the rectangle's centre, the cone is
    (Caron, Pham, Nakamura 2015, in the ``tau = sum p x f`` convention):

    * ``|f_x| <= mu' f_z``, ``|f_y| <= mu' f_z``                     (rows 0-3, slipping)
    * ``|tau_x| <= Y f_z``, ``|tau_y| <= X f_z``                     (rows 4-7, CoP in the rectangle)
    * ``tau_min <= tau_z <= tau_max`` with                              (rows 8-15, yaw friction)
      ``tau_min = -mu'(X + Y) f_z + |Y f_x - mu' tau_x| + |X f_y - mu' tau_y|``,
      ``tau_max = +mu'(X + Y) f_z - |Y f_x + mu' tau_x| - |X f_y + mu' tau_y|``.

    The torque about the surface origin is mapped to the centre by
    ``tau_c = tau - c x f``. All of length, width, mu and centre may be traced.
    """
    X, Y = 0.5 * as_float(length), 0.5 * as_float(width)
    m = pyramid_mu(mu, 4, inscribed)
    dtype = jnp.result_type(X, Y, m)
    X, Y, m = X.astype(dtype), Y.astype(dtype), m.astype(dtype)
    c = as_float(centre).astype(dtype)
    expect_shape("centre", c, (2,))
    z, o = jnp.zeros((), dtype), jnp.ones((), dtype)
    rows = [
        [o, z, -m, z, z, z], [-o, z, -m, z, z, z],
        [z, o, -m, z, z, z], [z, -o, -m, z, z, z],
        [z, z, -Y, o, z, z], [z, z, -Y, -o, z, z],
        [z, z, -X, z, o, z], [z, z, -X, z, -o, z],
    ]
    for s1 in (1.0, -1.0):  # tau_min - tau_z <= 0
        for s2 in (1.0, -1.0):
            rows.append([s1 * Y, s2 * X, -m * (X + Y), -s1 * m, -s2 * m, -o])
    for s1 in (1.0, -1.0):  # tau_z - tau_max <= 0
        for s2 in (1.0, -1.0):
            rows.append([s1 * Y, s2 * X, -m * (X + Y), s1 * m, s2 * m, o])
    C_c = jnp.stack([jnp.stack(r) for r in rows])  # acts on [f; tau about the centre]
    # tau_c = tau_O - c x f, with c = (cx, cy, 0): w_c = T w_O
    cx = skew(jnp.concatenate([c, jnp.zeros(1, dtype)]))
    T = jnp.block([[jnp.eye(3, dtype=dtype), jnp.zeros((3, 3), dtype)], [-cx, jnp.eye(3, dtype=dtype)]])
    return C_c @ T


def surface_wrench_cone(surface: ContactSurface, inscribed: bool = True, world: bool = False):
    """CWC (16, 6) of a rectangular :class:`ContactSurface` (``kind == "rectangle"``, checked
    statically), for surface-frame wrenches, or for world-axes wrenches about the surface
    origin if ``world``. Dimensions and centre are read from the (possibly traced) vertices."""
    if surface.kind != "rectangle":
        raise ModelError(f"the closed-form contact-wrench cone needs a rectangular surface, got kind "
                         f"{surface.kind!r}; use wrench_cone_generators for a general polygon")
    v = surface.vertices
    expect_shape("rectangle vertices", v, (4, 2))
    C = rectangle_wrench_cone(v[1, 0] - v[0, 0], v[2, 1] - v[1, 1], surface.mu, jnp.mean(v, axis=0), inscribed)
    if world:
        R = surface.rotation
        C = jnp.concatenate([C[:, :3] @ R.T, C[:, 3:] @ R.T], axis=1)
    return C


def wrench_cone_generators(vertices, mu, n_facets: int = 4, inscribed: bool = True):
    """Span form of the CWC of any polygon: G (6, k * n_facets), the CWC is ``{G lam, lam >= 0}``.

    Column ``i * n_facets + j`` is the wrench ``[g_j; p_i x g_j]`` (surface frame, torque about
    the origin) of the pyramid edge ``g_j`` applied at vertex ``p_i = (x_i, y_i, 0)``.
    vertices: (k, 2).
    """
    v = as_float(vertices)
    expect_shape("vertices", v, (None, 2))
    g = friction_pyramid_generators(mu, n_facets, inscribed).astype(v.dtype)  # (3, n)
    p = jnp.concatenate([v, jnp.zeros((v.shape[0], 1), v.dtype)], axis=1)  # (k, 3)
    f = jnp.broadcast_to(g.T[None], (v.shape[0], n_facets, 3))
    tau = jnp.cross(p[:, None, :], f)
    return jnp.concatenate([f, tau], axis=-1).reshape(-1, 6).T
