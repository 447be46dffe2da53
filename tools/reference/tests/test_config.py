import copy
import subprocess
import json
import os

import pytest

from conftest import CONFIG_DIR, ENGINE, GOLDEN, config, needs_engine
from trajgraph_ref.config import ConfigError, parse_config


def raw(name="paper"):
    with open(os.path.join(CONFIG_DIR, name + ".json")) as f:
        return json.load(f)


def test_paper_config_matches_model_md():
    c = config("paper")
    assert (c.hidden, c.num_modes, c.history_steps, c.future_steps) == (128, 10, 5, 12)
    assert (c.layers_agent, c.layers_map, c.layers_fusion, c.layers_merge) == (2, 2, 2, 1)
    assert c.gat_heads == 4 and c.gat_channels == 32
    assert [(l.out_ch, l.out_px) for l in c.ma_layers] == [(32, 64), (64, 32), (128, 16), (128, 8), (128, 4), (128, 1)]
    assert c.latent_dim == 128
    macs = sum(l.out_ch * l.out_px ** 2 * l.in_ch * l.kernel ** 2 for l in c.ma_layers)
    assert 0.10e9 < macs < 0.12e9  # docs/model.md: about 0.11 G multiply-adds per patch
    rels = c.all_relations()
    assert len(rels) == 4 + 4 + 14 + 4 + 2 + 10
    assert len({r.key for r in rels}) == len(rels)
    assert len(c.stage_relations("fusion")) == 8 + 14 + 4


@pytest.mark.parametrize("name", GOLDEN)
def test_golden_configs_parse(name):
    config(name)


@pytest.mark.parametrize("mutate, where", [
    (lambda c: c.update(extra=1), "$: unknown field(s) extra"),
    (lambda c: c.pop("hidden"), "$: missing field(s) hidden"),
    (lambda c: c.update(hidden="128"), "$.hidden: expected an integer"),
    (lambda c: c.update(hidden=130), "$.gat_heads: hidden 130 is not divisible"),
    (lambda c: c["variant"].update(social="gcn"), "$.variant.social"),
    (lambda c: c["layers"].update(agent=-1), "$.layers.agent"),
    (lambda c: c["map_encoder"]["layers"][5].update(kernel=9), "$.map_encoder.layers[5]: kernel 9 does not fit"),
    (lambda c: c["map_encoder"].update(patch_px=100), "multiple of 8"),
    (lambda c: c["graph"]["classes"]["nrb"].append("vehicle.car"), "already listed under rb"),
    (lambda c: c["graph"]["drives_on"].update(radius_m=float("nan")), "$.graph.drives_on.radius_m: must be finite"),
    (lambda c: c.update(schema_version=2), "$.schema_version"),
])
def test_bad_configs_name_the_field(mutate, where):
    c = copy.deepcopy(raw())
    mutate(c)
    with pytest.raises(ConfigError) as e:
        parse_config(c)
    assert where in str(e.value)


def test_variant_switches_change_the_relation_schema():
    c = raw()
    full = parse_config(c)
    c2 = copy.deepcopy(c)
    c2["variant"] = {"social": "full", "anchors": False, "map_ae": False}
    hg = parse_config(c2)
    assert {r.name for r in full.social_relations()} == {"ssg"}
    assert {r.edge_dim for r in full.social_relations()} == {5}
    assert {r.name for r in hg.social_relations()} == {"social"}
    assert {r.edge_dim for r in hg.social_relations()} == {3}
    assert len(full.anchor_relations()) == 10 and hg.anchor_relations() == []


@needs_engine
def test_the_parser_reads_exactly_the_engines_field_list(monkeypatch):
    """The configuration's fields are described once, in the engine's core (`config::fields::FIELDS`, printed by
    `trajgraph config --fields`); this parser is written separately, so check it against that list: the same leaf
    paths with the same JSON types, the same ranges (evaluated for paper.json) and finiteness for every number."""
    import trajgraph_ref.config as cfgmod

    types, ranges = {}, {}
    expect, rng = cfgmod._expect, cfgmod._range

    def recording_expect(obj, path, keys):
        for k, ty in keys.items():
            types[f"{path}.{k}"] = ty
        return expect(obj, path, keys)

    def recording_range(path, v, lo, hi):
        ranges[path] = (lo, hi)
        return rng(path, v, lo, hi)

    monkeypatch.setattr(cfgmod, "_expect", recording_expect)
    monkeypatch.setattr(cfgmod, "_range", recording_range)
    cfgmod.parse_config(raw())
    out = subprocess.run([ENGINE, "config", os.path.join(CONFIG_DIR, "paper.json"), "--fields"],
                         capture_output=True, text=True, check=True).stdout
    engine = json.loads(out)["fields"]
    assert len(engine) > 40, out[:400]

    # Not model fields: the file's identity, the class table and the training settings, read by both sides apart;
    # the encoder's per-layer objects are the engine's `conv_layers` field (its rules are written out in validate).
    def json_only(p):
        return (p in ("$.schema", "$.schema_version", "$.name") or p.startswith(("$.train", "$.graph.classes"))
                or p.startswith("$.map_encoder.layers["))

    leaves = {p: ty for p, ty in types.items() if ty is not dict and not json_only(p)}
    json_type = {"u32": int, "f32": float, "f64": float, "bool": bool, "social": str, "conv_layers": list}
    assert {f["path"]: json_type[f["type"]] for f in engine} == leaves
    for f in engine:
        if f["min"] is None:
            assert f["path"] not in ranges, f
        else:
            assert ranges[f["path"]] == (f["min"], f["max"]), f
        # The reference refuses a non-finite value of every number (in _expect).
        assert f["finite"] == (json_type[f["type"]] in (int, float)), f
    assert {p for p in ranges if not json_only(p)} == {f["path"] for f in engine if f["min"] is not None}
