"""eGCN and GATv2 checked against direct per-edge formulas (docs/model.md 4.3, 4.4) on tiny hand-made graphs.

The hand-made graph has an isolated destination, duplicate edges, a self edge and one destination taking most
edges; this is where a misreading of PyG's semantics (which projection is the message, where the bias goes, the
1e-16 in the softmax) would show.
"""

import math

import numpy as np
import torch

from trajgraph_ref.egcn import EGCNConv
from trajgraph_ref.model import make_gatv2, time_table
from conftest import config

# Sources 0..3, destinations 0..2; destination 2 receives nothing.
SRC = [0, 1, 2, 3, 3, 0, 1, 1]
DST = [0, 0, 0, 0, 0, 1, 1, 1]  # (3 -> 0) and (1 -> 1) are duplicated


def leaky(x, s):
    return x if x > 0 else s * x


def test_egcn_matches_formula():
    torch.manual_seed(0)
    h_in, h_out = 5, 4
    conv = EGCNConv(h_in, h_in, h_out).double()
    x_src = torch.randn(4, h_in, dtype=torch.float64)
    x_dst = torch.randn(3, h_in, dtype=torch.float64)
    e = torch.randn(len(SRC), h_in, dtype=torch.float64)
    ei = torch.tensor([SRC, DST])
    out = conv((x_src, x_dst), ei, e).detach().numpy()

    wm, bm = conv.lin_msg.weight.detach().numpy(), conv.lin_msg.bias.detach().numpy()
    wr = conv.lin_root.weight.detach().numpy()
    xs, xd, en = x_src.numpy(), x_dst.numpy(), e.numpy()
    for i in range(3):
        msgs = [wm @ np.concatenate([xs[j], en[k]]) + bm for k, (j, d) in enumerate(zip(SRC, DST)) if d == i]
        agg = sum(msgs) / len(msgs) if msgs else np.zeros(h_out)
        np.testing.assert_allclose(out[i], wr @ xd[i] + agg, rtol=1e-12, atol=1e-12)
    # Isolated destination: root term only (mean over zero edges is zero).
    np.testing.assert_allclose(out[2], wr @ xd[2], rtol=1e-12, atol=1e-12)


def test_gatv2_matches_formula():
    cfg = config("golden_full")
    torch.manual_seed(1)
    conv = make_gatv2(cfg).double()
    with torch.no_grad():
        conv.att.normal_(0, 2.0)  # peaked attention, so the max shift matters
        conv.bias.normal_(0, 1.0)
        conv.lin_l.bias.normal_(0, 1.0)
        conv.lin_r.bias.normal_(0, 1.0)
    hdim, heads, c = cfg.hidden, cfg.gat_heads, cfg.gat_channels
    x_src = torch.randn(4, hdim, dtype=torch.float64)
    x_dst = torch.randn(3, hdim, dtype=torch.float64)
    e = torch.randn(len(SRC), hdim, dtype=torch.float64)
    out = conv((x_src, x_dst), torch.tensor([SRC, DST]), e).detach().numpy()

    p = {k: v.detach().numpy() for k, v in conv.state_dict().items()}
    xl = x_src.numpy() @ p["lin_l.weight"].T + p["lin_l.bias"]
    xr = x_dst.numpy() @ p["lin_r.weight"].T + p["lin_r.bias"]
    ee = e.numpy() @ p["lin_edge.weight"].T
    att = p["att"][0]
    slope = cfg.gat_negative_slope
    for i in range(3):
        edges = [k for k, d in enumerate(DST) if d == i]
        res = np.zeros(hdim)
        for h in range(heads):
            sl = slice(h * c, (h + 1) * c)
            s = [sum(att[h, cc] * leaky(xl[SRC[k], sl][cc] + xr[i, sl][cc] + ee[k, sl][cc], slope) for cc in range(c))
                 for k in edges]
            if s:
                m = max(s)
                w = [math.exp(v - m) for v in s]
                z = sum(w) + 1e-16
                res[sl] = sum((w[n] / z) * xl[SRC[k], sl] for n, k in enumerate(edges))
        np.testing.assert_allclose(out[i], res + p["bias"], rtol=1e-10, atol=1e-12)
    # A destination without incoming edges outputs exactly the bias.
    np.testing.assert_array_equal(out[2], p["bias"])


def test_time_table_formula():
    b = time_table(240, 128).numpy().astype(np.float64)
    for tau in (0, 1, 4, 239):
        for i in (0, 5, 63):
            w = 10000.0 ** (-2 * i / 128)
            assert abs(b[tau, 2 * i] - math.sin(tau * w) / math.sqrt(128)) < 1e-7
            assert abs(b[tau, 2 * i + 1] - math.cos(tau * w) / math.sqrt(128)) < 1e-7
