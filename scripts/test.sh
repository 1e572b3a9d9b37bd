#!/usr/bin/env bash
# Install everything the tests need (scripts/setup.sh dev), then run the test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh dev
export OMP_WAIT_POLICY=PASSIVE  # torch on a busy 2-core machine slows tenfold without it
exec .venv/bin/python -m pytest -q "$@"
