#!/usr/bin/env bash
# Rebuilds the demo model from nothing: synthesised maps -> simulated traffic -> samples -> training -> weights.
#   tools/demo/make_demo.sh WORKDIR [EPOCHS] [BUDGET_MIN] [CONFIG]
# CONFIG defaults to tools/reference/configs/demo.json (HG+SSG+AP); demo_hg.json trains the HG ablation variant.
# Training data: 8 synthesised maps (four kinds x two seeds), 180 s of traffic each, one sample per second.
# Validation: one more synthesised map per kind, 60 s each. The real example map's traffic is the held-out test set
# (tools/demo/eval_demo.sh). Everything is deterministic for the seeds below.
set -euo pipefail
cd "$(dirname "$0")/../.."
W="${1:?work directory}"; EPOCHS="${2:-8}"; BUDGET="${3:-40}"
TG=target/release/trajgraph
PY="${TRAJGRAPH_PYTHON:-python3}"
export PYTHONPATH="$PWD/tools/reference"
CFG="${4:-tools/reference/configs/demo.json}"
NAME="$(basename "$CFG" .json)"
mkdir -p "$W"
i=0
for kind in intersection t-junction roundabout highway-merge; do
    for seed in 1 2 3; do
        i=$((i + 1))
        peds=10; [ "$kind" = highway-merge ] && peds=0
        split=train; dur=180; [ "$seed" = 3 ] && split=val && dur=60
        $TG map synth --kind "$kind" --seed "$seed" -o "$W/$kind-$seed.osm" >/dev/null
        $TG simulate --map "$W/$kind-$seed.osm" --duration "$dur" --seed "$((100 + i))" --vehicles 18 \
            --pedestrians "$peds" --cyclists 3 --radius 90 -o "$W/$kind-$seed.csv" >/dev/null
        $TG dataset build --map "$W/$kind-$seed.osm" --tracks "$W/$kind-$seed.csv" --config "$CFG" \
            --every-ms 1000 --quiet -o "$W/$split/$kind-$seed"
    done
done
train_dirs=$(for d in "$W"/train/*; do printf -- '--samples %s ' "$d"; done)
val_dirs=$(for d in "$W"/val/*; do printf -- '--val %s ' "$d"; done)
"$PY" -m trajgraph_ref train --config "$CFG" $train_dirs $val_dirs --epochs "$EPOCHS" --seed 1 \
    --weight-decay 0.005 --score-loss hinge --wta-eps 0 \
    --time-budget-min "$BUDGET" --log "$W/$NAME.train.log" -o "$W/$NAME.pt"
$TG convert "$W/$NAME.pt" --config "$CFG" -o "$W/$NAME.tgw"
