"""Random but valid graphs for parity tests and benchmarks.

A graph looks like a plausible scene: lanes made of chained segments with branching successors and left/right
neighbours, agents mostly driving along lanes (some off-lane), 1..history_steps history nodes per agent, agent-map
edges from the geometric rules of the config, SSG or fully connected social edges, anchors along lane chains, random
blocky map patches and a ground-truth future. The generator also plants the corner cases the engine must handle:
empty relations, isolated nodes, agents without anchors or future, and a hub node with many incoming edges.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import numpy as np

from .config import AGENT_TYPES, ModelConfig
from .graphio import Graph, edge_attr_name, edge_index_name, pack_patches


def geom_attr(pos_src: np.ndarray, pos_dst: np.ndarray) -> np.ndarray:
    """Default edge feature [|d|, dx, dy] with d = p_src - p_dst (docs/model.md section 3)."""
    d = (pos_src - pos_dst).astype(np.float64)
    return np.concatenate([np.linalg.norm(d, axis=1, keepdims=True), d], axis=1).astype(np.float32)


class _Lanes:
    def __init__(self, rng: np.random.Generator, n_segments: int, seg_len: float, half_extent: float):
        self.mid = np.zeros((n_segments, 2))
        self.dir = np.zeros((n_segments, 2))
        self.lane_of = np.zeros(n_segments, dtype=np.int64)
        self.lanes: List[np.ndarray] = []
        s = 0
        lane = 0
        while s < n_segments:
            n = int(min(n_segments - s, rng.integers(3, 40)))
            start = rng.uniform(-half_extent, half_extent, size=2)
            heading = rng.uniform(-np.pi, np.pi)
            curvature = rng.normal(0.0, 0.03)
            p = start.copy()
            idx = np.arange(s, s + n)
            for i in idx:
                d = np.array([np.cos(heading), np.sin(heading)])
                self.mid[i] = p + 0.5 * seg_len * d
                self.dir[i] = d
                p = p + seg_len * d
                heading += curvature * seg_len
            self.lane_of[idx] = lane
            self.lanes.append(idx)
            s += n
            lane += 1
        n_lanes = len(self.lanes)
        # Successor lanes: each lane continues into 0..2 other lanes (branches fan out).
        self.lane_succ = [list(rng.choice(n_lanes, size=int(rng.integers(0, 3)), replace=False)) if n_lanes > 1 else []
                          for _ in range(n_lanes)]
        self.seg_succ: List[List[int]] = [[] for _ in range(n_segments)]
        for li, idx in enumerate(self.lanes):
            for a, b in zip(idx[:-1], idx[1:]):
                self.seg_succ[a].append(int(b))
            for lj in self.lane_succ[li]:
                if lj != li:
                    self.seg_succ[idx[-1]].append(int(self.lanes[lj][0]))
        # Neighbour lanes.
        self.left: List[Tuple[int, int]] = []
        self.right: List[Tuple[int, int]] = []
        if n_lanes > 1:
            for li in range(n_lanes):
                if rng.random() < 0.3:
                    lj = int(rng.integers(0, n_lanes))
                    if lj != li:
                        (self.left if rng.random() < 0.5 else self.right).append((li, lj))


def _nearest_on_lane(mid: np.ndarray, segs: np.ndarray, p: np.ndarray) -> int:
    d = np.linalg.norm(mid[segs] - p, axis=1)
    return int(segs[int(np.argmin(d))])


def random_graph(cfg: ModelConfig, seed: int, agents: Optional[int] = None, segments: Optional[int] = None,
                 allow_empty: bool = True) -> Graph:
    """A random valid graph; `allow_empty=False` keeps every relation that has candidate edges non-empty."""
    rng = np.random.default_rng(seed)
    gcfg = cfg.graph
    half = 0.5 * gcfg["crop_m"]
    seg_len = gcfg["segment_max_m"]
    dt = cfg.step_s
    n_agents = int(agents) if agents is not None else int(rng.integers(0, 17))
    n_seg = int(segments) if segments is not None else int(rng.integers(0, 200))
    hub_case = rng.random() < 0.3

    lanes = _Lanes(rng, n_seg, seg_len, half * 0.8)
    # Agent type split: sometimes all of one type.
    r = rng.random()
    frac_rb = 1.0 if r < 0.1 else (0.0 if r < 0.2 else rng.uniform(0.3, 0.8))
    is_rb = rng.random(n_agents) < frac_rb

    g: Graph = {}
    node_pos: Dict[str, np.ndarray] = {}
    node_head: Dict[str, np.ndarray] = {}
    node_tau: Dict[str, np.ndarray] = {}
    node_agent: Dict[str, np.ndarray] = {}
    agent_seg: Dict[str, List[int]] = {}
    hub = None
    if hub_case and n_seg > 0:
        hub = int(rng.integers(0, n_seg))
    for t in AGENT_TYPES:
        want = is_rb if t == "rb" else ~is_rb
        na = int(want.sum())
        xs, taus, ags, curs, heads, segs = [], [], [], [], [], []
        node = 0
        for a in range(na):
            steps = int(rng.integers(1, cfg.history_steps + 1))
            speed = rng.uniform(0.0, 15.0 if t == "rb" else 2.5)
            on_lane = n_seg > 0 and rng.random() < 0.75
            if on_lane:
                s = hub if hub is not None and rng.random() < 0.5 else int(rng.integers(0, n_seg))
                p0 = lanes.mid[s] + rng.normal(0, 0.5, size=2)
                heading = np.arctan2(lanes.dir[s, 1], lanes.dir[s, 0]) + rng.normal(0, 0.2)
            else:
                s = -1
                p0 = rng.uniform(-half, half, size=2)
                heading = rng.uniform(-np.pi, np.pi)
            v = speed * np.array([np.cos(heading), np.sin(heading)])
            # Positions at tau = steps-1 .. 0 (oldest first).
            pos = np.array([p0 - v * dt * tau + rng.normal(0, 0.05, size=2) for tau in range(steps - 1, -1, -1)])
            vel = np.zeros_like(pos)
            if steps > 1:
                vel[1:] = (pos[1:] - pos[:-1]) / dt
                vel[0] = vel[1]
            else:
                vel[0] = v
            for i, tau in enumerate(range(steps - 1, -1, -1)):
                xs.append([pos[i, 0], pos[i, 1], vel[i, 0], vel[i, 1]])
                taus.append(tau)
                ags.append(a)
                heads.append(heading)
            curs.append(node + steps - 1)
            segs.append(s)
            node += steps
        g[f"{t}.x"] = np.asarray(xs, dtype=np.float32).reshape(-1, 4)
        g[f"{t}.tau"] = np.asarray(taus, dtype=np.int64)
        g[f"{t}.agent"] = np.asarray(ags, dtype=np.int64)
        g[f"{t}.cur"] = np.asarray(curs, dtype=np.int64)
        g[f"{t}.track_id"] = rng.permutation(100000)[:na].astype(np.int64) if na else np.zeros(0, np.int64)
        node_pos[t] = g[f"{t}.x"][:, :2].astype(np.float64)
        node_head[t] = np.asarray(heads, dtype=np.float64)
        node_tau[t] = g[f"{t}.tau"]
        node_agent[t] = g[f"{t}.agent"]
        agent_seg[t] = segs
    g["m.x"] = np.concatenate([lanes.mid, lanes.dir], axis=1).astype(np.float32).reshape(-1, 4)
    node_pos["m"] = g["m.x"][:, :2].astype(np.float64)

    edges: Dict[str, Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]] = {}

    # Temporal edges: (a, tau) -> (a, tau - 1) and the reverse.
    for t in AGENT_TYPES:
        ag, tau = node_agent[t], node_tau[t]
        n = len(ag)
        src = [i for i in range(n - 1) if ag[i] == ag[i + 1]]
        edges[f"{t}__suc__{t}"] = (np.asarray(src, np.int64), np.asarray(src, np.int64) + 1, None)
        edges[f"{t}__pre__{t}"] = (np.asarray(src, np.int64) + 1, np.asarray(src, np.int64), None)

    # Social edges between agent nodes of the same tau.
    for s_t in AGENT_TYPES:
        for d_t in AGENT_TYPES:
            key = f"{s_t}__{cfg.social_name}__{d_t}"
            same = node_tau[s_t][:, None] == node_tau[d_t][None, :]
            if s_t == d_t:
                same &= node_agent[s_t][:, None] != node_agent[d_t][None, :]
            src, dst = (a.astype(np.int64) for a in np.nonzero(same))
            if cfg.social == "ssg":
                # Keep a random subset of pairs as forward relations, then add their reverse edges.
                keep = rng.random(len(src)) < 0.3
                src, dst = src[keep], dst[keep]
                rel = rng.integers(0, 3, size=len(src))
                dist = rng.uniform(-40.0, 40.0, size=len(src))
                fwd = np.zeros((len(src), 5), np.float32)
                fwd[np.arange(len(src)), rel] = 1.0
                fwd[:, 3] = dist
                edges[key] = (src, dst, fwd)
            else:
                edges[key] = (src, dst, None)
    if cfg.social == "ssg":
        # Reverse edges: each forward edge (s_t i -> d_t j) yields (d_t j -> s_t i) with distance negated, flag 1.
        fwd_edges = {k: v for k, v in edges.items() if f"__{cfg.social_name}__" in k}
        for s_t in AGENT_TYPES:
            for d_t in AGENT_TYPES:
                src, dst, attr = fwd_edges[f"{s_t}__{cfg.social_name}__{d_t}"]
                rev = attr.copy()
                rev[:, 3] = -rev[:, 3]
                rev[:, 4] = 1.0
                k2 = f"{d_t}__{cfg.social_name}__{s_t}"
                s2, d2, a2 = edges[k2]
                edges[k2] = (np.concatenate([s2, dst]), np.concatenate([d2, src]), np.concatenate([a2, rev]))

    # Map edges: i-th successors along the segment successor graph (fan-out), their reverses, left/right.
    frontier = [[s] for s in range(n_seg)]
    for i in range(1, cfg.map_dilations + 1):
        src, dst = [], []
        nxt = []
        for s in range(n_seg):
            reach = sorted({b for a in frontier[s] for b in lanes.seg_succ[a]})
            nxt.append(reach)
            for b in reach:
                src.append(s)
                dst.append(b)
        frontier = nxt
        edges[f"m__suc{i}__m"] = (np.asarray(src, np.int64), np.asarray(dst, np.int64), None)
        edges[f"m__pre{i}__m"] = (np.asarray(dst, np.int64), np.asarray(src, np.int64), None)
    for side, pairs in (("left", lanes.left), ("right", lanes.right)):
        src, dst = [], []
        for li, lj in pairs:
            for s in lanes.lanes[li]:
                src.append(int(s))
                dst.append(_nearest_on_lane(lanes.mid, lanes.lanes[lj], lanes.mid[s]))
        edges[f"m__{side}__m"] = (np.asarray(src, np.int64), np.asarray(dst, np.int64), None)

    # Agent-map edges from the config's geometric rules.
    do = gcfg["drives_on"]
    gti = gcfg["gives_traffic_info"]
    for t in AGENT_TYPES:
        p = node_pos[t]
        src_do, dst_do, src_ti, dst_ti = [], [], [], []
        if n_seg and len(p):
            d = np.linalg.norm(p[:, None, :] - node_pos["m"][None, :, :], axis=2)
            for i in range(len(p)):
                order = np.lexsort((np.arange(n_seg), d[i]))
                near = [s for s in order[:max(do["max_edges"] * 4, 16)] if d[i, s] <= do["radius_m"]]
                if t == "rb":
                    hd = np.array([np.cos(node_head[t][i]), np.sin(node_head[t][i])])
                    cos_lim = np.cos(np.deg2rad(do["max_heading_diff_deg"]))
                    near = [s for s in near if float(lanes.dir[s] @ hd) >= cos_lim]
                for s in near[:do["max_edges"]]:
                    src_do.append(i)
                    dst_do.append(int(s))
                for s in [s for s in order[:gti["max_edges"]] if d[i, s] <= gti["radius_m"]]:
                    src_ti.append(int(s))
                    dst_ti.append(i)
        edges[f"{t}__drives_on__m"] = (np.asarray(src_do, np.int64), np.asarray(dst_do, np.int64), None)
        edges[f"m__traffic_info__{t}"] = (np.asarray(src_ti, np.int64), np.asarray(dst_ti, np.int64), None)

    # Merge edges: every node of an agent -> its tau = 0 node, including the self edge.
    for t in AGENT_TYPES:
        cur = g[f"{t}.cur"]
        src = np.arange(len(node_agent[t]), dtype=np.int64)
        dst = cur[node_agent[t]] if len(src) else np.zeros(0, np.int64)
        edges[f"{t}__merge__{t}"] = (src, dst.astype(np.int64), None)

    # Anchors: for most rb agents on a lane, K paths along successor chains from their segment.
    if cfg.anchors:
        k_modes = cfg.num_modes
        na = len(g["rb.cur"])
        mask = np.zeros((na, k_modes), np.uint8)
        polys: List[np.ndarray] = []
        anchor_edges = [([], []) for _ in range(k_modes)]
        for a in range(na):
            s0 = agent_seg["rb"][a]
            has = s0 >= 0 and rng.random() < 0.8
            for k in range(k_modes):
                if not has:
                    polys.append(np.zeros((0, 2), np.float32))
                    continue
                mask[a, k] = 1
                path = [s0]
                length = int(rng.integers(0, 60))
                while len(path) < length and lanes.seg_succ[path[-1]]:
                    succ = lanes.seg_succ[path[-1]]
                    path.append(int(succ[int(rng.integers(0, len(succ)))]))
                if rng.random() < 0.1 and allow_empty:
                    path = []  # an anchor whose segments all lie outside the crop: no edges, but valid
                for s in path:
                    anchor_edges[k][0].append(s)
                    anchor_edges[k][1].append(int(g["rb.cur"][a]))
                pts = lanes.mid[path] if path else lanes.mid[[s0]]
                polys.append(pts.astype(np.float32))
        for k in range(k_modes):
            edges[f"m__anchor{k}__rb"] = (np.asarray(anchor_edges[k][0], np.int64),
                                         np.asarray(anchor_edges[k][1], np.int64), None)
        g["rb.anchor_mask"] = mask
        lens = np.array([len(p) for p in polys], dtype=np.int64)
        g["rb.anchor_ptr"] = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        g["rb.anchor_xy"] = (np.concatenate(polys) if polys else np.zeros((0, 2))).astype(np.float32).reshape(-1, 2)

    # Some relations are left empty on purpose: HeteroConv still runs them (bias / root term only).
    for key in list(edges):
        if rng.random() < 0.1 and allow_empty:
            src, dst, attr = edges[key]
            edges[key] = (src[:0], dst[:0], None if attr is None else attr[:0])

    src_type_of = {r.key: (r.src, r.dst, r.edge_dim) for r in cfg.all_relations()}
    for key, (s_t, d_t, dim) in src_type_of.items():
        src, dst, attr = edges[key]
        if attr is None:
            attr = geom_attr(node_pos[s_t][src], node_pos[d_t][dst]) if len(src) else np.zeros((0, dim), np.float32)
        # Edges are stored in a shuffled order: the format does not promise any order.
        perm = rng.permutation(len(src))
        g[edge_index_name(key)] = np.stack([src[perm], dst[perm]]).astype(np.int64).reshape(2, -1)
        g[edge_attr_name(key)] = attr[perm].astype(np.float32).reshape(-1, dim)

    if cfg.map_ae:
        p = cfg.ma_patch_px
        c = cfg.ma_channels
        block = 8 if p >= 64 else 4
        for t in AGENT_TYPES:
            n = len(node_tau[t])
            coarse = rng.random((n, c, p // block, p // block)) < rng.uniform(0.2, 0.6)
            bits = np.repeat(np.repeat(coarse, block, axis=2), block, axis=3)
            g[f"{t}.patch"] = pack_patches(bits).reshape(n, c, p, p // 8)

    # Ground truth: the future continues each agent's motion with noise; some futures are truncated or absent.
    f = cfg.future_steps
    for t in AGENT_TYPES:
        cur = g[f"{t}.cur"]
        na = len(cur)
        gt = np.zeros((na, f, 2), np.float32)
        gm = np.zeros((na, f), np.uint8)
        for a in range(na):
            x0 = g[f"{t}.x"][cur[a]].astype(np.float64)
            turn = rng.normal(0, 0.1)
            v = x0[2:].copy()
            p = x0[:2].copy()
            for s in range(f):
                c_, s_ = np.cos(turn * dt), np.sin(turn * dt)
                v = np.array([c_ * v[0] - s_ * v[1], s_ * v[0] + c_ * v[1]])
                p = p + v * dt + rng.normal(0, 0.1, size=2)
                gt[a, s] = p
            r = rng.random()
            n_valid = 0 if r < 0.05 else (int(rng.integers(1, f)) if r < 0.2 else f)
            gm[a, :n_valid] = 1
            gt[a, n_valid:] = 0.0
        g[f"{t}.gt_xy"] = gt
        g[f"{t}.gt_mask"] = gm
    g["scene.origin"] = rng.uniform(-1e4, 1e4, size=2).astype(np.float64)
    return g
