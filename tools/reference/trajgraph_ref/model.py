"""The HG+SSG+AP+MA network of docs/model.md section 4, in torch and torch_geometric.

State-dict names are part of the contract with the converter (docs/weight-format.md lists the mapping):

    node_embed.<t>.{0,2}.{weight,bias}                 per node type, Linear -> ReLU -> Linear
    edge_embed.<src__rel__dst>.{0,2}.{weight,bias}     per relation
    time_enc.<t>.{weight,bias}, time_table             rb/nrb; the fixed HGT table is a buffer
    <stage>.<l>.conv.convs.<src___rel___dst>.*         stage in agent/map/fusion/merge; eGCN or GATv2Conv
    <stage>.<l>.norms.<t>.{weight,bias}                LayerNorm per updated node type
    map_ctx.<t>.{0,2}.{weight,bias}                    MA only
    map_encoder.blocks.<i>.conv.{weight,bias}, map_encoder.blocks.<i>.bn.*   MA only
    anchor_convs.<k>.*                                 AP only, GATv2Conv per anchor index
    heads.<t>.<k>.{traj,score}.{0,2}.{weight,bias}
"""

from __future__ import annotations

import math
from typing import Dict, List, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import GATv2Conv, HeteroConv

from .config import AGENT_TYPES, EGCN, NODE_FEATURE_DIM, NODE_TYPES, ModelConfig, Relation
from .egcn import EGCNConv
from .graphio import Graph, edge_attr_name, edge_index_name, unpack_patches

# Patches are decoded and encoded in chunks so that capacity-sized scenes fit in memory.
PATCH_CHUNK = 64
# Optional in-memory graph key with precomputed map-AE latents per agent node (not part of the file format).
ZMAP_KEY = "{}.zmap"


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def time_table(length: int, hidden: int) -> Tensor:
    """HGT relative temporal encoding base: B[t, 2i] = sin(t w_i)/sqrt(H), B[t, 2i+1] = cos(t w_i)/sqrt(H)."""
    t = np.arange(length, dtype=np.float64)[:, None]
    w = np.power(10000.0, -np.arange(0, hidden, 2, dtype=np.float64) / hidden)[None, :]
    b = np.zeros((length, hidden), dtype=np.float64)
    b[:, 0::2] = np.sin(t * w) / math.sqrt(hidden)
    b[:, 1::2] = np.cos(t * w) / math.sqrt(hidden)
    return torch.from_numpy(b.astype(np.float32))


def make_gatv2(cfg: ModelConfig) -> GATv2Conv:
    return GATv2Conv((cfg.hidden, cfg.hidden), cfg.gat_channels, heads=cfg.gat_heads, concat=True,
                     negative_slope=cfg.gat_negative_slope, dropout=0.0, add_self_loops=False,
                     edge_dim=cfg.hidden, share_weights=False, bias=True)


class HeteroLayer(nn.Module):
    """One heterogeneous layer: h_T <- LayerNorm_T(h_T + ReLU(sum_r out_r)) for each destination type T."""

    def __init__(self, cfg: ModelConfig, relations: List[Relation]):
        super().__init__()
        convs = {}
        for r in relations:
            if r.op == EGCN:
                convs[r.triple] = EGCNConv(cfg.hidden, cfg.hidden, cfg.hidden)
            else:
                convs[r.triple] = make_gatv2(cfg)
        self.relations = relations
        self.conv = HeteroConv(convs, aggr="sum")
        self.dst_types = [t for t in NODE_TYPES if any(r.dst == t for r in relations)]
        self.norms = nn.ModuleDict({t: nn.LayerNorm(cfg.hidden, eps=cfg.layer_norm_eps) for t in self.dst_types})

    def forward(self, h: Dict[str, Tensor], ei: Dict, ea: Dict) -> Dict[str, Tensor]:
        keys = [r.triple for r in self.relations]
        out = self.conv(h, {k: ei[k] for k in keys}, edge_attr_dict={k: ea[k] for k in keys})
        new = dict(h)
        for t in self.dst_types:
            new[t] = self.norms[t](h[t] + F.relu(out[t]))
        return new


class MapEncoder(nn.Module):
    """Conv2d -> BatchNorm2d -> LeakyReLU per configured layer; output flattened to the latent.

    `freeze()` (used with a pretrained encoder, map_ae.py) turns gradients off and pins the module in eval mode:
    a later `.train()` of the enclosing model leaves it in eval mode, so BatchNorm keeps its running statistics."""

    frozen = False

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        blocks = []
        for l in cfg.ma_layers:
            b = nn.Module()
            b.conv = nn.Conv2d(l.in_ch, l.out_ch, l.kernel, stride=l.stride, padding=l.padding, bias=True)
            b.bn = nn.BatchNorm2d(l.out_ch, eps=cfg.ma_bn_eps)
            blocks.append(b)
        self.blocks = nn.ModuleList(blocks)
        self.slope = cfg.ma_leaky_slope
        self.latent_dim = cfg.latent_dim

    def forward(self, x: Tensor) -> Tensor:
        for b in self.blocks:
            x = F.leaky_relu(b.bn(b.conv(x)), self.slope)
        return x.flatten(1)

    def freeze(self) -> "MapEncoder":
        for p in self.parameters():
            p.requires_grad_(False)
        self.frozen = True
        return self.eval()

    def train(self, mode: bool = True) -> "MapEncoder":
        return super().train(mode and not self.frozen)

    def encode_packed(self, packed: np.ndarray) -> Tensor:
        """Latents [N, latent] of bit-packed patches [N, C, P, P/8], without gradient, in chunks of PATCH_CHUNK."""
        n = packed.shape[0]
        # The parameters' dtype: float32, or float64 for parity's exact yardstick (0/1 pixels widen exactly).
        dtype = next(self.parameters()).dtype
        out = torch.zeros(n, self.latent_dim, dtype=dtype)
        with torch.no_grad():
            for s in range(0, n, PATCH_CHUNK):
                x = torch.from_numpy(unpack_patches(packed[s:s + PATCH_CHUNK])).to(dtype)
                out[s:s + PATCH_CHUNK] = self(x)
        return out


class Head(nn.Module):
    def __init__(self, d_in: int, hidden: int, future_steps: int):
        super().__init__()
        self.traj = mlp(d_in, hidden, future_steps * 2)
        self.score = mlp(d_in, hidden, 1)


class TrajGraphModel(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        h = cfg.hidden
        self.node_embed = nn.ModuleDict({t: mlp(NODE_FEATURE_DIM, h, h) for t in NODE_TYPES})
        self.edge_embed = nn.ModuleDict({r.key: mlp(r.edge_dim, h, h) for r in cfg.all_relations()})
        self.time_enc = nn.ModuleDict({t: nn.Linear(h, h) for t in AGENT_TYPES})
        self.register_buffer("time_table", time_table(cfg.time_table_len, h))
        self.agent_stage = nn.ModuleList([HeteroLayer(cfg, cfg.stage_relations("agent")) for _ in range(cfg.layers_agent)])
        self.map_stage = nn.ModuleList([HeteroLayer(cfg, cfg.stage_relations("map")) for _ in range(cfg.layers_map)])
        self.fusion_stage = nn.ModuleList([HeteroLayer(cfg, cfg.stage_relations("fusion")) for _ in range(cfg.layers_fusion)])
        self.merge_stage = nn.ModuleList([HeteroLayer(cfg, cfg.stage_relations("merge")) for _ in range(cfg.layers_merge)])
        if cfg.map_ae:
            self.map_encoder = MapEncoder(cfg)
            self.map_ctx = nn.ModuleDict({t: mlp(h + cfg.latent_dim, h, h) for t in AGENT_TYPES})
            self.map_dropout = nn.Dropout(cfg.ma_dropout)
        if cfg.anchors:
            self.anchor_convs = nn.ModuleList([make_gatv2(cfg) for _ in range(cfg.num_modes)])
        d_rb = 2 * h if cfg.anchors else h
        self.heads = nn.ModuleDict({
            "rb": nn.ModuleList([Head(d_rb, h, cfg.future_steps) for _ in range(cfg.num_modes)]),
            "nrb": nn.ModuleList([Head(h, h, cfg.future_steps) for _ in range(cfg.num_modes)]),
        })

    # ------------------------------------------------------------------------------------------------------
    def encode_patches(self, packed: np.ndarray) -> Tensor:
        """Map-AE latent for bit-packed patches [N, C, P, P/8]; the encoder is frozen (no gradient)."""
        return self.map_encoder.encode_packed(packed)

    def forward(self, g: Graph, intermediates: Optional[Dict[str, Tensor]] = None,
                marks: Optional[list] = None) -> Dict[str, Tensor]:
        """Outputs for graph `g`. `intermediates` collects per-stage tensors; `marks` collects (stage, time) pairs
        at the same stage boundaries the engine reports (for `bench`).

        MA: where `g` carries `<t>.zmap` [N_t, latent] float32 (map-AE latents computed beforehand, e.g. the
        trainer's cache from map_ae.cache_zmap), those are used and the encoder is skipped; otherwise the latents
        are encoded from `<t>.patch`. Dropout applies to either after the lookup."""
        import time
        cfg = self.cfg
        rec = intermediates if intermediates is not None else None

        def keep(name, t):
            if rec is not None:
                rec[name] = t.detach().clone()

        def mark(name):
            if marks is not None:
                marks.append((name, time.perf_counter()))

        mark("start")
        ei, ea = {}, {}
        for r in cfg.all_relations():
            ei[r.triple] = torch.from_numpy(np.asarray(g[edge_index_name(r.key)]))
            ea[r.triple] = self.edge_embed[r.key](torch.from_numpy(np.asarray(g[edge_attr_name(r.key)])))
            keep(f"edge_embed.{r.key}", ea[r.triple])
        mark("graph")

        x = {t: torch.from_numpy(np.asarray(g[f"{t}.x"])) for t in NODE_TYPES}
        h = {t: self.node_embed[t](x[t]) for t in NODE_TYPES}
        for t in AGENT_TYPES:
            tau = torch.from_numpy(np.asarray(g[f"{t}.tau"]))
            h[t] = h[t] + self.time_enc[t](self.time_table.index_select(0, tau))
        for t in NODE_TYPES:
            keep(f"embed.{t}", h[t])
        mark("embedding")

        for stage, layers in (("agent", self.agent_stage), ("map", self.map_stage), ("fusion", self.fusion_stage)):
            for li, layer in enumerate(layers):
                h = layer(h, ei, ea)
                for t in layer.dst_types:
                    keep(f"{stage}.{li}.{t}", h[t])
            mark(stage)
        h_map = h["m"]

        if cfg.map_ae:
            for t in AGENT_TYPES:
                zk = ZMAP_KEY.format(t)
                z = torch.from_numpy(np.asarray(g[zk])) if zk in g else self.encode_patches(np.asarray(g[f"{t}.patch"]))
                keep(f"zmap.{t}", z)
                h[t] = self.map_ctx[t](torch.cat([h[t], self.map_dropout(z)], dim=-1))
                keep(f"ctx.{t}", h[t])
            mark("map_encoder")

        for li, layer in enumerate(self.merge_stage):
            h = layer(h, ei, ea)
            for t in layer.dst_types:
                keep(f"merge.{li}.{t}", h[t])
        mark("merge")

        out = {}
        for t in AGENT_TYPES:
            cur = torch.from_numpy(np.asarray(g[f"{t}.cur"]))
            z_agent = h[t].index_select(0, cur)
            keep(f"z_agent.{t}", z_agent)
            n_agents = z_agent.shape[0]
            if t == "rb" and cfg.anchors:
                mask = torch.from_numpy(np.asarray(g["rb.anchor_mask"]).astype(np.float32))
                z_anchor = []
                for k, conv in enumerate(self.anchor_convs):
                    key = ("m", f"anchor{k}", "rb")
                    za = conv((h_map, h["rb"]), ei[key], ea[key]).index_select(0, cur)
                    z_anchor.append(za * mask[:, k:k + 1])
                z_anchor = torch.stack(z_anchor, dim=1) if z_anchor else torch.zeros(n_agents, 0, cfg.hidden)
                keep("z_anchor.rb", z_anchor)
                mark("anchors")
                inputs = [torch.cat([z_agent, z_anchor[:, k]], dim=-1) for k in range(cfg.num_modes)]
            else:
                inputs = [z_agent] * cfg.num_modes
            pos = x[t].index_select(0, cur)[:, :2]
            trajs, scores = [], []
            for k, head in enumerate(self.heads[t]):
                off = head.traj(inputs[k]).view(n_agents, cfg.future_steps, 2)
                trajs.append(pos[:, None, :] + off)
                scores.append(head.score(inputs[k])[:, 0])
            traj = torch.stack(trajs, dim=1)
            score = torch.stack(scores, dim=1)
            out[f"traj_{t}"] = traj
            out[f"score_{t}"] = score
            out[f"prob_{t}"] = torch.softmax(score, dim=1)
        mark("decoder")
        return out


# ----------------------------------------------------------------------------------------------------------
def init_model(cfg: ModelConfig, seed: int) -> TrajGraphModel:
    """Deterministic initialisation: torch's default init under `seed`, then every parameter that PyTorch would
    leave at a constant (biases, LayerNorm/BatchNorm affine terms, BatchNorm running statistics) is randomised, so
    that parity tests exercise all of them and the BatchNorm folding."""
    torch.manual_seed(seed)
    model = TrajGraphModel(cfg)
    gen = torch.Generator().manual_seed(seed + 0x5EED)
    with torch.no_grad():
        for name, mod in model.named_modules():
            if isinstance(mod, (nn.LayerNorm, nn.BatchNorm2d)):
                mod.weight.copy_(torch.rand(mod.weight.shape, generator=gen) + 0.5)
                mod.bias.copy_(torch.randn(mod.bias.shape, generator=gen) * 0.1)
            if isinstance(mod, nn.BatchNorm2d):
                mod.running_mean.copy_(torch.randn(mod.running_mean.shape, generator=gen) * 0.1)
                mod.running_var.copy_(torch.rand(mod.running_var.shape, generator=gen) + 0.5)
                mod.num_batches_tracked.fill_(100)
            if isinstance(mod, GATv2Conv):
                mod.bias.copy_(torch.randn(mod.bias.shape, generator=gen) * 0.1)
                mod.lin_l.bias.copy_(torch.randn(mod.lin_l.bias.shape, generator=gen) * 0.1)
                mod.lin_r.bias.copy_(torch.randn(mod.lin_r.bias.shape, generator=gen) * 0.1)
                mod.att.copy_(torch.randn(mod.att.shape, generator=gen) * 0.5)
    model.eval()
    return model
