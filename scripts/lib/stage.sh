# `stage NAME CMD...`: runs CMD and prints how long it took and the disk left after it, so a
# slow stage or one that fills the disk is visible in every log (sourced by scripts/test.sh and
# .ci/run). Returns CMD's status, also where `set -e` is off (inside `||`, `if`, a background
# job), so a failing stage is never reported as passed.
stage() {
  local name="$1" start rc=0
  shift
  start=$(date +%s)
  echo "stage: $name ..."
  "$@" || rc=$?
  if [ "$rc" -ne 0 ]; then
    echo "stage: $name FAILED (status $rc) after $(( $(date +%s) - start ))s ($(disk_free) free)"
    return "$rc"
  fi
  echo "stage: $name took $(( $(date +%s) - start ))s ($(disk_free) free)"
}

# Free space of the file system holding the working directory, as df prints it ("41G").
disk_free() {
  df -Ph . 2>/dev/null | awk 'NR == 2 { print $4 }'
}
