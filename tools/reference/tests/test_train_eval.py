import copy

import numpy as np
import pytest
import torch

from conftest import config
from trajgraph_ref.config import parse_config
from trajgraph_ref.evaluate import agent_metrics, compare, off_road, order_within_rounding, rank_modes, summary
from trajgraph_ref.graphio import validate_graph
from trajgraph_ref.losses import compute_losses
from trajgraph_ref.model import init_model
from trajgraph_ref.random_graph import random_graph
from trajgraph_ref.train import collate


def no_ma(name):
    raw = copy.deepcopy(config(name).raw)
    raw["variant"]["map_ae"] = False
    return parse_config(raw)


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_collated_scenes_give_the_per_scene_outputs_and_the_pooled_loss(name):
    cfg = no_ma(name)
    model = init_model(cfg, 1)
    model.eval()
    graphs = [random_graph(cfg, s) for s in (1, 2, 3)]
    batch = collate(graphs)
    validate_graph(batch, cfg)
    with torch.no_grad():
        joint = model(batch)
        single = [model(g) for g in graphs]
    for t in ("rb", "nrb"):
        cat = torch.cat([o[f"traj_{t}"] for o in single])
        assert torch.allclose(cat, joint[f"traj_{t}"], atol=1e-5)
        cat = torch.cat([o[f"score_{t}"] for o in single])
        assert torch.allclose(cat, joint[f"score_{t}"], atol=1e-5)
    # The regression loss of the batch is the agent-weighted mean of the scenes' losses.
    with torch.no_grad():
        lj = compute_losses(cfg, joint, batch)
        ls = [compute_losses(cfg, o, g) for o, g in zip(single, graphs)]
    n = [int(sum(np.asarray(g[f"{t}.gt_mask"]).any(1).sum() for t in ("rb", "nrb") if f"{t}.gt_mask" in g)) for g in graphs]
    want = sum(float(l["reg"]) * k for l, k in zip(ls, n)) / sum(n)
    assert abs(float(lj["reg"]) - want) < 1e-4


def test_metrics_follow_the_devkit():
    gt = np.stack([np.arange(1, 13, dtype=float), np.zeros(12)], axis=1)
    modes = np.stack([gt + [0, 3.0], gt + [0, 1.0], gt])
    r = agent_metrics(modes, np.array([0.5, 0.3, 0.2]), gt, None)
    assert r["order"] == [0, 1, 2]
    assert r["ade"] == [3.0, 0.0, 0.0]
    assert r["fde"] == [3.0, 0.0, 0.0]
    assert r["miss"] == [1.0, 0.0, 0.0]
    # Exactly 2 m misses.
    r = agent_metrics((gt + [0, 2.0])[None], np.ones(1), gt, None)
    assert r["miss"] == [1.0, 1.0, 1.0]


def test_expected_displacement_ranking_by_hand():
    # Standing modes at x = 10 (p 0.4) and x = 0, 1, 2 (p 0.2 each). Expected ADE: 5.4, 4.6, 4.0, 3.8 -> mode 3;
    # then adding mode 0 leaves 0.6 (modes 1, 2: 3.4) -> mode 0; then modes 1 and 2 both leave 0.2: the lower.
    xs = [10.0, 0.0, 1.0, 2.0]
    modes = np.stack([np.tile([x, 0.0], (3, 1)) for x in xs])
    order, gaps = rank_modes(modes, np.array([0.4, 0.2, 0.2, 0.2]))
    assert order == [3, 0, 1, 2]
    assert abs(gaps[0] - 0.2) < 1e-12 and abs(gaps[1] - 2.8) < 1e-12 and gaps[2] < 1e-12 and gaps[3] == float("inf")
    # Only k < K changes: the top mode is now the middle one (x = 2, 1.0 m ADE from the truth at x = 1, against
    # 9 m for the most probable mode).
    gt = np.tile([1.0, 0.0], (3, 1))
    by_p = agent_metrics(modes, np.array([0.4, 0.2, 0.2, 0.2]), gt, None)
    by_e = agent_metrics(modes, np.array([0.4, 0.2, 0.2, 0.2]), gt, None, "expected-ade")
    assert by_p["ade"][0] == 9.0 and by_e["ade"][0] == 1.0
    assert by_p["ade"][2] == by_e["ade"][2] == 0.0
    # A mode moving 1 m per step against one standing: ADE 2.5; equal weights tie -> the lower mode first.
    move = np.stack([np.stack([np.arange(1, 5, dtype=float), np.zeros(4)], 1), np.zeros((4, 2))])
    assert rank_modes(move, np.array([0.5, 0.5]))[0] == [0, 1]
    assert rank_modes(move, np.array([0.4, 0.6]))[0] == [1, 0]
    # The comparison forgives an order that differs only after a near tie.
    row = {"order": [0, 1, 2], "gaps": [0.5, 5e-5, float("inf")], "prob": [0.5, 0.3, 0.2]}
    assert order_within_rounding([0, 2, 1], row)
    assert not order_within_rounding([1, 0, 2], row)


def test_off_road_uses_the_mask_grid():
    mask = np.zeros((100, 100), dtype=np.uint8)
    mask[:, :50] = 1
    m = (mask, 0, 0)
    inside = np.stack([np.linspace(0.5, 4.0, 12), np.full(12, 5.0)], axis=1)
    assert not off_road(inside, m)
    outside = np.stack([np.linspace(0.5, 6.0, 12), np.full(12, 5.0)], axis=1)
    assert off_road(outside, m)
    assert off_road(inside + [0, 20.0], m)


def test_recorded_future_is_a_one_mode_forecast_and_its_vehicle_orr_is_compared():
    mask = np.zeros((100, 100), dtype=np.uint8)
    mask[:, :50] = 1
    m = (mask, 0, 0)
    on = np.stack([np.full(12, 2.0), np.linspace(1.0, 8.0, 12)], axis=1)
    off = np.stack([np.linspace(2.0, 7.0, 12), np.full(12, 5.0)], axis=1)
    rec = [{"model": 2, "sample": 0, "type": "rb", "id": i, **agent_metrics(gt[None], np.ones(1), gt, m)}
           for i, gt in enumerate((on, off))]
    assert [r["orr"] for r in rec] == [0.0, 1.0]
    assert all(r["ade"] == [0.0] * 3 and r["miss"] == [0.0] * 3 for r in rec)
    assert summary(rec, 2, "rb")["ORR"] == 0.5
    # compare(): model 2's rows are not agents of the model, but their vehicle ORR must agree with the engine's.
    same = [dict(r) for r in rec]
    assert compare(rec, same) == []
    wrong = [dict(r, orr=0.0) for r in rec]
    assert any("model 2 rb: ORR" in p for p in compare(rec, wrong))
