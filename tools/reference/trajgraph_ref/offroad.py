"""Off-road penalty for training (a deviation from docs/model.md section 6, off unless `train --offroad-weight W` > 0).

The evaluation counts a vehicle mode as off-road when any point of its smoothed path leaves the sample directory's
drivable mask (evaluate.off_road). Recorded vehicles do so rarely: 2.0% of the validation vehicles' true futures
(docs/interaction.md), against 17% of the shipped model's modes after 14 epochs. The regression term only pulls the
best mode towards the truth; the other nine get 5% of it (relaxed winner-takes-all) and nothing keeps them on the
road. This term does:

    L_off = mean over rb agents, modes and path points of relu(d(p) + margin)

d is the signed distance in metres from point p to the drivable area's edge (positive outside, negative inside),
bilinear in the mask's pixel centres, so it has a gradient; the margin pushes points that are within `margin`
metres of the edge inwards too. The path points are the predicted steps and the midpoints between consecutive steps
(2 Hz steps are up to 8 m apart; the evaluation's spline runs between them). A point outside the mask's extent gets
the field at the nearest pixel of a ring of outside pixels around the mask plus its distance to that ring.

Training scenes are rotated and shifted (train.transform_scene); predictions are taken back to the map frame first:
p_map = (p - shift) R^T + origin, R the rotation transform_scene applied.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch
from torch import Tensor


class DrivableField:
    """Signed distance to the drivable mask's edge, metres, one value per mask pixel (10 px/m)."""

    def __init__(self, mask_bits: np.ndarray, px0: int, py0: int, res_m: float = 0.1):
        from scipy.ndimage import distance_transform_edt
        inside = np.asarray(mask_bits, dtype=bool)
        if inside.ndim != 2 or inside.size == 0:
            raise ValueError(f"drivable mask: expected a non-empty 2-D array, got shape {inside.shape}")
        if not inside.any():
            raise ValueError("drivable mask has no drivable pixel")
        # The evaluation counts points beyond the mask as off-road: a ring of outside pixels makes the field say so.
        inside = np.pad(inside, 1)
        # Distance from an outside pixel's centre to the nearest inside pixel's centre, and the reverse; minus half a
        # pixel puts the zero crossing on the edge between them.
        out_d = distance_transform_edt(~inside)
        in_d = distance_transform_edt(inside)
        sd = np.where(inside, -(in_d - 0.5), out_d - 0.5) * res_m
        self.sd = torch.from_numpy(sd.astype(np.float32))
        self.px0, self.py0, self.res_m = int(px0) - 1, int(py0) - 1, float(res_m)

    @classmethod
    def from_file(cls, path: str) -> "DrivableField":
        from .evaluate import load_mask
        m, px0, py0 = load_mask(path)
        return cls(m, px0, py0)

    def __call__(self, pts: Tensor) -> Tensor:
        """Signed distance at map-frame points [..., 2] (metres), differentiable in the points."""
        h, w = self.sd.shape
        # Pixel (row r, column c) covers x in [(c + px0) res, (c + 1 + px0) res); its centre is at c + 0.5.
        u = pts[..., 0] / self.res_m - self.px0 - 0.5
        v = pts[..., 1] / self.res_m - self.py0 - 0.5
        uc, vc = u.clamp(0.0, w - 1.0), v.clamp(0.0, h - 1.0)
        beyond = torch.sqrt((u - uc) ** 2 + (v - vc) ** 2 + 1e-12) * self.res_m
        # The padded field is at least 3 x 3 pixels, so a cell [u0, u0 + 1] x [v0, v0 + 1] always exists.
        u0 = uc.detach().floor().clamp(max=w - 2).long()
        v0 = vc.detach().floor().clamp(max=h - 2).long()
        u1, v1 = u0 + 1, v0 + 1
        fu, fv = uc - u0.to(uc.dtype), vc - v0.to(vc.dtype)
        f = self.sd
        top = f[v0, u0] * (1 - fu) + f[v0, u1] * fu
        bot = f[v1, u0] * (1 - fu) + f[v1, u1] * fu
        return top * (1 - fv) + bot * fv + beyond


def field_key(path: str) -> str:
    """Recordings of one location share their mask; this names the mask by its content."""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()[:16]


def to_map_frame(traj: Tensor, angle: Tensor, shift: Tensor, origin: Tensor) -> Tensor:
    """Points [A, ..., 2] of scenes rotated by `angle` [A] about the scene origin and then shifted by `shift` [A, 2]
    (train.transform_scene), back in the map frame: (p - shift) R^T + origin [A, 2]."""
    c, s = torch.cos(angle), torch.sin(angle)
    extra = (1,) * (traj.dim() - 2)
    c, s = c.view(-1, *extra), s.view(-1, *extra)
    q = traj - shift.view(-1, *extra, 2)
    # transform_scene: p' = p @ [[c, s], [-s, c]], i.e. x' = c x - s y, y' = s x + c y; the inverse rotates by -angle.
    x = c * q[..., 0] + s * q[..., 1]
    y = -s * q[..., 0] + c * q[..., 1]
    return torch.stack([x, y], dim=-1) + origin.view(-1, *extra, 2)


def path_points(traj: Tensor) -> Tensor:
    """The predicted steps [A, K, F, 2] and the midpoints between consecutive steps: [A, K, 2F - 1, 2]."""
    mid = 0.5 * (traj[:, :, 1:] + traj[:, :, :-1])
    return torch.cat([traj, mid], dim=2)


def offroad_loss(traj: Tensor, fields: list, field_of: np.ndarray, angle: np.ndarray, shift: np.ndarray,
                 origin: np.ndarray, margin_m: float) -> Tensor:
    """L_off of the rb agents' predictions `traj` [A, K, F, 2] (scene frame): field_of [A] indexes `fields`,
    angle [A], shift [A, 2] and origin [A, 2] say how each agent's scene was moved. 0 for no agents."""
    if traj.shape[0] == 0:
        return traj.new_zeros(())
    as_t = lambda v: torch.as_tensor(np.asarray(v), dtype=traj.dtype)
    pts = to_map_frame(path_points(traj), as_t(angle), as_t(shift), as_t(origin))
    total = traj.new_zeros(())
    field_of = np.asarray(field_of)
    for i in np.unique(field_of):
        sel = torch.from_numpy(np.nonzero(field_of == i)[0])
        d = fields[int(i)](pts.index_select(0, sel))
        total = total + torch.relu(d + margin_m).flatten(1).mean(dim=1).sum()
    return total / traj.shape[0]
