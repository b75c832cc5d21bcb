# `pip_install PYTHON ARGS...`: `PYTHON -m pip install ARGS` that survives a flaky network.
# A CI run once lost its landing to one interrupted download (torch's 547 MB wheel broke off at
# 442 MB six times within a few seconds); pip's own resume retries come back at once, so the
# whole install is also retried after a pause. Sourced by scripts/setup.sh and
# scripts/test-torch.sh.
pip_install() {
  local python="$1" attempt resume=()
  shift
  # --resume-retries exists from pip 25.1 on; a fresh venv's bundled pip may be older.
  if "$python" -m pip install --help 2>/dev/null | grep -q -- --resume-retries; then
    resume=(--resume-retries 20)
  fi
  for attempt in 1 2 3 4; do
    # Bytecode compiled at install time (pip's default), not left to the first import: this
    # machine's environment sets PYTHONDONTWRITEBYTECODE=1, so Python never writes a .pyc
    # itself, and every process recompiled each module it imported — with `--no-compile`
    # CI's Python tests took 326 s instead of 189 s (2026-12-25).
    if "$python" -m pip install --quiet --retries 10 --timeout 60 "${resume[@]}" "$@"; then
      return 0
    fi
    if [ "$attempt" -lt 4 ]; then
      echo "pip install failed (attempt $attempt of 4): retrying in $((attempt * 20)) s" >&2
      sleep $((attempt * 20))
    fi
  done
  echo "pip install failed 4 times: $*" >&2
  return 1
}
