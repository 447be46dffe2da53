"""The engine against the reference on the benchmark scenes, in one script: per-stage medians, ratios, and the
matrix-product kernels against the measured FMA peak. Writes docs/performance.md.

    python -m trajgraph_ref compare --engine target/release/trajgraph --workdir /tmp/cmp --markdown docs/performance.md

Both sides run the same graph files (written by `trajgraph graph synth`), one after the other on the same core,
the reference with one thread. Every figure is the median over `--rounds` rounds of the median over `--runs` timed
forward passes (after warm-up), which damps the noise of a shared machine.
"""

from __future__ import annotations

import copy
import json
import os
import platform
import subprocess
import sys

import numpy as np

from .bench import STAGES, bench
from .checkpoint import save_pt
from .config import load_config, parse_config
from .model import init_model

SCENES = [("small", 8, 300), ("typical", 32, 1500), ("capacity", 128, 6000)]
HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_json(cmd):
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out)


def main(a) -> int:
    os.makedirs(a.workdir, exist_ok=True)
    paper = load_config(os.path.join(HERE, "configs", "paper.json"))
    no_ma = copy.deepcopy(paper.raw)
    no_ma["name"] = "paper-no-ma"
    no_ma["variant"]["map_ae"] = False
    models = [("paper", paper.raw), ("paper-no-ma", no_ma)]
    results = {}
    for mname, raw in models:
        cfg = parse_config(raw)
        cpath = os.path.join(a.workdir, f"{mname}.json")
        with open(cpath, "w") as f:
            json.dump(raw, f, indent=2)
        pt = os.path.join(a.workdir, f"{mname}.pt")
        tgw = os.path.join(a.workdir, f"{mname}.tgw")
        save_pt(init_model(cfg, 1), pt)
        subprocess.run([a.engine, "convert", pt, "--config", cpath, "-o", tgw], check=True, capture_output=True)
        for sname, agents, segments in SCENES:
            if mname != "paper" and sname == "capacity" and a.quick:
                continue
            gp = os.path.join(a.workdir, f"{mname}-{sname}.safetensors")
            subprocess.run([a.engine, "graph", "synth", "--config", cpath, "--agents", str(agents), "--segments",
                            str(segments), "--seed", "1", "-o", gp], check=True, capture_output=True)
            eng, ref = [], []
            for _ in range(a.rounds):
                eng.append(run_json([a.engine, "bench", "--weights", tgw, "--graph", gp, "--runs", str(a.runs), "--json"]))
                ref.append(bench(cpath, pt, gp, a.runs))
                print(f"{mname} {sname}: engine {eng[-1]['stages']['total']['median_ms']:.1f} ms, "
                      f"reference {ref[-1]['stages']['total']['median_ms']:.1f} ms", file=sys.stderr)
            results[(mname, sname)] = (eng, ref)
    kernels = run_json([a.engine, "bench-kernels", "--json"])
    md = render(results, kernels, a)
    if a.markdown:
        with open(a.markdown, "w") as f:
            f.write(md)
    print(md)
    return 0


def med(runs, stage, key="median_ms"):
    return float(np.median([r["stages"][stage][key] for r in runs]))


def render(results, kernels, a) -> str:
    lines = ["# Performance", "",
             "Measured on this project's CI-class machine: " + cpu_name() + ", 1 core used, "
             f"Linux {platform.release()}. Command:", "",
             f"    python -m trajgraph_ref compare --engine target/release/trajgraph --workdir {a.workdir} "
             f"--rounds {a.rounds} --runs {a.runs} --markdown docs/performance.md", "",
             "Engine: `trajgraph bench` (release build, kernels chosen at init); reference: "
             "`python -m trajgraph_ref bench` (PyTorch, 1 thread, eval mode, no autograd). Same synthetic graph "
             "files (`trajgraph graph synth`, seed 1), paper-sized model (H 128, K 10, 6-layer map encoder on "
             "10 x 128 x 128 patches), random weights (timing does not depend on the values). Each figure is the "
             f"median over {a.rounds} rounds of the median of {a.runs} timed passes after 3 warm-up passes.", ""]
    for (mname, sname), (eng, ref) in results.items():
        e0, r0 = eng[0], ref[0]
        lines += [f"## {mname}, {sname} scene: {e0['agents']} agents, {e0['nodes']} nodes, {e0['edges']} edges, "
                  f"{e0['patches']} patches", "",
                  "| stage | engine median ms | engine p99 ms | PyTorch median ms | PyTorch / engine |",
                  "|---|---:|---:|---:|---:|"]
        for s in STAGES + ["total"]:
            em, ep, rm = med(eng, s), med(eng, s, "p99_ms"), med(ref, s)
            if em == 0.0 and rm == 0.0:
                continue
            ratio = f"{rm / em:.1f}x" if em > 0 else "-"
            name = "**end to end**" if s == "total" else s
            lines.append(f"| {name} | {em:.2f} | {ep:.2f} | {rm:.2f} | {ratio} |")
        if e0["patches"]:
            lines.append(f"| map encoder per patch | {med(eng, 'map_encoder') / e0['patches']:.3f} | | "
                         f"{med(ref, 'map_encoder') / e0['patches']:.3f} | |")
        lines.append("")
    peak = kernels["fma_peak_gflops"]
    lines += ["## Matrix-product kernels on the model's shapes", "",
              f"Measured FMA peak of one core: {peak:.1f} GFLOP/s (64 FLOP/cycle with AVX-512, i.e. "
              f"{peak / 64:.2f} GHz)." if peak else "No SIMD FMA peak on this CPU.", "",
              "| shape | m | k | n | kernel | GFLOP/s | % of peak |", "|---|---:|---:|---:|---|---:|---:|"]
    for r in kernels["results"]:
        pct = f"{100 * r['gflops'] / peak:.0f}%" if peak else "-"
        lines.append(f"| {r['shape']} | {r['m']} | {r['k']} | {r['n']} | {r['kernel']} | {r['gflops']:.1f} | {pct} |")
    lines.append("")
    return "\n".join(lines)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"
