#!/usr/bin/env bash
# Trains (or resumes, from OUT.state.pt) the INTERACTION model on samples made by build_dataset.sh.
#   tools/interaction/train.sh DATA CONFIG OUT [THREADS] [EPOCHS]
# DATA is build_dataset.sh's output directory; OUT the model (.pt), with OUT.state.pt (resumable state) and
# OUT.train.log (settings and one line per epoch, with the constant-velocity baseline on validation scenes).
set -euo pipefail
DATA="${1:?samples}"; CONFIG="${2:?config}"; OUT="${3:?output .pt}"; THREADS="${4:-2}"; EPOCHS="${5:-40}"
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
PY="${TRAJGRAPH_PYTHON:-$ROOT/.venv/bin/python}"
args=()
for d in "$DATA"/train/*/; do args+=(--samples "$d"); done
for d in "$DATA"/val/*/; do args+=(--val "$d"); done
PYTHONPATH="$ROOT/tools/reference" exec "$PY" -m trajgraph_ref train --config "$CONFIG" "${args[@]}" \
    --val-max 400 --epochs "$EPOCHS" --seed 1 --threads "$THREADS" \
    --weight-decay 1e-4 --score-loss ce --wta-eps 0.05 --rotate --translate-m 5 \
    --checkpoint-min 10 --resume-state auto --log "$OUT.train.log" -o "$OUT"
