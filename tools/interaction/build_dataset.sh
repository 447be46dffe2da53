#!/usr/bin/env bash
# Training and validation samples from the INTERACTION recordings in $TRAJGRAPH_DATA/interaction (never copied into
# the repository): every location's map compiled with its UTM origin (0, 0), every recording (vehicle file plus the
# pedestrian file of the same number, merged into one scene) through `trajgraph dataset build`. The dataset's own
# validation list decides the split. Deterministic: the same inputs give the same sample files.
#
#   tools/interaction/build_dataset.sh OUT CONFIG [EVERY_MS] [BUSY_EVERY_MS]
#   RECORDINGS_PER_LOCATION=N tools/interaction/build_dataset.sh ...   # the first N training recordings only
#
# OUT/maps/LOC.tgm, OUT/train/LOC_NNN/, OUT/val/LOC_NNN/. EVERY_MS (default 2000) is the time between samples;
# the two locations with the most recorded time (DR_USA_Roundabout_FT, DR_USA_Intersection_MA: 61% of all frames)
# are sampled every BUSY_EVERY_MS (default 4000) so that no location dominates training. RECORDINGS_PER_LOCATION
# (default 0: all) keeps the first N training recordings of each location and no validation ones: the map
# autoencoder's pretraining set (docs/interaction.md).
set -euo pipefail
OUT="${1:?output directory}"; CONFIG="${2:?model config (.json) or weights (.tgw)}"
EVERY="${3:-2000}"; BUSY_EVERY="${4:-4000}"; LIMIT="${RECORDINGS_PER_LOCATION:-0}"
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
DATA="${TRAJGRAPH_INTERACTION:-${TRAJGRAPH_DATA:-$ROOT/../shared/data}/interaction}"
TG="${TRAJGRAPH:-$ROOT/target/release/trajgraph}"
VAL_LIST="$DATA/recorded_trackfiles/validation-set-list_INTERACTION-dataset_v1.txt"
[ -x "$TG" ] || { echo "build the CLI first: cargo build --release -p trajgraph-tools" >&2; exit 1; }
[ -f "$VAL_LIST" ] || { echo "no INTERACTION data under $DATA (set TRAJGRAPH_INTERACTION)" >&2; exit 1; }
mkdir -p "$OUT/maps" "$OUT/train" "$OUT/val"

# "LOC" header lines followed by "vehicle_tracks_NNN" lines -> "LOC/vehicle_tracks_NNN" entries.
is_val() {
    awk -v want="$1/$2" 'NF == 0 { next } /^vehicle_tracks_/ { if (loc "/" $1 == want) found = 1; next }
        { loc = $1 } END { exit !found }' "$VAL_LIST"
}

for osm in "$DATA"/maps/*.osm; do
    loc="$(basename "$osm" .osm)"
    [ -d "$DATA/recorded_trackfiles/$loc" ] || continue
    pack="$OUT/maps/$loc.tgm"
    if [ ! -f "$pack" ] || [ "$osm" -nt "$pack" ] || [ "$TG" -nt "$pack" ]; then
        "$TG" map compile "$osm" --origin 0,0 --config "$CONFIG" -o "$pack"
    fi
    every="$EVERY"
    case "$loc" in DR_USA_Roundabout_FT|DR_USA_Intersection_MA) every="$BUSY_EVERY" ;; esac
    taken=0
    for veh in "$DATA/recorded_trackfiles/$loc"/vehicle_tracks_*.csv; do
        rec="$(basename "$veh" .csv)"; num="${rec#vehicle_tracks_}"
        tracks="$veh"
        ped="$DATA/recorded_trackfiles/$loc/pedestrian_tracks_$num.csv"
        [ -f "$ped" ] && tracks="$tracks,$ped"
        split=train; is_val "$loc" "$rec" && split=val
        if [ "$LIMIT" -gt 0 ]; then
            [ "$split" = val ] && continue
            [ "$taken" -ge "$LIMIT" ] && break
            taken=$((taken + 1))
        fi
        dest="$OUT/$split/${loc}_$num"
        [ -f "$dest/shard-0-of-1.json" ] && continue   # done in an earlier run
        "$TG" dataset build --map "$pack" --tracks "$tracks" --config "$CONFIG" \
            --every-ms "$every" --quiet -o "$dest"
    done
done
for split in train val; do
    printf '%s: %s recordings, %s samples\n' "$split" "$(ls "$OUT/$split" | wc -l)" \
        "$(find "$OUT/$split" -name 'sample-*.safetensors' | wc -l)"
done
