#!/usr/bin/env bash
# Create .venv with a Python 3.12 and install shield-data with its pinned dependencies.
# Idempotent: reinstalls only when pyproject.toml changed since the last successful install.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}

find_python312() {
  local c
  # 1. A plain python3.12 that answers (a user's machine, a distro package, an activated env).
  if command -v python3.12 >/dev/null 2>&1 && python3.12 -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null; then
    command -v python3.12; return 0
  fi
  # 2. pyenv: its shim only answers when a 3.12 is selected, so ask pyenv for the interpreter itself.
  if command -v pyenv >/dev/null 2>&1; then
    for c in "$(pyenv root)"/versions/3.12*/bin/python3.12; do
      [[ -x $c ]] && "$c" -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null && { echo "$c"; return 0; }
    done
  fi
  # 3. Common install places (python.org, deadsnakes, Homebrew, uv).
  for c in /usr/bin/python3.12 /usr/local/bin/python3.12 /opt/homebrew/bin/python3.12 \
           "$HOME"/.pyenv/versions/3.12*/bin/python3.12 "$HOME"/.local/share/uv/python/cpython-3.12*/bin/python3.12; do
    [[ -x $c ]] && "$c" -c 'import sys; assert sys.version_info[:2]==(3,12)' 2>/dev/null && { echo "$c"; return 0; }
  done
  return 1
}

if [[ ! -x $VENV/bin/python ]]; then
  PY=$(find_python312) || { echo "shield-data needs Python 3.12 (lerobot 0.6 requires it); none found. Install python3.12 and retry." >&2; exit 1; }
  echo "bootstrap: creating $VENV with $PY"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.shield-data-installed"
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [[ ! -f $stamp || $(cat "$stamp") != "$want" ]]; then
  echo "bootstrap: installing shield-data and its dependencies into $VENV (first time: a few minutes)"
  "$VENV/bin/python" -m pip install --quiet --upgrade pip
  "$VENV/bin/python" -m pip install --quiet -e '.[dev,ray]'  # ray: the optional executor, so its tests run
  echo "$want" > "$stamp"
fi
