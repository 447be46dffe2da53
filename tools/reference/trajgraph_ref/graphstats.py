"""What the graph builder makes of real traffic (issue 13 item 6), read from `trajgraph dataset build` samples:

- SSG density: the semantic scene graph's agent-agent edges (the four `ssg` relations, reverse edges included)
  against the fully connected per-step social edges the HG variant would use (every ordered pair of distinct
  agent nodes at the same time step), the share of those ordered pairs the SSG connects at all, and the split by
  relation type (longitudinal, lateral, intersecting);
- anchors: per road-bound agent with ground truth, how many of the K anchor slots are filled and how many
  distinct anchor paths (distinct polylines) fill them.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Dict, Iterable, List

import numpy as np

from .config import ModelConfig
from .graphio import load_graph

SSG_RELATIONS = ("rb__ssg__rb", "rb__ssg__nrb", "nrb__ssg__rb", "nrb__ssg__nrb")
SSG_KINDS = ("longitudinal", "lateral", "intersecting")


def scene_stats(g: Dict[str, np.ndarray], k: int) -> Dict[str, object]:
    """Counts of one graph (a dict of arrays as `load_graph` returns)."""
    taus = np.concatenate([g["rb.tau"], g["nrb.tau"]])
    per_step = np.bincount(taus) if taus.size else np.zeros(0, dtype=np.int64)
    full = int(np.sum(per_step * (per_step - 1)))
    kinds = [0, 0, 0]
    ssg = 0
    n_rb = g["rb.tau"].shape[0]
    pairs = set()
    for rel in SSG_RELATIONS:
        attr = g.get(f"edge.{rel}.attr")
        if attr is None:
            continue
        ssg += attr.shape[0]
        for j in range(3):
            kinds[j] += int(np.sum(attr[:, j] > 0.5))
        src_t, _, dst_t = rel.split("__")
        idx = g[f"edge.{rel}.index"]
        off = lambda t: 0 if t == "rb" else n_rb
        pairs.update(zip((idx[0] + off(src_t)).tolist(), (idx[1] + off(dst_t)).tolist()))
    filled, distinct = [], []
    if "rb.anchor_mask" in g:
        mask, ptr, xy = g["rb.anchor_mask"], g["rb.anchor_ptr"], g["rb.anchor_xy"]
        for a in range(mask.shape[0]):
            paths = [xy[ptr[a * k + s]:ptr[a * k + s + 1]].tobytes() for s in range(k) if mask[a, s]]
            filled.append(len(paths))
            distinct.append(len(set(paths)))
    return {"full": full, "ssg": ssg, "pairs": len(pairs), "kinds": kinds, "filled": filled, "distinct": distinct}


def location_of(path: str) -> str:
    """`.../val/DR_USA_Roundabout_FT_003/sample-000001.safetensors` -> `DR_USA_Roundabout_FT`."""
    d = path.replace("\\", "/").rstrip("/").split("/")[-2]
    head, _, tail = d.rpartition("_")
    return head if tail.isdigit() else d


def summarise(stats: Iterable[Dict[str, object]], k: int) -> Dict[str, object]:
    full = ssg = pairs = 0
    kinds = [0, 0, 0]
    filled: List[int] = []
    distinct: List[int] = []
    scenes = 0
    for s in stats:
        scenes += 1
        full += s["full"]
        ssg += s["ssg"]
        pairs += s["pairs"]
        kinds = [a + b for a, b in zip(kinds, s["kinds"])]
        filled += s["filled"]
        distinct += s["distinct"]
    d = np.array(distinct, dtype=np.int64)
    return {
        "scenes": scenes,
        "ssg_edges": ssg,
        "full_edges": full,
        "ssg_share_of_full": (ssg / full) if full else None,
        "connected_pairs": pairs,
        "connected_share": (pairs / full) if full else None,
        "ssg_kinds": dict(zip(SSG_KINDS, kinds)),
        "rb_agents": int(d.size),
        "anchor_slots_filled_mean": float(np.mean(filled)) if filled else None,
        "distinct_anchors_mean": float(np.mean(d)) if d.size else None,
        "distinct_anchors_hist": {str(i): int(np.sum(d == i)) for i in range(k + 1)},
        "one_anchor_share": float(np.mean(d == 1)) if d.size else None,
    }


def run(paths: List[str], cfg: ModelConfig) -> Dict[str, object]:
    k = cfg.num_modes
    by_loc: Dict[str, List[Dict[str, object]]] = defaultdict(list)
    for p in paths:
        by_loc[location_of(p)].append(scene_stats(load_graph(p, cfg), k))
    out = {loc: summarise(v, k) for loc, v in sorted(by_loc.items())}
    out["pooled"] = summarise((s for v in by_loc.values() for s in v), k)
    return out


def table(res: Dict[str, object]) -> str:
    rows = ["| location | scenes | SSG edges | fully connected | SSG / full | pairs connected | lon / lat / int | "
            "rb agents | filled slots | distinct anchors | one anchor for all |",
            "|---|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|"]
    for loc, r in res.items():
        pct = lambda v: "-" if v is None else f"{100 * v:.1f}%"
        share, conn = pct(r["ssg_share_of_full"]), pct(r["connected_share"])
        kinds = " / ".join(str(r["ssg_kinds"][n]) for n in SSG_KINDS)
        f = lambda v, fmt: "-" if v is None else fmt.format(v)
        rows.append(f"| {loc} | {r['scenes']} | {r['ssg_edges']} | {r['full_edges']} | {share} | {conn} | {kinds} | "
                    f"{r['rb_agents']} | {f(r['anchor_slots_filled_mean'], '{:.2f}')} | "
                    f"{f(r['distinct_anchors_mean'], '{:.2f}')} | {f(r['one_anchor_share'], '{:.0%}')} |")
    return "\n".join(rows)


def main(a) -> None:
    import glob
    import os
    from .config import load_config
    cfg = load_config(a.config)
    paths: List[str] = []
    for d in a.samples:
        paths += sorted(glob.glob(os.path.join(d, "sample-*.safetensors")))
    if not paths:
        raise SystemExit("graphstats: no sample files (sample-*.safetensors) under the given --samples directories")
    res = run(paths, cfg)
    print(json.dumps(res) if a.json else table(res))
