#!/usr/bin/env bash
# Regenerates the shipped default heads of one simulated profile, monitor-models/<profile>/:
# training data from `vigil sim --offline`, the probe and both SAFE heads from `vigil_train`
# (their wide input projections then stored in float16 by `vigil_train half`),
# the attention layer and head from `vigil attn-select`, then the model card.
#
#   scripts/models.sh tiny|openvla|pi0
#
# The curve of the metrics against the simulator's noise (noise_curve.json) is
# scripts/noise_curve.sh, run last; VIGIL_CURVE=0 skips it.
#
# Needs the Python environment of scripts/setup.sh. Data goes to $VIGIL_DATA (default
# /tmp/vigil-models/<profile>; openvla's training log is ~9 GB, its probe's ~28 GB and ~11 GB
# of RAM to train on); the binary is $VIGIL_BIN
# (default: target/release/vigil, built here). Same profile and vigil: the same heads, byte for
# byte (the card and recipe also name the machine).
set -euo pipefail
cd "$(dirname "$0")/.."

profile=${1:?usage: scripts/models.sh tiny|openvla|pi0}
source scripts/lib/profile.sh

data=${VIGIL_DATA:-/tmp/vigil-models/$profile}
out=monitor-models/$profile
if [[ -z ${VIGIL_BIN:-} ]]; then
  cargo build --release --quiet
  VIGIL_BIN=target/release/vigil
fi
py=.venv/bin/python
mkdir -p "$data" "$out"

gen_train=(sim --offline --profile "$profile" --episodes "$train" --seed "$seed" --without-attention --out "$data/train.mcap")
gen_val=(sim --offline --profile "$profile" --episodes "$val" --seed "$((seed + 100))" --tensors all --out "$data/val.mcap")
"$VIGIL_BIN" "${gen_train[@]}" > /dev/null
"$VIGIL_BIN" "${gen_val[@]}" > /dev/null
# The probe's own, larger log where the profile asks for one (same seed: its first episodes are
# the SAFE heads' episodes).
probe_log=$data/train.mcap
gen_probe=()
if [[ $probe_train != "$train" ]]; then
  probe_log=$data/probe.mcap
  gen_probe=(sim --offline --profile "$profile" --episodes "$probe_train" --seed "$seed" --without-attention --out "$probe_log")
  "$VIGIL_BIN" "${gen_probe[@]}" > /dev/null
fi

"$py" -m vigil_train probe --log "$probe_log" --layer "$probe_layer" --out "$out" --seeds 1,2 "${probe_opts[@]}"
"$py" -m vigil_train safe --log "$data/train.mcap" --layer "$safe_layer" --out "$out" --head mlp "${safe_opts[@]}"
"$py" -m vigil_train safe --log "$data/train.mcap" --layer "$safe_layer" --out "$out" --head lstm "${safe_opts[@]}"
# The wide input projections (openvla's and pi0's, D ≥ 1024) in float16: half the bytes a step
# reads; the outputs' largest change on the validation episodes goes into each manifest.
"$py" -m vigil_train half "$out" --log "$data/val.mcap"
"$VIGIL_BIN" attn-select "$data/val.mcap" --out "$out/attention.toml"

cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
"$py" - "$out/recipe.json" "$profile" "$cpu" "${gen_train[*]}" "${gen_val[*]}" "${gen_probe[*]}" <<'EOF'
import json, sys
path, profile, cpu, train, val, probe = sys.argv[1:]
recipe = {
    "profile": profile,
    "command": f"scripts/models.sh {profile}",
    "machine": f"{cpu} ({__import__('os').cpu_count()} cores)",
    "data": [f"vigil {train}", f"vigil {val}"] + ([f"vigil {probe}"] if probe else []),
}
open(path, "w").write(json.dumps(recipe, indent=2) + "\n")
EOF
"$py" -m vigil_train card "$out"
if [[ ${VIGIL_CURVE:-1} != 0 ]]; then
  VIGIL_BIN=$VIGIL_BIN VIGIL_DATA=$data scripts/noise_curve.sh "$profile"
fi
