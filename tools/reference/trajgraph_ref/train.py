"""Training (MODEL.md section 7) on sample directories written by `trajgraph dataset build`.

    python -m trajgraph_ref train --config C.json --samples DIR [--samples DIR ...] [--val DIR] \\
        --epochs 40 --seed 1 -o model.pt [--log train.log] [--time-budget-min M]

- Adam, lr 1e-3 multiplied by 0.5 every 5 epochs (the config's `train` block), weight decay as Adam's L2 term.
- One sample is one scene with many agents. The batch is counted in agents with ground truth: consecutive scenes
  are joined into one graph (disjoint union) until `train.batch` agents are in it, then one forward pass, the
  losses (means over the batch's agents) and one optimiser step.
- Deterministic for a seed on one thread: initialisation from the seed, shuffling with `random.Random(seed + epoch)`.
- The map autoencoder (MA) is pretrained separately and frozen in the paper; this trainer trains configurations
  without MA (the demo config) and refuses MA configs rather than training the encoder end to end silently.
- `--resume CKPT --start-epoch N` continues a run from its epoch-N weights (the learning rate where the schedule
  has it; Adam's moments start afresh).
- The checkpoint is written after every epoch (temporary file, then rename); the log gets one line per epoch:
  losses, learning rate, time, and with `--val` the validation minADE_10 / minFDE_1 of the reference model.
"""

from __future__ import annotations

import glob
import math
import os
import random
import time

import numpy as np
import torch

from .checkpoint import save_pt
from .config import load_config
from .graphio import load_graph
from .losses import compute_losses
from .model import init_model


def sample_files(dirs) -> list[str]:
    files = []
    for d in dirs:
        files.extend(sorted(glob.glob(os.path.join(d, "sample-*.safetensors"))))
    return files


def agents_with_truth(g) -> int:
    n = 0
    for t in ("rb", "nrb"):
        if f"{t}.gt_mask" in g:
            n += int(np.asarray(g[f"{t}.gt_mask"]).any(axis=1).sum())
    return n


def collate(graphs: list) -> dict:
    """Scenes as one graph (disjoint union): node, agent and anchor-point indices shifted by the earlier scenes'
    counts. The losses, being means over agents, then see the whole batch at once."""
    if len(graphs) == 1:
        return graphs[0]
    out = {}
    nodes = {"rb": 0, "nrb": 0, "m": 0}
    agents = {"rb": 0, "nrb": 0}
    anchor_pts = 0
    parts: dict = {}
    for g in graphs:
        for k, v in g.items():
            if k == "scene.origin":
                continue
            v = np.asarray(v)
            if k.startswith("edge.") and k.endswith(".index"):
                src, _, dst = k[len("edge."):-len(".index")].split("__")
                v = v + np.array([[nodes[src]], [nodes[dst]]], dtype=v.dtype)
            elif k.endswith(".agent"):
                v = v + agents[k.split(".")[0]]
            elif k.endswith(".cur"):
                v = v + nodes[k.split(".")[0]]
            elif k == "rb.anchor_ptr":
                v = (v + anchor_pts)[(1 if "rb.anchor_ptr" in parts else 0):]
            parts.setdefault(k, []).append(v)
        for t in nodes:
            nodes[t] += len(g[f"{t}.x"])
        for t in agents:
            agents[t] += len(g[f"{t}.cur"])
        if "rb.anchor_xy" in g:
            anchor_pts += len(g["rb.anchor_xy"])
    for k, vs in parts.items():
        out[k] = np.concatenate(vs, axis=1 if (k.startswith("edge.") and k.endswith(".index")) else 0)
    missing = [k for g in graphs for k in g if k not in out and k != "scene.origin"]
    if missing:
        raise ValueError(f"collate lost {missing}")
    return out


def quick_val(model, graphs) -> tuple[float, float]:
    """Mean minADE_10 and minFDE_1 (probability-ranked) over agents with a complete horizon."""
    ade, fde = [], []
    with torch.no_grad():
        for g in graphs:
            out = model(g)
            for t in ("rb", "nrb"):
                if f"{t}.gt_mask" not in g:
                    continue
                mask = np.asarray(g[f"{t}.gt_mask"]).astype(bool)
                full = mask.all(axis=1)
                if not full.any():
                    continue
                traj = out[f"traj_{t}"].numpy()[full]
                score = out[f"score_{t}"].numpy()[full]
                gt = np.asarray(g[f"{t}.gt_xy"])[full]
                d = np.linalg.norm(traj - gt[:, None], axis=-1)
                ade.extend(d.mean(-1).min(-1))
                top = score.argmax(-1)
                fde.extend(d[np.arange(len(top)), top, -1])
    return (float(np.mean(ade)) if ade else math.nan, float(np.mean(fde)) if fde else math.nan)


def main_train(a) -> int:
    torch.set_num_threads(a.threads)
    # Subnormal floats appear as training goes on and slow x86 arithmetic many times over; flush them to zero.
    torch.set_flush_denormal(True)
    torch.manual_seed(a.seed)
    cfg = load_config(a.config)
    if cfg.map_ae:
        raise SystemExit(f"{a.config}: the map autoencoder is pretrained and frozen (MODEL.md section 7); "
                         "train a configuration without map_ae")
    files = sample_files(a.samples)
    if not files:
        raise SystemExit("no sample-*.safetensors under " + ", ".join(a.samples))
    graphs = [load_graph(f, cfg) for f in files]
    graphs = [g for g in graphs if agents_with_truth(g) > 0]
    val = [load_graph(f, cfg) for f in sample_files(a.val)] if a.val else []
    tc = cfg.raw["train"]
    model = init_model(cfg, a.seed)
    if a.resume:
        model.load_state_dict(torch.load(a.resume, map_location="cpu", weights_only=True), strict=True)
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=tc["lr"], weight_decay=tc["weight_decay"])
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=tc["lr_step_epochs"], gamma=tc["lr_gamma"])
    batch = int(tc["batch"])
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(a.start_epoch):
            sched.step()
    log = open(a.log, "a") if a.log else None

    def say(line: str) -> None:
        print(line, flush=True)
        if log:
            log.write(line + "\n")
            log.flush()

    say(f"train {cfg.name}: {len(graphs)} scenes ({sum(agents_with_truth(g) for g in graphs)} agents with ground truth) "
        f"from {len(a.samples)} directories, {len(val)} validation scenes; epochs {a.epochs}, seed {a.seed}, "
        f"batch {batch} agents, Adam lr {tc['lr']} x{tc['lr_gamma']} every {tc['lr_step_epochs']} epochs, "
        f"weight decay {tc['weight_decay']}")
    if a.resume:
        say(f"resumed from {a.resume} at epoch {a.start_epoch + 1} (model weights; Adam's moments start afresh), "
            f"lr {opt.param_groups[0]['lr']:.2e}")
    start = time.time()
    for epoch in range(a.start_epoch, a.epochs):
        t0 = time.time()
        order = list(range(len(graphs)))
        random.Random(a.seed + epoch).shuffle(order)
        sums = {"total": 0.0, "reg": 0.0, "score": 0.0, "yaw": 0.0}
        seen = 0
        pending = []
        steps = 0
        for idx in order:
            g = graphs[idx]
            pending.append((g, agents_with_truth(g)))
            if sum(p[1] for p in pending) < batch and idx != order[-1]:
                continue
            nn = sum(p[1] for p in pending)
            gg = collate([p[0] for p in pending])
            opt.zero_grad()
            losses = compute_losses(cfg, model(gg), gg)
            losses["total"].backward()
            for k in sums:
                sums[k] += float(losses[k].detach()) * nn
            seen += nn
            opt.step()
            steps += 1
            pending = []
        sched.step()
        model.eval()
        v = quick_val(model, val) if val else (math.nan, math.nan)
        model.train()
        tmp = a.output + ".tmp"
        save_pt(model, tmp)
        os.replace(tmp, a.output)
        say(f"epoch {epoch + 1:3d}/{a.epochs}: loss {sums['total'] / seen:.4f} (reg {sums['reg'] / seen:.4f}, "
            f"score {sums['score'] / seen:.4f}, yaw {sums['yaw'] / seen:.4f}), {steps} steps, "
            f"lr {opt.param_groups[0]['lr']:.2e}, {time.time() - t0:.0f} s; val minADE_10 {v[0]:.3f} m, minFDE_1 {v[1]:.3f} m")
        if a.time_budget_min and (time.time() - start) / 60.0 > a.time_budget_min:
            say(f"stopping after epoch {epoch + 1}: time budget of {a.time_budget_min} min used")
            break
    say(f"done in {(time.time() - start) / 60.0:.1f} min -> {a.output}")
    return 0
