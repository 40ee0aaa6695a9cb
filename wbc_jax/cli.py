"""The command line moved to the ``wbc_jax_cli`` package (the ``wbc-jax`` command)."""

import sys

if __name__ == "__main__":
    sys.exit("python -m wbc_jax.cli is now: wbc-jax ... (or python -m wbc_jax_cli ...)")
