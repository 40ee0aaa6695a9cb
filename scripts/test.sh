#!/usr/bin/env bash
# The whole test suite, from a fresh clone: creates .venv, installs the test extras, runs pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup-env.sh test
exec python -m pytest -n 2 --dist loadfile --no-loadscope-reorder -q "$@"
