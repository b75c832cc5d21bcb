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
    # --no-compile: Python compiles a module's bytecode when it is first imported; pip compiles
    # every file it installs (12 s of CPU for .venv's 4 500 here), and both venvs are set up
    # while the suite's build needs the cores.
    if "$python" -m pip install --quiet --no-compile --retries 10 --timeout 60 "${resume[@]}" "$@"; then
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
