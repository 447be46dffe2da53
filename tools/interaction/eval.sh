#!/usr/bin/env bash
# Evaluates weight files on the INTERACTION validation samples of build_dataset.sh, per location and pooled, beside
# constant velocity: minADE/minFDE/MR at k = 1, 5, 10 and the off-road rate (its rb rows: vehicles only), rb and
# nrb apart. Writes OUT/LOC.json (`trajgraph eval --json`) and OUT/pooled.json (their agent-weighted means) and
# prints a Markdown table.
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
for loc in $(ls "$DATA/val" | sed 's/_[0-9]*$//' | sort -u); do
    dirs=(); for d in "$DATA/val/${loc}"_*/; do dirs+=(--samples "$d"); done
    "$TG" eval "${dirs[@]}" "${weights[@]}" --json > "$OUT/$loc.json"
done
"${TRAJGRAPH_PYTHON:-python3}" - "$OUT" <<'PY'
import json, os, sys
out = sys.argv[1]
# Pooled: every metric is a mean over agents, so the pooled value is the agent-weighted mean of the locations'
# (the same numbers as one `trajgraph eval` over all directories, up to rounding, at half the evaluation time).
locs = [json.load(open(os.path.join(out, f))) for f in sorted(os.listdir(out)) if f.endswith(".json") and f != "pooled.json"]
rows = []
for i, r0 in enumerate(locs[0]["rows"]):
    parts = [l["rows"][i] for l in locs]
    assert all((p["model"], p["split"]) == (r0["model"], r0["split"]) for p in parts), "locations' rows differ"
    n = sum(p["agents"] for p in parts)
    mean = lambda get: None if n == 0 or any(get(p) is None for p in parts if p["agents"]) else \
        sum(p["agents"] * get(p) for p in parts if p["agents"]) / n
    rows.append({"model": r0["model"], "split": r0["split"], "agents": n,
                 **{m: {k: mean(lambda p: p[m][k]) for k in r0[m]} for m in ("minADE", "minFDE", "MR")},
                 "ORR": mean(lambda p: p["ORR"])})
json.dump({"samples": sum(l["samples"] for l in locs), "ranking": locs[0].get("ranking"), "rows": rows},
          open(os.path.join(out, "pooled.json"), "w"), indent=1)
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
