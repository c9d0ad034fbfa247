#!/usr/bin/env bash
# Create .venv (Python 3.13) with procam and its pinned dependencies. Idempotent.
# PYTHON=/path/to/python3.13 picks the interpreter; otherwise the first Python 3.13 found on
# PATH or under pyenv is used.
set -euo pipefail
cd "$(dirname "$0")"

is313() { "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 13))' >/dev/null 2>&1; }

find_python() {
  local c
  for c in ${PYTHON:-} python3.13 python3 "$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"/versions/3.13*/bin/python3.13 \
           /usr/local/bin/python3.13 /usr/bin/python3.13; do
    [ -n "$c" ] && is313 "$c" && { echo "$c"; return 0; }
  done
  return 1
}

if ! PY=$(find_python); then
  echo "procam needs Python 3.13 (bpy 5.3.1, Blender 5.3 as a module, is built for it only)." >&2
  echo "Install one (e.g. 'pyenv install 3.13' or your system's python3.13 package), or set PYTHON=/path/to/python3.13." >&2
  exit 1
fi
if [ -x .venv/bin/python ] && ! is313 .venv/bin/python; then
  echo "procam: .venv is not Python 3.13 (an older procam's); making a new one"
  rm -rf .venv
fi
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# PIP_CONSTRAINT=/dev/null: a machine-wide pip constraints file may cap torch below procam's pin
PIP_CONSTRAINT=/dev/null .venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]' 2>&1 \
  | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import bpy, cv2, OpenEXR, pyoidn, torch, torchvision, gen" >/dev/null
echo "procam: .venv ready ($(.venv/bin/python --version), bpy $(.venv/bin/python -c 'import bpy; print(bpy.app.version_string)' 2>/dev/null))"
