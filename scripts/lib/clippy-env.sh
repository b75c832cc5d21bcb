# Makes clippy's driver the workspace's rustc wrapper with `-D warnings`, so one build both
# compiles the tests and applies every lint (sourced by scripts/test.sh and scripts/loaded.sh:
# the same environment keeps their builds the same, so neither rebuilds the other's).
export RUSTC_WORKSPACE_WRAPPER CLIPPY_ARGS
RUSTC_WORKSPACE_WRAPPER="$(rustup which clippy-driver)"
CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
