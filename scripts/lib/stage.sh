# `stage NAME CMD...`: runs CMD and prints how long it took, so a slow stage is visible in
# every log (sourced by scripts/test.sh and .ci/run).
stage() {
  local name="$1" start
  shift
  start=$(date +%s)
  echo "stage: $name ..."
  "$@"
  echo "stage: $name took $(( $(date +%s) - start ))s"
}
