"""Gradient-safe elementary operations shared by the contact modules (private).

Every guard uses the "double where": the argument of the singular operation is replaced by a
harmless value where the guard fails, *and* the result is selected afterwards, so that the
unused branch is finite in the forward pass and contributes a zero (not NaN) cotangent.
"""

from __future__ import annotations

import jax.numpy as jnp


def as_float(x, dtype=None):
    """``jnp.asarray(x)`` with an integer or boolean input promoted to the default float."""
    x = jnp.asarray(x, dtype=dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def tiny(dtype):
    """Smallest positive normal number of ``dtype``."""
    return jnp.finfo(dtype).tiny


def safe_norm(x, axis=-1):
    """(``|x|``, ``|x|^2 > tiny``) with a finite gradient at ``x = 0`` (where it is 0)."""
    n2 = jnp.sum(x * x, axis=axis)
    ok = n2 > tiny(n2.dtype)
    n = jnp.sqrt(jnp.where(ok, n2, 1.0))
    return jnp.where(ok, n, 0.0), ok


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` with a finite gradient at 0."""
    ok = x > tiny(x.dtype)
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_divide(num, den, ok, fallback=0.0):
    """``num / den`` where ``ok`` else ``fallback``; ``den`` is made 1 where not ``ok``.

    ``ok`` broadcasts against ``num``; ``den`` against ``num``.
    """
    den_safe = jnp.where(ok, den, jnp.ones_like(den))
    return jnp.where(ok, num / den_safe, fallback)


def safe_normalize(x, fallback):
    """(``x / |x|``, ok); ``fallback`` (same shape as ``x``) where ``x`` is (numerically) zero."""
    n, ok = safe_norm(x)
    n_safe = jnp.where(ok, n, 1.0)
    return jnp.where(ok[..., None], x / n_safe[..., None], fallback), ok


def expect_shape(name, x, shape):
    """Raise :class:`wbc_jax.errors.ShapeError` unless ``x.shape`` matches ``shape`` (a tuple;
    ``None`` matches any size). Shapes are static, so this costs nothing under ``jit``."""
    from wbc_jax.errors import ShapeError

    got = tuple(x.shape)
    if len(got) != len(shape) or any(s is not None and s != g for s, g in zip(shape, got)):
        want = "(" + ", ".join("n" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise ShapeError(f"{name} must have shape {want}, got {got}")
    return x
