#!/usr/bin/env bash
# Runs vigil's whole test suite from a fresh clone: sets up Python, checks formatting and
# lints, runs the Rust tests (which spawn real vigil processes over real shared memory) and the
# Python tests (which talk to the same vigil binary across languages).
set -euo pipefail
cd "$(dirname "$0")/.."

scripts/setup.sh

cargo fmt --all -- --check
cargo clippy --workspace --all-targets -- -D warnings
# `cargo test` also builds the binaries (target/debug/vigil, which the Python tests use); a
# separate `cargo build` would compile tract a second time under the other feature set.
cargo test --workspace

VIGIL_BIN="$PWD/target/debug/vigil" .venv/bin/python -m pytest -q tools/python/tests monitor-models/tests
