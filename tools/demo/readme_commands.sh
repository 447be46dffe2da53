#!/usr/bin/env bash
# Runs every command README.md and docs/commands.md list (the synopses), with concrete arguments on the
# shipped demo map and models, and fails on the first one that fails or writes nothing. CI runs it from a clean
# clone, so a README command that stops working fails CI.
#   tools/demo/readme_commands.sh [TRAJGRAPH]      (default: target/release/trajgraph)
set -euo pipefail
cd "$(dirname "$0")/../.."
T="${1:-target/release/trajgraph}"
W="$(mktemp -d)"
trap 'rm -rf "$W"' EXIT
run() { echo "+ trajgraph $*"; "$T" "$@" > "$W/out.txt"; tail -n 2 "$W/out.txt"; }
exists() { for f in "$@"; do [ -s "$f" ] || { echo "missing or empty: $f"; exit 1; }; done; }

MAP=weights/demo-map.osm
run predict --demo --png "$W/demo.png" --svg "$W/demo.svg"
exists "$W/demo.png" "$W/demo.svg"
run simulate --map $MAP --duration 12 --seed 1 -o "$W/tracks.csv"
run dataset build --map $MAP --tracks "$W/tracks.csv" --config weights/demo.tgw --quiet -o "$W/shards"
exists "$W/shards/shard-0-of-1.json"
run predict --map $MAP --weights weights/demo.tgw --tracks "$W/tracks.csv" --at 4000 --json "$W/f.json" \
    --png "$W/f.png" --svg "$W/f.svg"
exists "$W/f.json" "$W/f.png" "$W/f.svg"
run predict --map $MAP --weights weights/demo.tgw --tracks "$W/tracks.csv" --at 4000 --ranking expected-ade \
    --json "$W/fe.json"
grep -q '"ranking": "expected-ade"' "$W/fe.json" || { echo "predict --ranking: not in $W/fe.json"; exit 1; }
run predict --map $MAP --weights weights/demo.tgw --tracks "$W/tracks.csv" --stream --quiet --json "$W/stats.json"
exists "$W/stats.json"
run eval --map $MAP --tracks "$W/tracks.csv" --weights weights/demo.tgw --weights weights/demo_hg.tgw --quiet \
    --details "$W/d.json"
exists "$W/d.json"
run eval --samples "$W/shards" --weights weights/demo.tgw --json --quiet
run map compile $MAP -o "$W/demo.tgm"
run graph build --map "$W/demo.tgm" --config tools/reference/configs/demo.json --tracks "$W/tracks.csv" --at 3000 \
    -o "$W/G.safetensors"
run graph render --map "$W/demo.tgm" --config weights/demo.tgw --graph "$W/G.safetensors" -o "$W/graph.png"
exists "$W/graph.png"
run graph inspect "$W/G.safetensors" --config weights/demo.tgw
run graph synth --config tools/reference/configs/demo.json --agents 32 --segments 1500 -o "$W/S.safetensors"
run anchors --map "$W/demo.tgm" --pose=-3,-40,1.57 --json
run convert weights/demo.pt --config tools/reference/configs/demo.json -o "$W/model.tgw"
cmp "$W/model.tgw" weights/demo.tgw
run inspect "$W/model.tgw"
run inspect weights/demo.pt --json
run config tools/reference/configs/paper.json
run config weights/demo.tgw --fields
run forward --weights weights/demo.tgw --graph "$W/G.safetensors" -o "$W/out.safetensors"
exists "$W/out.safetensors"
# The wgpu backend (the README's test command builds with every feature; CI runs it on lavapipe).
run forward --weights weights/demo.tgw --graph "$W/G.safetensors" -o "$W/out_wgpu.safetensors" --backend wgpu
exists "$W/out_wgpu.safetensors"
run bench --weights weights/demo.tgw --graph "$W/G.safetensors" --runs 2 --backend wgpu
run predict --map $MAP --weights weights/demo.tgw --tracks "$W/tracks.csv" --at 4000 --backend wgpu
run bench --weights weights/demo.tgw --graph "$W/G.safetensors" --runs 5 --json
run bench --weights weights/demo.tgw --graph "$W/S.safetensors" --runs 3 --threads 2
run bench-kernels --config weights/demo.tgw
run plan --config weights/interaction.tgw --agents 64 --segments 1500
run map inspect "$W/demo.tgm" --json -o "$W/map.json"
exists "$W/map.json"
run map render "$W/demo.tgm" -o "$W/example.png"
run map render $MAP -o "$W/layers.png" --layers
run map synth --kind roundabout -o "$W/r.osm"
exists "$W/example.png" "$W/layers.png" "$W/r.osm"
echo "every README command ran"
