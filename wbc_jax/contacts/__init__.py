"""Contact geometry (Nori et al. 2015, section 2 and appendices A-B).

One contact per call, pure JAX, differentiable, float32 or float64; batch with ``jax.vmap``.

* :mod:`~wbc_jax.contacts.surfaces`: :class:`ContactSurface` (planar, convex polygon,
  friction), :class:`PointContact`, host constructors (:func:`rectangle`,
  :func:`polygon_surface`, :func:`point_contact`, :func:`sole_surface` for the iCub soles)
  and wrench frame changes.
* :mod:`~wbc_jax.contacts.stability`: Poinsot axis (eq. A1-A5), CoP existence (A.2), ZMP
  (A6-A7), CoP, FRI (2.2.3), global CoP (2.3.1), :func:`contact_is_stable`.
* :mod:`~wbc_jax.contacts.polygon`: convexity checks, signed distance to the border,
  Chebyshev centre, convex hull.
* :mod:`~wbc_jax.contacts.cones`: friction cone and pyramids ``C f <= 0``, the closed-form
  contact-wrench cone of a rectangle ``C w <= 0`` and the span form for any polygon.
"""

from wbc_jax.contacts.cones import (  # noqa: F401
    friction_cone_margin,
    friction_pyramid,
    friction_pyramid_generators,
    friction_pyramid_margin,
    point_contact_friction_pyramid,
    pyramid_mu,
    rectangle_wrench_cone,
    surface_friction_pyramid,
    surface_wrench_cone,
    tangent_basis,
    wrench_cone_generators,
)
from wbc_jax.contacts.polygon import (  # noqa: F401
    chebyshev_centre,
    convex_hull,
    point_in_polygon,
    polygon_halfplanes,
    polygon_signed_distance,
    validate_convex_polygon,
)
from wbc_jax.contacts.stability import (  # noqa: F401
    DEFAULT_EPS,
    ContactStability,
    PoinsotAxis,
    PointContactStability,
    contact_is_stable,
    contact_is_stable_world,
    cop,
    cop_exists,
    cop_world,
    fri,
    fri_world,
    global_cop,
    global_cop_surfaces,
    minimum_torque,
    point_contact_is_stable,
    poinsot_axis,
    zmp,
    zmp_on_plane,
)
from wbc_jax.contacts.surfaces import (  # noqa: F401
    ContactSurface,
    PointContact,
    point_contact,
    polygon_surface,
    rectangle,
    shift_wrench,
    sole_surface,
    wrench_surface_to_world,
    wrench_world_to_surface,
)
