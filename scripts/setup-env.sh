#!/usr/bin/env bash
# Create (once) the project's virtual environment in .venv and install the package into it.
# Usage: source scripts/setup-env.sh [extras]   e.g. "test"
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
extras="${1:-}"
# The installer is uv (from PyPI, into the environment) where it can be had: it resolves the same
# versions as pip and installs them in a third of the time (no bytecode compiled up front), which
# counts in every fresh clone's test run; pip where it cannot.
if [ ! -x "$root/.venv/bin/python" ]; then
  python3 -m venv "$root/.venv"
  "$root/.venv/bin/python" -m pip install -q --upgrade pip
  "$root/.venv/bin/python" -m pip install -q uv || echo "setup-env: no uv; installing with pip" >&2
fi
stamp="$root/.venv/.installed-${extras:-base}"
if [ ! -f "$stamp" ] || [ "$root/pyproject.toml" -nt "$stamp" ]; then
  spec="$root"; [ -n "$extras" ] && spec="$root[$extras]"
  if [ -x "$root/.venv/bin/uv" ]; then
    "$root/.venv/bin/uv" pip install -q --python "$root/.venv/bin/python" -e "$spec"
  else
    "$root/.venv/bin/python" -m pip install -q -e "$spec"
  fi
  touch "$stamp"
fi
export PATH="$root/.venv/bin:$PATH"
