"""Training (docs/model.md section 7) on sample directories written by `trajgraph dataset build`.

    python -m trajgraph_ref train --config C.json --samples DIR [--samples DIR ...] [--val DIR [--val-max N]] \\
        --epochs 40 --seed 1 -o model.pt [--log train.log] [--time-budget-min M] [--resume-state auto] \\
        [--score-loss ce] [--wta-eps 0.05] [--rotate] [--translate-m S] [--weight-decay 1e-4] [--lr LR] \\
        [--map-encoder MA.pt [--zmap-cache DIR]] [--init-from CKPT] [--ctx-passthrough] [--offroad-weight W]

- One sample is one scene with many agents. The batch is counted in agents with ground truth: consecutive scenes
  are joined into one graph (disjoint union) until `train.batch` agents are in it, then one forward pass, the
  losses (means over the batch's agents) and one optimiser step. Scenes without ground truth are dropped. All
  scenes are loaded into memory up front (the log says how long that took).
- Deterministic for a seed on one thread: initialisation from the seed, shuffling with `random.Random(seed + epoch)`,
  augmentation from `numpy.random.default_rng((seed, epoch, position in the epoch's order))`.
- The map autoencoder (MA) is pretrained separately and frozen, as in the paper: MA configs need
  `--map-encoder MA.pt` (the output of `pretrain-ma`, map_ae.py) and are refused without it rather than training
  the encoder end to end silently. The encoder's weights are loaded into the model's map encoder and frozen (no
  gradients, not given to the optimiser, BatchNorm kept in eval mode while the rest trains, so its running
  statistics stay those of pretraining). Every agent node's z_map is computed once when its scene is loaded and
  kept in the scene as `<t>.zmap` (the patches are then dropped from memory); the forward pass uses it and skips
  the encoder. Dropout on z_map still applies per step. The encoder's weights (unchanged) are part of `-o`.
  `--zmap-cache DIR` keeps those latents on disk (`DIR/<encoder digest>/<hash of the scene's patches>.npz`), so
  that a later run reads them instead of running the encoder again (INTERACTION, 419,707 agent nodes: 1,261 s of
  encoder time on two threads, then 15 s to read them back; map_ae.cache_zmap_on_disk).

Deviations from docs/model.md sections 6 and 7 (each a command-line flag; the configuration file is unchanged):
- Optimiser: AdamW (decoupled weight decay, `--weight-decay`, default 1e-4) instead of Adam with the config's L2
  term of 5e-3, which shrank the weights to a fraction of their initial norm. lr and its StepLR schedule come from
  the config's `train` block unless `--lr` / `--lr-step-epochs` override them.
- Score loss (`--score-loss`, default ce): cross-entropy of the softmax over the K mode scores (the engine's
  probabilities) against the best mode k*, instead of section 6's max-margin hinge, which left the probabilities
  uncalibrated; `both` adds the two, `hinge` is section 6.
- Relaxed winner-takes-all (`--wta-eps`, default 0.05): the regression term is (1 - eps) L(k*) + eps / (K - 1) times
  the sum of the other modes' L (losses.py), so that modes that never win still learn; eps 0 is section 6.
- Walker weight (`--nrb-weight W`, default 1): each nrb agent counts W times in the regression and score means
  (losses.py), instead of section 6's plain mean over all agents, in which INTERACTION's walkers (about 8% of the
  agents) barely register.
- Augmentation: `--rotate` rotates each training scene about the scene origin by a uniform random angle,
  `--translate-m S` then shifts it by a normal offset of std S metres (transform_scene: node positions and
  velocities / directions, geometric edge features [|d|, dx, dy], anchors and ground truth; SSG edge features and
  the heading-up map patches and their cached z_map are invariant; `scene.origin` is left as it is, so an
  augmented scene no longer maps to the map frame, which training does not use).
- Off-road penalty (`--offroad-weight W`, default 0 = off; `--offroad-margin-m`, default 0.5): W times the mean of
  relu(signed distance to the drivable edge + margin) over the modes and path points of the rb agents recorded over
  the whole horizon (offroad.py; a record that ends early may be a vehicle leaving the mapped area), each
  agent's predictions taken back to the map frame through its scene's augmentation and origin; the fields come from
  each sample directory's `drivable.safetensors`.

Checkpoints and resuming:
- `-o` gets the model's state dict after every epoch (temporary file, then rename; the converter reads it).
- `<output>.state.pt` gets the whole training state (model, optimiser, scheduler, epoch, position in the epoch's
  shuffled order, cumulative loss sums, torch's RNG state) every `--checkpoint-min` minutes and after every epoch.
  `--resume-state FILE` (or `auto`: `<output>.state.pt` if it exists) continues exactly where that state was
  written (the command line must give the same data, seed and training options; the state file names any
  difference).
- `--resume CKPT --start-epoch N` continues from plain epoch-N weights (the learning rate where the schedule has
  it; the optimiser's moments start afresh).
- `--init-from CKPT` starts a new run (epoch 1, fresh optimiser) from every tensor of CKPT that this model shares
  by name and shape, the others initialised from the seed: the HG+SSG+AP model gives HG+SSG+AP+MA all of its
  825 tensors, leaving the map_ctx layers fresh (and the encoder, which --map-encoder loads). The log lists what
  was taken and what kept its initial values.
- `--ctx-passthrough` (MA, new runs) sets the map_ctx layers to return the node features unchanged, so that with
  `--init-from` the MA model starts with exactly the outputs of the model it came from (up to rounding) instead of
  having a fresh MLP scramble them; the z_map columns start at zero (passthrough_map_ctx).
- `--warmup-steps N` ramps the learning rate linearly over the first N optimiser steps of the run's first epoch
  (step k trains at lr * k / N, then the schedule's lr). A run that starts from trained weights (`--init-from`,
  `--resume --start-epoch`) starts with fresh AdamW moments: without a warm-up its first steps move every
  parameter by about the full lr whatever its gradient's size, and undo part of what was learnt.
- The log (`--log`, appended) gets the options and settings, one line per epoch (losses, learning rate, time, and
  with `--val` the validation metrics of the model and of the constant-velocity baseline: minADE_1, minADE_10,
  minFDE_1, minFDE_10 and MR_10, pooled and per agent type) and a line for each resume.
"""

from __future__ import annotations

import glob
import math
import os
import random
import time

import numpy as np
import torch

from .runlog import run_log
from .checkpoint import save_pt
from .config import GEOM_EDGE_DIM, NODE_TYPES, load_config
from .evaluate import scene_rows, summary
from .graphio import edge_attr_name, load_graph
from .losses import LossOptions, compute_losses
from .map_ae import cache_zmap, cache_zmap_on_disk, encoder_digest, load_map_encoder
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


def transform_scene(cfg, g: dict, angle: float, shift) -> dict:
    """Scene `g` rotated by `angle` (radians, counter-clockwise) about the scene origin, then shifted by `shift`
    [2] metres. Positions (node x, y; anchor polylines; ground truth) rotate and shift; velocities, map directions
    and the [dx, dy] of geometric edge features rotate; everything else (|d|, SSG features, indices, masks,
    patches, which are heading-up per node, and scene.origin) is shared with `g` unchanged. That includes the
    cached map latents `<t>.zmap` of `train --map-encoder`: each is the encoder's output for a patch rendered in
    the node's own heading-up frame, so it does not depend on the orientation or origin of the scene frame and
    stays valid for the rotated, shifted scene."""
    c, s = math.cos(angle), math.sin(angle)
    rot_t = np.array([[c, s], [-s, c]])  # v @ rot_t rotates row vectors v by angle
    shift = np.asarray(shift, dtype=np.float64)

    def turn(v, move=False):
        return (np.asarray(v, dtype=np.float64) @ rot_t + (shift if move else 0.0)).astype(np.float32)

    out = dict(g)
    for t in NODE_TYPES:
        x = g[f"{t}.x"]
        out[f"{t}.x"] = np.concatenate([turn(x[:, :2], move=True), turn(x[:, 2:])], axis=1)
    for rel in cfg.all_relations():
        if rel.edge_dim == GEOM_EDGE_DIM:
            attr = g[edge_attr_name(rel.key)]
            out[edge_attr_name(rel.key)] = np.concatenate([attr[:, :1], turn(attr[:, 1:])], axis=1)
    for k in ("rb.anchor_xy", "rb.gt_xy", "nrb.gt_xy"):
        if k in g:
            out[k] = turn(g[k], move=True)
    return out


def augmentation(a, epoch: int, position: int) -> tuple[float, np.ndarray]:
    """The rotation (radians) and shift (metres) of the scene at `position` of epoch `epoch`'s order."""
    if not (a.rotate or a.translate_m):
        return 0.0, np.zeros(2)
    rng = np.random.default_rng((a.seed, epoch, position))
    angle = rng.uniform(-math.pi, math.pi) if a.rotate else 0.0
    shift = rng.normal(0.0, a.translate_m, size=2) if a.translate_m else np.zeros(2)
    return angle, shift


def augment(cfg, g: dict, a, epoch: int, position: int) -> dict:
    """The training copy of the scene at `position` of epoch `epoch`'s order (`--rotate`, `--translate-m`)."""
    if not (a.rotate or a.translate_m):
        return g
    return transform_scene(cfg, g, *augmentation(a, epoch, position))


class OffroadFrames:
    """What `--offroad-weight` needs per training scene: the index of its drivable field (one per distinct mask:
    `dataset build` writes each recording's mask over that recording's extent) and its origin; `batch` lays them out
    per rb agent of a collated batch."""

    def __init__(self, files: list[str]):
        from .offroad import DrivableField, field_key
        self.fields, self.scene_field, self.kept, self.origin = [], [], [], []
        of_path: dict = {}  # mask file -> field index
        of_key: dict = {}  # mask content -> field index
        for f in files:
            mask = os.path.join(os.path.dirname(f), "drivable.safetensors")
            if mask not in of_path:
                if not os.path.exists(mask):
                    raise SystemExit(f"--offroad-weight: {mask} is missing (made by `trajgraph dataset build`)")
                key = field_key(mask)
                if key not in of_key:
                    of_key[key] = len(self.fields)
                    self.fields.append(DrivableField.from_file(mask))
                of_path[mask] = of_key[key]
            self.scene_field.append(of_path[mask])

    def keep(self, index: int, g) -> None:
        """Scene `index` of the file list survived loading as the next training graph."""
        self.kept.append(self.scene_field[index])
        self.origin.append(np.asarray(g.get("scene.origin", np.zeros(2)), dtype=np.float64))

    def batch(self, a, graphs, order, epoch: int, lo: int, hi: int):
        """field index [A], angle [A], shift [A, 2], origin [A, 2] of the rb agents of scenes order[lo:hi]."""
        field, angle, shift, origin = [], [], [], []
        for i in range(lo, hi):
            s = order[i]
            n = len(graphs[s]["rb.cur"])
            ang, sh = augmentation(a, epoch, i)
            field += [self.kept[s]] * n
            angle += [ang] * n
            shift += [sh] * n
            origin += [self.origin[s]] * n
        z = np.zeros((0, 2))
        return (np.asarray(field, dtype=np.int64), np.asarray(angle, dtype=np.float64),
                np.asarray(shift, dtype=np.float64).reshape(-1, 2) if shift else z,
                np.asarray(origin, dtype=np.float64).reshape(-1, 2) if origin else z)

    def loss(self, a, traj, gg, graphs, order, epoch: int, lo: int, hi: int):
        """The off-road penalty of the collated batch `gg` of scenes order[lo:hi], whose rb predictions are `traj`.
        Only agents recorded over the whole horizon (those the evaluation judges) take part: a record that ends
        early may be a vehicle leaving the mapped area, where the mask says nothing about the road."""
        from .offroad import offroad_loss
        full = (np.asarray(gg["rb.gt_mask"]).astype(bool).all(axis=1) if "rb.gt_mask" in gg
                else np.zeros(len(gg["rb.cur"]), dtype=bool))
        frames = [v[full] for v in self.batch(a, graphs, order, epoch, lo, hi)]
        return offroad_loss(traj[torch.from_numpy(full)], self.fields, *frames, a.offroad_margin_m)


def validation_text(cfg, model, graphs) -> str:
    """minADE_1/10, minFDE_1/10 and MR_10 of the model and of the constant-velocity baseline (evaluate.py), pooled
    and per agent type, over the agents with a complete horizon."""
    model.eval()
    rows = [r for i, g in enumerate(graphs) for r in scene_rows(cfg, model, g, None, i)]
    model.train()
    parts = []
    for split in (None, "rb", "nrb"):
        m, cv = summary(rows, 1, split), summary(rows, 0, split)
        if m is None:
            continue
        f = lambda s: (f"ADE {s['minADE']['1']:.3f}/{s['minADE']['10']:.3f} FDE {s['minFDE']['1']:.3f}/"
                       f"{s['minFDE']['10']:.3f} MR {s['MR']['10']:.3f}")
        parts.append(f"{split or 'all'} {m['agents']}: {f(m)} (cv {f(cv)})")
    return "; ".join(parts) if parts else "no agents with a complete horizon"


def completed_epochs(log_path: str | None) -> int:
    """The highest `epoch N/M:` line of a training log (0 without a log)."""
    if not log_path or not os.path.exists(log_path):
        return 0
    done = 0
    with open(log_path) as f:
        for line in f:
            if line.startswith("epoch ") and "/" in line and ":" in line:
                try:
                    done = max(done, int(line.split()[1].split("/")[0]))
                except ValueError:
                    pass
    return done


def save_state(path: str, state: dict) -> None:
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def evenly_spaced(items: list, n) -> list:
    if not n or len(items) <= n:
        return items
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


def init_partial(model, src: dict, path: str) -> str:
    """Loads into `model` every tensor of the state dict `src` whose name and shape it shares (a checkpoint of
    another configuration: the HG+SSG+AP model into HG+SSG+AP+MA, whose map_ctx layers and encoder it lacks); the
    rest keep their initial values. Refuses a checkpoint that shares nothing. Returns the line for the log."""
    own = model.state_dict()
    taken = {k: v for k, v in src.items() if k in own and tuple(own[k].shape) == tuple(v.shape)}
    if not taken:
        raise SystemExit(f"--init-from {path}: none of its {len(src)} tensors fits this model")
    model.load_state_dict(taken, strict=False)
    fresh = sorted({k.rsplit(".", 2)[0] for k in own if k not in taken})
    unused = sorted(k for k in src if k not in taken)
    return (f"initialised {len(taken)} of {len(own)} tensors from {path} (a new run: fresh optimiser, schedule from "
            f"epoch 1); initial values kept for {len(own) - len(taken)} tensors ({', '.join(fresh[:8])}"
            f"{', ...' if len(fresh) > 8 else ''}); {len(unused)} of its tensors unused"
            + (f" ({', '.join(unused[:4])}{', ...' if len(unused) > 4 else ''})" if unused else ""))


def passthrough_map_ctx(model, types=None) -> str:
    """Sets every map_ctx MLP (Linear(h + latent, h), ReLU, Linear(h, h)) to return its node features unchanged,
    whatever z_map: first layer [I | 0] with bias c, second layer I with bias -c. Its input is a LayerNorm output
    (the last agent, map or fusion layer that updates the type), gamma * x_hat + beta with |x_hat| <= sqrt(h - 1)
    for h features, so c = max(|gamma| sqrt(h - 1) - beta, 0) + 1 keeps every hidden unit above zero for every
    input: the ReLU passes all of them and the MLP is the identity up to the rounding of (y + c) - c. An MA model
    initialised from a model without MA (`--init-from`) then starts with that model's outputs, and the z_map
    columns (zero) learn from the first step. Initialisation only: the architecture (docs/model.md) is unchanged.
    `types` (default: every agent type) limits it to those types' map_ctx. Returns the line for the log."""
    h = model.cfg.hidden
    bound = math.sqrt(h - 1)
    layers = list(model.agent_stage) + list(model.map_stage) + list(model.fusion_stage)
    shifts = []
    with torch.no_grad():
        for t, seq in model.map_ctx.items():
            if types is not None and t not in types:
                continue
            norm = next((l.norms[t] for l in reversed(layers) if t in l.dst_types), None)
            if norm is None:
                raise SystemExit(f"--ctx-passthrough: no layer before map_ctx updates {t} nodes, so its input is "
                                 "not a LayerNorm output and has no bound")
            c = torch.clamp(norm.weight.abs() * bound - norm.bias, min=0.0) + 1.0
            first, second = seq[0], seq[2]
            first.weight.zero_()
            first.weight[:, :h].copy_(torch.eye(h))
            first.bias.copy_(c)
            second.weight.copy_(torch.eye(h))
            second.bias.copy_(-c)
            shifts.append(f"{t} {float(c.max()):.2f}")
    return f"map_ctx set to pass its features through (shift c up to {', '.join(shifts)}; z_map columns zero)"


def main_train(a) -> int:
    torch.set_num_threads(a.threads)
    # Subnormal floats appear as training goes on and slow x86 arithmetic many times over; flush them to zero.
    torch.set_flush_denormal(True)
    torch.manual_seed(a.seed)
    cfg = load_config(a.config)
    ma_path = getattr(a, "map_encoder", None)
    passthrough = getattr(a, "ctx_passthrough", False)
    if passthrough and not cfg.map_ae:
        raise SystemExit("--ctx-passthrough: the configuration has no map autoencoder (no map_ctx layers)")
    if cfg.map_ae and not ma_path:
        raise SystemExit(f"{a.config}: the map autoencoder is pretrained and frozen (docs/model.md section 7); give "
                         "its weights with --map-encoder MA.pt (from `python -m trajgraph_ref pretrain-ma`), or train "
                         "a configuration without map_ae")
    if ma_path and not cfg.map_ae:
        raise SystemExit(f"--map-encoder: {a.config} has no map autoencoder (variant.map_ae is off)")
    files = sample_files(a.samples)
    if not files:
        raise SystemExit("no sample-*.safetensors under " + ", ".join(a.samples))
    encoder = load_map_encoder(cfg, ma_path) if cfg.map_ae else None
    zmap_dir = getattr(a, "zmap_cache", None)
    if zmap_dir and encoder is None:
        raise SystemExit(f"--zmap-cache: {a.config} has no map autoencoder (variant.map_ae is off)")
    digest = encoder_digest(encoder) if encoder is not None else None
    t_zmap = [0.0, 0, 0]

    def prepared(g):
        """MA: the scene with its z_map cache instead of its patches (map_ae.cache_zmap; with --zmap-cache read
        from or written to disk), timed."""
        if encoder is None:
            return g
        t = time.time()
        if zmap_dir:
            g, hit = cache_zmap_on_disk(encoder, g, zmap_dir, digest)
            t_zmap[2] += int(hit)
        else:
            g = cache_zmap(encoder, g)
        t_zmap[0] += time.time() - t
        t_zmap[1] += 1
        return g

    t_load = time.time()
    offroad = OffroadFrames(files) if getattr(a, "offroad_weight", 0.0) > 0.0 else None
    graphs = []
    for i, f in enumerate(files):
        g = load_graph(f, cfg)
        if agents_with_truth(g) > 0:
            if offroad:
                offroad.keep(i, g)
            graphs.append(prepared(g))
    val_files = sample_files(a.val) if a.val else []
    val = [prepared(load_graph(f, cfg)) for f in evenly_spaced(val_files, a.val_max)]
    t_load = time.time() - t_load
    counts = [agents_with_truth(g) for g in graphs]
    tc = cfg.raw["train"]
    batch = int(tc["batch"])
    opts = LossOptions(a.score_loss, a.wta_eps, getattr(a, "nrb_weight", 1.0))
    # What a resumed run must share with the run that wrote the state.
    settings = {"scenes": len(graphs), "agents": sum(counts), "seed": a.seed, "batch": batch,
                "lr": tc["lr"] if a.lr is None else a.lr, "lr_step_epochs": a.lr_step_epochs or tc["lr_step_epochs"],
                "lr_gamma": tc["lr_gamma"], "weight_decay": a.weight_decay, "score_loss": opts.score,
                "wta_eps": opts.wta_eps, "rotate": bool(a.rotate), "translate_m": a.translate_m}
    if opts.nrb_weight != 1.0:  # only when set, so that states written before the option still resume
        settings["nrb_weight"] = opts.nrb_weight
    warmup = getattr(a, "warmup_steps", 0)
    if warmup < 0:
        raise SystemExit(f"--warmup-steps {warmup}: a step count, at least 0")
    if warmup:  # the warm-up belongs to the epoch the run started at, which a state resume cannot know otherwise
        settings["warmup_steps"] = warmup
    if encoder is not None:
        settings["map_encoder"] = digest
    if offroad:
        settings["offroad_weight"] = a.offroad_weight
        settings["offroad_margin_m"] = a.offroad_margin_m
        settings["offroad_agents"] = "full horizon"
    state_path = a.output + ".state.pt"
    resume_path = a.resume_state
    if resume_path == "auto":
        resume_path = state_path if os.path.exists(state_path) else None
    state = torch.load(resume_path, map_location="cpu", weights_only=True) if resume_path else None
    init_from = getattr(a, "init_from", None)
    if state and a.resume:
        raise SystemExit("--resume and --resume-state: give one")
    if init_from and (a.resume or state):
        raise SystemExit("--init-from starts a new run; it cannot be combined with --resume or a training state")
    if passthrough and (a.resume or state):
        raise SystemExit("--ctx-passthrough initialises a new run; it cannot be combined with --resume or a "
                         "training state")
    done = completed_epochs(a.log)
    if state and state["epoch"] < done:
        # The log records more finished epochs than the state has seen: the state is older than the model in
        # `output` (a session kept the model but not the 87 MB state). Resuming would train the old model again.
        raise SystemExit(f"{resume_path} is from epoch {state['epoch'] + 1} but {a.log} records {done} finished "
                         f"epochs: continue from the model with --resume {a.output} --start-epoch {done} "
                         f"(tools/interaction/train.sh: START_EPOCH={done})")
    if state and state["settings"] != settings:
        diff = {k: (state["settings"].get(k), v) for k, v in settings.items() if state["settings"].get(k) != v}
        raise SystemExit(f"{resume_path}: written with other settings (state, now): {diff}")

    model = init_model(cfg, a.seed)
    if a.resume:
        model.load_state_dict(torch.load(a.resume, map_location="cpu", weights_only=True), strict=True)
    init_note = None
    if init_from:
        init_note = init_partial(model, torch.load(init_from, map_location="cpu", weights_only=True), init_from)
        if encoder is not None:
            init_note += f"; the map encoder's tensors are then replaced by those of {ma_path}"
    if passthrough:
        line = passthrough_map_ctx(model)
        init_note = f"{init_note}; {line}" if init_note else line
    if encoder is not None:
        # The pretrained encoder replaces the initial (or --resume) one; frozen, it stays in eval mode.
        model.map_encoder.load_state_dict(encoder.state_dict(), strict=True)
        model.map_encoder.freeze()
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=settings["lr"],
                            weight_decay=a.weight_decay)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=settings["lr_step_epochs"], gamma=settings["lr_gamma"])
    new_progress = lambda: {"sums": {"total": 0.0, "reg": 0.0, "score": 0.0, "yaw": 0.0, "offroad": 0.0}, "seen": 0,
                            "steps": 0, "epoch_s": 0.0}
    epoch, pos, progress = a.start_epoch, 0, new_progress()
    warm_epoch = a.start_epoch
    if state:
        model.load_state_dict(state["model"], strict=True)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        epoch, pos, progress = state["epoch"], state["position"], state["progress"]
        warm_epoch = state.get("warmup_epoch", 0)
        progress["sums"].setdefault("offroad", 0.0)  # states written before the off-road term
    else:
        import warnings
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            for _ in range(a.start_epoch):
                sched.step()
    say = run_log(a.log)

    def state_now() -> dict:
        return {"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "epoch": epoch, "position": pos, "progress": {**progress, "epoch_s": time.time() - t0},
                "torch_rng": torch.get_rng_state(), "settings": settings, "warmup_epoch": warm_epoch}

    say("options: " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k not in ("cmd", "fn")))
    say(f"train {cfg.name}: {len(graphs)} scenes ({sum(counts)} agents with ground truth) from {len(a.samples)} "
        f"directories, {len(val)} validation scenes (of {len(val_files)}), loaded in {t_load:.1f} s; "
        f"epochs {a.epochs}, seed {a.seed}, batch {batch} agents")
    if encoder is not None:
        nodes = sum(len(g[f"{t}.x"]) for g in graphs + val for t in ("rb", "nrb"))
        say(f"map encoder {ma_path} (digest {settings['map_encoder']}): frozen, eval-mode BatchNorm; z_map of "
            f"{nodes} agent nodes in {t_zmap[1]} scenes cached at load in {t_zmap[0]:.1f} s "
            f"({1000.0 * t_zmap[0] / max(t_zmap[1], 1):.1f} ms per scene, "
            f"{1000.0 * t_zmap[0] / max(nodes, 1):.2f} ms per node)"
            + (f"; {t_zmap[2]} of the {t_zmap[1]} scenes read from {zmap_dir}" if zmap_dir else ""))
    say(f"AdamW lr {settings['lr']} betas {opt.defaults['betas']} eps {opt.defaults['eps']} weight decay "
        f"{a.weight_decay} (decoupled), StepLR x{sched.gamma} every {sched.step_size} epochs"
        + (f", linear warm-up over the first {warmup} steps of epoch {warm_epoch + 1}" if warmup else "")
        + f"; score loss {opts.score}, "
        f"relaxed WTA eps {opts.wta_eps}, walker weight {opts.nrb_weight}; augmentation: rotate "
        f"{'on' if a.rotate else 'off'}, translate std {a.translate_m} m; state every {a.checkpoint_min} min -> "
        f"{state_path}")
    if offroad:
        say(f"off-road penalty: weight {a.offroad_weight}, margin {a.offroad_margin_m} m, {len(offroad.fields)} "
            f"drivable fields (one per distinct mask) for {len(a.samples)} directories")
    if state:
        say(f"resumed from {resume_path}: epoch {epoch + 1}, scene {pos} of {len(graphs)} in its order, after "
            f"{progress['steps']} steps of it; lr {opt.param_groups[0]['lr']:.2e}")
    elif init_note:
        say(init_note)
    elif a.resume:
        say(f"resumed from {a.resume} at epoch {a.start_epoch + 1} (model weights; the optimiser's moments start "
            f"afresh), lr {opt.param_groups[0]['lr']:.2e}")
    if val:
        say("val columns: minADE_1/minADE_10 m, minFDE_1/minFDE_10 m, MR_10 (2 m) of the model; cv = constant velocity")
    start = last_save = time.time()
    while epoch < a.epochs:
        t0 = time.time() - progress["epoch_s"]
        sums = progress["sums"]
        order = list(range(len(graphs)))
        random.Random(a.seed + epoch).shuffle(order)
        while pos < len(order):
            end, nn = pos, 0
            while end < len(order) and nn < batch:
                nn += counts[order[end]]
                end += 1
            gg = collate([augment(cfg, graphs[order[i]], a, epoch, i) for i in range(pos, end)])
            opt.zero_grad()
            out = model(gg)
            losses = compute_losses(cfg, out, gg, opts)
            if offroad:
                losses["offroad"] = offroad.loss(a, out["traj_rb"], gg, graphs, order, epoch, pos, end)
                losses["total"] = losses["total"] + a.offroad_weight * losses["offroad"]
            else:
                losses["offroad"] = torch.zeros(())
            losses["total"].backward()
            for k in sums:
                sums[k] += float(losses[k].detach()) * nn
            progress["seen"] += nn
            progress["steps"] += 1
            if warmup and epoch == warm_epoch:
                # The schedule's rate (get_last_lr: StepLR scales the groups' lr, so it is put back below).
                for g in opt.param_groups:
                    g["lr"] = sched.get_last_lr()[0] * min(1.0, progress["steps"] / warmup)
            opt.step()
            pos = end
            if pos < len(order) and time.time() - last_save >= 60.0 * a.checkpoint_min:
                save_state(state_path, state_now())
                last_save = time.time()
        lr_used = sched.get_last_lr()[0]   # the epoch's own rate, before the schedule moves it on
        for g in opt.param_groups:
            g["lr"] = lr_used   # after a warm-up longer than the epoch
        sched.step()
        v = f"; val {validation_text(cfg, model, val)}" if val else ""
        tmp = a.output + ".tmp"
        save_pt(model, tmp)
        os.replace(tmp, a.output)
        n = max(progress["seen"], 1)
        off = f", off-road {sums['offroad'] / n:.4f}" if offroad else ""
        say(f"epoch {epoch + 1:3d}/{a.epochs}: loss {sums['total'] / n:.4f} (reg {sums['reg'] / n:.4f}, "
            f"score {sums['score'] / n:.4f}, yaw {sums['yaw'] / n:.4f}{off}), {progress['steps']} steps, "
            f"lr {lr_used:.2e}, {time.time() - t0:.0f} s{v}")
        epoch, pos = epoch + 1, 0
        progress = new_progress()
        t0 = time.time()
        save_state(state_path, state_now())
        last_save = time.time()
        if a.time_budget_min and (time.time() - start) / 60.0 > a.time_budget_min:
            say(f"stopping after epoch {epoch}: time budget of {a.time_budget_min} min used")
            break
    say(f"done in {(time.time() - start) / 60.0:.1f} min -> {a.output}")
    return 0


def main_ctx_passthrough(a) -> int:
    """`ctx-passthrough`: a trained MA checkpoint with the map_ctx of the given agent types set to the pass-through
    (passthrough_map_ctx), every other tensor unchanged: those types then use no map context. For the shipped full
    model, the walkers' (docs/interaction.md, "The full model")."""
    cfg = load_config(a.config)
    if not cfg.map_ae:
        raise SystemExit(f"ctx-passthrough: {a.config} has no map autoencoder (no map_ctx layers)")
    model = init_model(cfg, 1)
    model.load_state_dict(torch.load(a.checkpoint, map_location="cpu", weights_only=True), strict=True)
    unknown = sorted(set(a.types) - set(model.map_ctx.keys()))
    if unknown:
        raise SystemExit(f"ctx-passthrough: no map_ctx for type(s) {', '.join(unknown)} (it has "
                         f"{', '.join(model.map_ctx.keys())})")
    print(f"{a.checkpoint} -> {a.output}: {passthrough_map_ctx(model, set(a.types))}")
    save_pt(model, a.output)
    return 0
