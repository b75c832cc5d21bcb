#!/usr/bin/env bash
# Runs every fuzz target for SECONDS each (default 20), as many at once as there are cores,
# and fails if any crashes, hangs (> 10 s per input) or blows up its memory (> 1 GB RSS).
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
# cargo-fuzz's release defaults (one codegen unit a crate; fuzz/Cargo.toml's opt-level 1). Tried
# (2026-12-25, cold, 2 cores): `--codegen-units 16` with every dependency at opt-level 0 built in
# 103 s instead of 184 s, but the targets ran 6–22× fewer inputs a second; sixteen units with only
# what the targets do not run at 0 (iceoryx2, clap, toml, …), 166 s and 2–3× fewer.
cargo fuzz build -s none
mkdir -p fuzz/artifacts
# One target per core at a time (each libFuzzer run is one process), so the stage takes
# ceil(targets / cores) × SECONDS instead of targets × SECONDS.
run_target() {
  local t="$1" log="fuzz/artifacts/$1.log"
  mkdir -p "fuzz/corpus/$t"
  cargo fuzz run -s none "$t" "fuzz/corpus/$t" "fuzz/seeds/$t" -- \
    -max_total_time="$seconds" -timeout=10 -rss_limit_mb=1024 -print_final_stats=1 \
    >"$log" 2>&1
}
jobs_max=$(nproc 2>/dev/null || echo 1)
failed=()
for ((i = 0; i < ${#targets[@]}; i += jobs_max)); do
  batch=("${targets[@]:i:jobs_max}")
  pids=()
  for t in "${batch[@]}"; do
    echo "fuzz.sh: $t for ${seconds}s (full output in fuzz/artifacts/$t.log)"
    run_target "$t" &
    pids+=($!)
  done
  for k in "${!batch[@]}"; do
    t="${batch[$k]}" status=0
    wait "${pids[$k]}" || status=$?
    grep -E '^#[0-9]+[[:space:]]+(INITED|DONE)|^stat::(number_of_executed_units|average_exec_per_sec|new_units_added|peak_rss_mb)' \
      "fuzz/artifacts/$t.log" | sed "s/^/$t: /" || true
    if [ "$status" -ne 0 ]; then
      tail -n 40 "fuzz/artifacts/$t.log" >&2
      echo "fuzz.sh: $t failed (exit $status); the input is in fuzz/artifacts/$t/" >&2
      failed+=("$t")
    fi
  done
done
if [ "${#failed[@]}" -gt 0 ]; then
  echo "fuzz.sh: ${failed[*]} failed" >&2
  exit 1
fi
echo "fuzz.sh: ${#targets[@]} targets ran ${seconds}s each without a crash"
