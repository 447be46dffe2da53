"""Timing the reference on a graph file, stage by stage, in the same layout as `trajgraph bench --json`."""

from __future__ import annotations

import json
import time

import numpy as np
import torch

from .checkpoint import load_checkpoint
from .config import load_config
from .graphio import load_graph

STAGES = ["graph", "embedding", "agent", "map", "fusion", "map_encoder", "merge", "anchors", "decoder"]


def nearest_rank(v, q):
    v = sorted(v)
    if not v:
        return 0.0
    i = min(max(int(np.ceil(q * len(v))), 1), len(v)) - 1
    return v[i]


def bench(config: str, checkpoint: str, graph: str, runs: int) -> dict:
    torch.set_num_threads(1)
    cfg = load_config(config)
    model = load_checkpoint(cfg, checkpoint)
    g = load_graph(graph, cfg)
    per = {s: [] for s in STAGES + ["total"]}
    with torch.no_grad():
        for i in range(3 + runs):
            marks = []
            model(g, marks=marks)
            if i < 3:
                continue
            t0 = marks[0][1]
            prev = t0
            seen = {}
            for name, t in marks[1:]:
                seen[name] = t - prev
                prev = t
            for s in STAGES:
                per[s].append(seen.get(s, 0.0))
            per["total"].append(marks[-1][1] - t0)
    agents = int(len(g["rb.cur"]) + len(g["nrb.cur"]))
    nodes = int(len(g["rb.x"]) + len(g["nrb.x"]) + len(g["m.x"]))
    edges = int(sum(g[f"edge.{r.key}.index"].shape[1] for r in cfg.all_relations()))
    patches = int(len(g["rb.x"]) + len(g["nrb.x"])) if cfg.map_ae else 0
    stages = {s: {"median_ms": nearest_rank(v, 0.5) * 1e3, "p99_ms": nearest_rank(v, 0.99) * 1e3,
                  "max_ms": max(v) * 1e3 if v else 0.0, "min_ms": min(v) * 1e3 if v else 0.0}
              for s, v in per.items()}
    return {"engine": "pytorch", "detail": f"torch {torch.__version__}, 1 thread", "graph": graph, "runs": runs,
            "threads": 1, "agents": agents, "nodes": nodes, "edges": edges, "patches": patches, "stages": stages}


def report(r: dict) -> str:
    lines = [f"{r['engine']} ({r['detail']}) on {r['graph']}: {r['agents']} agents, {r['nodes']} nodes, "
             f"{r['edges']} edges, {r['patches']} patches; {r['runs']} runs",
             f"{'stage':<12} {'median ms':>11} {'p99 ms':>11} {'max ms':>11}"]
    for s, v in r["stages"].items():
        lines.append(f"{s:<12} {v['median_ms']:>11.3f} {v['p99_ms']:>11.3f} {v['max_ms']:>11.3f}")
    return "\n".join(lines)


def main_bench(a) -> None:
    r = bench(a.config, a.checkpoint, a.graph, a.runs)
    print(json.dumps(r) if a.json else report(r))
