"""``python -m wbc_jax_cli``: the ``wbc-jax`` command."""

import sys

from wbc_jax_cli.main import main

sys.exit(main())
