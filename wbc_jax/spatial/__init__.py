"""Spatial algebra: rotations, quaternions (wxyz), skew matrices."""

from wbc_jax.spatial.rotation import quat_integrate, quat_multiply, quat_normalize, quat_to_matrix, skew  # noqa: F401
