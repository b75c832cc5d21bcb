#!/usr/bin/env bash
# Sets up what vigil's tests and tools need on a fresh machine: a Python venv in .venv with
# the pinned packages and vigil's own two Python packages (editable). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/pip.sh

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
pip_install .venv/bin/python --upgrade pip
pip_install .venv/bin/python -r tools/python/requirements.txt
pip_install .venv/bin/python --no-deps -e ipc-schemas/python -e tools/python -e monitor-models
