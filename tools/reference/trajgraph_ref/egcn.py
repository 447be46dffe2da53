"""Edge-enhanced graph convolution (docs/model.md section 4.3, decision D2).

For a destination node i with incoming edges j -> i of one relation:

    m_ji  = W_m [h_j ; e_ji] + b_m
    a_i   = (1 / max(1, |N(i)|)) * sum_j m_ji          (zero when i has no incoming edge)
    out_i = W_root h_i + a_i                            (no bias on the root term)
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class EGCNConv(nn.Module):
    def __init__(self, in_channels: int, edge_channels: int, out_channels: int):
        super().__init__()
        self.lin_msg = nn.Linear(in_channels + edge_channels, out_channels, bias=True)
        self.lin_root = nn.Linear(in_channels, out_channels, bias=False)
        # HeteroConv asks every conv whether it adds self loops; eGCN never does.
        self.add_self_loops = False

    def forward(self, x, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        if isinstance(x, (tuple, list)):
            x_src, x_dst = x
        else:
            x_src = x_dst = x
        src, dst = edge_index[0], edge_index[1]
        msg = self.lin_msg(torch.cat([x_src.index_select(0, src), edge_attr], dim=-1))
        n_dst = x_dst.shape[0]
        agg = torch.zeros(n_dst, msg.shape[1], dtype=msg.dtype, device=msg.device)
        agg = agg.index_add(0, dst, msg)
        deg = torch.zeros(n_dst, dtype=msg.dtype, device=msg.device).index_add(
            0, dst, torch.ones_like(dst, dtype=msg.dtype))
        agg = agg / deg.clamp(min=1.0).unsqueeze(-1)
        return self.lin_root(x_dst) + agg
