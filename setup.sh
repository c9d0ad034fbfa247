#!/usr/bin/env bash
# Create .venv (Python 3.11) with procam and its pinned dependencies. Idempotent.
set -euo pipefail
cd "$(dirname "$0")"
PY=${PYTHON:-python3.11}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test]' 2>&1 | grep -v "^WARNING: Location" || true
.venv/bin/python -c "import bpy, cv2, OpenEXR, torch, torchvision, gen" >/dev/null
echo "procam: .venv ready"
