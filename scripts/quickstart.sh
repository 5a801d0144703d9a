#!/usr/bin/env bash
# The quick start on a fresh machine: creates/updates .venv (scripts/setup.sh), then runs the main job
# (python -m brs_jax.quickstart): collect expert demonstrations of wipe_table, train WB-VIMA, export the
# bundle, evaluate policy vs no-op vs expert on the same seeds, print the table.
# Usage: scripts/quickstart.sh [WORKDIR] [path=value ...]     (default WORKDIR: runs/quickstart)
# Rerunning it skips finished stages (see docs/quickstart.md).
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
workdir=${1:-runs/quickstart}
shift $(( $# > 0 ? 1 : 0 ))
exec .venv/bin/python -m brs_jax.quickstart --workdir "$workdir" "$@"
