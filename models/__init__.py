"""Robot descriptions (``*.toml``, one per robot; format in :mod:`wbc_jax.robot.description`).

This folder holds data: the library finds the descriptions here (and in the folders of
``WBC_JAX_ROBOT_PATH``) without importing this package. Generated MJCF models go to
``models/build/`` (``wbc-jax models build``).
"""
