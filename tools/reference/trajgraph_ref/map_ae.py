"""The map autoencoder (docs/model.md section 4.7, paper section "Map Autoencoder"): pretraining and the frozen encoder.

    python -m trajgraph_ref pretrain-ma --config C.json --samples DIR [--samples DIR ...] [--patches N] \\
        [--epochs E] [--lr 2e-4] [--batch B] [--seed S] [--threads T] [--log F] [--resume-state auto] -o ma.pt

- Model: the full model's encoder (model.MapEncoder, the config's layer list) and a decoder that mirrors it
  (MapDecoder): one ConvTranspose2d per encoder layer in reverse order, each undoing its conv's shape change
  (kernel, stride and padding of that conv, output_padding = the rows the conv's floor division dropped), followed
  by BatchNorm + ReLU except for the last, which ends in tanh. For the paper-sized six-layer encoder that is the
  paper's "5 deconv + BN + ReLU layers, then a final layer with tanh" back to 10x128x128. Loss: MSE against the
  {-1, +1} patch (mean over channels and pixels), Adam.
- Data: up to N patches of the rb and nrb nodes of the sample files (`trajgraph dataset build` with an MA config),
  evenly spaced over all nodes in file order (so spread over the files in proportion to their nodes), kept
  bit-packed in memory. Held out: every 10th sample file (whole scenes, so that the near-identical patches of one
  agent's consecutive nodes do not leak); with fewer than 10 files, a seeded random 10% of the patches.
- Each epoch logs the train MSE (mean over the epoch's batches, BatchNorm in training mode) and the held-out MSE
  (eval mode, as the frozen encoder runs later), beside the held-out MSE of the mean image of the training patches
  as a trivial baseline.
- Output (`-o`, after every epoch, temporary file then rename): a flat state dict with the encoder under the full
  model's names (`map_encoder.blocks.<i>.conv.*`, `map_encoder.blocks.<i>.bn.*`, loadable into TrajGraphModel and
  converted like any other checkpoint) and the decoder under `map_decoder.blocks.<i>.{deconv,bn}.*`.
  `<output>.state.pt` holds the training state after every epoch; `--resume-state FILE|auto` continues after the
  last finished epoch (same data, seed and options).

The trainer (`train --map-encoder ma.pt`) loads the encoder part (load_map_encoder), freezes it and computes every
agent node's z_map once at load time (cache_zmap); the forward pass then skips the encoder.
"""

from __future__ import annotations

import hashlib
import os
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .runlog import run_log
from .config import AGENT_TYPES, ModelConfig, load_config
from .graphio import Graph, unpack_patches
from .model import PATCH_CHUNK, ZMAP_KEY, MapEncoder
from .ptfile import save_reproducible

ENCODER_PREFIX = "map_encoder."
DECODER_PREFIX = "map_decoder."

# Paper (nuScenes, GPU): 100 epochs, lr 2e-4, reconstruction MSE 0.59. Defaults here are scaled to a CPU.
PAPER = {"epochs": 100, "lr": 2e-4, "mse": 0.59}
DEFAULT_PATCHES = 4000
DEFAULT_EPOCHS = 10
DEFAULT_BATCH = 32


class MapDecoder(nn.Module):
    """Mirror of the encoder's layer list: ConvTranspose2d (+ BatchNorm2d + ReLU), the last layer with tanh."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        last = cfg.ma_layers[-1]
        self.latent_shape = (last.out_ch, last.out_px, last.out_px)
        layers = list(reversed(cfg.ma_layers))
        blocks = []
        for i, l in enumerate(layers):
            b = nn.Module()
            # The conv maps in_px to floor((in_px + 2p - k) / s) + 1; the transpose maps that back to
            # (out_px - 1) s - 2p + k + output_padding = in_px with output_padding the remainder (< s).
            extra = (l.in_px + 2 * l.padding - l.kernel) % l.stride
            b.deconv = nn.ConvTranspose2d(l.out_ch, l.in_ch, l.kernel, stride=l.stride, padding=l.padding,
                                          output_padding=extra, bias=True)
            if i < len(layers) - 1:
                b.bn = nn.BatchNorm2d(l.in_ch, eps=cfg.ma_bn_eps)
            blocks.append(b)
        self.blocks = nn.ModuleList(blocks)

    def forward(self, z: Tensor) -> Tensor:
        x = z.reshape(z.shape[0], *self.latent_shape)
        for i, b in enumerate(self.blocks):
            x = b.deconv(x)
            x = F.relu(b.bn(x)) if i < len(self.blocks) - 1 else torch.tanh(x)
        return x


class MapAutoencoder(nn.Module):
    """Encoder and decoder; the attribute names give the full model's `map_encoder.*` state-dict names."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.map_encoder = MapEncoder(cfg)
        self.map_decoder = MapDecoder(cfg)

    def forward(self, x: Tensor) -> Tensor:
        return self.map_decoder(self.map_encoder(x))


# ---- the frozen encoder in the trainer -------------------------------------------------------------------------
def load_map_encoder(cfg: ModelConfig, path: str) -> MapEncoder:
    """The encoder part (`map_encoder.*`) of `path` (a pretrain-ma output or a full checkpoint), frozen: no
    gradients, eval mode kept through later `.train()` calls. Its keys must match the config's encoder exactly."""
    sd = torch.load(path, map_location="cpu", weights_only=True)
    enc = {k[len(ENCODER_PREFIX):]: v for k, v in sd.items() if k.startswith(ENCODER_PREFIX)}
    if not enc:
        raise SystemExit(f"{path}: no {ENCODER_PREFIX}* tensors (expected the output of `pretrain-ma`)")
    encoder = MapEncoder(cfg)
    try:
        encoder.load_state_dict(enc, strict=True)
    except RuntimeError as e:
        raise SystemExit(f"{path}: the map encoder does not fit config {cfg.name!r}: {e}") from None
    return encoder.freeze()


def encoder_digest(encoder: MapEncoder) -> str:
    """A short digest of the encoder's tensors (names and values), to tie a training state to its encoder."""
    h = hashlib.sha256()
    for k, v in sorted(encoder.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def cache_zmap(encoder: MapEncoder, g: Graph, drop_patches: bool = True) -> Graph:
    """`g` with `<t>.zmap` = the encoder's latent of every agent node's patch (no gradient; eval-mode BatchNorm if
    the encoder is frozen) and, with `drop_patches`, without the patches. The model's forward then uses the cached
    latents. The patches are heading-up per node, so z_map does not change when a scene is rotated or shifted
    (train.transform_scene leaves these keys as they are)."""
    out = {k: v for k, v in g.items() if not (drop_patches and k.endswith(".patch"))}
    for t in AGENT_TYPES:
        out[ZMAP_KEY.format(t)] = encoder.encode_packed(np.asarray(g[f"{t}.patch"])).numpy()
    return out


def cache_zmap_on_disk(encoder: MapEncoder, g: Graph, directory: str, digest: str) -> tuple[Graph, bool]:
    """[`cache_zmap`] with its latents kept in `directory/<digest>/` (digest: [`encoder_digest`]), one file per
    scene named by a hash of the scene's patches: a later run (another session, the same samples rebuilt) reads
    them instead of running the encoder again. A file whose arrays do not fit the scene is an error, not a silent
    recomputation. Written to a temporary name, then renamed. Returns the scene and whether it came from disk."""
    patches = {t: np.ascontiguousarray(np.asarray(g[f"{t}.patch"])) for t in AGENT_TYPES}
    h = hashlib.sha256()
    for t, arr in patches.items():
        h.update(f"{t}{arr.shape}{arr.dtype}".encode())
        h.update(arr.tobytes())
    folder = os.path.join(directory, digest)
    path = os.path.join(folder, h.hexdigest()[:32] + ".npz")
    if os.path.exists(path):
        out = {k: v for k, v in g.items() if not k.endswith(".patch")}
        with np.load(path) as z:
            for t, arr in patches.items():
                got = z[t]
                if got.shape != (arr.shape[0], encoder.latent_dim) or got.dtype != np.float32:
                    raise SystemExit(f"{path}: {t} latents {got.shape} {got.dtype} for {arr.shape[0]} nodes of "
                                     f"latent {encoder.latent_dim} (remove the file to recompute it)")
                out[ZMAP_KEY.format(t)] = got
        return out, True
    computed = cache_zmap(encoder, g)
    os.makedirs(folder, exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "wb") as fh:
        np.savez(fh, **{t: computed[ZMAP_KEY.format(t)] for t in AGENT_TYPES})
    os.replace(tmp, path)
    return computed, False


# ---- pretraining data ---------------------------------------------------------------------------------------------
def node_counts(cfg: ModelConfig, files: list[str]) -> list[tuple[int, int]]:
    """(rb nodes, nrb nodes) per file, from the headers only; the patch layout must be the config's."""
    from safetensors import safe_open
    want = (cfg.ma_channels, cfg.ma_patch_px, cfg.ma_patch_px // 8)
    counts = []
    for f in files:
        with safe_open(f, framework="numpy") as fh:
            n = []
            for t in AGENT_TYPES:
                name = f"{t}.patch"
                if name not in fh.keys():
                    raise SystemExit(f"{f}: no {name} (build the samples with a configuration that has map_ae)")
                shape = tuple(fh.get_slice(name).get_shape())
                if shape[1:] != want:
                    raise SystemExit(f"{f}: {name} has shape {list(shape)}, config {cfg.name!r} wants "
                                     f"[N, {want[0]}, {want[1]}, {want[2]}]")
                n.append(shape[0])
            counts.append((n[0], n[1]))
    return counts


def select_patches(cfg: ModelConfig, files: list[str], n_max: int, seed: int):
    """Up to `n_max` bit-packed patches, evenly spaced over all agent nodes (files in order, rb then nrb), split
    into (train, held-out, description)."""
    from safetensors import safe_open
    counts = node_counts(cfg, files)
    per_file = np.array([a + b for a, b in counts], dtype=np.int64)
    total = int(per_file.sum())
    if total == 0:
        raise SystemExit("the sample files hold no agent nodes")
    pick = np.arange(total) if total <= n_max else np.unique(np.linspace(0, total - 1, n_max).round().astype(np.int64))
    starts = np.concatenate([[0], np.cumsum(per_file)])
    by_file = {"train": [], "held": []}
    by_file_split = len(files) >= 10
    for i, f in enumerate(files):
        local = pick[(pick >= starts[i]) & (pick < starts[i + 1])] - starts[i]
        if not len(local):
            continue
        with safe_open(f, framework="numpy") as fh:
            both = np.concatenate([fh.get_tensor(f"{t}.patch") for t in AGENT_TYPES], axis=0)
        chosen = both[local]
        by_file["held" if by_file_split and i % 10 == 9 else "train"].append(chosen)
    shape = (0, cfg.ma_channels, cfg.ma_patch_px, cfg.ma_patch_px // 8)
    cat = lambda xs: np.concatenate(xs, axis=0) if xs else np.zeros(shape, dtype=np.uint8)
    train, held = cat(by_file["train"]), cat(by_file["held"])
    if by_file_split:
        how = f"held out: every 10th of {len(files)} sample files"
    else:
        perm = np.random.default_rng(seed).permutation(len(train))
        n_held = max(1, len(train) // 10) if len(train) >= 2 else 0
        held, train = train[perm[:n_held]], train[perm[n_held:]]
        how = f"held out: a random 10% of the patches ({len(files)} sample files, fewer than 10)"
    return train, held, f"{len(pick)} of {total} agent-node patches ({len(train)} train, {len(held)} held out; {how})"


def mean_image(packed: np.ndarray) -> Tensor:
    acc = None
    for s in range(0, len(packed), PATCH_CHUNK):
        x = unpack_patches(packed[s:s + PATCH_CHUNK]).astype(np.float64).sum(0)
        acc = x if acc is None else acc + x
    return torch.from_numpy((acc / max(len(packed), 1)).astype(np.float32))


def held_out_mse(model: nn.Module, packed: np.ndarray, const: Tensor | None = None) -> float:
    """Mean squared error over the patches (eval mode), of the autoencoder or of the constant image `const`."""
    if not len(packed):
        return float("nan")
    was = model.training
    model.eval()
    total = 0.0
    with torch.no_grad():
        for s in range(0, len(packed), PATCH_CHUNK):
            x = torch.from_numpy(unpack_patches(packed[s:s + PATCH_CHUNK]))
            y = const.expand_as(x) if const is not None else model(x)
            total += float(F.mse_loss(y, x, reduction="sum"))
    model.train(was)
    return total / (len(packed) * packed.shape[1] * packed.shape[2] * packed.shape[3] * 8)


def train_epoch(model: nn.Module, opt, packed: np.ndarray, batch: int, rng: np.random.Generator) -> float:
    """One pass over `packed` in a shuffled order; the patch-weighted mean of the batch MSEs. A trailing batch of
    one patch is skipped (BatchNorm in training mode needs two values per channel at the 1x1 latent)."""
    model.train()
    order = rng.permutation(len(packed))
    total, seen = 0.0, 0
    for s in range(0, len(order), batch):
        idx = order[s:s + batch]
        if len(idx) < 2:
            continue
        x = torch.from_numpy(unpack_patches(packed[idx]))
        loss = F.mse_loss(model(x), x)
        opt.zero_grad()
        loss.backward()
        opt.step()
        total += float(loss.detach()) * len(idx)
        seen += len(idx)
    return total / max(seen, 1)


def save_state(path: str, state: dict) -> None:
    tmp = path + ".tmp"
    torch.save(state, tmp)
    os.replace(tmp, path)


def main_pretrain(a) -> int:
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    from .train import sample_files
    cfg = load_config(a.config)
    if not cfg.map_ae:
        raise SystemExit(f"{a.config}: variant.map_ae is off; pretrain the map autoencoder of an MA configuration "
                         "(its samples carry the patches)")
    files = sample_files(a.samples)
    if not files:
        raise SystemExit("no sample-*.safetensors under " + ", ".join(a.samples))
    say = run_log(a.log)

    t_load = time.time()
    train, held, desc = select_patches(cfg, files, a.patches, a.seed)
    t_load = time.time() - t_load
    if len(train) < 2:
        raise SystemExit(f"only {len(train)} training patches")
    settings = {"config": cfg.name, "encoder": [list(map(int, (l.in_ch, l.out_ch, l.kernel, l.stride, l.padding)))
                                                 for l in cfg.ma_layers],
                "files": len(files), "train": len(train), "held": len(held), "seed": a.seed, "batch": a.batch,
                "lr": a.lr}
    torch.manual_seed(a.seed)
    model = MapAutoencoder(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=a.lr)
    state_path = a.output + ".state.pt"
    resume = a.resume_state
    if resume == "auto":
        resume = state_path if os.path.exists(state_path) else None
    epoch, history = 0, []
    if resume:
        state = torch.load(resume, map_location="cpu", weights_only=True)
        if state["settings"] != settings:
            diff = {k: (state["settings"].get(k), v) for k, v in settings.items() if state["settings"].get(k) != v}
            raise SystemExit(f"{resume}: written with other settings (state, now): {diff}")
        model.load_state_dict(state["model"], strict=True)
        opt.load_state_dict(state["optimizer"])
        epoch, history = state["epoch"], state["history"]

    n_params = sum(p.numel() for p in model.parameters())
    n_enc = sum(p.numel() for p in model.map_encoder.parameters())
    say("options: " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if k not in ("cmd", "fn")))
    say(f"pretrain-ma {cfg.name}: {cfg.ma_channels}x{cfg.ma_patch_px}x{cfg.ma_patch_px} -> latent "
        f"{cfg.latent_dim}, encoder {len(cfg.ma_layers)} conv+BN+LeakyReLU layers, decoder "
        f"{len(cfg.ma_layers) - 1} deconv+BN+ReLU + 1 deconv+tanh; {n_params} parameters ({n_enc} in the encoder)")
    say(f"data: {desc}, from {len(files)} sample files in {len(a.samples)} directories, read in {t_load:.1f} s "
        f"({train.nbytes / 2**20:.0f} MiB bit-packed)")
    say(f"Adam lr {a.lr} betas {opt.defaults['betas']}, batch {a.batch}, epochs {a.epochs}, seed {a.seed}, "
        f"{a.threads} thread(s); paper: {PAPER['epochs']} epochs, lr {PAPER['lr']}, MSE {PAPER['mse']}")
    const = mean_image(train)
    say(f"baseline: held-out MSE of the training patches' mean image {held_out_mse(model, held, const):.4f}; "
        f"of the autoencoder {f'after epoch {epoch}' if resume else 'untrained'} {held_out_mse(model, held):.4f}")
    if resume:
        say(f"resumed from {resume} after epoch {epoch}")
    start = time.time()
    while epoch < a.epochs:
        t0 = time.time()
        mse = train_epoch(model, opt, train, a.batch, np.random.default_rng((a.seed, epoch)))
        t_train = time.time() - t0
        val = held_out_mse(model, held)
        epoch += 1
        history.append({"epoch": epoch, "train": mse, "held": val})
        save_reproducible(model.state_dict(), a.output)
        save_state(state_path, {"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch,
                                "history": history, "settings": settings})
        say(f"epoch {epoch:3d}/{a.epochs}: train MSE {mse:.4f}, held-out MSE {val:.4f}, {t_train:.1f} s "
            f"({1000.0 * t_train / len(train):.2f} ms per training patch), {time.time() - t0:.1f} s with evaluation")
    say(f"done in {(time.time() - start) / 60.0:.1f} min -> {a.output} (encoder {ENCODER_PREFIX}*, decoder "
        f"{DECODER_PREFIX}*)")
    return 0
