#!/usr/bin/env bash
# The main job on the default robot (iCubGazeboV2_5): dynamics demo and benchmark.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/setup-env.sh ""  # no extras (an explicit argument, so "$@" is not passed on)
exec python -m experiments.dynamics_benchmark "$@"
