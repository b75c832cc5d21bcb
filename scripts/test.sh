#!/usr/bin/env bash
# Runs vigil's whole test suite from a fresh clone: sets up Python, checks formatting, builds
# everything once with clippy's lints applied, runs the Rust tests (which spawn real vigil
# processes over real shared memory), the doc tests and the Python tests (which talk to the
# same vigil binary across languages). Prints the time of each stage.
# VIGIL_SLOW=1 (scripts/slow.sh) runs the property tests with ten times their cases.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/stage.sh

stage "python setup" scripts/setup.sh
stage "format" cargo fmt --all -- --check

# One compile for lints and tests (scripts/lib/clippy-env.sh): the build that the tests need
# also applies every lint to every target, benches and examples included; a separate `cargo
# clippy --all-targets` checked the whole workspace a second time (5.5 min of a 32 min CI run).
source scripts/lib/clippy-env.sh
stage "build and lint" cargo test --workspace --all-targets --no-run

# cargo-nextest when it is installed (a process per test, slow tests first, each test's time);
# cargo's own runner otherwise. Both run the same tests.
if cargo nextest --version >/dev/null 2>&1; then
  stage "rust tests (nextest)" cargo nextest run --workspace --no-fail-fast
else
  stage "rust tests" cargo test --workspace --no-fail-fast
fi
stage "doc tests" cargo test --workspace --doc

# `cargo test` built target/debug/vigil, which the Python tests use.
stage "python tests" env VIGIL_BIN="$PWD/target/debug/vigil" \
  .venv/bin/python -m pytest -q tools/python/tests monitor-models/tests
