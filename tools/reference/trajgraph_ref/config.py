"""Model configuration: parsing, validation and the relation schema it implies.

The JSON layout is documented field by field in docs/model-config.md. Every unknown key, missing key, wrong type or
out-of-range value is a ConfigError naming the JSON path, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any, Dict, List, Tuple

SCHEMA = "trajgraph.model-config"
SCHEMA_VERSION = 1

NODE_TYPES = ("rb", "nrb", "m")
AGENT_TYPES = ("rb", "nrb")
NODE_FEATURE_DIM = 4
GEOM_EDGE_DIM = 3
SSG_EDGE_DIM = 5

EGCN = "egcn"
GATV2 = "gatv2"


class ConfigError(ValueError):
    """A model configuration that is malformed; the message names the JSON path."""


def _expect(obj: Dict[str, Any], path: str, keys: Dict[str, type]) -> Dict[str, Any]:
    if not isinstance(obj, dict):
        raise ConfigError(f"{path}: expected an object, got {type(obj).__name__}")
    missing = [k for k in keys if k not in obj]
    extra = [k for k in obj if k not in keys]
    if missing:
        raise ConfigError(f"{path}: missing field(s) {', '.join(missing)}")
    if extra:
        raise ConfigError(f"{path}: unknown field(s) {', '.join(extra)}")
    out = {}
    for k, ty in keys.items():
        v = obj[k]
        p = f"{path}.{k}"
        if ty is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{p}: expected a number, got {v!r}")
            v = float(v)
            if v != v or v in (float("inf"), float("-inf")):
                raise ConfigError(f"{p}: must be finite")
        elif ty is int:
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{p}: expected an integer, got {v!r}")
        elif ty is bool:
            if not isinstance(v, bool):
                raise ConfigError(f"{p}: expected true or false, got {v!r}")
        elif ty is str:
            if not isinstance(v, str):
                raise ConfigError(f"{p}: expected a string, got {v!r}")
        elif ty in (dict, list):
            if not isinstance(v, ty):
                raise ConfigError(f"{p}: expected {'an object' if ty is dict else 'a list'}, got {type(v).__name__}")
        out[k] = v
    return out


def _range(path: str, v, lo, hi):
    if not (lo <= v <= hi):
        raise ConfigError(f"{path}: {v} is outside [{lo}, {hi}]")


@dataclass(frozen=True)
class ConvLayer:
    in_ch: int
    out_ch: int
    kernel: int
    stride: int
    padding: int
    in_px: int
    out_px: int


@dataclass(frozen=True)
class Relation:
    src: str
    name: str
    dst: str
    op: str
    edge_dim: int

    @property
    def key(self) -> str:
        return f"{self.src}__{self.name}__{self.dst}"

    @property
    def triple(self) -> Tuple[str, str, str]:
        return (self.src, self.name, self.dst)


@dataclass(frozen=True)
class ModelConfig:
    raw: Dict[str, Any]
    name: str
    hidden: int
    num_modes: int
    history_steps: int
    future_steps: int
    step_s: float
    social: str
    anchors: bool
    map_ae: bool
    layers_agent: int
    layers_map: int
    layers_fusion: int
    layers_merge: int
    gat_heads: int
    gat_negative_slope: float
    layer_norm_eps: float
    time_table_len: int
    map_dilations: int
    ma_channels: int
    ma_patch_px: int
    ma_patch_m: float
    ma_leaky_slope: float
    ma_bn_eps: float
    ma_dropout: float
    ma_layers: Tuple[ConvLayer, ...]
    graph: Dict[str, Any]
    loss: Dict[str, float]
    train: Dict[str, Any]

    # ---- derived quantities -------------------------------------------------------------------------------
    @property
    def gat_channels(self) -> int:
        return self.hidden // self.gat_heads

    @property
    def latent_dim(self) -> int:
        last = self.ma_layers[-1]
        return last.out_ch * last.out_px * last.out_px

    @property
    def social_name(self) -> str:
        return "ssg" if self.social == "ssg" else "social"

    @property
    def social_edge_dim(self) -> int:
        return SSG_EDGE_DIM if self.social == "ssg" else GEOM_EDGE_DIM

    # ---- relation schema ------------------------------------------------------------------------------------
    def temporal_relations(self) -> List[Relation]:
        return [Relation(t, r, t, EGCN, GEOM_EDGE_DIM) for t in AGENT_TYPES for r in ("suc", "pre")]

    def social_relations(self) -> List[Relation]:
        return [Relation(s, self.social_name, d, GATV2, self.social_edge_dim) for s in AGENT_TYPES for d in AGENT_TYPES]

    def map_relations(self) -> List[Relation]:
        rels = [Relation("m", f"suc{i}", "m", EGCN, GEOM_EDGE_DIM) for i in range(1, self.map_dilations + 1)]
        rels += [Relation("m", f"pre{i}", "m", EGCN, GEOM_EDGE_DIM) for i in range(1, self.map_dilations + 1)]
        rels += [Relation("m", "left", "m", EGCN, GEOM_EDGE_DIM), Relation("m", "right", "m", EGCN, GEOM_EDGE_DIM)]
        return rels

    def agent_map_relations(self) -> List[Relation]:
        return [
            Relation("rb", "drives_on", "m", GATV2, GEOM_EDGE_DIM),
            Relation("nrb", "drives_on", "m", GATV2, GEOM_EDGE_DIM),
            Relation("m", "traffic_info", "rb", GATV2, GEOM_EDGE_DIM),
            Relation("m", "traffic_info", "nrb", GATV2, GEOM_EDGE_DIM),
        ]

    def merge_relations(self) -> List[Relation]:
        return [Relation(t, "merge", t, GATV2, GEOM_EDGE_DIM) for t in AGENT_TYPES]

    def anchor_relations(self) -> List[Relation]:
        if not self.anchors:
            return []
        return [Relation("m", f"anchor{k}", "rb", GATV2, GEOM_EDGE_DIM) for k in range(self.num_modes)]

    def stage_relations(self, stage: str) -> List[Relation]:
        if stage == "agent":
            return self.temporal_relations() + self.social_relations()
        if stage == "map":
            return self.map_relations()
        if stage == "fusion":
            return self.stage_relations("agent") + self.map_relations() + self.agent_map_relations()
        if stage == "merge":
            return self.merge_relations()
        raise KeyError(stage)

    def all_relations(self) -> List[Relation]:
        """Every relation of the graph, in the canonical order used by files, weights and the engine."""
        return (self.temporal_relations() + self.social_relations() + self.map_relations()
                + self.agent_map_relations() + self.merge_relations() + self.anchor_relations())

    def stage_layers(self, stage: str) -> int:
        return {"agent": self.layers_agent, "map": self.layers_map, "fusion": self.layers_fusion,
                "merge": self.layers_merge}[stage]


def parse_config(obj: Dict[str, Any]) -> ModelConfig:
    top = _expect(obj, "$", {
        "schema": str, "schema_version": int, "name": str, "hidden": int, "num_modes": int,
        "history_steps": int, "future_steps": int, "step_s": float, "variant": dict, "layers": dict,
        "gat_heads": int, "gat_negative_slope": float, "layer_norm_eps": float, "time_table_len": int,
        "map_dilations": int, "map_encoder": dict, "graph": dict, "loss": dict, "train": dict,
    })
    if top["schema"] != SCHEMA:
        raise ConfigError(f"$.schema: expected {SCHEMA!r}, got {top['schema']!r}")
    if top["schema_version"] != SCHEMA_VERSION:
        raise ConfigError(f"$.schema_version: this reference reads version {SCHEMA_VERSION}, got {top['schema_version']}")
    _range("$.hidden", top["hidden"], 1, 4096)
    _range("$.num_modes", top["num_modes"], 1, 64)
    _range("$.history_steps", top["history_steps"], 1, 64)
    _range("$.future_steps", top["future_steps"], 1, 256)
    _range("$.step_s", top["step_s"], 1e-3, 10.0)
    if top["hidden"] % 2 != 0:
        raise ConfigError(f"$.hidden: {top['hidden']} must be even (the time encoding pairs sin/cos channels)")
    _range("$.gat_heads", top["gat_heads"], 1, 64)
    if top["hidden"] % top["gat_heads"] != 0:
        raise ConfigError(f"$.gat_heads: hidden {top['hidden']} is not divisible by {top['gat_heads']} heads")
    _range("$.gat_negative_slope", top["gat_negative_slope"], 0.0, 1.0)
    _range("$.layer_norm_eps", top["layer_norm_eps"], 1e-12, 1e-1)
    _range("$.time_table_len", top["time_table_len"], top["history_steps"], 100000)
    _range("$.map_dilations", top["map_dilations"], 1, 32)

    var = _expect(top["variant"], "$.variant", {"social": str, "anchors": bool, "map_ae": bool})
    if var["social"] not in ("ssg", "full"):
        raise ConfigError(f"$.variant.social: expected \"ssg\" or \"full\", got {var['social']!r}")
    lay = _expect(top["layers"], "$.layers", {"agent": int, "map": int, "fusion": int, "merge": int})
    for k, v in lay.items():
        _range(f"$.layers.{k}", v, 0, 16)

    ma = _expect(top["map_encoder"], "$.map_encoder", {
        "channels": int, "patch_px": int, "patch_m": float, "leaky_slope": float, "bn_eps": float,
        "dropout": float, "layers": list})
    _range("$.map_encoder.channels", ma["channels"], 1, 64)
    _range("$.map_encoder.patch_px", ma["patch_px"], 8, 1024)
    if ma["patch_px"] % 8 != 0:
        raise ConfigError(f"$.map_encoder.patch_px: {ma['patch_px']} is not a multiple of 8 (patches are bit-packed)")
    _range("$.map_encoder.patch_m", ma["patch_m"], 1.0, 1000.0)
    _range("$.map_encoder.leaky_slope", ma["leaky_slope"], 0.0, 1.0)
    _range("$.map_encoder.bn_eps", ma["bn_eps"], 1e-12, 1e-1)
    _range("$.map_encoder.dropout", ma["dropout"], 0.0, 0.99)
    if not (1 <= len(ma["layers"]) <= 16):
        raise ConfigError("$.map_encoder.layers: expected 1 to 16 layers")
    convs = []
    in_ch, in_px = ma["channels"], ma["patch_px"]
    for i, l in enumerate(ma["layers"]):
        p = f"$.map_encoder.layers[{i}]"
        l = _expect(l, p, {"out": int, "kernel": int, "stride": int, "padding": int})
        _range(p + ".out", l["out"], 1, 4096)
        _range(p + ".kernel", l["kernel"], 1, 16)
        _range(p + ".stride", l["stride"], 1, 16)
        _range(p + ".padding", l["padding"], 0, 16)
        span = in_px + 2 * l["padding"] - l["kernel"]
        if span < 0:
            raise ConfigError(f"{p}: kernel {l['kernel']} does not fit a {in_px} px input with padding {l['padding']}")
        out_px = span // l["stride"] + 1
        convs.append(ConvLayer(in_ch, l["out"], l["kernel"], l["stride"], l["padding"], in_px, out_px))
        in_ch, in_px = l["out"], out_px

    graph = _parse_graph(top["graph"])
    loss = _expect(top["loss"], "$.loss", {"smooth_l1_beta": float, "score_margin": float, "w_score": float,
                                          "w_yaw": float, "yaw_min_step_m": float})
    _range("$.loss.smooth_l1_beta", loss["smooth_l1_beta"], 1e-6, 100.0)
    train = _expect(top["train"], "$.train", {"epochs": int, "lr": float, "lr_gamma": float, "lr_step_epochs": int,
                                             "batch": int, "weight_decay": float})

    cfg = ModelConfig(
        raw=obj, name=top["name"], hidden=top["hidden"], num_modes=top["num_modes"],
        history_steps=top["history_steps"], future_steps=top["future_steps"], step_s=top["step_s"],
        social=var["social"], anchors=var["anchors"], map_ae=var["map_ae"],
        layers_agent=lay["agent"], layers_map=lay["map"], layers_fusion=lay["fusion"], layers_merge=lay["merge"],
        gat_heads=top["gat_heads"], gat_negative_slope=top["gat_negative_slope"],
        layer_norm_eps=top["layer_norm_eps"], time_table_len=top["time_table_len"],
        map_dilations=top["map_dilations"], ma_channels=ma["channels"], ma_patch_px=ma["patch_px"],
        ma_patch_m=ma["patch_m"], ma_leaky_slope=ma["leaky_slope"], ma_bn_eps=ma["bn_eps"],
        ma_dropout=ma["dropout"], ma_layers=tuple(convs), graph=graph, loss=loss, train=train,
    )
    if cfg.map_ae:
        last = cfg.ma_layers[-1]
        if cfg.latent_dim > 65536:
            raise ConfigError(f"$.map_encoder.layers: latent {last.out_ch}x{last.out_px}x{last.out_px} is too large")
    return cfg


def _parse_graph(obj) -> Dict[str, Any]:
    g = _expect(obj, "$.graph", {"segment_max_m": float, "crop_m": float, "heading_min_speed_mps": float,
                                 "drives_on": dict, "gives_traffic_info": dict, "ssg": dict, "anchors": dict,
                                 "classes": dict})
    _range("$.graph.segment_max_m", g["segment_max_m"], 0.05, 100.0)
    _range("$.graph.crop_m", g["crop_m"], 1.0, 10000.0)
    g["drives_on"] = _expect(g["drives_on"], "$.graph.drives_on",
                             {"radius_m": float, "max_edges": int, "max_heading_diff_deg": float})
    g["gives_traffic_info"] = _expect(g["gives_traffic_info"], "$.graph.gives_traffic_info",
                                      {"radius_m": float, "max_edges": int})
    _range("$.graph.drives_on.radius_m", g["drives_on"]["radius_m"], 0.0, 1000.0)
    _range("$.graph.drives_on.max_edges", g["drives_on"]["max_edges"], 0, 64)
    _range("$.graph.gives_traffic_info.radius_m", g["gives_traffic_info"]["radius_m"], 0.0, 1000.0)
    _range("$.graph.gives_traffic_info.max_edges", g["gives_traffic_info"]["max_edges"], 0, 1024)
    g["ssg"] = _expect(g["ssg"], "$.graph.ssg", {"match_kappa": float, "match_pos_var_m2": float,
                                                 "match_max_dist_m": float, "match_eps": float, "max_path_m": float})
    g["anchors"] = _expect(g["anchors"], "$.graph.anchors", {
        "length_m": float, "match_pos_var_m2": float, "match_yaw_std_deg": float, "match_max_dist_m": float,
        "match_closeness_min": float, "match_prob_min": float, "edge_back_m": float, "edge_fwd_m": float,
        "lane_change_gap_m": float, "blend_samples": int, "simplify_tol_m": float})
    _range("$.graph.anchors.blend_samples", g["anchors"]["blend_samples"], 2, 100000)
    cls = _expect(g["classes"], "$.graph.classes", {"rb": list, "nrb": list})
    seen = {}
    for t in AGENT_TYPES:
        for i, name in enumerate(cls[t]):
            if not isinstance(name, str) or not name:
                raise ConfigError(f"$.graph.classes.{t}[{i}]: expected a non-empty string")
            if name in seen:
                raise ConfigError(f"$.graph.classes.{t}[{i}]: class {name!r} is already listed under {seen[name]}")
            seen[name] = t
    g["classes"] = cls
    return g


def load_config(path: str) -> ModelConfig:
    with open(path, "r", encoding="utf-8") as f:
        text = f.read()
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{path}: not valid JSON: {e}") from None
    return parse_config(obj)
