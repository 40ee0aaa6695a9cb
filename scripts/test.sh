#!/usr/bin/env bash
# The whole test suite, from a fresh clone: creates .venv, installs the test extras, checks the
# import layers (lint-imports, contracts in pyproject.toml), runs pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup-env.sh test
lint-imports --no-cache
exec python -m pytest -n 2 --dist loadfile --no-loadscope-reorder -q "$@"
