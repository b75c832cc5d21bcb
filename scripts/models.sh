#!/usr/bin/env bash
# Regenerates the shipped default heads of one simulated profile, monitor-models/<profile>/:
# training data from `vigil sim --offline`, the probe and both SAFE heads from `vigil_train`,
# the attention layer and head from `vigil attn-select`, then the model card.
#
#   scripts/models.sh tiny|openvla|pi0
#
# Needs the Python environment of scripts/setup.sh. Data goes to $VIGIL_DATA (default
# /tmp/vigil-models/<profile>; openvla's training log is ~9 GB); the binary is $VIGIL_BIN
# (default: target/release/vigil, built here). Same profile and vigil: the same heads, byte for
# byte (the card and recipe also name the machine).
set -euo pipefail
cd "$(dirname "$0")/.."

profile=${1:?usage: scripts/models.sh tiny|openvla|pi0}
# episodes for training and for attention validation, sim seed, probe layer, SAFE layer,
# extra SAFE options (wide profiles get whitened PCA first: numpy training on 4096 raw
# features is slow).
case $profile in
  tiny)    train=3000 val=40 seed=4 probe_layer=2  safe_layer=2  safe_opts=() ;;
  openvla) train=2500 val=12 seed=1 probe_layer=8  safe_layer=16 safe_opts=(--components 128) ;;
  pi0)     train=2500 val=8  seed=1 probe_layer=12 safe_layer=12 safe_opts=(--components 128) ;;
  *) echo "unknown profile $profile: expected tiny, openvla or pi0" >&2; exit 2 ;;
esac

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

"$py" -m vigil_train probe --log "$data/train.mcap" --layer "$probe_layer" --out "$out"
"$py" -m vigil_train safe --log "$data/train.mcap" --layer "$safe_layer" --out "$out" --head mlp "${safe_opts[@]}"
"$py" -m vigil_train safe --log "$data/train.mcap" --layer "$safe_layer" --out "$out" --head lstm "${safe_opts[@]}"
"$VIGIL_BIN" attn-select "$data/val.mcap" --out "$out/attention.toml"

cpu=$(lscpu | sed -n 's/^Model name: *//p' | head -1)
"$py" - "$out/recipe.json" "$profile" "$cpu" "${gen_train[*]}" "${gen_val[*]}" <<'EOF'
import json, sys
path, profile, cpu, train, val = sys.argv[1:]
recipe = {
    "profile": profile,
    "command": f"scripts/models.sh {profile}",
    "machine": f"{cpu} ({__import__('os').cpu_count()} cores)",
    "data": [f"vigil {train}", f"vigil {val}"],
}
open(path, "w").write(json.dumps(recipe, indent=2) + "\n")
EOF
"$py" -m vigil_train card "$out"
