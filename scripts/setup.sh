#!/usr/bin/env bash
# Creates (or reuses) the project's Python 3.12 virtual environment in .venv and installs brs-jax into it.
# Idempotent: a second run only re-checks the install. Usage: scripts/setup.sh
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
  for cand in "${PYTHON:-}" python3.12 "$HOME"/.pyenv/versions/3.12*/bin/python3.12 /usr/bin/python3.12; do
    [ -n "$cand" ] || continue
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))'; then
      echo "$cand"; return 0
    fi
  done
  echo "error: Python 3.12 not found (jax >= 0.11 needs it). Install it (e.g. 'pyenv install 3.12') or set PYTHON=/path/to/python3.12" >&2
  return 1
}

if [ ! -x .venv/bin/python ]; then
  py=$(find_python)
  "$py" -m venv .venv
  .venv/bin/python -m pip install --quiet --upgrade pip
fi
stamp=.venv/.brs_jax_installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ] || [ packages/brs-jax-client/pyproject.toml -nt "$stamp" ]; then
  # One command, so that the brs-jax-client requirement resolves to this checkout's package (not an index).
  .venv/bin/python -m pip install --quiet -e packages/brs-jax-client -e ".[dev]"
  touch "$stamp"
fi
