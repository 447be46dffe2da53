"""The engine's streaming frame latency against PyTorch's from-scratch forward pass on the same frames, in one
script (issue 10's side-by-side evidence):

    python -m trajgraph_ref streamcompare --engine target/release/trajgraph \
        --map /tmp/ia/maps/DR_USA_Intersection_EP0.tgm \
        --tracks .../vehicle_tracks_000.csv,.../pedestrian_tracks_000.csv \
        --from-ms 10000 --to-ms 40000 --every 15 --workdir /tmp/streamcompare --json streamcompare.json

The rows of the track files inside [--from-ms, --to-ms] are written to trimmed copies in the workdir. The engine
streams every frame of them through its Predictor (`trajgraph predict --stream`: push + graph build + forward per
frame, with the predictor's exact frame-to-frame reuse); its latency statistics come from its `--json` file. The
reference then takes every `--every`-th frame after the history window is full, gets that frame's graph from
`trajgraph graph build` (built beforehand and not timed: the prebuilt graph is free for PyTorch, which favours
it) and times one forward pass of it (one thread, eval mode, no autograd, after one untimed warm-up pass on the
first graph). Both sides run one after the other, single-threaded, with the same weights (random with seed 1
unless --checkpoint).
"""

from __future__ import annotations

import datetime
import json
import os
import shlex
import subprocess
import sys
import time

import torch

from .bench import STAGES, nearest_rank
from .checkpoint import load_checkpoint, save_pt
from .compare import cpu_name
from .config import load_config
from .graphio import load_graph
from .model import init_model

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_CONFIG = os.path.join(HERE, "configs", "paper.json")
ENGINE_STAGES = ["push", "graph", "patches", "encode", "forward", "output"]
# Issue 10's targets: the streaming p99 at least 5x faster than PyTorch from scratch with the engine on one core,
# 10x with it on two (PyTorch on one thread either way).
TARGET_P99 = {1: 5.0, 2: 10.0}


def trim_tracks(paths, lo, hi, outdir):
    """Copy the rows of each track file with lo <= timestamp_ms <= hi (None: unbounded) to outdir; returns the
    trimmed files that kept a row and the sorted timestamps of all of them."""
    os.makedirs(outdir, exist_ok=True)
    out, stamps = [], set()
    for i, p in enumerate(paths):
        with open(p) as f:
            header = f.readline()
            cols = [c.strip() for c in header.strip().split(",")]
            if "timestamp_ms" not in cols:
                raise ValueError(f"{p}: no timestamp_ms column in the header")
            k = cols.index("timestamp_ms")
            rows = []
            for line in f:
                if not line.strip():
                    continue
                t = int(line.split(",", k + 1)[k])
                if (lo is None or t >= lo) and (hi is None or t <= hi):
                    rows.append(line)
                    stamps.add(t)
        if not rows:
            print(f"streamcompare: {p} has no row in the window, left out", file=sys.stderr)
            continue
        dst = os.path.join(outdir, f"{i}-{os.path.basename(p)}")
        with open(dst, "w") as f:
            f.write(header)
            f.writelines(rows)
        out.append(dst)
    if not out:
        raise ValueError("no track file has a row in the window")
    return out, sorted(stamps)


def stats_ms(v):
    """p50/p99/max/min in ms of a list of seconds (nearest rank, as bench)."""
    return {"p50_ms": nearest_rank(v, 0.5) * 1e3, "p99_ms": nearest_rank(v, 0.99) * 1e3,
            "max_ms": max(v) * 1e3 if v else 0.0, "min_ms": min(v) * 1e3 if v else 0.0}


def engine_version(engine):
    r = subprocess.run([engine, "--version"], capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else ""


def time_forward(model, g):
    """Seconds of one forward pass, and its per-stage seconds from the model's marks."""
    marks = []
    t0 = time.perf_counter()
    model(g, marks=marks)
    total = time.perf_counter() - t0
    seen, prev = {}, marks[0][1]
    for name, t in marks[1:]:
        seen[name] = t - prev
        prev = t
    return total, seen


def main(a) -> int:
    if a.every < 1:
        print(f"error: --every must be at least 1, got {a.every}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    wd = os.path.abspath(a.workdir)
    os.makedirs(wd, exist_ok=True)
    load0 = os.getloadavg()
    config = os.path.abspath(a.config or DEFAULT_CONFIG)
    cfg = load_config(config)
    origin = ["--origin", a.origin] if a.origin else []

    # Weights: the checkpoint given, or a random initialisation with seed 1; the engine gets the same, converted.
    if a.checkpoint:
        pt, weights_note = os.path.abspath(a.checkpoint), a.checkpoint
    else:
        pt, weights_note = os.path.join(wd, f"{cfg.name}.pt"), "random init, seed 1"
        save_pt(init_model(cfg, 1), pt)
    tgw = os.path.join(wd, f"{cfg.name}.tgw")
    r = subprocess.run([a.engine, "convert", pt, "--config", config, "-o", tgw], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"trajgraph convert failed ({r.returncode}):\n{r.stderr}")

    tracks, stamps = trim_tracks([p.strip() for p in a.tracks.split(",") if p.strip()], a.from_ms, a.to_ms,
                                 os.path.join(wd, "tracks"))
    tracks_arg = ",".join(tracks)

    # Engine: every frame of the trimmed recording through the predictor.
    stats_path = os.path.join(wd, "stream-stats.json")
    print(f"streamcompare: engine streams {len(stamps)} frames ({stamps[0]}..{stamps[-1]} ms)", file=sys.stderr)
    t0 = time.perf_counter()
    r = subprocess.run([a.engine, "predict", "--map", a.map, *origin, "--weights", tgw, "--tracks", tracks_arg,
                        "--stream", "--quiet", "--threads", str(a.threads), "--json", stats_path],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"trajgraph predict --stream failed ({r.returncode}):\n{r.stderr}")
    engine_wall = time.perf_counter() - t0
    with open(stats_path) as f:
        eng = json.load(f)

    # PyTorch: every N-th frame once the history window is full, graphs built by the engine (untimed).
    hist_ms = round((cfg.history_steps - 1) * cfg.step_s * 1000)
    chosen = [t for t in stamps if t >= stamps[0] + hist_ms][::a.every]
    if not chosen:
        raise ValueError(f"the window is shorter than the {hist_ms} ms history: no frame for PyTorch")
    print(f"streamcompare: building {len(chosen)} graphs for PyTorch ({chosen[0]}..{chosen[-1]} ms, every "
          f"{a.every}th frame)", file=sys.stderr)
    graphs, skipped = [], []
    for t in chosen:
        gp = os.path.join(wd, f"graph-{t}.safetensors")
        r = subprocess.run([a.engine, "graph", "build", "--map", a.map, *origin, "--config", config, "--tracks",
                            tracks_arg, "--at", str(t), "-o", gp], capture_output=True, text=True)
        if r.returncode != 0:
            skipped.append({"t_ms": t, "error": r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""})
            print(f"streamcompare: no graph at {t} ms: {skipped[-1]['error']}", file=sys.stderr)
            continue
        graphs.append((t, gp))
    if not graphs:
        raise RuntimeError("graph build failed for every chosen frame")

    model = load_checkpoint(cfg, pt)
    per_frame, totals, stages = [], [], {s: [] for s in STAGES}
    with torch.no_grad():
        g = load_graph(graphs[0][1], cfg)
        time_forward(model, g)  # warm-up, untimed
        for t, gp in graphs:
            g = load_graph(gp, cfg)
            total, seen = time_forward(model, g)
            totals.append(total)
            for s in STAGES:
                stages[s].append(seen.get(s, 0.0))
            agents = int(len(g["rb.cur"]) + len(g["nrb.cur"]))
            nodes = int(len(g["rb.x"]) + len(g["nrb.x"]) + len(g["m.x"]))
            patches = int(len(g["rb.x"]) + len(g["nrb.x"])) if cfg.map_ae else 0
            per_frame.append({"t_ms": t, "ms": total * 1e3, "agents": agents, "nodes": nodes, "patches": patches})
            print(f"streamcompare: PyTorch {t} ms: {agents} agents, {nodes} nodes, {total * 1e3:.1f} ms",
                  file=sys.stderr)
            del g
    load1 = os.getloadavg()

    pyt = stats_ms(totals)
    ratio_p50 = pyt["p50_ms"] / eng["total"]["p50_ms"] if eng["total"]["p50_ms"] > 0 else float("nan")
    ratio_p99 = pyt["p99_ms"] / eng["total"]["p99_ms"] if eng["total"]["p99_ms"] > 0 else float("nan")
    res = {
        "date": datetime.date.today().isoformat(),
        "command": "python -m trajgraph_ref " + shlex.join(sys.argv[1:]),
        "cpu": cpu_name(),
        "engine_binary": {"path": a.engine, "version": engine_version(a.engine),
                          "mtime": datetime.datetime.fromtimestamp(os.path.getmtime(a.engine)).isoformat(
                              timespec="seconds")},
        "loadavg_start": list(load0), "loadavg_end": list(load1),
        "map": a.map, "tracks": a.tracks, "window_ms": [a.from_ms, a.to_ms],
        "config": cfg.name, "weights": weights_note,
        "engine": {"frames_streamed": eng["frames"] + 1, "warm_frames": eng["frames"], "first_ms": stamps[0],
                   "last_ms": stamps[-1], "cold_ms": eng["cold_ms"], "setup_ms": eng["setup_ms"],
                   "skipped_frames": eng["skipped_frames"], "latent_reuse": eng["latent_reuse"],
                   "threads": eng["threads"], "wall_s": engine_wall, "stages": eng["stages"],
                   "total": eng["total"], "work": eng.get("work")},
        "pytorch": {"detail": f"torch {torch.__version__}, 1 thread, no_grad, eval", "every": a.every,
                    "history_ms": hist_ms, "frames": len(totals), "graph_build_failed": skipped,
                    "stages": {s: stats_ms(v) for s, v in stages.items()}, "total": pyt, "per_frame": per_frame},
        "ratio": {"p50": ratio_p50, "p99": ratio_p99},
        "target": {"p99_ratio": TARGET_P99[a.threads], "met": bool(ratio_p99 >= TARGET_P99[a.threads])},
    }
    text = render(res)
    print(text)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1)
            f.write("\n")
    return 0


def render(r) -> str:
    e, p = r["engine"], r["pytorch"]
    et, pt = e["total"], p["total"]
    pf = p["per_frame"]
    mid = lambda k: int(nearest_rank([f[k] for f in pf], 0.5))  # noqa: E731
    la0 = ", ".join(f"{x:.2f}" for x in r["loadavg_start"])
    la1 = ", ".join(f"{x:.2f}" for x in r["loadavg_end"])
    lines = [
        f"streamcompare {r['date']}: model {r['config']} ({r['weights']}), map {r['map']}, window "
        f"{e['first_ms']}..{e['last_ms']} ms; {r['cpu']}; load average {la0} at start, {la1} at end "
        "(other processes, e.g. training, may share the machine)",
        f"engine {r['engine_binary']['path']} ({r['engine_binary']['version']}, file of "
        f"{r['engine_binary']['mtime']}): {e['frames_streamed']} frames streamed (the first, cold one apart: {e['warm_frames']} timed; cold "
        f"{e['cold_ms']:.1f} ms, set-up {e['setup_ms']:.1f} ms, {e['skipped_frames']} without agents), "
        f"{e['threads']} thread(s), map latents reused for {100 * e['latent_reuse']:.0f}% of agent nodes",
        f"PyTorch: {p['frames']} frames (every {p['every']}th after the {p['history_ms']} ms history is full), "
        f"median {mid('agents')} agents, {mid('nodes')} nodes, {mid('patches')} patches; {p['detail']}",
        "",
        f"{'':<28} {'p50 ms':>10} {'p99 ms':>10} {'max ms':>10}",
    ]
    for name in ENGINE_STAGES:
        s = e["stages"][name]
        lines.append(f"{'engine ' + name:<28} {s['p50_ms']:>10.2f} {s['p99_ms']:>10.2f} {s['max_ms']:>10.2f}")
    lines.append(f"{'engine streaming total':<28} {et['p50_ms']:>10.2f} {et['p99_ms']:>10.2f} {et['max_ms']:>10.2f}")
    for name in STAGES:
        s = p["stages"][name]
        if s["max_ms"] > 0:
            label = "PyTorch " + ("edge embedding" if name == "graph" else name)
            lines.append(f"{label:<28} {s['p50_ms']:>10.2f} {s['p99_ms']:>10.2f} {s['max_ms']:>10.2f}")
    lines.append(f"{'PyTorch from-scratch total':<28} {pt['p50_ms']:>10.2f} {pt['p99_ms']:>10.2f} "
                 f"{pt['max_ms']:>10.2f}")
    lines.append(f"{'PyTorch / engine':<28} {r['ratio']['p50']:>9.2f}x {r['ratio']['p99']:>9.2f}x")
    w = e.get("work")
    if w:
        # The engine's matrix products (encode + forward) at the FMA peak of as many cores as it has threads (the
        # engine's floor figures): no exact-f32 engine doing this work is faster, so PyTorch / floor bounds the
        # ratio it can reach.
        wf = w["encode_forward"]
        f50, f99 = wf["floor_p50_ms"], wf["floor_p99_ms"]
        lines.append(f"{'engine work floor':<28} {f50:>10.2f} {f99:>10.2f} {wf['floor_max_ms']:>10.2f}")
        lines.append(f"{'PyTorch / work floor':<28} {pt['p50_ms'] / f50:>9.2f}x {pt['p99_ms'] / f99:>9.2f}x")
    lines += [
        "",
        f"target (issue 10): streaming p99 at least {r['target']['p99_ratio']:.0f}x faster than PyTorch from scratch "
        f"with the engine on {'one core' if e['threads'] == 1 else 'two cores'}; reached {r['ratio']['p99']:.2f}x at p99: {'met' if r['target']['met'] else 'NOT met'}.",
        *([f"work floor: the engine's encode and forward matrix products per frame ({w['encode_forward']['macs_p50'] / 1e6:.0f} M "
           f"multiply-adds p50, {w['encode_forward']['macs_p99'] / 1e6:.0f} M p99) at {e['threads']} x one core's measured FMA peak "
           f"({w['peak_gflops']:.1f} GFLOP/s); they ran at {100 * w['encode_forward']['efficiency_p50']:.0f}% of it (median "
           "frame). The target needs the streaming p99 at most "
           f"{pt['p99_ms'] / r['target']['p99_ratio']:.1f} ms; graph building, patches and the rest come on top of the floor."]
          if w else []),
        "notes: the engine's numbers include its own graph build (push, graph, patches); PyTorch gets each graph",
        "prebuilt by `trajgraph graph build` for free (not timed), which favours PyTorch. The engine's statistics",
        "cover every frame of the window, its first frames with a partly filled history included; PyTorch's cover",
        f"{p['frames']} frames, and its p99 is nearest-rank over them (with under 100 frames, the max).",
    ]
    if p["graph_build_failed"]:
        lines.append(f"graph build failed for {len(p['graph_build_failed'])} chosen frames (left out): "
                     + ", ".join(str(f["t_ms"]) for f in p["graph_build_failed"]))
    return "\n".join(lines)
