#!/usr/bin/env bash
# vigil's performance on this machine, in one command: builds the release binaries, runs every
# harness of perf/ (each beside the floor it measures in the same run) and writes
# perf/RESULTS.md (dated, with the machine: CPU model and SIMD level) from their JSON, with
# latency plots drawn by `vigil hist` from the system runs' own logs.
#
#   scripts/perf.sh            # the full run (release build, ~15 min of runs on 2 cores)
#   scripts/perf.sh --smoke    # CI: every harness briefly on the debug build, and the
#                              # 1-minute soak of the demo's system at 50 Hz; writes nothing
#                              # into perf/ and fails only when a harness fails
#
# VIGIL_PERF_OUT=DIR keeps the raw JSON and logs there (default: a temporary directory).
# VIGIL_PERF_SOAK_MINUTES=30 adds the soak to the full run: the demo's system (tiny) at 50 Hz
# for that long, deadlines included in its checks (system_latency --soak --strict-deadlines).
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/lib/stage.sh

# `into FILE CMD...`: CMD's stdout into FILE (the stage's own lines stay on the terminal).
into() {
  local file="$1"
  shift
  "$@" >"$file"
}

smoke=0
[[ "${1:-}" == "--smoke" ]] && smoke=1
out="${VIGIL_PERF_OUT:-$(mktemp -d /tmp/vigil-perf.XXXXXX)}"
mkdir -p "$out"

if (( smoke )); then
  bin=target/debug
  # Built by the test suite's build (`cargo test --workspace --all-targets --no-run`).
  for b in vigil kernel_latency heads_latency sidecar_latency system_latency; do
    [[ -x "$bin/$b" ]] || { echo "perf smoke: $bin/$b missing (run the test build first)" >&2; exit 1; }
  done
  stage "perf smoke: kernels" into "$out/kernels.json" "$bin/kernel_latency" --calls 5 --json
  stage "perf smoke: heads" into "$out/heads.jsonl" "$bin/heads_latency" --dir monitor-models/tiny --calls 20 --json
  stage "perf smoke: sidecar" into "$out/sidecar.json" "$bin/sidecar_latency" --vigil "$bin/vigil" --models monitor-models/tiny \
    --profile tiny --secs 1 --rates 50 --json
  # The soak smoke: the demo's system (tiny) at 50 Hz for a minute, checked (RSS flat, nothing
  # dropped or rejected, every step judged and commanded; late steps counted, not failed on a
  # debug build: a deadline is wall-clock time).
  stage "perf smoke: soak 60 s at 50 Hz" into "$out/soak.json" "$bin/system_latency" --vigil "$bin/vigil" --profile tiny \
    --rates 50 --secs 60 --soak --json
  stage "perf smoke: python publisher" into "$out/python.json" .venv/bin/python perf/python_publisher.py --calls 50
  python3 perf/report.py --check "$out"
  # The report renders from what the smoke wrote (into the run's directory, not perf/).
  python3 perf/report.py "$out" >"$out/RESULTS.md"
  exit 0
fi

stage "release build" cargo build --release --locked --workspace --bins
bin=target/release
python3 perf/report.py --machine >"$out/machine.json"
stage "kernels" into "$out/kernels.json" "$bin/kernel_latency" --calls 3000 --json
: >"$out/heads.jsonl"
for dir in monitor-models/tiny monitor-models/openvla; do
  stage "heads $dir" into "$out/heads-$(basename "$dir").jsonl" "$bin/heads_latency" --dir "$dir" --calls 3000 --json
  sed "s|^{|{\"dir\":\"$dir\",|" "$out/heads-$(basename "$dir").jsonl" >>"$out/heads.jsonl"
done
stage "sidecar critical path" into "$out/sidecar.json" "$bin/sidecar_latency" --secs 10 --rates 10,50 --json
for run in "openvla pooled" "openvla full" "pi0 pooled"; do
  set -- $run
  stage "system $1 $2" into "$out/system-$1-$2.json" "$bin/system_latency" --profile "$1" --hidden "$2" --rates 10,50 --secs 30 \
    --out "$out/logs" --json
done
if stage "embedded envelope" into "$out/envelope.json" "$bin/system_latency" --profile openvla --rates 10,50 --secs 30 --envelope \
    --vigil-cpus 1 --vla-cpus 0 --memory-mb 512 --out "$out/logs-envelope" --json; then :
else
  echo "perf: the envelope needs a writable memory cgroup (root); RESULTS.md says it did not run" >&2
  rm -f "$out/envelope.json"
fi
if [[ -n "${VIGIL_PERF_SOAK_MINUTES:-}" ]]; then
  stage "soak ${VIGIL_PERF_SOAK_MINUTES} min" into "$out/soak.json" "$bin/system_latency" --profile tiny --rates 50 \
    --secs $(( VIGIL_PERF_SOAK_MINUTES * 60 )) --soak --strict-deadlines --json ||
    echo "perf: the soak failed its checks (RESULTS.md lists why)" >&2
fi
if [[ -x .venv/bin/python ]]; then
  stage "python publisher" into "$out/python.json" .venv/bin/python perf/python_publisher.py --calls 3000
fi
stage "recorder" into "$out/record.json" "$bin/record_throughput" --secs 10 --rates 10,50,100 --json
stage "replay" into "$out/replay.md" "$bin/replay_throughput" --episodes 20 --dir "$out/replay"
mkdir -p perf/plots
for f in "$out"/logs/openvla-pooled-50hz/demo.mcap "$out"/logs/pi0-pooled-50hz/demo.mcap; do
  name=$(basename "$(dirname "$f")")
  [[ -f "$f" ]] && "$bin/vigil" hist --period-ms 20 --svg "perf/plots/$name.svg" "$f" >/dev/null
done
python3 perf/report.py --machine >"$out/machine-after.json"
python3 perf/report.py "$out" >perf/RESULTS.md
# Machines differ from session to session (AVX-512 or AVX2 only): each run is also kept under
# its date and SIMD level, so the latest of each kind stays beside the other.
simd=$(python3 -c 'import json,sys; print(json.load(open(sys.argv[1]))["simd"].replace("-", "").lower())' "$out/machine.json")
mkdir -p perf/results
# (its links to the plots made relative to perf/results/; the plots are the latest run's)
sed "s|(plots/|(../plots/|g" perf/RESULTS.md >"perf/results/$(date +%F)-$simd.md"
echo "perf: wrote perf/RESULTS.md and perf/results/$(date +%F)-$simd.md (raw results in $out)"
