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
# START_EPOCH=N: continue from OUT's plain weights after epoch N (fresh optimiser moments) instead of OUT.state.pt,
# for when the model was kept but not its state (the trainer says so). EXTRA_ARGS: more trainer options, e.g. for
# the MA model "--map-encoder weights/interaction_ma_ae.pt --zmap-cache DIR" (and "--init-from weights/interaction.pt
# --ctx-passthrough" on its first run only: a run that resumes a training state or START_EPOCH refuses them; a
# "--warmup-steps N" stays on the command line of a resumed run; docs/interaction.md, "The full model").
if [ -n "${START_EPOCH:-}" ]; then
    resume=(--resume "$OUT" --start-epoch "$START_EPOCH")
else
    resume=(--resume-state auto)
fi
PYTHONPATH="$ROOT/tools/reference" exec "$PY" -m trajgraph_ref train --config "$CONFIG" "${args[@]}" \
    --val-max 400 --epochs "$EPOCHS" --seed 1 --threads "$THREADS" \
    --weight-decay 1e-4 --score-loss ce --wta-eps 0.05 --rotate --translate-m 5 \
    --checkpoint-min 10 "${resume[@]}" ${EXTRA_ARGS:-} --log "$OUT.train.log" -o "$OUT"
