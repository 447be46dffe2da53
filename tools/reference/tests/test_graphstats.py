"""`graphstats`: SSG density and distinct anchors, checked against counts made another way on hand-made graphs and
on the golden graph files."""

import os

import numpy as np

from conftest import WEIGHTS, config
from trajgraph_ref.graphio import load_graph
from trajgraph_ref.graphstats import location_of, scene_stats, summarise


def tiny_graph():
    """Two time steps: 3 agent nodes at tau 0 (2 rb, 1 nrb), 2 at tau 1 (rb); SSG edges with one duplicate pair;
    one rb agent with 3 anchor slots of which 2 share a polyline."""
    g = {
        "rb.tau": np.array([0, 0, 1, 1], dtype=np.int64),
        "nrb.tau": np.array([0], dtype=np.int64),
        # rb0 -> rb1 twice (forward and the reverse of rb1 -> rb0's partner), rb2 -> rb3, rb0 -> nrb0.
        "edge.rb__ssg__rb.index": np.array([[0, 0, 2], [1, 1, 3]], dtype=np.int64),
        "edge.rb__ssg__rb.attr": np.array([[1, 0, 0, 5, 0], [0, 0, 1, 3, 1], [0, 1, 0, 2, 0]], dtype=np.float32),
        "edge.rb__ssg__nrb.index": np.array([[0], [0]], dtype=np.int64),
        "edge.rb__ssg__nrb.attr": np.array([[0, 0, 1, 7, 0]], dtype=np.float32),
        "rb.anchor_mask": np.array([[1, 1, 1, 0]], dtype=np.uint8),
        "rb.anchor_ptr": np.array([0, 2, 4, 6, 6], dtype=np.int64),
        "rb.anchor_xy": np.array([[0, 0], [1, 0], [0, 0], [1, 0], [0, 0], [0, 1]], dtype=np.float32),
    }
    return g


def test_counts_of_a_hand_made_graph():
    s = scene_stats(tiny_graph(), 4)
    # Fully connected: 3 nodes at tau 0 -> 6 ordered pairs, 2 at tau 1 -> 2.
    assert s["full"] == 8
    assert s["ssg"] == 4
    assert s["pairs"] == 3
    assert s["kinds"] == [1, 1, 2]
    assert s["filled"] == [3] and s["distinct"] == [2]
    r = summarise([s, s], 4)
    assert r["scenes"] == 2 and r["ssg_share_of_full"] == 0.5 and r["connected_share"] == 0.375
    assert r["distinct_anchors_hist"] == {"0": 0, "1": 0, "2": 2, "3": 0, "4": 0}


def test_golden_graphs_are_consistent():
    cfg = config("golden_full")
    for i in range(3):
        g = load_graph(os.path.join(WEIGHTS, "golden", f"golden_full.graph{i}.safetensors"), cfg)
        s = scene_stats(g, cfg.num_modes)
        taus = np.concatenate([g["rb.tau"], g["nrb.tau"]])
        full = sum(int(a != b and taus[a] == taus[b]) for a in range(len(taus)) for b in range(len(taus)))
        assert s["full"] == full
        assert s["pairs"] <= s["ssg"] and s["pairs"] <= full
        assert all(1 <= d <= f for d, f in zip(s["distinct"], s["filled"]) if f)


def test_location_names():
    assert location_of("/tmp/ia/val/DR_USA_Roundabout_FT_003/sample-000001.safetensors") == "DR_USA_Roundabout_FT"
    assert location_of("samples/demo/sample-000000.safetensors") == "demo"
