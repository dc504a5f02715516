# Sourced by bootstrap.sh and lock.sh: find_python312 prints a working Python 3.12 interpreter.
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
