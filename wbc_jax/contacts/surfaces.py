"""Contact descriptions: planar surfaces (feet) and point contacts (e.g. a forearm on a table).

Frames and names
----------------
A :class:`ContactSurface` has a frame ``S``: ``rotation = W_R_S`` (3, 3), the surface axes in
world axes, and ``origin = W_p_S`` (3,), its origin in world coordinates. The contact plane is
the x-y plane of ``S``; its normal, the z axis of ``S`` (``W_R_S[:, 2]``), points **from the
environment into the body**, so a pushing (unilateral) contact force has a positive normal
component. The support polygon is given by its vertices (k, 2) in the x-y plane of ``S``,
counter-clockwise seen from the tip of the normal.

Wrenches are ``[force; torque]`` (6,), as everywhere in :mod:`wbc_jax`. A *surface-frame*
wrench ``S_w`` has force and torque in ``S`` axes, the torque about ``S``'s origin. A
*world* wrench ``W_w`` has world axes and, unless a reference point is given, its torque
about the surface origin (the robot's convention for a wrench "at frame F").

Both dataclasses are pytrees (``jax.tree_util.register_dataclass``): arrays are leaves (so
surfaces can be stacked and ``vmap``-ped, and differentiated), ``ContactSurface.kind`` is
static metadata (``"rectangle"`` or ``"polygon"``; the closed-form contact-wrench cone
exists for rectangles).

Constructors (:func:`rectangle`, :func:`polygon_surface`, :func:`point_contact`,
:func:`sole_surface`) run on the host and validate their input once.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from wbc_jax.contacts._safe import as_float, expect_shape, safe_normalize
from wbc_jax.contacts.polygon import validate_convex_polygon
from wbc_jax.errors import ModelError, ShapeError, UnknownNameError

__all__ = [
    "ContactSurface",
    "PointContact",
    "rectangle",
    "polygon_surface",
    "point_contact",
    "sole_surface",
    "shift_wrench",
    "wrench_world_to_surface",
    "wrench_surface_to_world",
]


@dataclasses.dataclass(frozen=True)
class ContactSurface:
    """A planar contact: frame ``S`` (``rotation`` W_R_S (3, 3), ``origin`` W_p_S (3,)),
    convex CCW support polygon ``vertices`` (k, 2) in the x-y plane of ``S``, friction
    coefficient ``mu`` (). ``kind`` (static): ``"rectangle"`` (axis-aligned in ``S``, vertices
    ``[(-,-), (+,-), (+,+), (-,+)]`` about the rectangle's centre) or ``"polygon"``."""

    rotation: Any
    origin: Any
    vertices: Any
    mu: Any
    kind: str = "polygon"

    @property
    def normal(self):
        """(3,) unit normal in world axes: the z axis of ``S``."""
        return self.rotation[..., :, 2]

    @property
    def n_vertices(self) -> int:
        return self.vertices.shape[-2]

    def at(self, rotation, origin) -> "ContactSurface":
        """The same polygon and friction with the frame placed at ``W_R_S`` (3, 3), ``W_p_S`` (3,)
        (e.g. the current pose of a sole site from the kinematics)."""
        rotation, origin = as_float(rotation), as_float(origin)
        _check_shape("rotation", rotation, (3, 3))
        _check_shape("origin", origin, (3,))
        return dataclasses.replace(self, rotation=rotation.astype(self.vertices.dtype),
                                   origin=origin.astype(self.vertices.dtype))

    def point_to_world(self, point):
        """World coordinates (3,) of a point (2,) of the contact plane given in ``S``."""
        point = as_float(point)
        return self.origin + self.rotation[:, :2] @ point


@dataclasses.dataclass(frozen=True)
class PointContact:
    """A point contact: ``position`` (3,) and unit ``normal`` (3,) (into the body) in world
    coordinates, friction coefficient ``mu`` (). It transmits a force only."""

    position: Any
    normal: Any
    mu: Any


jax.tree_util.register_dataclass(ContactSurface, data_fields=["rotation", "origin", "vertices", "mu"],
                                 meta_fields=["kind"])
jax.tree_util.register_dataclass(PointContact, data_fields=["position", "normal", "mu"], meta_fields=[])


# ----------------------------------------------------------------------------------------
# constructors (host)
# ----------------------------------------------------------------------------------------
def _check_shape(name, x, shape):
    if jnp.shape(x) != shape:
        raise ShapeError(f"{name} must have shape {shape}, got {jnp.shape(x)}")


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _dtype(dtype):
    return jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)


def _mu(mu, dtype, what):
    mu = as_float(mu, dtype)
    _check_shape(f"{what}: mu", mu, ())
    if _is_concrete(mu) and not (np.isfinite(float(mu)) and float(mu) >= 0):
        raise ModelError(f"{what}: the friction coefficient must be finite and >= 0, got {float(mu)}")
    return mu


def _pose(rotation, origin, dtype, what):
    R = jnp.eye(3, dtype=dtype) if rotation is None else as_float(rotation, dtype)
    o = jnp.zeros(3, dtype) if origin is None else as_float(origin, dtype)
    _check_shape(f"{what}: rotation", R, (3, 3))
    _check_shape(f"{what}: origin", o, (3,))
    if _is_concrete(R):
        Rn = np.asarray(R, dtype=np.float64)
        if not np.allclose(Rn.T @ Rn, np.eye(3), atol=1e-5) or np.linalg.det(Rn) <= 0:
            raise ModelError(f"{what}: rotation is not a proper rotation matrix: {Rn.tolist()}")
    return R, o


def polygon_surface(vertices, mu=1.0, rotation=None, origin=None, *, dtype=None) -> ContactSurface:
    """A planar contact whose support polygon has the given vertices (k, 2) in ``S``.

    The vertices must be concrete, counter-clockwise and strictly convex (checked here, see
    :func:`wbc_jax.contacts.polygon.validate_convex_polygon`; use
    :func:`wbc_jax.contacts.polygon.convex_hull` to order arbitrary points). ``rotation``
    (3, 3) and ``origin`` (3,) default to the identity pose; ``mu`` () >= 0.
    """
    dtype = _dtype(dtype)
    v = validate_convex_polygon(vertices)
    R, o = _pose(rotation, origin, dtype, "polygon_surface")
    return ContactSurface(R, o, jnp.asarray(v, dtype), _mu(mu, dtype, "polygon_surface"), "polygon")


def rectangle(length, width, centre=(0.0, 0.0), mu=1.0, rotation=None, origin=None, *,
              dtype=None) -> ContactSurface:
    """A rectangular contact: ``length`` along the x axis of ``S``, ``width`` along y, centred
    at ``centre`` (2,) of the x-y plane of ``S``. Vertices, counter-clockwise:
    ``centre + [(-l/2, -w/2), (l/2, -w/2), (l/2, w/2), (-l/2, w/2)]``. ``kind = "rectangle"``.
    """
    dtype = _dtype(dtype)
    try:
        length, width = float(length), float(width)
        c = np.asarray(centre, dtype=np.float64)
    except Exception as exc:
        raise ShapeError(f"rectangle: length, width and centre must be concrete numbers ({exc})") from None
    if c.shape != (2,):
        raise ShapeError(f"rectangle: centre must have shape (2,), got {c.shape}")
    if not (length > 0 and width > 0 and np.isfinite(length) and np.isfinite(width)):
        raise ModelError(f"rectangle: length and width must be finite and > 0, got {length}, {width}")
    hl, hw = 0.5 * length, 0.5 * width
    v = c + np.array([[-hl, -hw], [hl, -hw], [hl, hw], [-hl, hw]])
    validate_convex_polygon(v, "rectangle")
    R, o = _pose(rotation, origin, dtype, "rectangle")
    return ContactSurface(R, o, jnp.asarray(v, dtype), _mu(mu, dtype, "rectangle"), "rectangle")


def point_contact(position, normal, mu=1.0, *, dtype=None) -> PointContact:
    """A point contact at ``position`` (3,) with ``normal`` (3,) into the body (normalized here;
    a zero normal is an error when concrete, and becomes +z when traced)."""
    dtype = _dtype(dtype)
    p, nrm = as_float(position, dtype), as_float(normal, dtype)
    _check_shape("point_contact: position", p, (3,))
    _check_shape("point_contact: normal", nrm, (3,))
    if _is_concrete(nrm) and not np.linalg.norm(np.asarray(nrm, np.float64)) > 1e-12:
        raise ModelError(f"point_contact: the normal must be a non-zero vector, got {np.asarray(nrm).tolist()}")
    nrm, _ = safe_normalize(nrm, jnp.array([0.0, 0.0, 1.0], dtype))
    return PointContact(p, nrm, _mu(mu, dtype, "point_contact"))


def _quat2mat(q) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, np.float64))
    return R.reshape(3, 3)


_SIDES = {"left": 0, "l": 0, "right": 1, "r": 1}


def sole_surface(robot, side: str, mu=None, *, dtype=None) -> ContactSurface:
    """A foot's sole as a rectangular :class:`ContactSurface`, in the sole contact frame.

    Reads the generated model: the foot contact's box geom and its contact site (both rigidly
    attached to the foot body; the robot description's ``[[contacts]]`` of kind ``"foot"``,
    :attr:`wbc_jax.Robot.contacts`). The box is expressed in the site frame from the
    body-relative poses (``geom_pos/geom_quat``, ``site_pos/site_quat``), which is the same at
    every configuration; the box face lying in the site's x-y plane is the sole. The surface
    frame is the site frame itself (``rotation = I``, ``origin = 0``): place it in the world
    with ``surface.at(W_R_site, W_p_site)``.

    side: ``"left"``/``"l"`` (the first foot contact) or ``"right"``/``"r"`` (the second), or
    a foot contact's name. mu: friction coefficient; by default the box geom's sliding
    friction in the model.
    """
    feet = robot.contacts_of_kind("foot")
    if side in _SIDES:
        if len(feet) != 2:
            raise ModelError(f"sole_surface({side!r}): the robot {robot.name!r} has {len(feet)} foot contacts in its "
                             "description, not two (left, right)")
        foot = feet[_SIDES[side]]
    else:
        foot = next((c for c in feet if c.name == side), None)
        if foot is None:
            raise UnknownNameError("sole side or foot contact", side, ["left", "right"] + [c.name for c in feet])
    if not foot.geoms:
        raise ModelError(f"sole_surface: foot contact {foot.name!r} has no collision geom")
    m = robot.mj_model
    gname, sname = foot.geoms[0], foot.name
    g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, gname)
    if g < 0:
        raise UnknownNameError("geom", gname, [m.geom(i).name for i in range(m.ngeom)])
    st = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, sname)
    if st < 0:
        raise UnknownNameError("site", sname, [m.site(i).name for i in range(m.nsite)])
    if m.geom_type[g] != mujoco.mjtGeom.mjGEOM_BOX:
        raise ModelError(f"sole_surface: geom {gname!r} is not a box (type {int(m.geom_type[g])})")
    if m.geom_bodyid[g] != m.site_bodyid[st]:
        raise ModelError(f"sole_surface: geom {gname!r} and site {sname!r} are on different bodies")
    R_g, R_s = _quat2mat(m.geom_quat[g]), _quat2mat(m.site_quat[st])
    half = np.asarray(m.geom_size[g], np.float64)
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
    corners_body = m.geom_pos[g] + (signs * half) @ R_g.T  # (8, 3)
    corners = (corners_body - m.site_pos[st]) @ R_s  # in the site frame
    tol = 1e-6 * float(np.max(half))
    face = corners[np.abs(corners[:, 2]) <= tol]
    if len(face) != 4:
        raise ModelError(f"sole_surface: no face of box {gname!r} lies in the x-y plane of site {sname!r} "
                         f"(corner heights {np.round(corners[:, 2], 6).tolist()})")
    if not np.all(corners[:, 2] >= -tol):
        raise ModelError(f"sole_surface: box {gname!r} lies below the plane of site {sname!r} "
                         "(the site z axis must point into the foot)")
    lo, hi = face[:, :2].min(axis=0), face[:, :2].max(axis=0)
    if mu is None:
        mu = float(m.geom_friction[g, 0])
    at_extremes = np.minimum(np.abs(face[:, :2] - lo), np.abs(face[:, :2] - hi)) <= tol
    if np.all(at_extremes):  # the face is axis-aligned in the site frame
        return rectangle(*(hi - lo), centre=0.5 * (lo + hi), mu=mu, dtype=dtype)
    from wbc_jax.contacts.polygon import convex_hull  # a box face rotated within the plane

    return polygon_surface(convex_hull(face[:, :2]), mu=mu, dtype=dtype)


# ----------------------------------------------------------------------------------------
# wrench transformations (JAX)
# ----------------------------------------------------------------------------------------
def shift_wrench(wrench, r):
    """The same wrench (6,) with its torque taken about a point displaced by ``r`` (3,):
    ``[f; tau - r x f]`` (eq. A2, A6). Axes unchanged."""
    w, r = as_float(wrench), as_float(r)
    expect_shape("wrench", w, (6,))
    expect_shape("r", r, (3,))
    f, tau = w[:3], w[3:]
    return jnp.concatenate([f, tau - jnp.cross(r, f)])


def wrench_world_to_surface(surface: ContactSurface, wrench_W, reference_point_W=None):
    """Surface-frame wrench ``S_w`` (6,) (``S`` axes, torque about ``S``'s origin) of a world
    wrench (6,) (world axes; torque about ``reference_point_W`` (3,), by default about the
    surface origin)."""
    w = as_float(wrench_W)
    expect_shape("wrench_W", w, (6,))
    if reference_point_W is not None:
        w = shift_wrench(w, surface.origin - as_float(reference_point_W))
    R = surface.rotation
    return jnp.concatenate([R.T @ w[:3], R.T @ w[3:]])


def wrench_surface_to_world(surface: ContactSurface, wrench_S):
    """World-axes wrench (6,), torque still about the surface origin, of ``S_w`` (6,)."""
    w = as_float(wrench_S)
    expect_shape("wrench_S", w, (6,))
    R = surface.rotation
    return jnp.concatenate([R @ w[:3], R @ w[3:]])
