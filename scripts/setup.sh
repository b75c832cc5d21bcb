#!/usr/bin/env bash
# Sets up what vigil's tests and tools need on a fresh machine: a Python venv in .venv with
# the pinned packages and vigil's own two Python packages (editable). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -r tools/python/requirements.txt
.venv/bin/python -m pip install --quiet --no-deps -e ipc-schemas/python -e tools/python -e monitor-models
