#!/usr/bin/env bash
# Runs the process tests (the ones that spawn vigil processes and wait on them) RUNS times
# (default 5) while one busy loop per core keeps the machine loaded, and prints each run's
# result: a test that needs an idle machine to pass fails here. Needs a built suite
# (scripts/test.sh) and cargo-nextest. The soak (`live`) is left out: it runs its own busy
# loop per core, and four on two cores starve its recorder (tests/suite/live.rs).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/clippy-env.sh
runs="${1:-5}"
cores=$(nproc)
modules="attn_select|cards|cli|closed_loop|demo|footprint|inspect|ipc|record|record_faults|record_pipeline|record_start|shutdown|sidecar|sidecar_rerun|sim_offline|sim_process"
hogs=()
trap 'kill "${hogs[@]}" 2>/dev/null || true' EXIT
for _ in $(seq "$cores"); do
  (while :; do :; done) &
  hogs+=($!)
done
failed=0
for r in $(seq "$runs"); do
  start=$(date +%s)
  # Two tests per core, as scripts/test.sh runs them.
  if cargo nextest run --workspace --no-fail-fast -j $(( 2 * cores )) \
      -E "binary(suite) & test(/^($modules)::/)" >"target/loaded-$r.log" 2>&1; then
    status=passed
  else
    status=FAILED
    failed=$((failed + 1))
  fi
  summary=$(grep -E '^ +Summary' "target/loaded-$r.log" | tail -n 1 | sed 's/^ *//')
  echo "loaded.sh: run $r of $runs beside $cores busy loops: $status in $(( $(date +%s) - start ))s ($summary; target/loaded-$r.log)"
done
exit $(( failed > 0 ))
