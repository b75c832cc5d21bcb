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
# What the installs below depend on; when a run has installed exactly this, pip's checks
# (≈ 10 s even when nothing is to do) are skipped. Deleting .venv/.vigil-setup forces them.
want=$(cat tools/python/requirements.txt ipc-schemas/python/pyproject.toml tools/python/pyproject.toml \
  monitor-models/pyproject.toml | sha256sum | cut -d' ' -f1)
if [ "$(cat .venv/.vigil-setup 2>/dev/null)" = "$want" ]; then
  echo "setup: .venv already has tools/python/requirements.txt and vigil's packages"
  exit 0
fi
pip_install .venv/bin/python --upgrade pip
pip_install .venv/bin/python -r tools/python/requirements.txt
pip_install .venv/bin/python --no-deps -e ipc-schemas/python -e tools/python -e monitor-models
echo "$want" >.venv/.vigil-setup
