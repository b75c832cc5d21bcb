#!/usr/bin/env bash
# The curve of a profile's heads against the simulator's hidden-state noise, for its model card:
# for each scale of `vigil sim --hidden-noise-scale` (scripts/lib/profile.sh), a fresh log of
# the same episodes (same seed: only the noise differs), the probe with its ridge baseline and
# the SAFE MLP with the Mahalanobis baseline trained with the shipped defaults' options, and
# their held-out metrics gathered into monitor-models/<profile>/noise_curve.json by `vigil_train curve`; then the
# card is rewritten. The curve's points use fewer episodes than the shipped heads (they are trained
# again per point), so read a point against the curve's own frozen-level point, not the card's
# headline figures.
#
#   scripts/noise_curve.sh tiny|openvla|pi0
#
# Same environment variables as scripts/models.sh (VIGIL_BIN, VIGIL_DATA).
set -euo pipefail
cd "$(dirname "$0")/.."

profile=${1:?usage: scripts/noise_curve.sh tiny|openvla|pi0}
source scripts/lib/profile.sh

data=${VIGIL_DATA:-/tmp/vigil-models/$profile}/curve
out=monitor-models/$profile
if [[ -z ${VIGIL_BIN:-} ]]; then
  cargo build --release --quiet
  VIGIL_BIN=target/release/vigil
fi
py=.venv/bin/python
curve_seed=$((seed + 200))

points=()
for scale in $curve_scales; do
  dir=$data/$scale
  mkdir -p "$dir"
  "$VIGIL_BIN" sim --offline --profile "$profile" --episodes "$curve_episodes" --seed "$curve_seed" \
    --without-attention --hidden-noise-scale "$scale" --out "$dir/train.mcap" > /dev/null 2> "$dir/sim.err"
  "$py" -m vigil_train probe --log "$dir/train.mcap" --layer "$probe_layer" --out "$dir" > /dev/null
  "$py" -m vigil_train safe --log "$dir/train.mcap" --layer "$safe_layer" --out "$dir" --head mlp "${safe_opts[@]}" > /dev/null
  rm -f "$dir/train.mcap"
  points+=("$scale=$dir")
done

"$py" -m vigil_train curve "$out" --command "scripts/noise_curve.sh $profile" \
  --data "vigil sim --offline --profile $profile --episodes $curve_episodes --seed $curve_seed --without-attention --hidden-noise-scale S" \
  "${points[@]}"
"$py" -m vigil_train card "$out"
