#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 20), one after the other, single process,
# and fails on the first crash, hang (> 10 s per input) or memory blow-up (> 1 GB RSS).
# Installs nothing: it needs cargo-fuzz on PATH (`.ci/run` installs it; see fuzz/README.md).
# Each target starts from its committed seeds (fuzz/seeds/<target>) and grows a working corpus
# in fuzz/corpus/<target> (not committed). A crash input lands in fuzz/artifacts/<target>/.
# Coverage-guided libFuzzer without sanitizers (`-s none`), so it builds on stable Rust.
set -euo pipefail
cd "$(dirname "$0")/.."

seconds="${1:-20}"
if ! cargo fuzz --version >/dev/null 2>&1; then
  echo "fuzz.sh: cargo-fuzz is not installed (cargo install cargo-fuzz --locked)" >&2
  exit 1
fi

targets=(validate_frame record_frames read_log kernels)
cargo fuzz build -s none
mkdir -p fuzz/artifacts
for t in "${targets[@]}"; do
  mkdir -p "fuzz/corpus/$t"
  log="fuzz/artifacts/$t.log"
  echo "fuzz.sh: $t for ${seconds}s (full output in $log)"
  status=0
  cargo fuzz run -s none "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" -- \
    -max_total_time="$seconds" -timeout=10 -rss_limit_mb=1024 -print_final_stats=1 \
    >"$log" 2>&1 || status=$?
  grep -E '^#[0-9]+[[:space:]]+(INITED|DONE)|^stat::(number_of_executed_units|average_exec_per_sec|new_units_added|peak_rss_mb)' "$log" || true
  if [ "$status" -ne 0 ]; then
    tail -n 40 "$log" >&2
    echo "fuzz.sh: $t failed (exit $status); the input is in fuzz/artifacts/$t/" >&2
    exit 1
  fi
done
echo "fuzz.sh: ${#targets[@]} targets ran ${seconds}s each without a crash"
