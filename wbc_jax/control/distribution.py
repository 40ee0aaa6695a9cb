"""Contact-force distribution (Nori et al. 2015, eq. 14-17 and section 4.3).

Frames and names
----------------
Contact ``k`` has a frame ``K``: origin ``points[k] = W_p_K`` (3,) and axes
``rotations[k] = W_R_K`` (3, 3). Its wrench ``K_w_k = [f_k; mu_k]`` (6,) has force and
torque in ``K`` axes, the torque about ``W_p_K``. For a foot, ``K`` is the sole contact frame
moved to the centre of the largest circle inscribed in the sole (:func:`foot_contact_frames`):
the paper expresses foot wrenches there so that penalizing the torque (``f0`` with zero
torque) keeps the CoP near the centre, away from the polygon border (section 4.3). The
stacked decision vector is ``f = [K_w_1; ...; K_w_m]`` (6m,), in the order of eq. 14
chosen by the caller (e.g. ``[w_ra; w_la; w_rf; w_lf]`` in S5).

Centroidal dynamics (eq. 15): ``C f + f_g = Hdot_com`` with ``C = [G_X*_1 ... G_X*_m]`` (6, 6m),
``G_X*_k = [[R_k, 0], [skew(p_k - x_com) R_k, R_k]]`` mapping a contact wrench to
``[force; torque about the CoM]`` in world axes, and ``f_g = [m g; 0]``, ``g = (0, 0, -9.81)``.

Distribution (eq. 16-17): ``f* = argmin ||f - f0||_W^2 s.t. C f + f_g = Hdot*``, whose solution
for a full-rank ``C`` is ``f* = C^{+W} (Hdot* - f_g) + (I - C^{+W} C) f0`` with
``C^{+W} = W^-1 C^T (C W^-1 C^T)^-1``.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from wbc_jax.control.tsid import _clean, _expect, _finite, _float, _fro, default_rcond, default_rtol, pinv
from wbc_jax.errors import ShapeError, UnknownNameError
from wbc_jax.spatial.rotation import skew

__all__ = ["DistributionResult", "centroidal_wrench_map", "distribute_forces", "foot_contact_frames",
           "wrenches_to_world"]


# ----------------------------------------------------------------------------------------
# eq. 15: the centroidal wrench map
# ----------------------------------------------------------------------------------------
def centroidal_wrench_map(com, points, rotations):
    """(6, 6m) ``C`` of eq. 15: block ``k`` is ``G_X*_k = [[R_k, 0], [skew(p_k - com) R_k, R_k]]``.

    com: (3,) ``x_com``. points: (m, 3) contact-frame origins ``W_p_K``. rotations: (m, 3, 3)
    contact-frame axes ``W_R_K``. ``C @ f`` is the total contact wrench
    ``[sum f; sum torque about the CoM]`` in world axes.
    """
    com, points, rotations = _float(com), _float(points), _float(rotations)
    _expect("com", com, (3,))
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError(f"points must have shape (m, 3), got {points.shape}")
    m = points.shape[0]
    _expect("rotations", rotations, (m, 3, 3))
    SR = jnp.einsum("kij,kjl->kil", skew(points - com), rotations)  # (m, 3, 3)
    Z = jnp.zeros_like(rotations)
    blocks = jnp.concatenate([jnp.concatenate([rotations, Z], 2), jnp.concatenate([SR, rotations], 2)], 1)
    return jnp.transpose(blocks, (1, 0, 2)).reshape(6, 6 * m)


def wrenches_to_world(f, points, rotations, frame_points=None):
    """(6m,) the contact wrenches ``f`` (6m,) (``K`` axes, torque about ``points[k]``) in world
    axes with the torque about ``frame_points[k]`` (m, 3) (default ``points[k]``).

    Use it to hand the distributed wrenches to :func:`wbc_jax.control.prioritized_tsid`, whose
    contact Jacobians are those of frames at ``frame_points`` (e.g. the sole sites):
    ``W_w = [R f_k; R mu_k + (p_k - o_k) x R f_k]``.
    """
    f, points, rotations = _float(f), _float(points), _float(rotations)
    m = points.shape[0] if points.ndim == 2 else -1
    _expect("points", points, (m, 3))
    _expect("rotations", rotations, (m, 3, 3))
    _expect("f", f, (6 * m,))
    fk = f.reshape(m, 2, 3)
    force = jnp.einsum("kij,kj->ki", rotations, fk[:, 0])
    torque = jnp.einsum("kij,kj->ki", rotations, fk[:, 1])
    if frame_points is not None:
        frame_points = _float(frame_points)
        _expect("frame_points", frame_points, (m, 3))
        torque = torque + jnp.cross(points - frame_points, force)
    return jnp.concatenate([force, torque], 1).reshape(6 * m)


# ----------------------------------------------------------------------------------------
# eq. 16-17: the distribution
# ----------------------------------------------------------------------------------------
class DistributionResult(NamedTuple):
    """f: (6m,) ``f*`` in contact axes (zero for inactive contacts). ok: () bool, see
    :func:`distribute_forces`. residual: () ``||[C f + f_g - Hdot*; E f - e]||_2`` over the
    active equality rows."""

    f: Any
    ok: Any
    residual: Any


def distribute_forces(C, hdot_star, f_grav, weights, f0, active, equality=None, *, rtol=None, rcond=None):
    """Solve eq. 16: ``f* = argmin ||f - f0||_W^2  s.t.  C f + f_g = Hdot*``, ``E f = e``.

    Args:
      C: (6, 6m) centroidal wrench map (:func:`centroidal_wrench_map`).
      hdot_star: (6,) ``Hdot*_com`` (eq. 13, :func:`wbc_jax.control.momentum_rate_reference`).
      f_grav: (6,) ``f_g = [m g; 0]`` (eq. 15).
      weights: (6m,) the diagonal of ``W`` (> 0).
      f0: (6m,) the reference wrenches (e.g. zero tangential forces and torques, section 4.3).
      active: (m,) bool; an inactive contact gets exactly zero wrench and no column in ``C``.
      equality: optional ``(E (r, 6m), e (r,), eq_active (r,) bool)``: extra equalities
        ``E f = e`` on the rows where ``eq_active`` (e.g. ``w_ra = w_d``, section 4.4).
      rtol: relative residual tolerance of ``ok`` (default :func:`default_rtol`).
      rcond: relative singular-value cut-off of the pseudo-inverse (default
        :func:`default_rcond`).

    Method: with ``D`` the 0/1 mask of the active entries and ``f = D (f0 + W^-1/2 y)``, the
    problem is ``min ||y||^2 s.t. B y = b - A D f0`` with ``A = [C; E]`` (inactive rows
    zeroed), ``b = [Hdot* - f_g; e]`` and ``B = A D W^-1/2``, solved by one SVD pseudo-inverse
    ``y = B^+ (b - A D f0)`` (singular values below ``rcond ||B||_F`` discarded). For a
    full-rank ``C`` and no ``E`` this is exactly eq. 17. Cost: one SVD of a (6 + r, 6m) matrix, ``O((6 + r)^2 6m)``.

    ``ok`` is ``True`` when every input is finite, every weight is positive, the active
    columns of ``C`` have rank 6 (at least one active contact; the six singular values of
    ``C D W^-1/2`` above ``rcond ||B||_F``) and the residual is at most ``rtol max(1, ||b||)``.
    Otherwise (no active contact, rank-deficient ``C``, contradictory equalities, bad
    input) the result is the **least-squares fallback**: the same formula, which then gives
    the minimum-``W``-norm deviation from ``f0`` among the wrenches that minimize the
    constraint residual, computed from the inputs with non-finite entries replaced by zero
    and non-positive weights by one. It is finite, and inactive contacts are still zero.
    """
    C, hdot_star, f_grav = _float(C), _float(hdot_star), _float(f_grav)
    weights, f0 = _float(weights), _float(f0)
    active = jnp.asarray(active)
    if C.ndim != 2 or C.shape[0] != 6 or C.shape[1] % 6 != 0 or C.shape[1] == 0:
        raise ShapeError(f"C must have shape (6, 6m) with m >= 1, got {C.shape}")
    n = C.shape[1]
    m = n // 6
    _expect("hdot_star", hdot_star, (6,))
    _expect("f_grav", f_grav, (6,))
    _expect("weights", weights, (n,))
    _expect("f0", f0, (n,))
    _expect("active", active, (m,))
    dtype = jnp.result_type(C, hdot_star, f_grav, weights, f0)
    inputs = [C, hdot_star, f_grav, weights, f0]
    A, b = C, hdot_star - f_grav
    if equality is not None:
        try:
            E, e, eq_active = equality
        except (TypeError, ValueError):
            raise ShapeError("equality must be a tuple (E (r, 6m), e (r,), eq_active (r,))") from None
        E, e, eq_active = _float(E), _float(e), jnp.asarray(eq_active)
        if E.ndim != 2 or E.shape[1] != n:
            raise ShapeError(f"equality E must have shape (r, {n}), got {E.shape}")
        r = E.shape[0]
        _expect("equality e", e, (r,))
        _expect("equality eq_active", eq_active, (r,))
        inputs += [E, e]
        eq_on = eq_active.astype(bool)
        A = jnp.concatenate([A, jnp.where(eq_on[:, None], E, 0.0)], 0)
        b = jnp.concatenate([b, jnp.where(eq_on, e, 0.0)], 0)
    finite = _finite(*inputs)
    A, b = _clean(A.astype(dtype)), _clean(b.astype(dtype))
    f0 = _clean(f0.astype(dtype))
    w = _clean(weights.astype(dtype))
    w_ok = w > 0
    w = jnp.where(w_ok, w, 1.0)
    rtol = default_rtol(dtype) if rtol is None else rtol
    rcond = default_rcond(dtype) if rcond is None else rcond

    d = jnp.repeat(active.astype(bool), 6).astype(dtype)  # (n,)
    scale = d / jnp.sqrt(w)
    B = A * scale[None, :]
    Bn = jax.lax.stop_gradient(_fro(B))
    y = pinv(B, rcond * Bn) @ (b - A @ (d * f0))
    f = d * f0 + scale * y

    s = jnp.linalg.svd(jax.lax.stop_gradient(B[:6]), compute_uv=False)  # (6,) descending; only for ``ok``
    full_rank = s[5] > rcond * Bn
    res = A @ f - b
    residual = _fro(res)
    small = residual <= rtol * jnp.maximum(1.0, _fro(b))
    ok = finite & jnp.all(w_ok) & full_rank & small
    return DistributionResult(f, ok, residual)


# ----------------------------------------------------------------------------------------
# section 4.3: foot wrenches at the centre of the largest inscribed circle
# ----------------------------------------------------------------------------------------
_SIDES = {"left": "l", "l": "l", "right": "r", "r": "r"}


def foot_contact_frames(robot, state, side: str, surface=None):
    """World ``(point (3,), rotation (3, 3))`` of the frame in which a foot wrench is expressed.

    ``rotation = W_R_sole`` is the pose of the site ``{l,r}_sole_contact`` (its z axis is the
    sole normal, into the foot); ``point`` is the centre of the largest circle inscribed in
    the sole polygon (:func:`wbc_jax.contacts.chebyshev_centre` of
    :func:`wbc_jax.contacts.sole_surface`), ``W_p_sole + W_R_sole[:, :2] c``.
    side: ``"left"``/``"l"``/``"right"``/``"r"``. surface: optional
    :class:`wbc_jax.contacts.ContactSurface` in the site frame to use instead of the model's
    sole box.
    """
    from wbc_jax.contacts import chebyshev_centre, sole_surface
    from wbc_jax.dynamics import frame_pose

    s = _SIDES.get(side)
    if s is None:
        raise UnknownNameError("sole side", side, ["left", "right"])
    if surface is None:
        surface = sole_surface(robot, side)
    H = frame_pose(robot, state, f"{s}_sole_contact")
    R, p = H[:3, :3], H[:3, 3]
    c, _ = chebyshev_centre(surface.vertices)
    c = c.astype(p.dtype)
    return p + R[:, :2] @ c, R
