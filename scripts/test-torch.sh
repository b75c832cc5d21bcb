#!/usr/bin/env bash
# The `torch` extra: vigil_tools.hooks on small random-weight transformers models, checked
# through the real `vigil sidecar` against the models' own attention (tools/python/tests/
# test_hooks_torch.py), then the hooks' cost harness briefly (perf/hooks_cost.py). Sets up its
# own venv (.venv-torch: torch and transformers from PyPI, ≈ 6 GB, ≈ 1 min here with pip's
# cache, more without) and needs target/debug/vigil (scripts/test.sh builds it). Idempotent:
# run again after `scripts/test-torch.sh setup`, its setup finds everything installed.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/stage.sh
source scripts/lib/pip.sh

PYTHON=${PYTHON:-python3}
setup() {
  if [ ! -x .venv-torch/bin/python ]; then
    "$PYTHON" -m venv .venv-torch
  fi
  # As scripts/setup.sh: when a run installed exactly this, pip's checks are skipped (14 s in
  # CI's second call, after `setup` beside the suite).
  local want
  want=$(cat tools/python/requirements-torch.txt ipc-schemas/python/pyproject.toml \
    tools/python/pyproject.toml | sha256sum | cut -d' ' -f1)
  if [ "$(cat .venv-torch/.vigil-setup 2>/dev/null)" = "$want" ]; then
    echo "torch setup: .venv-torch already has tools/python/requirements-torch.txt and vigil's packages"
    return 0
  fi
  pip_install .venv-torch/bin/python --upgrade pip
  pip_install .venv-torch/bin/python -r tools/python/requirements-torch.txt
  pip_install .venv-torch/bin/python --no-deps -e ipc-schemas/python -e tools/python
  echo "$want" >.venv-torch/.vigil-setup
}
stage "torch setup" setup
# `scripts/test-torch.sh setup`: the venv only (.ci/run sets it up beside the suite's build).
if [ "${1:-}" = setup ]; then
  exit 0
fi
if [ ! -x target/debug/vigil ]; then
  source scripts/lib/clippy-env.sh
  stage "vigil build" cargo build
fi
# VIGIL_TORCH_TESTS=1: a missing torch fails the run instead of skipping the tests.
stage "torch hooks tests" env VIGIL_TORCH_TESTS=1 VIGIL_BIN="$PWD/target/debug/vigil" \
  .venv-torch/bin/python -m pytest -q tools/python/tests/test_hooks_torch.py
stage "torch hooks cost (smoke)" .venv-torch/bin/python perf/hooks_cost.py --steps 3
