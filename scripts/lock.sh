#!/usr/bin/env bash
# Refresh requirements.lock: resolve shield-data's dependencies afresh in a throw-away venv (no constraints)
# and write the whole resolved set, pinned, for scripts/bootstrap.sh to install from. Run it with
# `make lock`, then run `make test` on the new lock before committing it.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/python312.sh
PY=$(find_python312) || { echo "lock: needs Python 3.12" >&2; exit 1; }
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$PY" -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install --quiet --upgrade pip
"$tmp/venv/bin/python" -m pip install --quiet -e '.[dev,ray]'
{
  echo "# The whole resolved dependency set that the tests last passed with (pip constraints; Python 3.12)."
  echo "# Installed by scripts/bootstrap.sh (make setup / demo / test, and so CI). Refresh: make lock."
  "$tmp/venv/bin/python" -m pip freeze --exclude-editable
} > requirements.lock.new
mv requirements.lock.new requirements.lock
echo "lock: wrote requirements.lock ($(grep -vc '^#' requirements.lock) packages)"
