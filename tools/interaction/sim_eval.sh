#!/usr/bin/env bash
# Simulated traffic (`trajgraph simulate`) on maps a model has and has not seen, to tell an unseen map from unseen
# traffic: the Lanelet2 example map (never in any training set; the same three areas as tools/demo/eval_demo.sh)
# and two INTERACTION maps (DR_USA_Roundabout_FT, DR_USA_Intersection_MA: the INTERACTION model trained on their
# real recordings). Each map gets three 80 m areas of DURATION_S seconds (18 vehicles, 10 pedestrians, 3 cyclists),
# one sample per second, and one `trajgraph eval` table of every weight file beside constant velocity and the
# simulated futures.
#   tools/interaction/sim_eval.sh WORKDIR DURATION_S WEIGHTS.tgw [MORE_WEIGHTS.tgw ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
W="${1:?work directory}"; DUR="${2:?duration}"; FIRST="${3:?weights}"; shift 2
TG=target/release/trajgraph
DATA="${TRAJGRAPH_DATA:-../shared/data}"
IA="$DATA/interaction/maps"
mkdir -p "$W"
weights=()
for w in "$@"; do weights+=(--weights "$w"); done
# name, OSM, origin, then the areas' centres ("-": the vehicle lane nearest the map's centre); area i has seed
# 500 + i. The map pack's anchor table uses the first weight file's settings.
run() {
    local name="$1" osm="$2" origin="$3"; shift 3
    "$TG" map compile "$osm" --origin "$origin" --config "$FIRST" -o "$W/$name.tgm" >/dev/null
    local tracks=() i=0 c
    for c in "$@"; do
        i=$((i + 1))
        local centre=()
        [ "$c" != - ] && centre=(--center "$c")
        "$TG" simulate --map "$W/$name.tgm" "${centre[@]}" --radius 80 --duration "$DUR" --seed "$((500 + i))" \
            --vehicles 18 --pedestrians 10 --cyclists 3 -o "$W/$name-$i.csv" >/dev/null
        tracks+=(--tracks "$W/$name-$i.csv")
    done
    echo "== $name"
    "$TG" eval --map "$W/$name.tgm" "${tracks[@]}" --every-ms 1000 "${weights[@]}" | tee "$W/$name.txt"
}
run example "$DATA/lanelet2/mapping_example.osm" 49,8.4 1800,330 1150,580 1750,1050
run DR_USA_Roundabout_FT "$IA/DR_USA_Roundabout_FT.osm" 0,0 - - -
run DR_USA_Intersection_MA "$IA/DR_USA_Intersection_MA.osm" 0,0 - - -
