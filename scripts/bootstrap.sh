#!/usr/bin/env bash
# Create .venv with a Python 3.12 and install shield-data with its pinned dependencies.
# Idempotent: reinstalls only when pyproject.toml or requirements.lock changed since the last successful install.
# Every package comes at its version in requirements.lock (pip constraints), so a fresh clone gets exactly
# the set the tests last passed with; `make lock` refreshes it.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}

source scripts/python312.sh

if [[ ! -x $VENV/bin/python ]]; then
  PY=$(find_python312) || { echo "shield-data needs Python 3.12 (lerobot 0.6 requires it); none found. Install python3.12 and retry." >&2; exit 1; }
  echo "bootstrap: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.shield-data-installed"
want=$(cat pyproject.toml requirements.lock | sha256sum | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$want" ]]; then
  echo "bootstrap: installing shield-data and its dependencies into $VENV (first time: a few minutes)"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -c requirements.lock -e '.[dev,ray]'  # ray: the optional executor, so its tests run
  echo "$want" > "$stamp"
fi
