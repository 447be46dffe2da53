"""The trainer's off-road penalty (offroad.py): the signed distance field, the way back to the map frame, and the
penalty against the evaluation's own off-road test (evaluate.off_road)."""

import copy
import math
import os

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from conftest import config, tiny_training_set
from trajgraph_ref import cli
from trajgraph_ref.config import parse_config
from trajgraph_ref.evaluate import off_road
from trajgraph_ref.graphio import save_graph
from trajgraph_ref.offroad import DrivableField, offroad_loss, path_points, to_map_frame
from trajgraph_ref.random_graph import random_graph
from trajgraph_ref.train import transform_scene


def half_plane(px0=0, py0=0):
    """A 10 x 10 m mask (10 px/m) whose left half, x < 5 m from its corner, is drivable."""
    mask = np.zeros((100, 100), dtype=np.uint8)
    mask[:, :50] = 1
    return mask, px0, py0


def test_signed_distance_is_metres_to_the_edge_negative_inside():
    mask, px0, py0 = half_plane(px0=-30, py0=20)  # corner at (-3, 2) m
    f = DrivableField(mask, px0, py0)
    ox, oy = -3.0, 2.0
    pts = torch.tensor([[ox + 2.5, oy + 5.0], [ox + 4.0, oy + 5.0], [ox + 6.0, oy + 5.0], [ox + 8.25, oy + 3.0]])
    d = f(pts).numpy()
    np.testing.assert_allclose(d, [-2.5, -1.0, 1.0, 3.25], atol=0.06)
    # Beyond the mask's extent counts as off-road, as in the evaluation, and grows with the distance.
    far = f(torch.tensor([[ox + 1.0, oy - 2.0]])).numpy()
    assert 1.9 < far[0] < 2.2


def test_to_map_frame_undoes_the_augmentation():
    raw = copy.deepcopy(config("golden_hg").raw)
    raw["variant"]["map_ae"] = False
    cfg = parse_config(raw)
    g = random_graph(cfg, 3, agents=8, segments=30)
    origin = np.array([312.5, -41.0])
    for angle, shift in ((1.1, (0.0, 0.0)), (-2.7, (3.0, -4.5)), (math.pi, (0.2, 9.0))):
        moved = transform_scene(cfg, g, angle, shift)
        gt = torch.from_numpy(moved["rb.gt_xy"].astype(np.float64))
        a = gt.shape[0]
        back = to_map_frame(gt[:, None], torch.full((a,), angle, dtype=torch.float64),
                            torch.tensor(np.array([shift] * a), dtype=torch.float64),
                            torch.tensor(np.array([origin] * a), dtype=torch.float64))[:, 0]
        np.testing.assert_allclose(back.numpy(), g["rb.gt_xy"] + origin, atol=2e-4)


def test_penalty_is_zero_on_the_road_and_its_gradient_brings_paths_back():
    mask, px0, py0 = half_plane()
    f = DrivableField(mask, px0, py0)
    steps = np.linspace(0.5, 4.0, 12)
    on = np.stack([np.full(12, 2.0), steps + 2.0], axis=1)   # along x = 2 m, 3 m from the edge
    off = np.stack([steps + 2.5, np.full(12, 5.0)], axis=1)   # crosses the edge at x = 5 m
    traj = torch.tensor(np.stack([on, off])[None], dtype=torch.float32, requires_grad=True)  # [1, 2, 12, 2]
    args = ([f], np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros((1, 2)), np.zeros((1, 2)))
    loss = offroad_loss(traj, *args, 0.5)
    loss.backward()
    assert loss.item() > 0.0
    assert torch.all(traj.grad[0, 0] == 0.0), "a path 3 m inside the road is not penalised"
    assert torch.all(traj.grad[0, 1, -1, 0] > 0.0), "the last point beyond the edge is pushed back towards -x"
    assert off_road(off, (mask, px0, py0)) and not off_road(on, (mask, px0, py0))
    # Gradient descent on the penalty alone puts the path back on the road as the evaluation judges it.
    x = traj.detach()[:, 1:].clone().requires_grad_(True)
    opt = torch.optim.SGD([x], lr=2.0)
    for _ in range(200):
        opt.zero_grad()
        offroad_loss(x, *args, 0.5).backward()
        opt.step()
    assert offroad_loss(x, *args, 0.5).item() == 0.0
    assert not off_road(x.detach()[0, 0].numpy().astype(np.float64), (mask, px0, py0))


def test_path_points_add_the_midpoints():
    t = torch.arange(2 * 3 * 4 * 2, dtype=torch.float32).view(2, 3, 4, 2)
    p = path_points(t)
    assert p.shape == (2, 3, 7, 2)
    assert torch.equal(p[:, :, :4], t)
    assert torch.equal(p[:, :, 4:], 0.5 * (t[:, :, 1:] + t[:, :, :-1]))


def test_penalty_uses_each_agents_own_field():
    road, px0, py0 = half_plane()
    f_left = DrivableField(road, px0, py0)
    f_right = DrivableField(road[:, ::-1].copy(), px0, py0)  # drivable x >= 5 m
    pt = torch.tensor([[[[2.0, 5.0]]], [[[2.0, 5.0]]]])  # both agents at x = 2 m
    z1, z2 = np.zeros(2), np.zeros((2, 2))
    both = offroad_loss(pt, [f_left, f_right], np.array([0, 1]), z1, z2, z2, 0.5)
    right_only = offroad_loss(pt[1:], [f_left, f_right], np.array([1]), z1[:1], z2[:1], z2[:1], 0.5)
    np.testing.assert_allclose(both.item(), right_only.item() / 2, rtol=1e-6)
    assert right_only.item() > 3.0


def test_trainer_adds_the_penalty_and_keeps_it_in_its_settings(tmp_path):
    tiny_training_set(tmp_path, range(10, 14))
    # A drivable strip through the middle of a 400 m square, as `dataset build` writes it (bits packed per row).
    mask = np.zeros((400, 400), dtype=np.uint8)
    mask[:, 190:210] = 1
    save_file({"drivable": np.packbits(mask, axis=1)}, str(tmp_path / "train" / "drivable.safetensors"),
              metadata={"x0": "-20.0", "y0": "-20.0", "res_m": "0.1"})
    out = tmp_path / "m.pt"
    argv = ["train", "--config", str(tmp_path / "cfg.json"), "--samples", str(tmp_path / "train"), "--epochs", "1",
            "--rotate", "--translate-m", "1.0", "--checkpoint-min", "0", "--log", str(out) + ".log", "-o", str(out)]
    assert cli.main(argv + ["--offroad-weight", "1.0"]) == 0
    log = open(str(out) + ".log").read()
    assert "off-road penalty: weight 1.0, margin 0.5 m, 1 drivable fields" in log
    epoch = [l for l in log.splitlines() if l.startswith("epoch ")][-1]
    assert float(epoch.split("off-road ")[1].split(")")[0]) > 0.0
    state = torch.load(str(out) + ".state.pt", weights_only=True)
    assert state["settings"]["offroad_weight"] == 1.0
    with pytest.raises(SystemExit, match="offroad_weight"):
        cli.main(argv + ["--epochs", "2", "--resume-state", "auto", "--offroad-weight", "2.0"])
    os.remove(tmp_path / "train" / "drivable.safetensors")
    with pytest.raises(SystemExit, match="drivable.safetensors is missing"):
        cli.main(argv + ["--offroad-weight", "1.0", "-o", str(tmp_path / "n.pt")])


def test_only_agents_recorded_over_the_whole_horizon_are_penalised(tmp_path):
    """A vehicle whose record ends early may be leaving the mapped area: its forecasts there are not penalised."""
    from types import SimpleNamespace
    from trajgraph_ref.train import OffroadFrames, collate
    raw = copy.deepcopy(config("golden_hg").raw)
    raw["variant"]["map_ae"] = False
    cfg = parse_config(raw)
    g = next(g for g in (random_graph(cfg, s, agents=8, segments=30) for s in range(1, 60)) if len(g["rb.cur"]) >= 2)
    n = len(g["rb.cur"])
    mask = np.ones_like(g["rb.gt_mask"])
    mask[0, 6:] = 0  # agent 0's record ends half-way
    g = dict(g, **{"rb.gt_mask": mask})
    os.makedirs(tmp_path / "d")
    save_graph(str(tmp_path / "d" / "sample-000000.safetensors"), g)
    road = np.zeros((400, 400), dtype=np.uint8)
    road[:, 190:210] = 1
    save_file({"drivable": np.packbits(road, axis=1)}, str(tmp_path / "d" / "drivable.safetensors"),
              metadata={"x0": "-20.0", "y0": "-20.0", "res_m": "0.1"})
    frames = OffroadFrames([str(tmp_path / "d" / "sample-000000.safetensors")])
    frames.keep(0, g)
    a = SimpleNamespace(rotate=False, translate_m=0.0, seed=1, offroad_margin_m=0.5)
    gg = collate([g])
    traj = torch.zeros((n, cfg.num_modes, cfg.future_steps, 2))  # x = 0 m, on the strip (-1 m to 1 m)
    base = frames.loss(a, traj, gg, [g], [0], 0, 0, 1)
    far = traj.clone()
    far[0] += 50.0  # the early-ending agent far off the road: no change
    assert frames.loss(a, far, gg, [g], [0], 0, 0, 1).item() == base.item()
    far[1] += 50.0  # a fully recorded one: penalised
    assert frames.loss(a, far, gg, [g], [0], 0, 0, 1).item() > base.item() + 1.0
