#!/usr/bin/env bash
# Regenerates every golden fixture: the reference's weights, graphs and outputs, then the engine weight files.
# Usage: weights/golden/regenerate.sh [PYTHON]   (PYTHON: an interpreter with tools/reference/requirements.txt)
set -euo pipefail
cd "$(dirname "$0")/../.."
PY="${1:-${TRAJGRAPH_PYTHON:-python3}}"
PYTHONPATH=tools/reference "$PY" -m trajgraph_ref golden -o weights/golden
for c in golden_full golden_hg golden_mixed; do
    cargo run --quiet --release -p trajgraph-tools -- convert "weights/golden/$c.pt" \
        --config "tools/reference/configs/$c.json" -o "weights/golden/$c.tgw"
done
