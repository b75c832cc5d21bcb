# Per-profile settings of the shipped defaults, sourced by scripts/models.sh and
# scripts/noise_curve.sh (with $profile set): episodes for training the SAFE heads, for the
# probe (openvla's reaches the paper's level only with more data: layer 8 R² 0.970 / 0.954 /
# 0.976 at 2500 episodes, 0.990 / 0.986 / 0.992 at 8000) and for attention validation, sim
# seed, probe layer, extra probe options (openvla's 8000 episodes skip the ridge baseline:
# its standardised float64 copy and RidgeCV's SVD of 137 160 × 4096 features passed 24 GB of
# RAM and were killed), SAFE layer, extra SAFE options (wide profiles get whitened PCA first:
# numpy training on 4096 raw features is slow), and the noise curve's episodes per point and
# noise scales (`vigil sim --hidden-noise-scale`; 1 is the frozen level).
case $profile in
  tiny)    train=3000 probe_train=3000 val=40 seed=4 probe_layer=2  probe_opts=()              safe_layer=2  safe_opts=()
           curve_episodes=1500 curve_scales="0 0.5 1 2 4" ;;
  openvla) train=2500 probe_train=8000 val=24 seed=1 probe_layer=8  probe_opts=(--no-baseline) safe_layer=16 safe_opts=(--components 128)
           curve_episodes=600  curve_scales="0 1 3" ;;
  pi0)     train=2500 probe_train=2500 val=24 seed=1 probe_layer=12 probe_opts=()              safe_layer=12 safe_opts=(--components 128)
           curve_episodes=600  curve_scales="0 1 3" ;;
  *) echo "unknown profile $profile: expected tiny, openvla or pi0" >&2; exit 2 ;;
esac
