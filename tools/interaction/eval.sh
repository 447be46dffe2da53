#!/usr/bin/env bash
# Evaluates weight files on the INTERACTION validation samples of build_dataset.sh, per location and pooled, beside
# constant velocity: minADE/minFDE/MR at k = 1, 5, 10 and the off-road rate (its rb rows: vehicles only), rb and
# nrb apart. Writes OUT/LOC.json and OUT/pooled.json (`trajgraph eval --json`) and prints a Markdown table.
#   tools/interaction/eval.sh DATA OUT W1.tgw [W2.tgw ...]
#   RANKING=expected-ade tools/interaction/eval.sh ...   # modes ranked by expected displacement (default: probability)
set -euo pipefail
DATA="${1:?samples}"; OUT="${2:?output directory}"; shift 2
[ "$#" -gt 0 ] || { echo "give at least one weight file" >&2; exit 1; }
ROOT="$(cd "$(dirname "$0")/../.." && pwd)"
TG="${TRAJGRAPH:-$ROOT/target/release/trajgraph}"
mkdir -p "$OUT"
weights=(); for w in "$@"; do weights+=(--weights "$w"); done
weights+=(--ranking "${RANKING:-probability}")
all=()
for loc in $(ls "$DATA/val" | sed 's/_[0-9]*$//' | sort -u); do
    dirs=(); for d in "$DATA/val/${loc}"_*/; do dirs+=(--samples "$d"); all+=(--samples "$d"); done
    "$TG" eval "${dirs[@]}" "${weights[@]}" --json > "$OUT/$loc.json"
done
"$TG" eval "${all[@]}" "${weights[@]}" --json > "$OUT/pooled.json"
"${TRAJGRAPH_PYTHON:-python3}" - "$OUT" <<'PY'
import json, os, sys
out = sys.argv[1]
names = sorted(f[:-5] for f in os.listdir(out) if f.endswith(".json") and f != "pooled.json") + ["pooled"]
print("| location | model | split | agents | minADE_1 | minADE_5 | minADE_10 | minFDE_1 | minFDE_5 | minFDE_10 | MR_1 | MR_5 | MR_10 | off-road |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
f2 = lambda v: "-" if v is None else f"{v:.2f}"
for n in names:
    for r in json.load(open(os.path.join(out, n + ".json")))["rows"]:
        a, f, m = r["minADE"], r["minFDE"], r["MR"]
        print(f"| {n} | {r['model']} | {r['split']} | {r['agents']} | " + " | ".join(f2(x[k]) for x in (a, f, m) for k in ("1", "5", "10"))
              + f" | {f2(r['ORR'])} |")
PY
