# `stage NAME CMD...`: runs CMD and prints how long it took and the disk left after it, so a
# slow stage or one that fills the disk is visible in every log (sourced by scripts/test.sh and
# .ci/run).
stage() {
  local name="$1" start
  shift
  start=$(date +%s)
  echo "stage: $name ..."
  "$@"
  echo "stage: $name took $(( $(date +%s) - start ))s ($(disk_free) free)"
}

# Free space of the file system holding the working directory, as df prints it ("41G").
disk_free() {
  df -Ph . 2>/dev/null | awk 'NR == 2 { print $4 }'
}
