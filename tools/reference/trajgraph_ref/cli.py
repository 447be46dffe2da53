"""Command line: python -m trajgraph_ref {init,random-graph,forward,loss} ..."""

from __future__ import annotations

import argparse
import sys
from typing import Dict

import numpy as np
import torch

from .checkpoint import CheckpointError, load_checkpoint, save_pt, save_safetensors
from .config import ConfigError, load_config
from .graphio import GraphError, load_graph, save_graph, validate_graph
from .losses import SCORE_LOSSES, compute_losses
from .model import init_model
from .random_graph import random_graph

OUTPUT_FORMAT = "trajgraph.output"
OUTPUT_VERSION = "1"


def run_forward(model, g, intermediates: bool) -> Dict[str, np.ndarray]:
    rec = {} if intermediates else None
    with torch.no_grad():
        out = model(g, rec)
    arrays = {k: v.numpy().astype(np.float32) for k, v in out.items()}
    if rec is not None:
        for k, v in rec.items():
            arrays[f"stage.{k}"] = v.numpy().astype(np.float32)
    return arrays


def cmd_init(a) -> None:
    cfg = load_config(a.config)
    model = init_model(cfg, a.seed)
    save_pt(model, a.output)
    sd = model.state_dict()
    n = sum(int(t.numel()) for t in sd.values())
    print(f"{a.output}: {len(sd)} tensors, {n} parameters of config {cfg.name}, seed {a.seed}")
    if a.safetensors:
        save_safetensors(model, cfg, a.safetensors)
        print(f"{a.safetensors}: the same weights as safetensors")


def cmd_random_graph(a) -> None:
    cfg = load_config(a.config)
    g = random_graph(cfg, a.seed, agents=a.agents, segments=a.segments)
    validate_graph(g, cfg)
    save_graph(a.output, g, {"generator": f"trajgraph_ref random-graph seed={a.seed}", "config": cfg.name})


def cmd_forward(a) -> None:
    torch.set_num_threads(1)
    cfg = load_config(a.config)
    model = load_checkpoint(cfg, a.checkpoint)
    g = load_graph(a.graph, cfg)
    arrays = run_forward(model, g, a.intermediates)
    save_graph(a.output, arrays, {"format": OUTPUT_FORMAT, "version": OUTPUT_VERSION, "config": cfg.name})


def cmd_loss(a) -> None:
    cfg = load_config(a.config)
    model = load_checkpoint(cfg, a.checkpoint)
    g = load_graph(a.graph, cfg)
    with torch.no_grad():
        losses = compute_losses(cfg, model(g), g)
    for k, v in losses.items():
        print(f"{k} {float(v):.6f}")


GOLDEN_CONFIGS = ("golden_full", "golden_hg", "golden_mixed")
# One safetensors twin is enough to prove that both checkpoint formats convert identically; it keeps the fixtures
# under 3 MB.
GOLDEN_SAFETENSORS = ("golden_mixed",)
# (seed, agents, segments): a typical small scene, a crowded one, and one without map or nrb agents decided by seed.
GOLDEN_GRAPHS = ((1, 6, 40), (2, 12, 100), (3, None, None))


def cmd_golden(a) -> None:
    """Regenerate weights/golden: per golden config its weights (.pt, .safetensors), graphs and reference outputs."""
    import os
    torch.set_num_threads(1)
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    os.makedirs(a.output, exist_ok=True)
    for name in GOLDEN_CONFIGS:
        cfg = load_config(os.path.join(here, "configs", name + ".json"))
        base = os.path.join(a.output, name)
        model = init_model(cfg, 1)
        save_pt(model, base + ".pt")
        if name in GOLDEN_SAFETENSORS:
            save_safetensors(model, cfg, base + ".safetensors")
        for i, (seed, agents, segments) in enumerate(GOLDEN_GRAPHS):
            g = random_graph(cfg, seed, agents=agents, segments=segments)
            gp = f"{base}.graph{i}.safetensors"
            save_graph(gp, g, {"generator": f"trajgraph_ref random-graph seed={seed}", "config": cfg.name})
            g = load_graph(gp, cfg)
            arrays = run_forward(model, g, intermediates=(i == 0))
            save_graph(f"{base}.graph{i}.out.safetensors", arrays,
                       {"format": OUTPUT_FORMAT, "version": OUTPUT_VERSION, "config": cfg.name})
        print(f"{name}: weights, {len(GOLDEN_GRAPHS)} graphs and outputs")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trajgraph_ref", description="PyTorch reference of trajgraph's model")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("init", help="deterministically initialise a model and save its state dict")
    s.add_argument("--config", required=True)
    s.add_argument("--seed", type=int, required=True)
    s.add_argument("-o", "--output", required=True, help="output .pt (torch.save zip format)")
    s.add_argument("--safetensors", help="also write the same weights as .safetensors")
    s.set_defaults(fn=cmd_init)

    s = sub.add_parser("random-graph", help="write a random but valid graph file")
    s.add_argument("--config", required=True)
    s.add_argument("--seed", type=int, required=True)
    s.add_argument("--agents", type=int, help="total number of agents (default: varies with the seed)")
    s.add_argument("--segments", type=int, help="number of map segments (default: varies with the seed)")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(fn=cmd_random_graph)

    s = sub.add_parser("forward", help="run the reference on a graph file")
    s.add_argument("--config", required=True)
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--graph", required=True)
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--intermediates", action="store_true", help="also store per-stage tensors (stage.*)")
    s.set_defaults(fn=cmd_forward)

    s = sub.add_parser("loss", help="print the training losses of a checkpoint on a graph with ground truth")
    s.add_argument("--config", required=True)
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--graph", required=True)
    s.set_defaults(fn=cmd_loss)

    s = sub.add_parser("train",
                       help="train on sample directories from `trajgraph dataset build` (docs/model.md section 7)",
                       description="Train on sample directories from `trajgraph dataset build`; the module docstring "
                       "of trajgraph_ref/train.py describes the procedure and its deviations from docs/model.md 6-7.")
    s.add_argument("--config", required=True, help="model configuration (JSON); its train block gives lr, schedule "
                   "and batch")
    s.add_argument("--samples", action="append", required=True, help="a sample directory (repeatable)")
    s.add_argument("--val", action="append", help="a validation sample directory (repeatable); metrics per epoch")
    s.add_argument("--val-max", type=int, metavar="N", help="use at most N validation scenes, evenly spaced")
    s.add_argument("--epochs", type=int, default=40, help="train until this many epochs are done (default 40)")
    s.add_argument("--seed", type=int, default=1, help="initialisation, shuffling and augmentation (default 1)")
    s.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    s.add_argument("--lr", type=float, help="initial learning rate (default: the config's train.lr)")
    s.add_argument("--lr-step-epochs", type=int, metavar="N",
                   help="multiply the lr by train.lr_gamma every N epochs (default: the config's train.lr_step_epochs)")
    s.add_argument("--weight-decay", type=float, default=1e-4,
                   help="AdamW's decoupled weight decay; replaces the config's train.weight_decay (default 1e-4)")
    s.add_argument("--score-loss", choices=SCORE_LOSSES, default="ce",
                   help="mode-score loss: ce = cross-entropy of softmax(scores) against the best mode, hinge = "
                   "docs/model.md's max-margin, both = their sum (default ce)")
    s.add_argument("--wta-eps", type=float, default=0.05,
                   help="relaxed winner-takes-all: the other modes share this weight of the regression loss, "
                   "0 = pure winner-takes-all (default 0.05)")
    s.add_argument("--nrb-weight", type=float, default=1.0, metavar="W",
                   help="each pedestrian or cyclist (nrb agent) counts W times in the regression and score means "
                   "(default 1: docs/model.md's plain mean over agents)")
    s.add_argument("--rotate", action="store_true",
                   help="rotate each training scene by a uniform random angle about its origin")
    s.add_argument("--translate-m", type=float, default=0.0, metavar="S",
                   help="shift each training scene by a normal random offset of std S metres (default 0)")
    s.add_argument("--offroad-weight", type=float, default=0.0, metavar="W",
                   help="add W times the off-road penalty of the vehicles' modes (offroad.py: signed distance to "
                   "each sample directory's drivable mask); 0 = off (default)")
    s.add_argument("--offroad-margin-m", type=float, default=0.5, metavar="M",
                   help="the off-road penalty also pushes points within M metres of the drivable edge inwards "
                   "(default 0.5)")
    s.add_argument("--time-budget-min", type=float, help="stop after the epoch that passes this many minutes")
    s.add_argument("--log", help="append the settings and one line per epoch to this file")
    s.add_argument("--checkpoint-min", type=float, default=10.0, metavar="M",
                   help="write the training state OUTPUT.state.pt every M minutes and after every epoch (default 10)")
    s.add_argument("--resume-state", metavar="FILE|auto",
                   help="continue exactly where this training state left off; auto: OUTPUT.state.pt if it exists")
    s.add_argument("--resume", help="start from these weights (.pt) ...")
    s.add_argument("--start-epoch", type=int, default=0, help="... as after this many epochs (learning-rate schedule, shuffling)")
    s.add_argument("--map-encoder", metavar="MA.pt",
                   help="MA configs: the pretrained map encoder (`pretrain-ma` output), loaded, frozen (eval-mode "
                   "BatchNorm) and run once per node at load time")
    s.add_argument("--zmap-cache", metavar="DIR",
                   help="MA configs: keep each scene's z_map in DIR/<encoder digest>/ (one file per scene, named by a "
                   "hash of its patches) and read it from there in later runs instead of running the encoder")
    s.add_argument("--init-from", metavar="CKPT",
                   help="start a new run from the tensors of CKPT (.pt) that this model shares by name and shape "
                   "(e.g. an HG+SSG+AP model for HG+SSG+AP+MA); the others keep their initial values")
    s.add_argument("--warmup-steps", type=int, default=0, metavar="N",
                   help="ramp the lr linearly over the first N steps of the run's first epoch (default 0: none); "
                   "for runs that start from trained weights with fresh optimiser moments")
    s.add_argument("--ctx-passthrough", action="store_true",
                   help="MA configs, new runs: start map_ctx as a pass-through of the node features (z_map "
                   "columns zero), so that with --init-from the model starts with its source's outputs")
    s.add_argument("-o", "--output", required=True, help="model state dict (.pt), written after every epoch")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.train", fromlist=["main_train"]).main_train(a))

    s = sub.add_parser("ctx-passthrough", help="set the map_ctx of some agent types of a trained MA checkpoint to "
                       "the pass-through (those types then use no map context); every other tensor unchanged")
    s.add_argument("--config", required=True, help="the checkpoint's model configuration (JSON, with map_ae)")
    s.add_argument("--checkpoint", required=True, help="trained MA state dict (.pt)")
    s.add_argument("--types", nargs="+", required=True, metavar="TYPE", help="agent types, e.g. nrb")
    s.add_argument("-o", "--output", required=True, help="the new state dict (.pt)")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.train", fromlist=["main_ctx_passthrough"])
                   .main_ctx_passthrough(a))

    from .map_ae import DEFAULT_BATCH, DEFAULT_EPOCHS, DEFAULT_PATCHES, PAPER
    s = sub.add_parser("pretrain-ma",
                       help="pretrain the map autoencoder on the patches of MA samples (docs/model.md 4.7)",
                       description="Pretrain the map autoencoder (encoder + mirrored decoder, MSE) on the rb/nrb "
                       "patches of `dataset build` samples; the module docstring of trajgraph_ref/map_ae.py "
                       "describes data, split and output.")
    s.add_argument("--config", required=True, help="an MA model configuration (its map_encoder block)")
    s.add_argument("--samples", action="append", required=True, help="a sample directory (repeatable)")
    s.add_argument("--patches", type=int, default=DEFAULT_PATCHES, metavar="N",
                   help=f"use at most N patches, evenly spaced over all agent nodes (default {DEFAULT_PATCHES})")
    s.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS,
                   help=f"default {DEFAULT_EPOCHS} (paper: {PAPER['epochs']}, on a GPU)")
    s.add_argument("--lr", type=float, default=PAPER["lr"], help=f"Adam learning rate (default {PAPER['lr']})")
    s.add_argument("--batch", type=int, default=DEFAULT_BATCH, help=f"patches per step (default {DEFAULT_BATCH})")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    s.add_argument("--log", help="append the settings and one line per epoch to this file")
    s.add_argument("--resume-state", metavar="FILE|auto",
                   help="continue after the last epoch of this state; auto: OUTPUT.state.pt if it exists")
    s.add_argument("-o", "--output", required=True,
                   help="state dict (.pt): map_encoder.* (the full model's names) and map_decoder.*")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.map_ae", fromlist=["main_pretrain"]).main_pretrain(a))

    s = sub.add_parser("eval", help="reference metrics on `dataset build` samples; optionally compare with the engine's")
    s.add_argument("--config", required=True)
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--samples", action="append", required=True, help="a sample directory (repeatable, in the engine's order)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--engine-details", help="`trajgraph eval --details` output to compare with")
    s.add_argument("--ranking", choices=("probability", "expected-ade"), default="probability",
                   help="the order of each agent's modes for the k < K metrics (the engine's --ranking)")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.evaluate", fromlist=["main_eval"]).main_eval(a))

    s = sub.add_parser("bench", help="time the reference on a graph file, per stage (one thread)")
    s.add_argument("--config", required=True)
    s.add_argument("--checkpoint", required=True)
    s.add_argument("--graph", required=True)
    s.add_argument("--runs", type=int, default=10)
    s.add_argument("--json", action="store_true")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.bench", fromlist=["main_bench"]).main_bench(a))

    s = sub.add_parser("parity", help="compare the engine with the reference on fresh random graphs")
    s.add_argument("--engine", required=True, help="path to the trajgraph binary")
    s.add_argument("--config", action="append", required=True, help="config file (repeatable; once with --checkpoint)")
    s.add_argument("--checkpoint", help="compare this trained checkpoint (.pt or .safetensors, of the one --config) "
                   "instead of random weights; judged against the float64 reference, as with --f64")
    s.add_argument("--graphs", type=int, default=50)
    s.add_argument("--backend", default="cpu", choices=["cpu", "wgpu"],
                   help="the engine's executor (`trajgraph forward --backend`; wgpu needs a build with that feature)")
    s.add_argument("--seed", type=int, default=1, help="random weights and graphs (default 1)")
    s.add_argument("--max-agents", type=int, default=128)
    s.add_argument("--max-segments", type=int, default=6000)
    s.add_argument("--graph", action="append", help="use these graph files (built by the engine) instead of random "
                   "ones; each config takes the files whose name contains the config's name (all of them with "
                   "--checkpoint)")
    s.add_argument("--f64", action="store_true", help="also run the reference in float64, print each side's error "
                   "against it and judge the engine by it (as accurate as the f32 reference); always on with "
                   "--checkpoint")
    s.add_argument("--workdir", help="keep the converted weights and the last graph here (default: a temporary "
                   "directory, removed at the end)")
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.parity", fromlist=["main"]).main(a)))
    parity = s

    s = sub.add_parser("compare", help="engine vs reference on the benchmark scenes; writes the performance table")
    s.add_argument("--engine", required=True)
    s.add_argument("--workdir", required=True)
    s.add_argument("--rounds", type=int, default=3)
    s.add_argument("--runs", type=int, default=5)
    s.add_argument("--quick", action="store_true", help="skip the capacity scene of the variant without MA")
    s.add_argument("--markdown", help="write the report here")
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.compare", fromlist=["main"]).main(a)))

    s = sub.add_parser("streamcompare", help="engine streaming latency (predict --stream) vs the reference's "
                       "from-scratch forward pass on the same frames' graphs (PyTorch on one thread; the engine on --threads)",
                       description="Stream a time window of a recording through the engine's predictor and time "
                       "PyTorch's forward pass on every N-th frame's graph (built by `trajgraph graph build`, "
                       "untimed); the module docstring of trajgraph_ref/streamcompare.py has the details.")
    s.add_argument("--engine", required=True, help="path to the trajgraph binary")
    s.add_argument("--map", required=True, help="map pack (.tgm) or Lanelet2 OSM file")
    s.add_argument("--origin", help="LAT,LON for an OSM map (passed to the engine; default: the engine's)")
    s.add_argument("--tracks", required=True, help="track file(s) of one recording, comma-separated")
    s.add_argument("--config", help="model configuration (default configs/paper.json: HG+SSG+AP+MA, paper-sized)")
    s.add_argument("--checkpoint", help="weights (.pt or .safetensors) of --config (default: random init, seed 1)")
    s.add_argument("--from-ms", type=int, help="first timestamp of the window (default: the recording's first)")
    s.add_argument("--to-ms", type=int, help="last timestamp of the window (default: the recording's last)")
    s.add_argument("--every", type=int, default=10, help="PyTorch times every N-th frame once the history is "
                   "full (default 10)")
    s.add_argument("--threads", type=int, choices=(1, 2), default=1,
                   help="engine threads (predict --threads; PyTorch keeps one)")
    s.add_argument("--json", help="write the numbers here")
    s.add_argument("--workdir", required=True)
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.streamcompare", fromlist=["main"]).main(a)))

    s = sub.add_parser("graphstats", help="SSG density against fully connected social edges and distinct anchors "
                       "per road-bound agent, per location, from `dataset build` samples")
    s.add_argument("--config", required=True, help="the samples' model configuration (.json)")
    s.add_argument("--samples", action="append", required=True, help="a sample directory (repeatable)")
    s.add_argument("--json", action="store_true", help="print JSON instead of a Markdown table")
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.graphstats", fromlist=["main"]).main(a))

    s = sub.add_parser("l2dump", help="dump a Lanelet2 map as the lanelet2 package sees it (for parity tests)")
    s.add_argument("osm")
    s.add_argument("--origin", required=True, help="LAT,LON")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.l2ref", fromlist=["main_dump"]).main_dump(a))

    s = sub.add_parser("l2compare", help="compare a lanelet2 dump with the engine's map dump")
    s.add_argument("reference")
    s.add_argument("engine")
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.l2ref", fromlist=["main_compare"]).main_compare(a)))

    s = sub.add_parser("l2parity", help="engine vs lanelet2 on given and synthesised maps (compile, inspect --json, compare)")
    s.add_argument("--engine", required=True)
    s.add_argument("--workdir", required=True)
    s.add_argument("--osm", action="append", help="a map to check, PATH or PATH@LAT,LON (default origin 49,8.4)")
    s.add_argument("--seed", type=int, default=1, help="first seed of the synthesised maps")
    s.add_argument("--synth-seeds", type=int, default=3, help="synthesised maps per kind")
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.l2ref", fromlist=["main_parity"]).main_parity(a)))

    s = sub.add_parser("anchorparity", help="engine vs lanelet2anchors: matches and anchors of random poses")
    s.add_argument("--engine", required=True)
    s.add_argument("--osm", required=True)
    s.add_argument("--origin", default="49,8.4")
    s.add_argument("--poses", type=int, default=120)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--workdir", required=True)
    s.set_defaults(fn=lambda a: sys.exit(__import__("trajgraph_ref.anchorref", fromlist=["main"]).main(a)))

    s = sub.add_parser("hostile", help="write the hostile-checkpoint corpus for the converter's tests")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(fn=lambda a: __import__("trajgraph_ref.hostile", fromlist=["write_corpus"]).write_corpus(a.output))

    s = sub.add_parser("golden", help="regenerate the golden fixtures (weights/golden)")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(fn=cmd_golden)

    a = p.parse_args(argv)
    if a.cmd == "parity" and a.checkpoint and len(a.config) != 1:
        parity.error(f"--checkpoint needs exactly one --config (the checkpoint's), got {len(a.config)}")
    try:
        a.fn(a)
    except (CheckpointError, ConfigError, GraphError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
