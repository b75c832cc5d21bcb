#!/usr/bin/env bash
# Runs vigil's whole test suite from a fresh clone: sets up Python, checks formatting, builds
# everything once with clippy's lints applied, runs the Rust tests (which spawn real vigil
# processes over real shared memory), the doc tests and the Python tests (which talk to the
# same vigil binary across languages). Prints the time of each stage.
# VIGIL_SLOW=1 (scripts/slow.sh) runs the property tests with ten times their cases.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/stage.sh

# Before the build, not beside it: pip's installs are CPU-bound here (unpacking wheels). In one
# run beside the build the setup took 97 s against 43 s and the build 766 s, against 666–810 s
# in runs without it the same day (2026-12-25): no gain shown, so not kept.
stage "python setup" scripts/setup.sh
stage "format" cargo fmt --all -- --check

# One compile for lints and tests (scripts/lib/clippy-env.sh): the build that the tests need
# also applies every lint to every target, benches and examples included; a separate `cargo
# clippy --all-targets` checked the whole workspace a second time (5.5 min of a 32 min CI run).
source scripts/lib/clippy-env.sh
stage "build and lint" cargo test --workspace --all-targets --no-run

# cargo-nextest when it is installed (a process per test, slow tests first, each test's time):
# the soak first and alone (it loads the machine itself, tests/suite/live.rs), then every other
# Rust test, twice as many at once as there are cores, beside the Python tests (which talk to
# target/debug/vigil, built above). Most Rust tests wait on vigil processes: one per core kept
# 1.1 of 2 cores busy (153 s), two per core took 101 s alone and 135 s beside the Python tests,
# which took 169 s there against 94 s alone. (pytest-xdist, a file per core, made no
# difference beside them, the cores being busy by then.) cargo's own runner otherwise, one
# stage after the other. Both run the same tests.
python_tests() {
  env VIGIL_BIN="$PWD/target/debug/vigil" \
    .venv/bin/python -m pytest -q tools/python/tests monitor-models/tests
}
if cargo nextest --version >/dev/null 2>&1; then
  # A failing stage is reported at the end, after every other test ran (as --no-fail-fast).
  soak=0
  stage "rust tests: the soak (nextest, alone)" cargo nextest run --workspace -E 'test(/^live::/)' ||
    soak=$?
  python_log=$(mktemp)
  stage "python tests (beside the rust tests)" python_tests >"$python_log" 2>&1 &
  python_job=$!
  trap 'kill "$python_job" 2>/dev/null || true; rm -f "$python_log"' EXIT
  rust=0
  stage "rust tests: the rest (nextest, beside the python tests)" cargo nextest run --workspace \
    --no-fail-fast -j $(( 2 * $(nproc) )) -E 'not test(/^live::/)' || rust=$?
  python=0
  wait "$python_job" || python=$?
  cat "$python_log"
  doc=0
  stage "doc tests" cargo test --workspace --doc || doc=$?
  if [ "$soak" -ne 0 ] || [ "$rust" -ne 0 ] || [ "$python" -ne 0 ] || [ "$doc" -ne 0 ]; then
    echo "test.sh: FAILED (status of the soak $soak, the other rust tests $rust," \
      "the python tests $python, the doc tests $doc)" >&2
    exit 1
  fi
else
  stage "rust tests" cargo test --workspace --no-fail-fast
  stage "doc tests" cargo test --workspace --doc
  stage "python tests" python_tests
fi
