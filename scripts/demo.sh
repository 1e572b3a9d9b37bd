#!/usr/bin/env bash
# Install sufleca (scripts/setup.sh), then run the demo on the embedded default assets and model.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/setup.sh
export OMP_WAIT_POLICY=PASSIVE
exec .venv/bin/sufleca demo --out "${1:-demo_out}"
