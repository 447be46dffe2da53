"""The map autoencoder: decoder shapes, pretraining, the saved encoder in the full model, and the trainer's frozen,
cached encoder (`train --map-encoder`)."""

import copy
import json
import os

import numpy as np
import pytest
import torch

from conftest import config
from trajgraph_ref import cli, map_ae
from trajgraph_ref.config import parse_config
from trajgraph_ref.graphio import pack_patches, save_graph
from trajgraph_ref.losses import LossOptions, compute_losses
from trajgraph_ref.map_ae import MapAutoencoder, cache_zmap, held_out_mse, load_map_encoder, train_epoch
from trajgraph_ref.model import ZMAP_KEY, init_model
from trajgraph_ref.random_graph import random_graph
from trajgraph_ref.train import collate, transform_scene


def banded_patches(cfg, n, seed):
    """`n` bit-packed patches, each channel one random band of columns (or rows): structure a small latent holds."""
    rng = np.random.default_rng(seed)
    p, c = cfg.ma_patch_px, cfg.ma_channels
    lo = rng.integers(0, p // 2, size=(n, c, 1))
    band = (np.arange(p) >= lo) & (np.arange(p) < lo + rng.integers(2, p // 2, size=(n, c, 1)))
    bits = np.broadcast_to(band[:, :, None, :], (n, c, p, p)).copy()
    flip = rng.random(n) < 0.5
    bits[flip] = bits[flip].transpose(0, 1, 3, 2)
    return pack_patches(bits)


def pretrained(cfg, seed=3):
    """An autoencoder after a few steps, with BatchNorm running statistics away from their initial 0 / 1."""
    torch.manual_seed(seed)
    ae = MapAutoencoder(cfg)
    opt = torch.optim.Adam(ae.parameters(), lr=1e-3)
    train_epoch(ae, opt, banded_patches(cfg, 24, seed), 8, np.random.default_rng(seed))
    return ae


# ---- the decoder -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["golden_full", "golden_mixed", "paper"])
def test_decoder_mirrors_the_encoder_back_to_the_patch(name):
    cfg = config(name)
    ae = MapAutoencoder(cfg).eval()
    n = len(cfg.ma_layers)
    assert len(ae.map_decoder.blocks) == n
    # n - 1 deconv + BN + ReLU layers, then a deconv with tanh and no BN (paper: 5 + 1 for six encoder layers).
    assert [hasattr(b, "bn") for b in ae.map_decoder.blocks] == [True] * (n - 1) + [False]
    x = torch.from_numpy(np.unpackbits(banded_patches(cfg, 2, 1), axis=-1).astype(np.float32) * 2 - 1)
    with torch.no_grad():
        z = ae.map_encoder(x)
        y = ae.map_decoder(z)
    assert z.shape == (2, cfg.latent_dim)
    assert y.shape == (2, cfg.ma_channels, cfg.ma_patch_px, cfg.ma_patch_px)
    assert float(y.abs().max()) < 1.0
    if name == "paper":
        assert x.shape == (2, 10, 128, 128) and cfg.latent_dim == 128 and n == 6


# ---- pretraining -------------------------------------------------------------------------------------------------
def test_a_few_pretraining_steps_reduce_the_mse():
    cfg = config("golden_full")
    packed = banded_patches(cfg, 32, 7)
    torch.manual_seed(1)
    ae = MapAutoencoder(cfg)
    opt = torch.optim.Adam(ae.parameters(), lr=5e-3)
    before = held_out_mse(ae, packed)
    rng = np.random.default_rng(1)
    for _ in range(8):  # 32 steps of 8 patches
        train_epoch(ae, opt, packed, 8, rng)
    after = held_out_mse(ae, packed)
    # From about 1 (untrained) to below the mean image's error.
    assert after < 0.75 * before and after < held_out_mse(ae, packed, map_ae.mean_image(packed)), (before, after)


@pytest.fixture()
def ma_data(tmp_path):
    """A small MA config (golden_full, batch 12) and random MA scenes written as sample files."""
    raw = copy.deepcopy(config("golden_full").raw)
    raw["train"]["batch"] = 12
    cfg_path = tmp_path / "cfg.json"
    cfg_path.write_text(json.dumps(raw))
    cfg = parse_config(raw)
    for split, seeds in (("train", range(10, 16)), ("val", range(30, 32))):
        os.makedirs(tmp_path / split)
        for i, s in enumerate(seeds):
            save_graph(str(tmp_path / split / f"sample-{i:06d}.safetensors"), random_graph(cfg, s, agents=6, segments=30))
    return tmp_path, cfg


def run_pretrain(d, out, *extra):
    argv = ["pretrain-ma", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--patches", "60",
            "--epochs", "2", "--batch", "16", "--lr", "2e-3", "--seed", "1", "--log", str(out) + ".log", "-o",
            str(out), *extra]
    assert cli.main(argv) == 0


def test_pretrain_command_writes_the_encoder_under_the_full_models_names_and_resumes(ma_data):
    d, cfg = ma_data
    out = d / "ma.pt"
    run_pretrain(d, out)
    log = open(str(out) + ".log").read()
    assert "60 of " in log and "Adam lr 0.002" in log and "paper: 100 epochs" in log
    epochs = [l for l in log.splitlines() if l.startswith("epoch ")]
    assert len(epochs) == 2 and all("train MSE" in l and "held-out MSE" in l for l in epochs)
    sd = torch.load(out, weights_only=True)
    model = init_model(cfg, 1)
    enc_keys = {k for k in model.state_dict() if k.startswith("map_encoder.")}
    assert {k for k in sd if k.startswith("map_encoder.")} == enc_keys
    assert all(k.startswith("map_encoder.") or k.startswith("map_decoder.") for k in sd)
    assert any(k.startswith("map_decoder.") for k in sd)
    # Strict for the encoder part: nothing unexpected, and only non-encoder tensors missing.
    res = model.load_state_dict({k: v for k, v in sd.items() if k.startswith("map_encoder.")}, strict=False)
    assert not res.unexpected_keys and not (set(res.missing_keys) & enc_keys)
    enc = load_map_encoder(cfg, str(out))
    assert all(torch.equal(v, sd["map_encoder." + k]) for k, v in enc.state_dict().items())
    # An encoder of another layer list is refused.
    with pytest.raises(SystemExit, match="does not fit"):
        load_map_encoder(config("golden_mixed"), str(out))
    # Resuming after epoch 2 for a third epoch gives what three epochs in one go give.
    run_pretrain(d, out, "--epochs", "3", "--resume-state", "auto")
    three = d / "three.pt"
    run_pretrain(d, three, "--epochs", "3")
    a, b = torch.load(out, weights_only=True), torch.load(three, weights_only=True)
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(SystemExit, match="batch"):
        run_pretrain(d, out, "--epochs", "4", "--resume-state", "auto", "--batch", "8")


# ---- the frozen encoder and the z_map cache ------------------------------------------------------------------------
def model_with_pretrained_encoder(cfg):
    model = init_model(cfg, 2)
    model.map_encoder.load_state_dict(pretrained(cfg).map_encoder.state_dict(), strict=True)
    model.map_encoder.freeze()
    return model


@pytest.mark.parametrize("name", ["golden_full", "golden_mixed"])
def test_cached_zmap_gives_the_uncached_outputs(name):
    cfg = config(name)
    model = model_with_pretrained_encoder(cfg)
    model.eval()
    graphs = [random_graph(cfg, s, agents=8, segments=40) for s in (1, 2)]
    cached = [cache_zmap(model.map_encoder, g) for g in graphs]
    for c in cached:
        assert not any(k.endswith(".patch") for k in c)
        assert all(c[ZMAP_KEY.format(t)].shape == (len(c[f"{t}.x"]), cfg.latent_dim) for t in ("rb", "nrb"))
    pairs = [(g, c) for g, c in zip(graphs, cached)]
    # Also through collate and the rotation/translation augmentation (z_map is heading-up, hence unchanged).
    pairs.append((collate(graphs), collate(cached)))
    pairs.append((transform_scene(cfg, graphs[0], 0.9, (3.0, -2.0)), transform_scene(cfg, cached[0], 0.9, (3.0, -2.0))))
    with torch.no_grad():
        for g, c in pairs:
            want, got = model(g), model(c)
            for k in want:
                torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-5, msg=k)


def test_frozen_encoder_is_unchanged_by_a_training_step():
    cfg = config("golden_full")
    model = model_with_pretrained_encoder(cfg)
    model.train()
    assert not model.map_encoder.training and all(not m.training for m in model.map_encoder.modules())
    assert model.map_ctx["rb"][0].training
    before = {k: v.clone() for k, v in model.map_encoder.state_dict().items()}
    others = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("map_ctx.")}
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    g = random_graph(cfg, 4, agents=8, segments=40)
    for graph in (g, cache_zmap(model.map_encoder, g)):  # the encoder runs (uncached), then the cache is used
        opt.zero_grad()
        compute_losses(cfg, model(graph), graph, LossOptions("ce", 0.05))["total"].backward()
        assert all(p.grad is None for p in model.map_encoder.parameters())
        opt.step()
    assert all(torch.equal(v, before[k]) for k, v in model.map_encoder.state_dict().items())
    assert any(not torch.equal(v, others[k]) for k, v in model.state_dict().items() if k in others)
    # The check has teeth: an encoder that is not frozen updates its BatchNorm statistics in training mode.
    loose = init_model(cfg, 2)
    loose.train()
    mean0 = loose.map_encoder.blocks[0].bn.running_mean.clone()
    loose(g)
    assert not torch.equal(loose.map_encoder.blocks[0].bn.running_mean, mean0)


def test_train_with_map_encoder_end_to_end(ma_data):
    d, cfg = ma_data
    ma = d / "ma.pt"
    run_pretrain(d, ma, "--epochs", "1")
    out = d / "m.pt"
    base = ["train", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--val", str(d / "val"),
            "--epochs", "1", "--rotate", "--checkpoint-min", "0", "-o", str(out)]
    with pytest.raises(SystemExit, match="--map-encoder"):
        cli.main(base)
    assert cli.main(base + ["--map-encoder", str(ma), "--log", str(out) + ".log"]) == 0
    log = open(str(out) + ".log").read()
    assert "frozen, eval-mode BatchNorm" in log and "cached at load" in log and "val all " in log
    # The trained model carries the pretrained encoder unchanged and loads strictly.
    sd, enc = torch.load(out, weights_only=True), torch.load(ma, weights_only=True)
    assert all(torch.equal(sd[k], v) for k, v in enc.items() if k.startswith("map_encoder."))
    init_model(cfg, 1).load_state_dict(sd, strict=True)
    # A training state is tied to its encoder.
    other = d / "other.pt"
    run_pretrain(d, other, "--epochs", "1", "--seed", "2")
    with pytest.raises(SystemExit, match="map_encoder"):
        cli.main(base + ["--epochs", "2", "--map-encoder", str(other), "--resume-state", "auto"])
    # --map-encoder on a configuration without MA is refused.
    raw = json.loads((d / "cfg.json").read_text())
    raw["variant"]["map_ae"] = False
    (d / "no_ma.json").write_text(json.dumps(raw))
    with pytest.raises(SystemExit, match="no map autoencoder"):
        cli.main(["train", "--config", str(d / "no_ma.json"), "--samples", str(d / "train"), "--epochs", "1",
                  "--map-encoder", str(ma), "-o", str(d / "x.pt")])


def test_zmap_disk_cache_is_reused_and_gives_the_same_training(ma_data):
    """--zmap-cache: the first run writes one latent file per scene, a second run reads every scene from them
    (the log says so) and trains to the same weights; a file that does not fit its scene is refused."""
    d, cfg = ma_data
    ma = d / "ma.pt"
    run_pretrain(d, ma, "--epochs", "1")
    cache = d / "zcache"
    runs = []
    for name in ("a", "b"):
        out = d / f"{name}.pt"
        argv = ["train", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--val", str(d / "val"),
                "--epochs", "1", "--checkpoint-min", "0", "--map-encoder", str(ma), "--zmap-cache", str(cache),
                "--log", str(out) + ".log", "-o", str(out)]
        assert cli.main(argv) == 0
        runs.append((out, open(str(out) + ".log").read(), argv))
    (digest,) = os.listdir(cache)
    files = sorted(os.listdir(cache / digest))
    assert len(files) == 8 and all(f.endswith(".npz") for f in files)  # 6 training and 2 validation scenes
    assert "0 of the 8 scenes read from" in runs[0][1] and "8 of the 8 scenes read from" in runs[1][1]
    a, b = (torch.load(r[0], weights_only=True) for r in runs)
    assert all(torch.equal(a[k], b[k]) for k in a)
    # The cached latents are the encoder's own.
    g = load_graph_for_test(d, cfg)
    enc = load_map_encoder(cfg, str(ma))
    direct = cache_zmap(enc, g)
    again, hit = map_ae.cache_zmap_on_disk(enc, g, str(cache), digest)
    assert hit and all(np.array_equal(direct[ZMAP_KEY.format(t)], again[ZMAP_KEY.format(t)]) for t in ("rb", "nrb"))
    # A corrupted (wrong-shaped) file is an error naming it.
    with np.load(cache / digest / files[0]) as z:
        bad = {t: z[t][:, :3] for t in z.files}
    np.savez(cache / digest / files[0], **bad)
    with pytest.raises(SystemExit, match="remove the file"):
        cli.main(runs[1][2])


def load_graph_for_test(d, cfg):
    from trajgraph_ref.graphio import load_graph
    return load_graph(str(d / "train" / "sample-000000.safetensors"), cfg)


def test_init_from_takes_the_shared_tensors_of_another_configuration(ma_data):
    """--init-from: an MA model started from a model without MA gets all of that model's tensors; only map_ctx
    (and the encoder, from --map-encoder) keep other values; a checkpoint sharing nothing is refused, and so is
    combining it with --resume."""
    d, cfg = ma_data
    ma = d / "ma.pt"
    run_pretrain(d, ma, "--epochs", "1")
    raw = json.loads((d / "cfg.json").read_text())
    raw["variant"]["map_ae"] = False
    no_ma = parse_config(raw)
    src = init_model(no_ma, 7).state_dict()
    torch.save(src, d / "no_ma.pt")
    out = d / "m.pt"
    base = ["train", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--epochs", "1",
            "--checkpoint-min", "0", "--map-encoder", str(ma), "--lr", "0", "--weight-decay", "0"]
    assert cli.main(base + ["--init-from", str(d / "no_ma.pt"), "--log", str(out) + ".log", "-o", str(out)]) == 0
    log = open(str(out) + ".log").read()
    assert f"initialised {len(src)} of " in log and "map_ctx" in log and "0 of its tensors unused" in log
    got = torch.load(out, weights_only=True)
    # lr 0: every taken tensor is still the source's (BatchNorm-free model; LayerNorm weights have gradients only).
    assert all(torch.equal(got[k], v) for k, v in src.items())
    # map_ctx is not in the checkpoint: it keeps the run's own initialisation (seed 1).
    fresh = init_model(cfg, 1).state_dict()
    assert all(torch.equal(got[k], fresh[k]) for k in got if k.startswith("map_ctx."))
    torch.save({"nothing.weight": torch.zeros(3)}, d / "junk.pt")
    with pytest.raises(SystemExit, match="none of its 1 tensors"):
        cli.main(base + ["--init-from", str(d / "junk.pt"), "-o", str(d / "j.pt")])
    with pytest.raises(SystemExit, match="--init-from starts a new run"):
        cli.main(base + ["--init-from", str(d / "no_ma.pt"), "--resume", str(out), "-o", str(d / "k.pt")])


def test_ctx_passthrough_starts_the_ma_model_with_its_sources_outputs(ma_data):
    """--ctx-passthrough: an MA model that takes every shared tensor of a model without MA and sets map_ctx to a
    pass-through gives that model's outputs (up to rounding) whatever z_map is, also with LayerNorm weights far
    from their initial 1 / 0 (the shift must cover gamma * sqrt(h - 1) - beta). The CLI logs it and refuses it for
    a configuration without MA."""
    from trajgraph_ref.train import passthrough_map_ctx
    d, cfg = ma_data
    raw = json.loads((d / "cfg.json").read_text())
    raw["variant"]["map_ae"] = False
    no_ma = parse_config(raw)
    src = init_model(no_ma, 7).eval()
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for name, p in src.named_parameters():
            if ".norms." in name:
                p.copy_(torch.randn(p.shape, generator=gen) * (2.0 if name.endswith("weight") else 3.0))
    model = init_model(cfg, 1)
    model.load_state_dict(src.state_dict(), strict=False)
    passthrough_map_ctx(model)
    model.eval()
    g = load_graph_for_test(d, cfg)
    rng = np.random.default_rng(2)
    with torch.no_grad():
        want = src(g)
        for z_scale in (0.0, 1.0, 100.0):
            gz = dict(g)
            for t in ("rb", "nrb"):
                n = np.asarray(g[f"{t}.x"]).shape[0]
                gz[ZMAP_KEY.format(t)] = (rng.standard_normal((n, cfg.latent_dim)) * z_scale).astype(np.float32)
            got = model(gz)
            for k, v in want.items():
                assert torch.allclose(got[k], v, rtol=1e-4, atol=1e-4), (k, z_scale)
    # Without the shift map_ctx's ReLU cuts the negative features: the check above can fail.
    bare = init_model(cfg, 1)
    bare.load_state_dict(model.state_dict())
    with torch.no_grad():
        for seq in bare.map_ctx.values():
            seq[0].bias.zero_()
            seq[2].bias.zero_()
        bare.eval()
        assert any(not torch.allclose(bare(g)[k], v, rtol=1e-4, atol=1e-4) for k, v in want.items())
    ma = d / "ma.pt"
    run_pretrain(d, ma, "--epochs", "1")
    torch.save(src.state_dict(), d / "no_ma.pt")
    out = d / "p.pt"
    base = ["train", "--config", str(d / "cfg.json"), "--samples", str(d / "train"), "--epochs", "1",
            "--checkpoint-min", "0", "--map-encoder", str(ma), "--lr", "0", "--weight-decay", "0"]
    assert cli.main(base + ["--init-from", str(d / "no_ma.pt"), "--ctx-passthrough", "--log", str(out) + ".log",
                            "-o", str(out)]) == 0
    assert "map_ctx set to pass its features through" in open(str(out) + ".log").read()
    got = torch.load(out, weights_only=True)
    assert torch.equal(got["map_ctx.rb.2.weight"], torch.eye(cfg.hidden))
    (d / "no_ma.json").write_text(json.dumps(raw))
    with pytest.raises(SystemExit, match="no map autoencoder"):
        cli.main(["train", "--config", str(d / "no_ma.json"), "--samples", str(d / "train"), "--epochs", "1",
                  "--ctx-passthrough", "-o", str(d / "q.pt")])


def test_ctx_passthrough_command_resets_only_the_given_types(ma_data):
    """`ctx-passthrough --types nrb`: the walkers' map_ctx becomes the pass-through (their outputs no longer depend
    on their z_map), every other tensor is the checkpoint's; an unknown type or a configuration without MA is
    refused."""
    d, cfg = ma_data
    src = init_model(cfg, 3).state_dict()
    torch.save(src, d / "trained.pt")
    out = d / "reset.pt"
    argv = ["ctx-passthrough", "--config", str(d / "cfg.json"), "--checkpoint", str(d / "trained.pt"), "-o", str(out)]
    assert cli.main(argv + ["--types", "nrb"]) == 0
    got = torch.load(out, weights_only=True)
    assert sorted(got) == sorted(src)
    assert all(torch.equal(got[k], v) for k, v in src.items() if not k.startswith("map_ctx.nrb."))
    assert torch.equal(got["map_ctx.nrb.2.weight"], torch.eye(cfg.hidden))
    assert not torch.equal(src["map_ctx.nrb.2.weight"], torch.eye(cfg.hidden))
    model = init_model(cfg, 1)
    model.load_state_dict(got)
    model.eval()
    g = load_graph_for_test(d, cfg)
    outs = []
    with torch.no_grad():
        for z_scale in (0.0, 100.0):
            gz = dict(g)
            for t in ("rb", "nrb"):
                n = np.asarray(g[f"{t}.x"]).shape[0]
                scale = z_scale if t == "nrb" else 1.0
                gz[ZMAP_KEY.format(t)] = (np.ones((n, cfg.latent_dim)) * scale).astype(np.float32)
            outs.append(model(gz))
    nrb_keys = [k for k in outs[0] if k.endswith("_nrb")]
    assert nrb_keys and all(torch.allclose(outs[0][k], outs[1][k], rtol=1e-4, atol=1e-4) for k in nrb_keys)
    with pytest.raises(SystemExit, match="no map_ctx for type"):
        cli.main(argv + ["--types", "bus"])
    raw = json.loads((d / "cfg.json").read_text())
    raw["variant"]["map_ae"] = False
    (d / "no_ma.json").write_text(json.dumps(raw))
    with pytest.raises(SystemExit, match="no map autoencoder"):
        cli.main(["ctx-passthrough", "--config", str(d / "no_ma.json"), "--checkpoint", str(d / "trained.pt"),
                  "--types", "nrb", "-o", str(d / "x.pt")])
