#!/usr/bin/env bash
# Creates (once) the venv of the Python IPC client (clients/python/requirements.txt: the iceoryx2 bindings of the
# same version as the Rust crate, numpy, pytest) and prints its interpreter path. tests/service_python.rs calls it.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
venv="$root/target/pyvenv-client"
req="$root/clients/python/requirements.txt"
stamp="$venv/.requirements.sha"
want="$(sha256sum "$req" | cut -d' ' -f1)"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  mkdir -p "$root/target"
  python3 -m venv "$venv" >&2
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r "$req" >&2
  echo "$want" > "$stamp"
fi
echo "$venv/bin/python"
