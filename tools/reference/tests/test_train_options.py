"""The trainer's options: scene augmentation, the CE score loss, relaxed winner-takes-all, and resumable training."""

import copy
import json
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import config, tiny_training_set
from trajgraph_ref import cli, train
from trajgraph_ref.config import GEOM_EDGE_DIM, NODE_TYPES, parse_config
from trajgraph_ref.graphio import edge_attr_name, edge_index_name, save_graph, validate_graph
from trajgraph_ref.losses import LossOptions, best_mode, compute_losses
from trajgraph_ref.model import init_model
from trajgraph_ref.random_graph import random_graph
from trajgraph_ref.train import transform_scene


def no_ma(name):
    raw = copy.deepcopy(config(name).raw)
    raw["variant"]["map_ae"] = False
    return parse_config(raw)


def moved_keys(cfg, g):
    """The tensors a rigid motion of the scene changes."""
    keys = {f"{t}.x" for t in NODE_TYPES} | {k for k in ("rb.anchor_xy", "rb.gt_xy", "nrb.gt_xy") if k in g}
    return keys | {edge_attr_name(r.key) for r in cfg.all_relations() if r.edge_dim == GEOM_EDGE_DIM}


# ---- augmentation ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
@pytest.mark.parametrize("seed", [1, 2, 5])
def test_rotation_and_back_is_the_identity_and_touches_only_geometry(name, seed):
    cfg = no_ma(name)
    g = random_graph(cfg, seed, agents=10, segments=80)
    rot = transform_scene(cfg, g, 1.1, (0.0, 0.0))
    validate_graph(rot, cfg)
    back = transform_scene(cfg, rot, -1.1, (0.0, 0.0))
    assert set(rot) == set(g) == set(back)
    moved = moved_keys(cfg, g)
    for k in g:
        if k in moved:
            assert rot[k].dtype == g[k].dtype and rot[k].shape == g[k].shape, k
            # 1e-5, or two float32 roundings for the odd value above 128 m.
            np.testing.assert_allclose(back[k], g[k], rtol=2.4e-7, atol=1e-5, err_msg=k)
        else:
            assert rot[k] is g[k] or np.array_equal(rot[k], g[k]), f"{k} changed"
    # The rotation really moved the geometry; SSG features are not geometric.
    for k in ("rb.x", "m.x", "rb.gt_xy", edge_attr_name("m__suc1__m")):
        if len(g[k]):
            assert not np.allclose(rot[k], g[k], atol=1e-3), f"{k} did not move"
    if cfg.social == "ssg":
        assert edge_attr_name("rb__ssg__rb") not in moved


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_geometric_edge_features_stay_p_src_minus_p_dst(name):
    cfg = no_ma(name)
    g = random_graph(cfg, 3, agents=12, segments=100, allow_empty=False)
    out = transform_scene(cfg, g, -2.3, (7.5, -3.0))
    pos = {t: out[f"{t}.x"][:, :2].astype(np.float64) for t in NODE_TYPES}
    checked = 0
    for r in cfg.all_relations():
        if r.edge_dim != GEOM_EDGE_DIM:
            continue
        ei, attr = out[edge_index_name(r.key)], out[edge_attr_name(r.key)]
        d = pos[r.src][ei[0]] - pos[r.dst][ei[1]]
        np.testing.assert_allclose(attr[:, 1:], d, rtol=0, atol=1e-4, err_msg=r.key)
        np.testing.assert_allclose(attr[:, 0], np.linalg.norm(d, axis=1), rtol=0, atol=1e-4, err_msg=r.key)
        checked += ei.shape[1]
    assert checked > 100
    for k in ("suc", "pre"):
        assert out[edge_index_name(f"rb__{k}__rb")].shape[1] > 0
    assert out[edge_index_name("m__suc1__m")].shape[1] > 0
    # Velocities and map directions rotate only; positions rotate and shift.
    c, s = math.cos(-2.3), math.sin(-2.3)
    for t in NODE_TYPES:
        x0, x1 = g[f"{t}.x"].astype(np.float64), out[f"{t}.x"].astype(np.float64)
        for cols, shift in (((0, 1), (7.5, -3.0)), ((2, 3), (0.0, 0.0))):
            u, v = x0[:, cols[0]], x0[:, cols[1]]
            want = np.stack([c * u - s * v + shift[0], s * u + c * v + shift[1]], axis=1)
            np.testing.assert_allclose(x1[:, list(cols)], want, rtol=0, atol=1e-4)


def test_augmentation_is_seeded_per_position():
    cfg = no_ma("golden_hg")
    g = random_graph(cfg, 1, agents=6, segments=30)
    args = lambda **kw: type("A", (), {"seed": 1, "rotate": True, "translate_m": 2.0, **kw})()
    a1 = train.augment(cfg, g, args(), 0, 3)
    a2 = train.augment(cfg, g, args(), 0, 3)
    a3 = train.augment(cfg, g, args(), 0, 4)
    assert all(np.array_equal(a1[k], a2[k]) for k in g)
    assert not np.array_equal(a1["rb.x"], a3["rb.x"])
    assert train.augment(cfg, g, args(rotate=False, translate_m=0.0), 0, 3) is g


# ---- losses ----------------------------------------------------------------------------------------------------
def outputs(name, seed):
    cfg = no_ma(name)
    model = init_model(cfg, seed)
    g = random_graph(cfg, seed, agents=10, segments=60)
    with torch.no_grad():
        return cfg, model(g), g


def valid_parts(cfg, out, g, t):
    mask = torch.from_numpy(g[f"{t}.gt_mask"].astype(bool))
    v = mask.any(1)
    traj, gt, mask = out[f"traj_{t}"][v], torch.from_numpy(g[f"{t}.gt_xy"])[v], mask[v]
    return traj, out[f"score_{t}"][v], out[f"prob_{t}"][v], gt, mask


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_default_losses_are_model_md_section_6(name):
    cfg, out, g = outputs(name, 2)
    a = compute_losses(cfg, out, g)
    b = compute_losses(cfg, out, g, LossOptions("hinge", 0.0))
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_ce_score_loss_is_minus_log_of_the_engines_probability_of_the_best_mode(name):
    cfg, out, g = outputs(name, 3)
    nll, n = 0.0, 0
    for t in ("rb", "nrb"):
        traj, _, prob, gt, mask = valid_parts(cfg, out, g, t)
        k_star = best_mode(traj, gt, mask)
        nll -= float(prob[torch.arange(len(k_star)), k_star].log().sum())
        n += len(k_star)
    ce = compute_losses(cfg, out, g, LossOptions("ce"))
    hinge = compute_losses(cfg, out, g, LossOptions("hinge"))
    both = compute_losses(cfg, out, g, LossOptions("both"))
    assert abs(float(ce["score"]) - nll / n) < 1e-5
    assert abs(float(both["score"]) - float(ce["score"]) - float(hinge["score"])) < 1e-5
    assert torch.equal(ce["reg"], hinge["reg"]) and torch.equal(ce["yaw"], hinge["yaw"])


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_relaxed_wta_weights_the_other_modes_by_eps(name):
    cfg, out, g = outputs(name, 4)
    eps, k = 0.1, cfg.num_modes
    total, n = 0.0, 0
    for t in ("rb", "nrb"):
        traj, _, _, gt, mask = valid_parts(cfg, out, g, t)
        k_star = best_mode(traj, gt, mask)
        m = mask.double()
        for a in range(len(k_star)):
            per = [float((F.smooth_l1_loss(traj[a, j].double(), gt[a].double(), reduction="none").sum(-1) * m[a]).sum()
                         / (2 * m[a].sum())) for j in range(k)]
            best = per[int(k_star[a])]
            total += (1 - eps) * best + eps / (k - 1) * (sum(per) - best)
        n += len(k_star)
    got = compute_losses(cfg, out, g, LossOptions("hinge", eps))
    assert abs(float(got["reg"]) - total / n) < 1e-5
    # eps 0 through the relaxed code path would equal the winner-takes-all term: compare via tiny eps.
    tiny = compute_losses(cfg, out, g, LossOptions("hinge", 1e-9))
    assert abs(float(tiny["reg"]) - float(compute_losses(cfg, out, g)["reg"])) < 1e-5


@pytest.mark.parametrize("name", ["golden_full", "golden_hg"])
def test_walker_weight_counts_each_nrb_agent_w_times(name):
    cfg, out, g = outputs(name, 4)
    eps, w, k = 0.05, 3.0, cfg.num_modes
    reg, nll, n = {}, {}, {}
    for t in ("rb", "nrb"):
        traj, _, prob, gt, mask = valid_parts(cfg, out, g, t)
        k_star = best_mode(traj, gt, mask)
        m = mask.double()
        reg[t] = nll[t] = 0.0
        for a in range(len(k_star)):
            per = [float((F.smooth_l1_loss(traj[a, j].double(), gt[a].double(), reduction="none").sum(-1) * m[a]).sum()
                         / (2 * m[a].sum())) for j in range(k)]
            best = per[int(k_star[a])]
            reg[t] += (1 - eps) * best + eps / (k - 1) * (sum(per) - best)
            nll[t] -= float(prob[a, k_star[a]].log())
        n[t] = len(k_star)
    assert n["rb"] > 0 and n["nrb"] > 0
    got = compute_losses(cfg, out, g, LossOptions("ce", eps, w))
    den = n["rb"] + w * n["nrb"]
    assert abs(float(got["reg"]) - (reg["rb"] + w * reg["nrb"]) / den) < 1e-5
    assert abs(float(got["score"]) - (nll["rb"] + w * nll["nrb"]) / den) < 1e-5
    # The weight moves the mean towards the walkers' own: it is not the plain mean.
    plain = compute_losses(cfg, out, g, LossOptions("ce", eps))
    assert abs(float(plain["reg"]) - (reg["rb"] + reg["nrb"]) / (n["rb"] + n["nrb"])) < 1e-5
    assert float(got["reg"]) != float(plain["reg"])
    with pytest.raises(ValueError, match="nrb_weight"):
        LossOptions("ce", eps, 0.0)


def test_trainer_takes_the_walker_weight_into_its_log_and_settings(tmp_path):
    tiny_training_set(tmp_path, range(3, 7))
    out = tmp_path / "m.pt"
    argv = ["train", "--config", str(tmp_path / "cfg.json"), "--samples", str(tmp_path / "train"), "--epochs", "1",
            "--checkpoint-min", "0", "--log", str(out) + ".log", "-o", str(out)]
    assert cli.main(argv + ["--nrb-weight", "2.5"]) == 0
    assert "walker weight 2.5" in open(str(out) + ".log").read()
    assert torch.load(str(out) + ".state.pt", weights_only=True)["settings"]["nrb_weight"] == 2.5
    with pytest.raises(SystemExit, match="nrb_weight"):
        cli.main(argv + ["--epochs", "2", "--resume-state", "auto", "--nrb-weight", "1.5"])
    # Left at 1 the setting is not recorded, so that states written before the option resume.
    plain = tmp_path / "p.pt"
    assert cli.main(argv[:-1] + [str(plain)]) == 0
    assert "nrb_weight" not in torch.load(str(plain) + ".state.pt", weights_only=True)["settings"]


@pytest.mark.parametrize("seed,t", [(1, "rb"), (4, "nrb")])
def test_relaxed_wta_trains_every_head_and_pure_wta_only_winners(seed, t):
    cfg, out, g = outputs("golden_hg", seed)
    traj, _, _, gt, mask = valid_parts(cfg, out, g, t)
    winners = set(best_mode(traj, gt, mask).tolist())
    model = init_model(cfg, seed)

    def trained_heads(eps):
        model.zero_grad()
        compute_losses(cfg, model(g), g, LossOptions("ce", eps))["reg"].backward()
        return {k for k, h in enumerate(model.heads[t])
                if h.traj[2].weight.grad is not None and float(h.traj[2].weight.grad.abs().sum()) > 0}

    assert 0 < len(winners) < cfg.num_modes
    assert trained_heads(0.0) == winners
    assert trained_heads(0.05) == set(range(cfg.num_modes))


# ---- the trainer, end to end --------------------------------------------------------------------------------------
@pytest.fixture()
def data(tmp_path):
    raw = copy.deepcopy(no_ma("golden_hg").raw)
    raw["train"]["batch"] = 12
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(raw))
    cfg = parse_config(raw)
    for split, seeds in (("train", range(10, 18)), ("val", range(30, 34))):
        os.makedirs(tmp_path / split)
        for i, s in enumerate(seeds):
            g = random_graph(cfg, s, agents=8, segments=40)
            save_graph(str(tmp_path / split / f"sample-{i:06d}.safetensors"), g)
    return tmp_path


def run_train(d, out, *extra):
    argv = ["train", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--val", str(d / "val"),
            "--val-max", "3", "--epochs", "2", "--seed", "1", "--rotate", "--translate-m", "1.0",
            "--checkpoint-min", "0", "--log", str(out) + ".log", "-o", str(out), *extra]
    assert cli.main(argv) == 0


def test_training_logs_settings_and_validation_and_resumes_exactly(data, monkeypatch):
    ref = data / "ref.pt"
    run_train(data, ref)
    # Each epoch line gives the rate that epoch trained at, not the one the schedule moves on to.
    halved = data / "halved.pt"
    run_train(data, halved, "--lr-step-epochs", "1")
    rates = [l.split(", lr ")[1].split(",")[0] for l in open(str(halved) + ".log").read().splitlines()
             if l.startswith("epoch ")]
    assert rates == ["1.00e-03", "5.00e-04"]
    log = open(str(ref) + ".log").read()
    assert "AdamW lr 0.001" in log and "weight decay 0.0001 (decoupled)" in log and "score loss ce" in log
    assert "relaxed WTA eps 0.05" in log and "rotate on" in log and "3 validation scenes (of 4)" in log
    epochs = [l for l in log.splitlines() if l.startswith("epoch ")]
    assert len(epochs) == 2
    for l in epochs:
        for part in ("val all ", "ADE ", "FDE ", "MR ", "(cv ADE "):
            assert part in l
    assert os.path.exists(str(ref) + ".state.pt")

    # Kill a second run in the middle of epoch 2 (after its first state file there), then resume it.
    out = data / "run.pt"
    real = train.save_state

    def dying(path, state):
        real(path, state)
        if state["epoch"] == 1 and state["position"] > 0:
            raise KeyboardInterrupt

    monkeypatch.setattr(train, "save_state", dying)
    with pytest.raises(KeyboardInterrupt):
        run_train(data, out)
    monkeypatch.setattr(train, "save_state", real)
    state = torch.load(str(out) + ".state.pt", weights_only=True)
    assert state["epoch"] == 1 and 0 < state["position"] < 8
    run_train(data, out, "--resume-state", "auto")
    a = torch.load(ref, weights_only=True)
    b = torch.load(out, weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    log2 = open(str(out) + ".log").read()
    assert "resumed from" in log2 and f"scene {state['position']} of 8" in log2
    last = lambda text: [l for l in text.splitlines() if l.startswith("epoch   2/")][-1].split(", lr")[0]
    assert last(log) == last(log2)
    # A state is only resumed with the settings that wrote it.
    with pytest.raises(SystemExit, match="wta_eps"):
        run_train(data, out, "--resume-state", "auto", "--wta-eps", "0.1")


def test_validation_subset_is_evenly_spaced():
    assert train.evenly_spaced(list(range(10)), 4) == [0, 3, 6, 9]
    assert train.evenly_spaced(list(range(10)), 1) == [0]
    assert train.evenly_spaced(list(range(3)), 5) == [0, 1, 2]
    assert train.evenly_spaced(list(range(3)), None) == [0, 1, 2]


def test_training_decreases_the_loss(data):
    out = data / "m.pt"
    argv = ["train", "--config", str(data / "cfg.json"), "--samples", str(data / "train"), "--epochs", "6",
            "--lr", "0.01", "--log", str(out) + ".log", "-o", str(out)]
    assert cli.main(argv) == 0
    losses = [float(l.split("loss ")[1].split()[0]) for l in open(str(out) + ".log") if l.startswith("epoch ")]
    assert len(losses) == 6 and losses[-1] < losses[0]


def test_warmup_ramps_the_first_steps_and_then_trains_at_the_schedules_rate(data):
    """--warmup-steps N: step k of the run's first epoch trains at lr * k / N. N = 1 is no warm-up (bit-identical
    weights); a warm-up longer than the run moves the weights far less than the full rate does, and the schedule
    is untouched by it (the next epoch's rate, the state's)."""
    ref = data / "ref.pt"
    run_train(data, ref)
    one = data / "one.pt"
    run_train(data, one, "--warmup-steps", "1")
    a, b = torch.load(ref, weights_only=True), torch.load(one, weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    init = init_model(parse_config(json.loads((data / "cfg.json").read_text())), 1).state_dict()
    long = data / "long.pt"
    run_train(data, long, "--warmup-steps", "100000", "--epochs", "1", "--lr-step-epochs", "1")
    c = torch.load(long, weights_only=True)
    run_train(data, data / "full.pt", "--epochs", "1", "--lr-step-epochs", "1")
    f = torch.load(data / "full.pt", weights_only=True)
    moved = lambda w: sum(float((w[k] - init[k]).abs().sum()) for k in init)
    assert 0.0 < moved(c) < 0.01 * moved(f)
    log = open(str(long) + ".log").read()
    assert "linear warm-up over the first 100000 steps of epoch 1" in log
    state = torch.load(str(long) + ".state.pt", weights_only=True)
    assert state["optimizer"]["param_groups"][0]["lr"] == pytest.approx(5e-4)   # halved after epoch 1, not ramped
    assert state["settings"]["warmup_steps"] == 100000 and state["warmup_epoch"] == 0
    with pytest.raises(SystemExit, match="at least 0"):
        run_train(data, data / "bad.pt", "--warmup-steps", "-1")
