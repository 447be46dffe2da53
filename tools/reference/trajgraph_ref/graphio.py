"""The graph interchange file (safetensors), as documented in docs/graph-format.md.

A `Graph` is a plain dict of numpy arrays keyed by the file's tensor names. `validate_graph` checks every invariant the
format promises (shapes, dtypes, node order, index ranges, anchor and patch layout) against a model configuration and
raises GraphError naming the tensor and the element at fault.
"""

from __future__ import annotations

import os
import tempfile
from typing import Dict

import numpy as np
from safetensors.numpy import load_file

from .config import AGENT_TYPES, NODE_FEATURE_DIM, ModelConfig

FORMAT = "trajgraph.graph"
VERSION = "1"

Graph = Dict[str, np.ndarray]


class GraphError(ValueError):
    """A graph file that violates the interchange format; the message names the tensor."""


def edge_index_name(key: str) -> str:
    return f"edge.{key}.index"


def edge_attr_name(key: str) -> str:
    return f"edge.{key}.attr"


def pack_patches(bits: np.ndarray) -> np.ndarray:
    """[N, C, P, P] bool -> [N, C, P, P/8] uint8, most significant bit = leftmost pixel."""
    return np.packbits(bits.astype(bool), axis=-1, bitorder="big")


def unpack_patches(packed: np.ndarray) -> np.ndarray:
    """[N, C, P, P/8] uint8 -> [N, C, P, P] float32 in {-1, +1}."""
    bits = np.unpackbits(packed, axis=-1, bitorder="big")
    return bits.astype(np.float32) * 2.0 - 1.0


_DTYPES = {np.dtype(np.float32): "F32", np.dtype(np.float64): "F64", np.dtype(np.int64): "I64",
           np.dtype(np.uint8): "U8", np.dtype(np.float16): "F16", np.dtype(np.int32): "I32"}


def safetensors_bytes(arrays: Dict[str, np.ndarray], metadata: Dict[str, str]) -> bytes:
    """A safetensors file with a canonical layout: tensors in name order, header keys sorted, header padded with
    spaces to a multiple of 8 bytes. (The safetensors library orders metadata keys by a hash map, so its files are
    not byte-reproducible; these are, and the library reads them.)"""
    import json
    header = {"__metadata__": dict(sorted(metadata.items()))}
    blobs = []
    off = 0
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        if a.dtype not in _DTYPES:
            raise GraphError(f"{name}: dtype {a.dtype} has no safetensors code here")
        b = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        header[name] = {"dtype": _DTYPES[a.dtype], "shape": list(a.shape), "data_offsets": [off, off + len(b)]}
        blobs.append(b)
        off += len(b)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    return len(h).to_bytes(8, "little") + h + b"".join(blobs)


def save_graph(path: str, g: Graph, metadata: Dict[str, str] | None = None) -> None:
    meta = {"format": FORMAT, "version": VERSION}
    if metadata:
        meta.update(metadata)
    data = safetensors_bytes(g, meta)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".safetensors", dir=d)
    os.close(fd)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_graph(path: str, cfg: ModelConfig) -> Graph:
    from safetensors import safe_open
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata() or {}
    if meta.get("format") != FORMAT:
        raise GraphError(f"{path}: metadata format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        raise GraphError(f"{path}: graph format version {meta.get('version')!r}, this reader knows {VERSION!r}")
    g = load_file(path)
    validate_graph(g, cfg)
    return g


def _need(g: Graph, name: str, dtype, shape) -> np.ndarray:
    if name not in g:
        raise GraphError(f"{name}: missing")
    a = g[name]
    if a.dtype != np.dtype(dtype):
        raise GraphError(f"{name}: dtype {a.dtype}, expected {np.dtype(dtype)}")
    if len(a.shape) != len(shape) or any(s is not None and s != t for s, t in zip(shape, a.shape)):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise GraphError(f"{name}: shape {list(a.shape)}, expected {want}")
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise GraphError(f"{name}: non-finite value at {tuple(int(i) for i in bad)}")
    return a


def num_nodes(g: Graph, t: str) -> int:
    return int(g[f"{t}.x"].shape[0])


def num_agents(g: Graph, t: str) -> int:
    return int(g[f"{t}.cur"].shape[0])


def validate_graph(g: Graph, cfg: ModelConfig) -> None:
    known = set()

    def need(name, dtype, shape):
        known.add(name)
        return _need(g, name, dtype, shape)

    sizes = {}
    for t in AGENT_TYPES:
        x = need(f"{t}.x", np.float32, (None, NODE_FEATURE_DIM))
        n = x.shape[0]
        tau = need(f"{t}.tau", np.int64, (n,))
        agent = need(f"{t}.agent", np.int64, (n,))
        cur = need(f"{t}.cur", np.int64, (None,))
        na = cur.shape[0]
        need(f"{t}.track_id", np.int64, (na,))
        # Node order: agent-major, tau descending and contiguous down to 0.
        expect_agent = 0
        i = 0
        while i < n:
            a = int(agent[i])
            if a != expect_agent:
                raise GraphError(f"{t}.agent[{i}]: agent {a}, expected {expect_agent} (nodes are agent-major, agents numbered in order)")
            steps = int(tau[i]) + 1
            if not (1 <= steps <= cfg.history_steps):
                raise GraphError(f"{t}.tau[{i}]: {int(tau[i])} is outside 0..{cfg.history_steps - 1}")
            for s in range(steps):
                j = i + s
                if j >= n or int(agent[j]) != a or int(tau[j]) != steps - 1 - s:
                    raise GraphError(f"{t}.tau[{min(j, n - 1)}]: agent {a}'s history must run tau {steps - 1}..0 without gaps")
            if int(cur[a]) != i + steps - 1:
                raise GraphError(f"{t}.cur[{a}]: {int(cur[a])}, expected node {i + steps - 1} (agent {a} at tau 0)")
            i += steps
            expect_agent += 1
        if expect_agent != na:
            raise GraphError(f"{t}.cur: {na} agents listed, nodes describe {expect_agent}")
        sizes[t] = n
    xm = need("m.x", np.float32, (None, NODE_FEATURE_DIM))
    sizes["m"] = xm.shape[0]

    for rel in cfg.all_relations():
        ei = need(edge_index_name(rel.key), np.int64, (2, None))
        e = ei.shape[1]
        need(edge_attr_name(rel.key), np.float32, (e, rel.edge_dim))
        for row, t in ((0, rel.src), (1, rel.dst)):
            if e and (ei[row].min() < 0 or ei[row].max() >= sizes[t]):
                bad = int(np.argmax((ei[row] < 0) | (ei[row] >= sizes[t])))
                raise GraphError(f"{edge_index_name(rel.key)}[{row}, {bad}]: node {int(ei[row, bad])} is outside 0..{sizes[t]} of type {rel.src if row == 0 else rel.dst}")

    if cfg.anchors:
        na = num_agents(g, "rb")
        k = cfg.num_modes
        need("rb.anchor_mask", np.uint8, (na, k))
        ptr = need("rb.anchor_ptr", np.int64, (na * k + 1,))
        xy = need("rb.anchor_xy", np.float32, (None, 2))
        if ptr[0] != 0 or np.any(np.diff(ptr) < 0) or ptr[-1] != xy.shape[0]:
            raise GraphError(f"rb.anchor_ptr: must start at 0, never decrease and end at {xy.shape[0]}")
        if np.any(g["rb.anchor_mask"] > 1):
            raise GraphError("rb.anchor_mask: values must be 0 or 1")

    if cfg.map_ae:
        p, c = cfg.ma_patch_px, cfg.ma_channels
        for t in AGENT_TYPES:
            need(f"{t}.patch", np.uint8, (sizes[t], c, p, p // 8))

    for t in AGENT_TYPES:
        has_xy, has_mask = f"{t}.gt_xy" in g, f"{t}.gt_mask" in g
        if has_xy != has_mask:
            raise GraphError(f"{t}.gt_xy and {t}.gt_mask must be given together")
        if has_xy:
            na = num_agents(g, t)
            need(f"{t}.gt_xy", np.float32, (na, cfg.future_steps, 2))
            need(f"{t}.gt_mask", np.uint8, (na, cfg.future_steps))

    if "scene.origin" in g:
        need("scene.origin", np.float64, (2,))

    extra = sorted(set(g) - known)
    if extra:
        raise GraphError(f"unknown tensor(s) {', '.join(extra)} for config {cfg.name!r}")
