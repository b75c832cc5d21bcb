# Per-profile settings of the shipped defaults, sourced by scripts/models.sh and
# scripts/noise_curve.sh (with $profile set): episodes for training and for attention
# validation, sim seed, probe layer, SAFE layer, extra SAFE options (wide profiles get whitened
# PCA first: numpy training on 4096 raw features is slow), and the noise curve's episodes per
# point and noise scales (`vigil sim --hidden-noise-scale`; 1 is the frozen level).
case $profile in
  tiny)    train=3000 val=40 seed=4 probe_layer=2  safe_layer=2  safe_opts=()
           curve_episodes=1500 curve_scales="0 0.5 1 2 4" ;;
  openvla) train=2500 val=24 seed=1 probe_layer=8  safe_layer=16 safe_opts=(--components 128)
           curve_episodes=600  curve_scales="0 1 3" ;;
  pi0)     train=2500 val=24 seed=1 probe_layer=12 safe_layer=12 safe_opts=(--components 128)
           curve_episodes=600  curve_scales="0 1 3" ;;
  *) echo "unknown profile $profile: expected tiny, openvla or pi0" >&2; exit 2 ;;
esac
