#!/usr/bin/env bash
# The whole suite with the property tests' deeper search (ten times their cases:
# `tests/suite/common::proptest_cases`). CI runs this (`.ci/run`).
set -euo pipefail
cd "$(dirname "$0")/.."
VIGIL_SLOW=1 exec scripts/test.sh
