"""Rotations and 3D algebra in JAX. Quaternions are ``wxyz`` (MuJoCo's order)."""

from __future__ import annotations

import jax.numpy as jnp


def skew(v):
    """``skew(v) @ w == cross(v, w)``; v: (..., 3) -> (..., 3, 3)."""
    z = jnp.zeros_like(v[..., 0])
    return jnp.stack([
        jnp.stack([z, -v[..., 2], v[..., 1]], -1),
        jnp.stack([v[..., 2], z, -v[..., 0]], -1),
        jnp.stack([-v[..., 1], v[..., 0], z], -1),
    ], -2)


def quat_normalize(q):
    """Unit quaternion; a zero or non-finite one becomes the identity (safe in gradients)."""
    n2 = jnp.sum(q * q, axis=-1, keepdims=True)
    ok = jnp.isfinite(n2) & (n2 > 1e-12)
    safe = jnp.where(ok, q, jnp.array([1.0, 0.0, 0.0, 0.0], dtype=q.dtype))
    return safe / jnp.sqrt(jnp.sum(safe * safe, axis=-1, keepdims=True))


def quat_to_matrix(q):
    """Rotation matrix (..., 3, 3) of a unit quaternion (..., 4), wxyz."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_multiply(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], -1)


def quat_integrate(q, omega_world, dt):
    """Quaternion after rotating for ``dt`` at constant world-axes angular velocity."""
    angle = jnp.linalg.norm(omega_world, axis=-1, keepdims=True) * dt
    half = 0.5 * angle
    # sin(half)/|omega| written so that it is smooth at omega = 0
    safe = jnp.where(angle > 1e-12, angle, 1.0)
    s = jnp.where(angle > 1e-12, jnp.sin(half) / safe * dt, 0.5 * dt * (1 - half ** 2 / 6))
    dq = jnp.concatenate([jnp.cos(half), s * omega_world], -1)
    return quat_normalize(quat_multiply(dq, q))
