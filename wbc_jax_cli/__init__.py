"""The ``wbc-jax`` command line: the top layer over the library (``wbc_jax``), the
identification package and the experiments, one module per command group.

The application folders of the project (``identification/``, ``experiments/``, ``models/``)
are not installed packages (their names are too generic to claim in a Python environment);
they are imported from the clone this package belongs to, whose root is put on the import
path here.
"""

import sys
from pathlib import Path

from wbc_jax._mjx_import import import_mjx

import_mjx()  # the experiments import mujoco.mjx before wbc_jax (see wbc_jax._mjx_import)

ROOT = Path(__file__).resolve().parents[1]
if (ROOT / "experiments").is_dir() and str(ROOT) not in sys.path:
    sys.path.append(str(ROOT))
