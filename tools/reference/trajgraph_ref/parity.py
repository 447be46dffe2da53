"""Live parity: fresh random graphs, sizes from empty to the capacity limit, through the reference (in process)
and the engine (`trajgraph convert` + `trajgraph forward`), compared with the project's tolerance
|engine - reference| <= 1e-4 * (1 + |reference|) on every trajectory coordinate, score and probability.

The weights are random (per config and --seed) or, with --checkpoint, a trained checkpoint of the one --config.
A trained checkpoint is judged against the float64 reference (as --f64 does): the engine must be as accurate as
PyTorch's f32 forward pass."""

from __future__ import annotations

import copy
import os
import shutil
import subprocess
import tempfile
import time

import numpy as np
import torch
from safetensors.numpy import load_file

from .checkpoint import model_from_state_dict, read_state_dict, save_pt
from .cli import run_forward
from .config import ModelConfig, load_config
from .graphio import load_graph, save_graph
from .model import TrajGraphModel, init_model
from .random_graph import random_graph

TOL = 1e-4
# With --f64 the verdict is against the float64 reference: the engine's worst error against it may be at most
# F64_FACTOR times the f32 reference's own worst error against it (or TOL, whichever is larger). Trained weights
# amplify f32 rounding: the two f32 computations then differ by more than TOL on some graphs while each is as
# close to the exact result as the other (docs/interaction.md, "Engine against the reference").
F64_FACTOR = 2.0


def as_accurate_as_reference(engine_vs_f64: float, reference_vs_f64: float) -> bool:
    """The --f64 verdict: the engine strays from the float64 result no more than F64_FACTOR times as far as the
    f32 reference does (and never fails below TOL)."""
    return engine_vs_f64 <= max(TOL, F64_FACTOR * reference_vs_f64)


def sizes(n: int, max_agents: int, max_segments: int):
    """Sizes from tiny to the capacity limit: the first graph is empty, the last is at capacity."""
    out = []
    for i in range(n):
        f = i / max(n - 1, 1)
        out.append((int(round(max_agents * f ** 1.5)), int(round(max_segments * f ** 1.5))))
    return out


def scaled_error(got: np.ndarray, want: np.ndarray) -> float:
    if want.size == 0:
        return 0.0
    return float(np.max(np.abs(got.astype(np.float64) - want) / (1.0 + np.abs(want))))


def forward_f64(model64: TrajGraphModel, g) -> dict:
    """The reference in float64 (weights widened exactly from f32, graph floats widened): a yardstick closer to
    the exact result than either f32 side, to tell which of the two f32 computations strays when they differ."""
    g64 = {}
    for k, v in g.items():
        arr = np.asarray(v)
        g64[k] = arr.astype(np.float64) if arr.dtype == np.float32 else v
    prev = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        with torch.no_grad():
            out = model64(g64, None)
    finally:
        torch.set_default_dtype(prev)
    return {k: v.numpy() for k, v in out.items()}


def weights(a, cfg: ModelConfig, seed: int) -> tuple[TrajGraphModel, str]:
    """The reference model and the checkpoint file the engine converts: random weights under `seed`, or
    --checkpoint."""
    if a.checkpoint is None:
        model = init_model(cfg, seed)
        pt = os.path.join(a.workdir, f"{cfg.name}.pt")
        save_pt(model, pt)
        return model, pt
    # Both sides read one snapshot: a running trainer replaces its output after every epoch.
    ext = ".safetensors" if a.checkpoint.endswith(".safetensors") else ".pt"
    snap = os.path.join(a.workdir, f"{cfg.name}.checkpoint{ext}")
    shutil.copyfile(a.checkpoint, snap)
    sd, _ = read_state_dict(snap)
    # The engine's converter reads nested checkpoints too ({"state_dict": ...}, {"model": ...}).
    return model_from_state_dict(cfg, sd, a.checkpoint), snap


def main(a) -> int:
    if a.workdir is None:
        with tempfile.TemporaryDirectory(prefix="trajgraph-parity-") as tmp:
            a.workdir = tmp
            return run_parity(a)
    return run_parity(a)


def run_parity(a) -> int:
    torch.set_num_threads(1)
    os.makedirs(a.workdir, exist_ok=True)
    failures = 0
    for ci, path in enumerate(a.config):
        cfg = load_config(path)
        seed = a.seed * 1000 + ci
        label = f"{cfg.name} ({a.checkpoint})" if a.checkpoint else cfg.name
        model, pt = weights(a, cfg, seed)
        tgw = os.path.join(a.workdir, f"{cfg.name}.tgw")
        conv = subprocess.run([a.engine, "convert", pt, "--config", path, "-o", tgw], capture_output=True, text=True)
        if conv.returncode != 0:
            print(f"{label}: engine convert failed: {conv.stderr.strip()}")
            failures += 1
            continue
        worst = 0.0
        t_ref = t_eng = 0.0
        # Trained weights are always judged against float64 (see F64_FACTOR); random ones with --f64.
        model64 = copy.deepcopy(model).double() if a.f64 or a.checkpoint else None
        worst64 = {"engine": 0.0, "reference": 0.0}
        given = [p for p in (a.graph or []) if a.checkpoint or cfg.name in os.path.basename(p)]
        plan = [(None, None, p) for p in given] if a.graph else [(n, m, None) for n, m in sizes(a.graphs, a.max_agents, a.max_segments)]
        for gi, (agents, segments, path_in) in enumerate(plan):
            if path_in is not None:
                # A graph built by the engine's graph builder.
                g = load_graph(path_in, cfg)
                agents, segments = len(g["rb.cur"]) + len(g["nrb.cur"]), g["m.x"].shape[0]
            else:
                g = random_graph(cfg, seed * 100 + gi, agents=agents, segments=segments)
            gp = os.path.join(a.workdir, "graph.safetensors")
            op = os.path.join(a.workdir, "out.safetensors")
            save_graph(gp, g)
            t0 = time.perf_counter()
            eng = subprocess.Popen([a.engine, "forward", "--weights", tgw, "--graph", gp, "-o", op,
                                    "--backend", getattr(a, "backend", "cpu")],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            t1 = time.perf_counter()
            ref = run_forward(model, g, intermediates=False)
            t2 = time.perf_counter()
            _, err = eng.communicate()
            t3 = time.perf_counter()
            t_ref += t2 - t1
            t_eng += t3 - t0
            if eng.returncode != 0:
                print(f"{cfg.name} graph {gi}: engine failed: {err.decode()}")
                failures += 1
                continue
            out = load_file(op)
            e = max(scaled_error(out[k], ref[k]) for k in ref)
            worst = max(worst, e)
            if model64 is not None:
                exact = forward_f64(model64, g)
                e_eng = max(scaled_error(out[k], exact[k]) for k in exact)
                e_ref = max(scaled_error(ref[k], exact[k]) for k in exact)
                worst64["engine"] = max(worst64["engine"], e_eng)
                worst64["reference"] = max(worst64["reference"], e_ref)
                print(f"{cfg.name} graph {gi} ({agents} agents, {segments} segments): engine vs reference {e:.2e}; "
                      f"against float64: engine {e_eng:.2e}, reference {e_ref:.2e}")
            if e > TOL:
                # With --f64 the run's verdict is the float64 comparison below; this is reported, not counted.
                failures += model64 is None
                print(f"{cfg.name} graph {gi} ({agents} agents, {segments} segments): scaled error {e:.2e} > {TOL}"
                      + (" (judged against float64)" if model64 is not None else ""))
        if model64 is not None:
            ok = as_accurate_as_reference(worst64["engine"], worst64["reference"])
            failures += not ok
            print(f"{label}: against the float64 reference, worst scaled error of the engine "
                  f"{worst64['engine']:.2e}, of the f32 reference {worst64['reference']:.2e}: "
                  f"{'as accurate' if ok else 'LESS ACCURATE'} (allowed max({TOL}, {F64_FACTOR} x reference))")
        if a.graph:
            print(f"{label}: {len(plan)} built graphs, worst scaled error {worst:.2e} (tolerance {TOL}); "
                  f"reference {t_ref:.1f} s, engine {t_eng:.1f} s wall")
            if not plan:
                print(f"{cfg.name}: no graph files given for this configuration")
                failures += 1
            continue
        print(f"{label}: {a.graphs} graphs up to {a.max_agents} agents / {a.max_segments} segments, "
              f"worst scaled error {worst:.2e} (tolerance {TOL}); reference {t_ref:.1f} s, engine {t_eng:.1f} s wall")
    return 1 if failures else 0
