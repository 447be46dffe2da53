"""Training losses of docs/model.md section 6: L = L_reg + w_score L_score + w_yaw L_yaw.

Every term is a mean over the agents that take part in it: agents with at least one valid future step for the
regression and score terms (rb and nrb pooled), rb agents with anchors for the yaw term.

`LossOptions` selects two deviations from section 6 (the defaults are section 6 exactly; the trainer's command line
turns them on):
- `score`: "hinge" is section 6's max-margin term; "ce" is the cross-entropy -log softmax_K(s)[k*] of the mode
  scores against the best mode k*, the same softmax over K that turns scores into the engine's probabilities
  (model.py `prob_t`), so that the probabilities are calibrated; "both" adds the two.
- `wta_eps`: relaxed winner-takes-all. With eps > 0 the regression term of an agent is
  (1 - eps) L_k* + eps / (K - 1) sum_{k != k*} L_k, L_k being mode k's smooth-L1 loss over the valid steps (the same
  masking and normalisation as L_k*), so that modes that never win still get a gradient towards the ground truth.
- `nrb_weight`: each nrb agent (pedestrian, cyclist) counts this many times in the regression and score means,
  (sum_rb + w sum_nrb) / (n_rb + w n_nrb); 1 is section 6's plain mean over the agents. Walkers are about 8% of
  INTERACTION's agents, so with w = 1 their heads and the shared trunk are trained almost only for vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .config import AGENT_TYPES, ModelConfig
from .graphio import Graph


SCORE_LOSSES = ("hinge", "ce", "both")


@dataclass(frozen=True)
class LossOptions:
    score: str = "hinge"
    wta_eps: float = 0.0
    nrb_weight: float = 1.0

    def __post_init__(self):
        if self.score not in SCORE_LOSSES:
            raise ValueError(f"score loss {self.score!r}: expected one of {', '.join(SCORE_LOSSES)}")
        if not 0.0 <= self.wta_eps < 1.0:
            raise ValueError(f"wta_eps {self.wta_eps}: expected 0 <= eps < 1")
        if not self.nrb_weight > 0.0:
            raise ValueError(f"nrb_weight {self.nrb_weight}: expected a positive weight")


def best_mode(traj: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Index of the mode with the smallest displacement at each agent's last valid future step."""
    steps = torch.arange(mask.shape[1])
    last = torch.where(mask, steps, torch.full_like(steps, -1)).max(dim=1).values.clamp(min=0)
    idx = last.view(-1, 1, 1, 1).expand(-1, traj.shape[1], 1, 2)
    p_last = traj.gather(2, idx)[:, :, 0]
    g_last = gt.gather(1, last.view(-1, 1, 1).expand(-1, 1, 2))[:, 0]
    return (p_last - g_last[:, None]).norm(dim=-1).argmin(dim=1)


def anchor_tangent_at(points: Tensor, poly: Tensor) -> Tensor:
    """Tangent angle of polyline `poly` [P, 2] at the point closest to each of `points` [..., 2]."""
    a, b = poly[:-1], poly[1:]
    d = b - a
    seg_len2 = (d * d).sum(-1).clamp(min=1e-12)
    rel = points[..., None, :] - a
    t = ((rel * d).sum(-1) / seg_len2).clamp(0.0, 1.0)
    closest = a + t[..., None] * d
    dist2 = ((points[..., None, :] - closest) ** 2).sum(-1)
    seg = dist2.argmin(dim=-1)
    dd = d[seg]
    return torch.atan2(dd[..., 1], dd[..., 0])


def yaw_loss(cfg: ModelConfig, traj: Tensor, g: Graph, cur_pos: Tensor) -> tuple[Tensor, int]:
    """Sum over rb agents with anchors of their mean 1 - cos(theta_anchor - theta_pred), and that agent count."""
    mask = np.asarray(g["rb.anchor_mask"])
    ptr = np.asarray(g["rb.anchor_ptr"])
    xy = torch.from_numpy(np.asarray(g["rb.anchor_xy"]))
    k_modes = cfg.num_modes
    min_step = cfg.loss["yaw_min_step_m"]
    total = traj.new_zeros(())
    count = 0
    for a in range(traj.shape[0]):
        if not mask[a].any():
            continue
        prev = torch.cat([cur_pos[a].expand(k_modes, 1, 2), traj[a, :, :-1]], dim=1)
        step = traj[a] - prev
        moving = step.norm(dim=-1) >= min_step
        # atan2 has a 0/0 gradient at a zero step; masked steps get a dummy direction so no NaN leaks back.
        safe = torch.where(moving[..., None], step, torch.ones_like(step))
        theta = torch.atan2(safe[..., 1], safe[..., 0])
        terms = []
        for k in range(k_modes):
            lo, hi = int(ptr[a * k_modes + k]), int(ptr[a * k_modes + k + 1])
            if mask[a, k] == 0 or hi - lo < 2:
                continue
            th_a = anchor_tangent_at(traj[a, k].detach(), xy[lo:hi])
            sel = moving[k]
            if sel.any():
                terms.append((1.0 - torch.cos(th_a - theta[k]))[sel])
        if terms:
            total = total + torch.cat(terms).mean()
            count += 1
    return total, count


def compute_losses(cfg: ModelConfig, out: Dict[str, Tensor], g: Graph,
                   opts: LossOptions = LossOptions()) -> Dict[str, Tensor]:
    beta = cfg.loss["smooth_l1_beta"]
    margin = cfg.loss["score_margin"]
    reg_sum = torch.zeros(())
    score_sum = torch.zeros(())
    n_agents = 0
    yaw = torch.zeros(())
    for t in AGENT_TYPES:
        if f"{t}.gt_xy" not in g:
            continue
        traj, score = out[f"traj_{t}"], out[f"score_{t}"]
        gt = torch.from_numpy(np.asarray(g[f"{t}.gt_xy"]))
        mask = torch.from_numpy(np.asarray(g[f"{t}.gt_mask"]).astype(bool))
        valid = mask.any(dim=1)
        if t == "rb" and cfg.anchors and cfg.loss["w_yaw"] != 0.0:
            cur = torch.from_numpy(np.asarray(g["rb.cur"]))
            cur_pos = torch.from_numpy(np.asarray(g["rb.x"])).index_select(0, cur)[:, :2]
            y_sum, y_n = yaw_loss(cfg, traj, g, cur_pos)
            yaw = y_sum / y_n if y_n else yaw
        if not valid.any():
            continue
        traj, score, gt, mask = traj[valid], score[valid], gt[valid], mask[valid]
        w_t = opts.nrb_weight if t == "nrb" else 1.0
        reg_t, score_t = torch.zeros(()), torch.zeros(())
        k_star = best_mode(traj, gt, mask)
        rows = torch.arange(traj.shape[0])
        k = score.shape[1]
        m = mask.to(traj.dtype)
        if opts.wta_eps > 0.0 and k > 1:
            # Every mode's loss [A, K]; the best mode weighs 1 - eps, the others share eps.
            per = F.smooth_l1_loss(traj, gt[:, None].expand_as(traj), beta=beta, reduction="none").sum(-1)
            per_mode = (per * m[:, None]).sum(-1) / (2.0 * m.sum(1, keepdim=True))
            w = torch.full_like(per_mode, opts.wta_eps / (k - 1))
            w[rows, k_star] = 1.0 - opts.wta_eps
            reg_t = (w * per_mode).sum()
        else:
            per = F.smooth_l1_loss(traj[rows, k_star], gt, beta=beta, reduction="none").sum(-1)
            reg_t = ((per * m).sum(1) / (2.0 * m.sum(1))).sum()
        if k > 1:
            if opts.score in ("hinge", "both"):
                s_best = score[rows, k_star]
                hinge = F.relu(score - s_best[:, None] + margin)
                hinge = hinge.masked_fill(F.one_hot(k_star, k).bool(), 0.0)
                score_t = score_t + (hinge.sum(1) / (k - 1)).sum()
            if opts.score in ("ce", "both"):
                score_t = score_t + F.cross_entropy(score, k_star, reduction="sum")
        # w_t = 1 multiplies exactly: the plain mean's bits.
        reg_sum, score_sum = reg_sum + w_t * reg_t, score_sum + w_t * score_t
        n_agents += w_t * traj.shape[0]
    reg = reg_sum / max(n_agents, 1)
    sc = score_sum / max(n_agents, 1)
    total = reg + cfg.loss["w_score"] * sc + cfg.loss["w_yaw"] * yaw
    return {"reg": reg, "score": sc, "yaw": yaw, "total": total}
