"""`parity --checkpoint`: a trained checkpoint through the reference and the engine, and the loader's checks."""

import copy
import os
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import CONFIG_DIR, ENGINE, ROOT, WEIGHTS, config, needs_engine
from trajgraph_ref.checkpoint import CheckpointError, load_checkpoint, read_state_dict, save_pt
from trajgraph_ref.model import init_model
from trajgraph_ref.parity import as_accurate_as_reference, forward_f64
from trajgraph_ref.random_graph import random_graph

DEMO_PT = os.path.join(WEIGHTS, "demo.pt")
DEMO_JSON = os.path.join(CONFIG_DIR, "demo.json")
SMALL = ["--graphs", "3", "--max-agents", "12", "--max-segments", "150"]


def run_cli(*args):
    env = dict(os.environ, PYTHONPATH=ROOT, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "trajgraph_ref", *args], env=env, capture_output=True, text=True)


def nest(src: str, dst: str, key: str) -> None:
    """Save the state dict of `src` under `key`, next to an optimizer state as a trainer would."""
    sd, _ = read_state_dict(src)
    torch.save({key: sd, "optimizer": {"state": {}, "param_groups": []}, "epoch": 3}, dst)


@needs_engine
@pytest.mark.parametrize("nested", [None, "state_dict"])
def test_parity_of_the_trained_demo_checkpoint(tmp_path, nested):
    """Nested, the engine's converter unwraps it as the reference's loader does."""
    ck = DEMO_PT
    if nested:
        ck = str(tmp_path / "nested.pt")
        nest(DEMO_PT, ck, nested)
    r = run_cli("parity", "--engine", ENGINE, "--checkpoint", ck, "--config", DEMO_JSON, *SMALL,
                "--workdir", str(tmp_path / "work"))
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"^demo \(.*\): 3 graphs .* worst scaled error (\S+) \(tolerance", r.stdout, re.M)
    assert m, r.stdout
    assert float(m.group(1)) <= 1e-4


def test_parity_checkpoint_with_the_wrong_config_names_the_first_mismatched_tensor(tmp_path):
    r = run_cli("parity", "--engine", ENGINE, "--checkpoint", DEMO_PT, "--config",
                os.path.join(CONFIG_DIR, "demo_hg.json"), *SMALL, "--workdir", str(tmp_path))
    assert r.returncode == 2, r.stdout + r.stderr
    assert re.search(r"error: .*demo\.pt does not fit configuration 'demo_hg': edge_embed\.\S+ is missing from the "
                     r"checkpoint \(and \d+ more mismatched tensors\)", r.stderr), r.stderr
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("configs", [0, 2])
def test_parity_checkpoint_needs_exactly_one_config(tmp_path, configs):
    args = ["--config", DEMO_JSON] * configs
    r = run_cli("parity", "--engine", ENGINE, "--checkpoint", DEMO_PT, *args, "--workdir", str(tmp_path))
    assert r.returncode == 2
    assert ("--checkpoint needs exactly one --config" if configs else "--config") in r.stderr


@pytest.mark.parametrize("key", ["state_dict", "model"])
def test_nested_checkpoints_load_like_flat_ones(tmp_path, key):
    cfg = config("golden_full")
    flat, nested = str(tmp_path / "flat.pt"), str(tmp_path / "nested.pt")
    save_pt(init_model(cfg, 3), flat)
    nest(flat, nested, key)
    assert read_state_dict(nested)[1] == key
    g = random_graph(cfg, 4, agents=6, segments=40)
    with torch.no_grad():
        a, b = load_checkpoint(cfg, flat)(g), load_checkpoint(cfg, nested)(g)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_a_checkpoint_of_another_shape_names_the_tensor(tmp_path):
    cfg = config("golden_full")
    sd = init_model(cfg, 3).state_dict()
    k = next(k for k, v in sd.items() if v.dim() == 2)
    sd[k] = sd[k][:, :-1]
    path = str(tmp_path / "m.pt")
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match=rf"does not fit configuration 'golden_full': {re.escape(k)} has shape"):
        load_checkpoint(cfg, path)


@needs_engine
def test_parity_against_float64_reports_both_sides(tmp_path):
    r = run_cli("parity", "--engine", ENGINE, "--checkpoint", DEMO_PT, "--config", DEMO_JSON, *SMALL, "--f64",
                "--workdir", str(tmp_path / "work"))
    assert r.returncode == 0, r.stdout + r.stderr
    m = re.search(r"^demo \(.*\): against the float64 reference, worst scaled error of the engine (\S+), of the f32 "
                  r"reference (\S+): as accurate", r.stdout, re.M)
    assert m, r.stdout
    # Each f32 side is close to the float64 result, and not trivially equal to it.
    assert 0 < float(m.group(1)) <= 1e-4 and 0 < float(m.group(2)) <= 1e-4


def test_the_float64_reference_is_the_f32_model_widened():
    """float64 outputs agree with f32 to f32 rounding, and really are computed in float64."""
    cfg = config("golden_full")
    model = init_model(cfg, 5)
    g = random_graph(cfg, 6, agents=8, segments=60)
    with torch.no_grad():
        f32 = {k: v.numpy() for k, v in model(g).items()}
    f64 = forward_f64(copy.deepcopy(model).double(), g)
    assert torch.get_default_dtype() == torch.float32
    for k in f32:
        assert f64[k].dtype == np.float64, k
        assert np.allclose(f64[k], f32[k], rtol=1e-4, atol=1e-4), k
        assert f64[k].size == 0 or not np.array_equal(f64[k].astype(np.float32), f32[k]), k


def test_the_float64_verdict():
    assert as_accurate_as_reference(5e-5, 1e-6)       # under TOL always passes
    assert as_accurate_as_reference(1.3e-4, 1.0e-4)   # trained weights: both sides stray alike
    assert not as_accurate_as_reference(3e-4, 1.0e-4)
    assert not as_accurate_as_reference(1e-2, 1e-5)   # a real error
