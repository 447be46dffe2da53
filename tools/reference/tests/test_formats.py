import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import CONFIG_DIR, ROOT, config
from trajgraph_ref.graphio import (GraphError, edge_index_name, load_graph, pack_patches, save_graph,
                                   unpack_patches, validate_graph)
from trajgraph_ref.random_graph import random_graph


def test_graph_round_trip(tmp_path):
    cfg = config("golden_full")
    g = random_graph(cfg, 9)
    path = str(tmp_path / "g.safetensors")
    save_graph(path, g)
    back = load_graph(path, cfg)
    assert set(back) == set(g)
    for k in g:
        np.testing.assert_array_equal(back[k], g[k])


def test_patch_bits_round_trip():
    rng = np.random.default_rng(0)
    bits = rng.random((3, 2, 16, 16)) < 0.5
    packed = pack_patches(bits)
    assert packed.shape == (3, 2, 16, 2)
    # Most significant bit first: pixel (0, 0) is bit 7 of byte 0.
    assert (packed[0, 0, 0, 0] >> 7) == bits[0, 0, 0, 0]
    np.testing.assert_array_equal(unpack_patches(packed), np.where(bits, 1.0, -1.0))


def bad(g, key, fn):
    g = dict(g)
    g[key] = fn(g[key].copy())
    return g


@pytest.mark.parametrize("key, fn, msg", [
    ("rb.tau", lambda a: a + 1, "rb.tau"),
    ("rb.cur", lambda a: a[:-1], "rb.track_id: shape"),
    ("rb.x", lambda a: a.astype(np.float64), "dtype float64"),
    ("m.x", lambda a: np.where(np.arange(a.size).reshape(a.shape) == 0, np.nan, a).astype(np.float32), "non-finite"),
    (edge_index_name("m__suc1__m"), lambda a: a + 10**6, "outside"),
    ("rb.anchor_ptr", lambda a: a[::-1].copy(), "rb.anchor_ptr"),
])
def test_validation_names_the_tensor(key, fn, msg):
    cfg = config("golden_full")
    g = random_graph(cfg, 1, agents=10, segments=80, allow_empty=False)
    assert len(g["rb.cur"]) and len(g["nrb.cur"])
    with pytest.raises(GraphError) as e:
        validate_graph(bad(g, key, fn), cfg)
    assert msg in str(e.value)


def test_missing_and_unknown_tensors():
    cfg = config("golden_full")
    g = random_graph(cfg, 5)
    g2 = dict(g)
    del g2["rb.patch"]
    with pytest.raises(GraphError, match="rb.patch: missing"):
        validate_graph(g2, cfg)
    g3 = dict(g)
    g3["rb.extra"] = np.zeros(1, np.float32)
    with pytest.raises(GraphError, match="unknown tensor"):
        validate_graph(g3, cfg)
    # A graph built for the SSG variant does not fit the HG baseline.
    with pytest.raises(GraphError, match="social"):
        validate_graph(g, config("golden_hg"))


def run_cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "trajgraph_ref", *args], env=env, capture_output=True, text=True)


def test_cli_init_is_byte_reproducible_and_loads(tmp_path):
    cfgp = os.path.join(CONFIG_DIR, "golden_mixed.json")
    a, b = str(tmp_path / "a" / "m.pt"), str(tmp_path / "b" / "m.pt")
    os.makedirs(os.path.dirname(a))
    os.makedirs(os.path.dirname(b))
    for p in (a, b):
        r = run_cli("init", "--config", cfgp, "--seed", "4", "-o", p, "--safetensors", p[:-3] + ".safetensors")
        assert r.returncode == 0, r.stderr
    assert open(a, "rb").read() == open(b, "rb").read()
    assert open(a[:-3] + ".safetensors", "rb").read() == open(b[:-3] + ".safetensors", "rb").read()
    sd = torch.load(a, weights_only=True)
    from safetensors.torch import load_file
    st = load_file(a[:-3] + ".safetensors")
    assert set(sd) == set(st)
    for k in sd:
        assert torch.equal(sd[k], st[k])


def test_cli_forward_pt_and_safetensors_agree(tmp_path):
    cfgp = os.path.join(CONFIG_DIR, "golden_full.json")
    pt, st, gp = str(tmp_path / "m.pt"), str(tmp_path / "m.safetensors"), str(tmp_path / "g.safetensors")
    assert run_cli("init", "--config", cfgp, "--seed", "1", "-o", pt, "--safetensors", st).returncode == 0
    assert run_cli("random-graph", "--config", cfgp, "--seed", "2", "--agents", "5", "--segments", "30", "-o", gp).returncode == 0
    outs = []
    for ck in (pt, st):
        o = str(tmp_path / (os.path.basename(ck) + ".out.safetensors"))
        r = run_cli("forward", "--config", cfgp, "--checkpoint", ck, "--graph", gp, "-o", o, "--intermediates")
        assert r.returncode == 0, r.stderr
        from safetensors.numpy import load_file
        outs.append(load_file(o))
    assert set(outs[0]) == set(outs[1])
    assert "stage.embed.rb" in outs[0] and "traj_rb" in outs[0]
    for k in outs[0]:
        np.testing.assert_array_equal(outs[0][k], outs[1][k])


def test_cli_reports_bad_graph(tmp_path):
    cfgp = os.path.join(CONFIG_DIR, "golden_full.json")
    gp = str(tmp_path / "g.safetensors")
    save_graph(gp, {"rb.x": np.zeros((1, 4), np.float32)})
    r = run_cli("forward", "--config", cfgp, "--checkpoint", "unused.pt", "--graph", gp, "-o", str(tmp_path / "o"))
    assert r.returncode != 0
