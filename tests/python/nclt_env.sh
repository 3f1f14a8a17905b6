#!/usr/bin/env bash
# Creates (once) target/pyvenv-nclt from tests/python/requirements-nclt.txt with a Python >= 3.12 (nclt-dataloader
# requires it) and prints its interpreter. Looks for python3.13/python3.12/python3 on PATH, then pyenv versions.
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
venv="$root/target/pyvenv-nclt"
req="$root/tests/python/requirements-nclt.txt"
stamp="$venv/.requirements.sha"
want="$(sha256sum "$req" | cut -d' ' -f1)"
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  py=""
  for c in python3.13 python3.12 python3 "${PYENV_ROOT:-$HOME/.pyenv}"/versions/3.1[2-9]*/bin/python3; do
    if command -v "$c" >/dev/null 2>&1 && ok "$c"; then py="$c"; break; fi
  done
  if [ -z "$py" ]; then
    echo "nclt_env.sh: no Python >= 3.12 found (nclt-dataloader requires it)" >&2
    exit 2
  fi
  mkdir -p "$root/target"
  rm -rf "$venv"
  "$py" -m venv "$venv" >&2
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
  echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
