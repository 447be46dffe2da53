import copy

import numpy as np
import pytest
import torch

from conftest import GOLDEN, config
from trajgraph_ref.config import parse_config
from trajgraph_ref.graphio import edge_attr_name, edge_index_name, validate_graph
from trajgraph_ref.losses import compute_losses
from trajgraph_ref.model import init_model
from trajgraph_ref.random_graph import random_graph

VARIANTS = [(s, a, m) for s in ("ssg", "full") for a in (False, True) for m in (False, True)]


def variant_config(base, social, anchors, map_ae):
    raw = copy.deepcopy(config(base).raw)
    raw["variant"] = {"social": social, "anchors": anchors, "map_ae": map_ae}
    return parse_config(raw)


def forward(model, g):
    with torch.no_grad():
        return model(g)


@pytest.mark.parametrize("name", GOLDEN)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_output_shapes_and_probabilities(name, seed):
    cfg = config(name)
    model = init_model(cfg, 7)
    g = random_graph(cfg, seed)
    validate_graph(g, cfg)
    out = forward(model, g)
    for t in ("rb", "nrb"):
        n = len(g[f"{t}.cur"])
        assert out[f"traj_{t}"].shape == (n, cfg.num_modes, cfg.future_steps, 2)
        assert out[f"score_{t}"].shape == (n, cfg.num_modes)
        assert torch.isfinite(out[f"traj_{t}"]).all()
        if n:
            np.testing.assert_allclose(out[f"prob_{t}"].sum(1).numpy(), 1.0, rtol=1e-6)


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: f"{v[0]}-ap{int(v[1])}-ma{int(v[2])}")
def test_every_variant_runs_forward_and_loss(variant):
    cfg = variant_config("golden_full", *variant)
    model = init_model(cfg, 3)
    model.train()
    model.map_encoder.eval() if cfg.map_ae else None
    g = random_graph(cfg, 11, agents=10, segments=60)
    losses = compute_losses(cfg, model(g), g)
    for k, v in losses.items():
        assert torch.isfinite(v), k
    losses["total"].backward()
    if cfg.anchors:
        assert float(losses["yaw"].detach()) > 0.0
    else:
        assert float(losses["yaw"].detach()) == 0.0


def test_paper_config_runs():
    cfg = config("paper")
    model = init_model(cfg, 1)
    g = random_graph(cfg, 5, agents=6, segments=80)
    out = forward(model, g)
    assert out["traj_rb"].shape[1:] == (10, 12, 2)


def test_gradients_reach_every_parameter():
    cfg = config("golden_mixed")  # K = 2: every mode is best for some agent
    model = init_model(cfg, 5)
    model.train()
    model.map_encoder.eval()
    for seed in range(6):
        g = random_graph(cfg, 100 + seed, agents=24, segments=120, allow_empty=False)
        compute_losses(cfg, model(g), g)["total"].backward()
    missing = [n for n, p in model.named_parameters()
               if not n.startswith("map_encoder.") and (p.grad is None or not torch.any(p.grad != 0))]
    assert missing == []
    # The map autoencoder is pretrained and frozen.
    assert all(p.grad is None for n, p in model.named_parameters() if n.startswith("map_encoder."))


def test_losses_follow_their_definitions():
    cfg = config("golden_mixed")
    g = random_graph(cfg, 3, agents=6, segments=50, allow_empty=False)
    g["rb.gt_mask"][:] = 1
    g["nrb.gt_mask"][:] = 1
    n_rb, n_nrb = len(g["rb.cur"]), len(g["nrb.cur"])
    k, f = cfg.num_modes, cfg.future_steps
    gt = {t: torch.from_numpy(g[f"{t}.gt_xy"]) for t in ("rb", "nrb")}
    # Mode 1 is the ground truth shifted by 0.5 m, mode 0 by 3 m: k* = 1, SmoothL1 of 0.5 is 0.125 per coordinate.
    out = {}
    for t, n in (("rb", n_rb), ("nrb", n_nrb)):
        traj = torch.zeros(n, k, f, 2)
        traj[:, 0] = gt[t] + 3.0
        traj[:, 1] = gt[t] + 0.5
        out[f"traj_{t}"] = traj
        out[f"score_{t}"] = torch.tensor([[1.0, 0.5]]).repeat(n, 1)
    losses = compute_losses(cfg, out, g)
    assert abs(float(losses["reg"]) - 0.125) < 1e-6
    assert abs(float(losses["score"]) - (1.0 - 0.5 + cfg.loss["score_margin"])) < 1e-6


def test_yaw_loss_is_zero_along_the_anchor():
    cfg = config("golden_mixed")
    g = random_graph(cfg, 4, agents=4, segments=40)
    na, k, f = len(g["rb.cur"]), cfg.num_modes, cfg.future_steps
    cur = g["rb.x"][g["rb.cur"], :2]
    # Every anchor is a straight line heading +x from the agent; a trajectory moving +x has zero yaw loss.
    polys = [np.stack([cur[a] + [-5.0, 0.0], cur[a] + [100.0, 0.0]]) for a in range(na) for _ in range(k)]
    g["rb.anchor_xy"] = np.concatenate(polys).astype(np.float32) if polys else np.zeros((0, 2), np.float32)
    g["rb.anchor_ptr"] = np.arange(0, 2 * na * k + 1, 2, dtype=np.int64)
    g["rb.anchor_mask"][:] = 1
    steps = torch.arange(1, f + 1, dtype=torch.float32)[:, None] * torch.tensor([1.0, 0.0])
    traj = torch.from_numpy(cur)[:, None, None, :] + steps[None, None]
    out = {"traj_rb": traj.repeat(1, k, 1, 1), "score_rb": torch.zeros(na, k),
           "traj_nrb": torch.zeros(len(g["nrb.cur"]), k, f, 2), "score_nrb": torch.zeros(len(g["nrb.cur"]), k)}
    assert float(compute_losses(cfg, out, g)["yaw"]) < 1e-6
    # Heading +y instead: 1 - cos(90 deg) = 1.
    out["traj_rb"] = (torch.from_numpy(cur)[:, None, None, :] + steps[None, None].flip(-1)).repeat(1, k, 1, 1)
    if na:
        assert abs(float(compute_losses(cfg, out, g)["yaw"]) - 1.0) < 1e-5


# ---- variant switches change what they should ----------------------------------------------------------------
def test_anchor_edges_change_rb_outputs_only():
    cfg = config("golden_full")
    model = init_model(cfg, 2)
    g = random_graph(cfg, 21, agents=10, segments=80, allow_empty=False)
    base = forward(model, g)
    g2 = dict(g)
    key = edge_attr_name("m__anchor0__rb")
    g2[key] = g[key] + 1.0
    out = forward(model, g2)
    assert not torch.allclose(out["traj_rb"], base["traj_rb"])
    assert torch.equal(out["traj_nrb"], base["traj_nrb"])
    # Only mode 0's head sees anchor 0.
    assert torch.equal(out["traj_rb"][:, 1:], base["traj_rb"][:, 1:])


def test_agents_without_anchors_see_a_zero_anchor_embedding():
    cfg = config("golden_full")
    model = init_model(cfg, 2)
    g = random_graph(cfg, 21, agents=10, segments=80, allow_empty=False)
    g["rb.anchor_mask"][:] = 0
    rec = {}
    with torch.no_grad():
        model(g, rec)
    assert torch.count_nonzero(rec["z_anchor.rb"]) == 0


def test_map_patches_matter_only_with_map_ae():
    cfg = config("golden_full")
    model = init_model(cfg, 2)
    g = random_graph(cfg, 22, agents=8, segments=60)
    base = forward(model, g)
    g2 = dict(g)
    g2["nrb.patch"] = 255 - g["nrb.patch"]
    g2["rb.patch"] = 255 - g["rb.patch"]
    out = forward(model, g2)
    for t in ("rb", "nrb"):
        if len(g[f"{t}.cur"]):
            assert not torch.allclose(out[f"traj_{t}"], base[f"traj_{t}"])
    cfg_off = variant_config("golden_full", "ssg", True, False)
    assert not hasattr(init_model(cfg_off, 2), "map_encoder")
    assert "rb.patch" not in random_graph(cfg_off, 22)


def test_social_edges_connect_agents():
    for social in ("ssg", "full"):
        cfg = variant_config("golden_full", social, False, False)
        model = init_model(cfg, 2)
        g = random_graph(cfg, 23, agents=8, segments=30, allow_empty=False)
        base = forward(model, g)
        g2 = dict(g)
        for s in ("rb", "nrb"):
            for d in ("rb", "nrb"):
                key = f"{s}__{cfg.social_name}__{d}"
                g2[edge_index_name(key)] = g[edge_index_name(key)][:, :0]
                g2[edge_attr_name(key)] = g[edge_attr_name(key)][:0]
        out = forward(model, g2)
        assert not torch.allclose(out["traj_rb"], base["traj_rb"]) or not torch.allclose(out["traj_nrb"], base["traj_nrb"])


def test_hg_social_edges_are_fully_connected_per_step():
    cfg = variant_config("golden_full", "full", False, False)
    g = random_graph(cfg, 24, agents=7, segments=10, allow_empty=False)
    for s in ("rb", "nrb"):
        for d in ("rb", "nrb"):
            ei = g[edge_index_name(f"{s}__social__{d}")]
            pairs = {(int(a), int(b)) for a, b in ei.T}
            want = {(i, j) for i in range(len(g[f"{s}.tau"])) for j in range(len(g[f"{d}.tau"]))
                    if g[f"{s}.tau"][i] == g[f"{d}.tau"][j] and not (s == d and g[f"{s}.agent"][i] == g[f"{d}.agent"][j])}
            assert pairs == want


# ---- empty relations -------------------------------------------------------------------------------------------
def test_empty_relations_add_bias_and_root_terms():
    """HeteroConv runs a relation whose key is present even without edges: GATv2 adds its bias, eGCN its root term."""
    cfg = config("golden_hg")
    model = init_model(cfg, 4)
    g = random_graph(cfg, 30, agents=4, segments=12)
    for r in cfg.all_relations():
        g[edge_index_name(r.key)] = g[edge_index_name(r.key)][:, :0]
        g[edge_attr_name(r.key)] = g[edge_attr_name(r.key)][:0]
    rec = {}
    with torch.no_grad():
        model(g, rec)
        layer = model.map_stage[0]
        h = rec["embed.m"]
        total = sum(layer.conv.convs[r.triple].lin_root(h) for r in cfg.stage_relations("map"))
        want = layer.norms["m"](h + torch.relu(total))
        torch.testing.assert_close(rec["map.0.m"], want)
        layer = model.merge_stage[0]
        h = rec["ctx.rb"] if "ctx.rb" in rec else rec["fusion.1.rb"]
        want = layer.norms["rb"](h + torch.relu(layer.conv.convs[("rb", "merge", "rb")].bias))
        torch.testing.assert_close(rec["merge.0.rb"], want)


def test_graph_without_agents_or_map():
    for name in GOLDEN:
        cfg = config(name)
        g = random_graph(cfg, 1, agents=0, segments=0)
        out = forward(init_model(cfg, 1), g)
        assert out["traj_rb"].shape[0] == 0 and out["traj_nrb"].shape[0] == 0
