"""Replaced by ``wbc-jax models build``."""

import sys

if __name__ == "__main__":
    sys.exit("python -m models.build is now: wbc-jax models build --robot NAME --scene SCENE --out models/build")
