"""Full float32 precision for matrix products, whatever the platform's default.

On NVIDIA GPUs since Ampere, JAX computes float32 matrix products with TensorFloat-32 by default
(inputs rounded to a 10-bit mantissa, about 1e-3 relative). That suits neural networks, not an
interior-point QP or a closed loop whose float32 tolerances assume float32 arithmetic. The
functions decorated here trace their body under ``jax.default_matmul_precision("float32")``:
every product they emit carries that precision explicitly, so it holds under ``jit``,
``vmap`` and ``grad`` (transposed products keep it). On the CPU, and in float64, nothing changes.
"""

from __future__ import annotations

import functools

import jax

MATMUL_PRECISION = "float32"


def full_float32_matmuls(fn):
    """Decorator: trace ``fn`` under ``jax.default_matmul_precision(MATMUL_PRECISION)``."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(MATMUL_PRECISION):
            return fn(*args, **kwargs)

    return wrapped
