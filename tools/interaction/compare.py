"""Compact comparison of the weight files of one or more `eval.sh` runs: per location the vehicles' off-road rate
and displacement, and the walkers' top mode, one column per model; then the pooled rows for all agents.

    python3 tools/interaction/compare.py OUT [OUT2 ...]

Each OUT is an eval.sh output directory (LOC.json, pooled.json). Models are named by their eval row name, with the
run's ranking appended when the runs differ in it (e.g. an OUT made with RANKING=expected-ade). Constant velocity
and the recorded future are taken from the first run only (they do not depend on the weights or the ranking).
"""

from __future__ import annotations

import json
import os
import sys

BASELINES = ("constant velocity", "recorded future")


def load(out: str) -> dict[str, dict]:
    names = sorted(f[:-5] for f in os.listdir(out) if f.endswith(".json") and f != "pooled.json") + ["pooled"]
    return {n: json.load(open(os.path.join(out, n + ".json"))) for n in names}


def columns(runs: list[dict[str, dict]]) -> list[tuple[int, str, str]]:
    """(run index, row model name, column label) for every model to show."""
    rankings = {next(iter(r.values())).get("ranking", "probability") for r in runs}
    cols = []
    for i, r in enumerate(runs):
        pooled = r["pooled"]
        tag = f" [{pooled.get('ranking', 'probability')}]" if len(rankings) > 1 else ""
        for m in dict.fromkeys(row["model"] for row in pooled["rows"]):
            if m in BASELINES:
                if i == 0:
                    cols.append((i, m, m))
                continue
            cols.append((i, m, m + tag))
    return cols


def row(run: dict, loc: str, model: str, split: str):
    for r in run[loc]["rows"]:
        if r["model"] == model and r["split"] == split:
            return r
    return None


def fmt(v, digits=2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def main(outs: list[str]) -> None:
    runs = [load(o) for o in outs]
    cols = columns(runs)
    locs = list(runs[0])
    print("Vehicles (rb): off-road / minADE_1 / minADE_10 / minFDE_10 / MR_10; walkers (nrb): minADE_1\n")
    print("| location | agents rb / nrb | " + " | ".join(c[2] for c in cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for loc in locs:
        cells = []
        for i, m, _ in cols:
            rb, nrb = row(runs[i], loc, m, "rb"), row(runs[i], loc, m, "nrb")
            if rb is None or not rb["agents"]:
                cells.append("-")
                continue
            a, f, mr = rb["minADE"], rb["minFDE"], rb["MR"]
            walkers = fmt(nrb["minADE"]["1"]) if nrb and nrb["agents"] else "-"
            cells.append(f"{fmt(rb['ORR'], 3)} / {fmt(a['1'])} / {fmt(a['10'])} / {fmt(f['10'])} / {fmt(mr['10'])}; "
                         f"{walkers}")
        rb0, nrb0 = row(runs[0], loc, cols[0][1], "rb"), row(runs[0], loc, cols[0][1], "nrb")
        print(f"| {loc} | {rb0['agents'] if rb0 else 0} / {nrb0['agents'] if nrb0 else 0} | " + " | ".join(cells) + " |")
    print("\nPooled, all agents:\n")
    keys = [("minADE", k) for k in ("1", "5", "10")] + [("minFDE", k) for k in ("1", "5", "10")] + \
        [("MR", k) for k in ("1", "5", "10")]
    print("| model | " + " | ".join(f"{m}_{k}" for m, k in keys) + " | off-road (vehicles) |")
    print("|---|" + "---|" * (len(keys) + 1))
    for i, m, label in cols:
        a, rb = row(runs[i], "pooled", m, "all"), row(runs[i], "pooled", m, "rb")
        print(f"| {label} | " + " | ".join(fmt(a[g][k], 3) for g, k in keys) + f" | {fmt(rb['ORR'], 3)} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(sys.argv[1:])
