"""Convex support polygons: validation, half-planes, signed distance, Chebyshev centre.

A polygon is an array of vertices ``(k, 2)`` in the x-y plane of a contact-surface frame,
**counter-clockwise** and **strictly convex** (no repeated or collinear consecutive
vertices). :func:`validate_convex_polygon` checks that on the host, once, when a surface is
built; the JAX functions below assume it and never branch on values.

Edge ``i`` joins vertex ``i`` to vertex ``i + 1`` (cyclically). Its outward unit normal is
``n_i = (e_y, -e_x) / |e|`` with ``e = v_{i+1} - v_i``, and the polygon is
``{p : n_i . p <= b_i for all i}`` with ``b_i = n_i . v_i``.

Used for the stability test of section 2.2.3 (the CoP / FRI must lie in the support
polygon, the "contact convex hull") and for a stability margin: the signed distance of the
CoP to the border, and the largest inscribed circle (the point with the largest margin).
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np

from wbc_jax.contacts._safe import as_float, expect_shape, safe_sqrt, tiny
from wbc_jax.errors import ModelError, ShapeError

__all__ = [
    "validate_convex_polygon",
    "convex_hull",
    "polygon_halfplanes",
    "polygon_signed_distance",
    "point_in_polygon",
    "chebyshev_centre",
]


# ----------------------------------------------------------------------------------------
# host side
# ----------------------------------------------------------------------------------------
def validate_convex_polygon(vertices, what: str = "support polygon") -> np.ndarray:
    """Check on the host that ``vertices`` (k, 2) form a strictly convex CCW polygon.

    Returns the vertices as a float64 numpy array. Raises :class:`wbc_jax.errors.ShapeError`
    for a wrong shape and :class:`wbc_jax.errors.ModelError` (naming the offending vertex)
    for non-finite values, coincident or collinear vertices, clockwise order, a non-convex
    or a self-intersecting polygon. ``vertices`` must be concrete (not traced).
    """
    try:
        v = np.asarray(vertices, dtype=np.float64)
    except Exception as exc:  # a tracer, ragged lists, ...
        raise ShapeError(f"{what}: vertices must be a concrete (k, 2) array of numbers ({exc})") from None
    if v.ndim != 2 or v.shape[1] != 2:
        raise ShapeError(f"{what}: vertices must have shape (k, 2), got {v.shape}")
    k = v.shape[0]
    if k < 3:
        raise ShapeError(f"{what}: a polygon needs at least 3 vertices, got {k}")
    if not np.all(np.isfinite(v)):
        raise ModelError(f"{what}: vertices are not all finite: {v.tolist()}")
    scale = float(np.max(np.ptp(v, axis=0)))
    if scale <= 0.0:
        raise ModelError(f"{what}: all {k} vertices coincide at {v[0].tolist()}")
    e = np.roll(v, -1, axis=0) - v  # edge i: v[i] -> v[i+1]
    elen = np.linalg.norm(e, axis=1)
    for i in range(k):
        if elen[i] <= 1e-12 * scale:
            raise ModelError(f"{what}: vertices {i} and {(i + 1) % k} coincide ({v[i].tolist()})")
    e_in = np.roll(e, 1, axis=0)  # edge arriving at vertex i
    turn_sin = (e_in[:, 0] * e[:, 1] - e_in[:, 1] * e[:, 0]) / (elen * np.roll(elen, 1))
    turn_cos = np.sum(e_in * e, axis=1) / (elen * np.roll(elen, 1))
    tol = 1e-9
    for i in range(k):
        if abs(turn_sin[i]) <= tol:
            how = "is collinear with its neighbours; remove it" if turn_cos[i] > 0 else "folds the border back"
            raise ModelError(f"{what}: vertex {i} {v[i].tolist()} {how}")
    winding = np.sum(np.arctan2(turn_sin, turn_cos)) / (2 * np.pi)
    if np.all(turn_sin < 0) and abs(winding + 1) < 1e-6:
        raise ModelError(f"{what}: vertices are ordered clockwise; give them counter-clockwise "
                         f"(reverse the order)")
    bad = np.flatnonzero(turn_sin < 0)
    if bad.size:
        i = int(bad[0])
        raise ModelError(f"{what}: polygon is not convex: it turns clockwise at vertex {i} {v[i].tolist()}")
    if abs(winding - 1) > 1e-6:
        raise ModelError(f"{what}: polygon is self-intersecting (it winds {winding:.3g} times around)")
    return v


def convex_hull(points) -> np.ndarray:
    """Host helper: the convex hull (m, 2) of planar points (n, 2), counter-clockwise.

    Andrew's monotone chain; collinear points on the hull are dropped, so the result passes
    :func:`validate_convex_polygon` (when the points are not all collinear). Use it to build
    the support polygon of several coplanar contacts from all their vertices.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ShapeError(f"convex_hull: points must have shape (n, 2), got {p.shape}")
    p = np.unique(p, axis=0)  # sorted by x then y
    if len(p) < 3:
        raise ModelError(f"convex_hull: needs at least 3 distinct points, got {len(p)}")
    scale = float(np.max(np.ptp(p, axis=0)))

    def half(pts):
        out = []
        for q in pts:
            while len(out) >= 2:
                a, b = out[-2], out[-1]
                if (b[0] - a[0]) * (q[1] - a[1]) - (b[1] - a[1]) * (q[0] - a[0]) > 1e-12 * scale ** 2:
                    break
                out.pop()
            out.append(q)
        return out

    lower, upper = half(p), half(p[::-1])
    hull = np.array(lower[:-1] + upper[:-1])
    if len(hull) < 3:
        raise ModelError("convex_hull: the points are collinear")
    return hull


# ----------------------------------------------------------------------------------------
# JAX side (pure, differentiable, one polygon; vmap for batches)
# ----------------------------------------------------------------------------------------
def polygon_halfplanes(vertices):
    """Outward unit edge normals ``n`` (k, 2) and offsets ``b`` (k,): inside iff ``n p <= b``.

    A zero-length edge (impossible for a validated polygon) gets ``n = 0, b = 0``.
    """
    v = as_float(vertices)
    expect_shape("vertices", v, (None, 2))
    e = jnp.roll(v, -1, axis=-2) - v
    e2 = jnp.sum(e * e, axis=-1)
    ok = e2 > tiny(e2.dtype)
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, e2, 1.0)), 0.0)
    n = jnp.stack([e[..., 1], -e[..., 0]], axis=-1) * inv[..., None]
    b = jnp.sum(n * v, axis=-1)
    return n, b


def polygon_signed_distance(vertices, point):
    """Signed Euclidean distance () of ``point`` (2,) to the border of a convex CCW polygon.

    Positive inside (the distance to the nearest edge line, which for a convex polygon is the
    distance to the border), negative outside (minus the distance to the nearest edge
    segment), zero on the border. Finite with finite gradients everywhere, including at a
    vertex and on the border.

    vertices: (k, 2) counter-clockwise, convex. point: (2,).
    """
    v, p = as_float(vertices), as_float(point)
    expect_shape("vertices", v, (None, 2))
    expect_shape("point", p, (2,))
    n, b = polygon_halfplanes(v)
    d_line = b - n @ p  # (k,) distance to each edge line, positive on the inner side
    e = jnp.roll(v, -1, axis=-2) - v
    e2 = jnp.sum(e * e, axis=-1)
    ok = e2 > tiny(e2.dtype)
    rel = p - v
    t = jnp.clip(jnp.where(ok, jnp.sum(rel * e, axis=-1) / jnp.where(ok, e2, 1.0), 0.0), 0.0, 1.0)
    q = rel - t[:, None] * e
    d_seg = safe_sqrt(jnp.min(jnp.sum(q * q, axis=-1)))
    # a zero-length edge has n = 0, so its line distance is 0: exclude it from the minimum
    big = jnp.finfo(d_line.dtype).max
    d_line = jnp.where(ok, d_line, big)
    inside = jnp.all(d_line >= 0)
    return jnp.where(inside, jnp.min(d_line), -d_seg)


def point_in_polygon(vertices, point, margin=0.0):
    """Whether ``point`` (2,) lies in the convex CCW polygon ``vertices`` (k, 2), at least
    ``margin`` from its border (a negative margin enlarges the polygon). Returns a bool ()."""
    return polygon_signed_distance(vertices, point) >= margin


def chebyshev_centre(vertices):
    """Centre (2,) and radius () of the largest circle inscribed in a convex CCW polygon.

    The Chebyshev centre solves the linear program ``max r  s.t.  n_i c + r <= b_i``. In the
    plane an optimal vertex of that LP has (at least) three active edges, so the solution is
    found exactly by enumerating every triple of edges (a 3x3 linear system each; ``k choose
    3`` of them, static), keeping the feasible ones and taking the largest radius. When the
    optimum is not unique (e.g. a rectangle, whose optimal centres form a segment along its
    long axis) the optimal set is a segment whose end points are among the enumerated
    solutions; the midpoint of that segment is returned, so a rectangle gives its centre.
    Pure JAX, differentiable almost everywhere; no iterations, no tolerance to tune.
    Zero-length edges (possible only for traced, unvalidated vertices) are ignored.

    vertices: (k, 2), k >= 3, counter-clockwise and strictly convex.
    """
    v = as_float(vertices)
    expect_shape("vertices", v, (None, 2))
    if v.shape[0] < 3:
        raise ShapeError(f"a polygon needs at least 3 vertices, got {v.shape[0]}")
    k = v.shape[0]
    n, b = polygon_halfplanes(v)
    edge_ok = jnp.sum(n * n, axis=-1) > 0.5  # a zero-length edge (n = 0) constrains nothing
    idx = np.array(list(itertools.combinations(range(k), 3)))  # (T, 3), static
    A = jnp.concatenate([n[idx], jnp.ones(idx.shape + (1,), v.dtype)], axis=-1)  # (T, 3, 3)
    rhs = b[idx]  # (T, 3)
    det = jnp.linalg.det(A)
    # unit normals: |det| is O(1) unless two normals coincide
    ok = (jnp.abs(det) > 1e-6) & jnp.all(edge_ok[idx], axis=1)
    A_safe = jnp.where(ok[:, None, None], A, jnp.eye(3, dtype=v.dtype))
    x = jnp.linalg.solve(A_safe, rhs[..., None])[..., 0]
    c, r = x[:, :2], x[:, 2]
    slack = b[None, :] - c @ n.T - r[:, None]  # (T, k)
    scale = jnp.max(jnp.abs(v - jnp.mean(v, axis=0)))
    tol = 64 * jnp.finfo(v.dtype).eps * scale
    feasible = ok & jnp.all((slack >= -tol) | ~edge_ok[None, :], axis=1) & (r >= -tol)
    r_best = jnp.max(jnp.where(feasible, r, -jnp.inf))
    opt = feasible & (r >= r_best - tol)
    # the optimal set is a point or a segment: find its two end points (farthest pair)
    p0 = c[jnp.argmax(opt)]
    e1 = c[jnp.argmax(jnp.where(opt, jnp.sum((c - p0) ** 2, axis=1), -1.0))]
    e2 = c[jnp.argmax(jnp.where(opt, jnp.sum((c - e1) ** 2, axis=1), -1.0))]
    centre = 0.5 * (e1 + e2)
    radius = jnp.min(jnp.where(edge_ok, b - n @ centre, jnp.finfo(v.dtype).max))
    return centre, radius
