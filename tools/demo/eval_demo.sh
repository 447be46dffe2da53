#!/usr/bin/env bash
# Held-out evaluation of demo models on the real Lanelet2 example map (never seen in training): simulated traffic
# around three busy areas, one sample per second. Prints the side-by-side table of every weight file (and the
# constant-velocity baseline), then checks the first weight file's engine metrics against the PyTorch reference's
# evaluation of REFERENCE_CKPT on the same samples, agent by agent.
#   tools/demo/eval_demo.sh WORKDIR DURATION_S REFERENCE_CKPT.pt WEIGHTS.tgw [MORE_WEIGHTS.tgw ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
W="${1:?work directory}"; DUR="${2:?duration}"; REF="${3:?reference checkpoint}"; shift 3
TG=target/release/trajgraph
PY="${TRAJGRAPH_PYTHON:-python3}"
export PYTHONPATH="$PWD/tools/reference"
mkdir -p "$W"
$TG map compile "${TRAJGRAPH_DATA:-../shared/data}/lanelet2/mapping_example.osm" --origin 49,8.4 -o "$W/example.tgm" >/dev/null
dirs=(); tracks=(); weights=()
for w in "$@"; do weights+=(--weights "$w"); done
i=0
for c in 1800,330 1150,580 1750,1050; do
    i=$((i + 1))
    $TG simulate --map "$W/example.tgm" --center "$c" --radius 80 --duration "$DUR" --seed "$((500 + i))" \
        --vehicles 18 --pedestrians 10 --cyclists 3 -o "$W/test-$i.csv" >/dev/null
    $TG dataset build --map "$W/example.tgm" --tracks "$W/test-$i.csv" --config "$1" --every-ms 1000 --quiet -o "$W/test-$i"
    dirs+=(--samples "$W/test-$i"); tracks+=(--tracks "$W/test-$i.csv")
done
$TG eval --map "$W/example.tgm" "${tracks[@]}" --every-ms 1000 "${weights[@]}" | tee "$W/table.txt"
$TG eval "${dirs[@]}" --weights "$1" --json --details "$W/engine-details.json" > "$W/engine.json"
"$PY" -m trajgraph_ref eval --config tools/reference/configs/demo.json --checkpoint "$REF" "${dirs[@]}" \
    --engine-details "$W/engine-details.json" | tee "$W/reference.txt"
