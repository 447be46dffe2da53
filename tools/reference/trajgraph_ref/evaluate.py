"""Reference evaluation: the PyTorch model on `dataset build` samples, with the nuScenes devkit's metric semantics
(docs/model.md section 8), and the comparison with the engine's `trajgraph eval --details`.

    python -m trajgraph_ref eval --config C.json --checkpoint M.pt --samples DIR [--samples DIR ...] [--json] \\
        [--engine-details ENGINE.json]

Per agent with a complete horizon: modes sorted by probability (numpy argsort, flipped), running minima of
ADE / FDE / miss (max distance >= 2 m) at k = 1, 5, 10; off-road rate over all modes with the devkit's smoothing
(duplicate points dropped, `scipy.interpolate.splprep(k=3, s=0.1)`, 200 points) against the sample directory's
drivable mask (10 px/m, pixel row floor(10 y), column floor(10 x); outside the mask counts as off-road).
The constant-velocity baseline extrapolates the current node's position with its velocity feature. The recorded
future itself is judged as a one-mode forecast too ("recorded future": distances 0 by definition): its off-road
rate is how often real traffic leaves the mask, the floor against which a forecast's rate is read.

With --ranking expected-ade the modes are ranked by expected displacement under the model's own mixture instead
(`rank_modes`: rank 1 the least expected ADE to the other modes, weighted by probability; then greedily the mode that
most lowers the expected minimum ADE; ties to the lower mode), written here apart from the engine's
`trajgraph::ranking`. Only the k < K metrics change.

With --engine-details, every agent's metrics must agree within 1e-3 m (miss indicators exactly) and its mode order
must be the same (by probability, modes whose reference probabilities differ by less than 1e-6 may swap; by
expected displacement, from the first rank where the reference's two best candidates' objectives differ by less
than 1e-4 m on: f32 rounding). The
off-road rate is compared in aggregate: the engine smooths with an interpolating cubic spline instead of FITPACK's
smoothing spline, so single paths within centimetres of the drivable edge can be judged differently; the
aggregate must agree within 0.02.
"""

from __future__ import annotations

import glob
import json
import math
import os

import numpy as np
import torch

KS = (1, 5, 10)
MISS_M = 2.0
TOL_M = 1e-3
TOL_PROB = 1e-6
TOL_ORR = 0.02
TOL_RANK_M = 1e-4


def load_mask(path: str):
    from safetensors import safe_open
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
        m = np.unpackbits(f.get_tensor("drivable"), axis=1)
    return m, round(float(meta["x0"]) * 10), round(float(meta["y0"]) * 10)


def off_road(path: np.ndarray, mask) -> bool:
    from scipy.interpolate import splev, splprep
    m, px0, py0 = mask
    _, idx = np.unique(path, axis=0, return_index=True)
    pts = path[np.sort(idx)]
    if len(pts) > 3:
        tck, _ = splprep(pts.T, k=3, s=0.1)
        pts = np.array(splev(np.linspace(0, 1, 200), tck)).T
    cols = np.floor(pts[:, 0] * 10).astype(np.int64) - px0
    rows = np.floor(pts[:, 1] * 10).astype(np.int64) - py0
    inside = (rows >= 0) & (cols >= 0) & (rows < m.shape[0]) & (cols < m.shape[1])
    if not inside.all():
        return True
    return bool((m[rows, cols] == 0).any())


def rank_modes(modes: np.ndarray, prob: np.ndarray) -> tuple[list[int], list[float]]:
    """Modes [K, F, 2] ranked by expected displacement under the mixture `prob` [K] (module docs): the order, and
    per rank the gap between the chosen mode's objective and the runner-up's (inf at the last rank)."""
    k = len(prob)
    total = float(np.sum(prob))
    w = np.asarray(prob, dtype=np.float64) / total if np.isfinite(total) and total > 0 else np.full(k, 1.0 / k)
    m = np.asarray(modes, dtype=np.float64)
    ade = np.linalg.norm(m[:, None] - m[None, :], axis=-1).mean(-1)  # [K, K]: ADE between modes
    best = np.full(k, np.inf)
    left, order, gaps = list(range(k)), [], []
    while left:
        cost = np.array([np.sum(w * np.minimum(best, ade[c])) for c in left])
        i = int(np.argmin(cost))  # the first minimum: the lower mode on ties
        rest = np.delete(cost, i)
        gaps.append(float(rest.min() - cost[i]) if len(rest) else math.inf)
        c = left.pop(i)
        order.append(c)
        best = np.minimum(best, ade[c])
    return order, gaps


def agent_metrics(modes: np.ndarray, prob: np.ndarray, gt: np.ndarray, mask, ranking: str = "probability") -> dict:
    gaps = None
    if ranking == "expected-ade":
        order, gaps = rank_modes(modes, prob)
        order = np.asarray(order)
    else:
        order = np.argsort(prob)[::-1]
    d = np.linalg.norm(modes[order] - gt[None], axis=-1)
    ade = np.minimum.accumulate(d.mean(-1))
    fde = np.minimum.accumulate(d[:, -1])
    miss = np.minimum.accumulate((d.max(-1) >= MISS_M).astype(np.float64))
    at = lambda run: [float(run[min(k, len(run)) - 1]) for k in KS]
    orr = float(np.mean([off_road(m, mask) for m in modes])) if mask is not None else None
    return {"order": [int(o) for o in order], "ade": at(ade), "fde": at(fde), "miss": at(miss), "orr": orr,
            "prob": prob, "gaps": gaps}


def constant_velocity(cfg, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """The constant-velocity baseline [A, F, 2]: current positions [A, 2] extrapolated with velocities [A, 2]."""
    steps = np.arange(1, cfg.future_steps + 1)[:, None] * cfg.step_s
    return pos[:, None, :] + vel[:, None, :] * steps


def scene_rows(cfg, model, g, mask, sample: int, ranking: str = "probability") -> list[dict]:
    """Metric rows of one scene: per agent with a complete horizon, the model's (model 1), the constant-velocity
    baseline's (model 0) and, with a mask, the recorded future's as a one-mode forecast (model 2: distances 0, its
    off-road rate the floor for a forecast's). `mask` None skips the off-road rate and model 2."""
    rows = []
    o = np.asarray(g.get("scene.origin", np.zeros(2)), dtype=np.float64)
    with torch.no_grad():
        out = model(g)
    for t in ("rb", "nrb"):
        if f"{t}.gt_mask" not in g:
            continue
        full = np.asarray(g[f"{t}.gt_mask"]).astype(bool).all(axis=1)
        traj = out[f"traj_{t}"].numpy().astype(np.float64) + o
        prob = torch.softmax(out[f"score_{t}"], dim=-1).numpy().astype(np.float64)
        gt = np.asarray(g[f"{t}.gt_xy"]).astype(np.float64) + o
        x = np.asarray(g[f"{t}.x"]).astype(np.float64)
        cur = np.asarray(g[f"{t}.cur"])
        cv = constant_velocity(cfg, x[cur, :2] + o, x[cur, 2:])
        ids = np.asarray(g[f"{t}.track_id"])
        for a in np.nonzero(full)[0]:
            r = agent_metrics(traj[a], prob[a], gt[a], mask, ranking)
            rows.append({"model": 1, "sample": sample, "type": t, "id": int(ids[a]), **r})
            rows.append({"model": 0, "sample": sample, "type": t, "id": int(ids[a]),
                         **agent_metrics(cv[a][None], np.ones(1), gt[a], mask)})
            if mask is not None:
                rows.append({"model": 2, "sample": sample, "type": t, "id": int(ids[a]),
                             **agent_metrics(gt[a][None], np.ones(1), gt[a], mask)})
    return rows


def evaluate(cfg, model, dirs, ranking: str = "probability") -> list[dict]:
    from .graphio import load_graph
    rows = []
    sample = 0
    for d in dirs:
        mask = load_mask(os.path.join(d, "drivable.safetensors"))
        for f in sorted(glob.glob(os.path.join(d, "sample-*.safetensors"))):
            rows.extend(scene_rows(cfg, model, load_graph(f, cfg), mask, sample, ranking))
            sample += 1
    return rows


def summary(rows, model: int, split: str | None) -> dict | None:
    sel = [r for r in rows if r["model"] == model and (split is None or r["type"] == split)]
    if not sel:
        return None
    mean = lambda key, i: float(np.mean([r[key][i] for r in sel]))
    return {"agents": len(sel), "minADE": {str(k): mean("ade", i) for i, k in enumerate(KS)},
            "minFDE": {str(k): mean("fde", i) for i, k in enumerate(KS)},
            "MR": {str(k): mean("miss", i) for i, k in enumerate(KS)},
            "ORR": float(np.mean([r["orr"] for r in sel])) if sel[0]["orr"] is not None else None}


def compare(rows, engine_rows) -> list[str]:
    problems = []
    key = lambda r: (r["model"] if r["model"] == 0 else 1, r["sample"], r["type"], r["id"])
    eng = {key(r): r for r in engine_rows if r["model"] <= 1}
    all_rows, rows = rows, [r for r in rows if r["model"] <= 1]
    if len(eng) != len(rows):
        problems.append(f"engine evaluated {len(eng)} (model, agent) pairs, the reference {len(rows)}")
    for r in rows:
        e = eng.get(key(r))
        tag = f"model {r['model']} sample {r['sample']} {r['type']} {r['id']}"
        if e is None:
            problems.append(f"{tag}: missing from the engine's details")
            continue
        for m in ("ade", "fde"):
            for i, k in enumerate(KS):
                if abs(e[m][i] - r[m][i]) > TOL_M:
                    problems.append(f"{tag}: {m}_{k} engine {e[m][i]:.5f} vs reference {r[m][i]:.5f}")
        if e["miss"] != r["miss"]:
            problems.append(f"{tag}: miss engine {e['miss']} vs reference {r['miss']}")
        if e["order"] != r["order"] and not order_within_rounding(e["order"], r):
            problems.append(f"{tag}: mode order engine {e['order']} vs reference {r['order']}")
    # The recorded futures (the engine's last model, 2 with one weight file) are compared for vehicles only: walkers'
    # recorded paths wiggle at walking pace, and there the engine's interpolating spline and FITPACK's smoothing
    # spline judge them differently (0.65 against 0.52 for the walkers of a simulated demo scene, whose forecasts
    # agree within 0.003).
    checks = [(m, s) for m in (0, 1) for s in (None, "rb", "nrb")] + [(2, "rb")]
    for model, split in checks:
        ref = [r["orr"] for r in all_rows if r["model"] == model and (split is None or r["type"] == split)]
        got = [e["orr"] for e in engine_rows if e["model"] == model and (split is None or e["type"] == split)]
        if ref and got and abs(np.mean(ref) - np.mean(got)) > TOL_ORR:
            problems.append(f"model {model} {split or 'all'}: ORR engine {np.mean(got):.4f} vs reference {np.mean(ref):.4f}")
    return problems


def order_within_rounding(engine_order: list[int], r: dict) -> bool:
    """Whether the engine's mode order differs from the reference row's only where f32 rounding can decide: by
    probability, swaps of modes within TOL_PROB; by expected displacement, from a rank on whose two best candidates'
    objectives lie within TOL_RANK_M (after such a near tie the later ranks follow from it)."""
    if r.get("gaps") is None:
        p = r["prob"]
        return all(abs(p[a] - p[b]) <= TOL_PROB for a, b in zip(engine_order, r["order"]))
    for rank, (a, b) in enumerate(zip(engine_order, r["order"])):
        if a != b:
            return r["gaps"][rank] <= TOL_RANK_M
    return len(engine_order) == len(r["order"])


def main_eval(a) -> int:
    from .checkpoint import load_checkpoint
    from .config import load_config
    torch.set_num_threads(1)
    cfg = load_config(a.config)
    model = load_checkpoint(cfg, a.checkpoint)
    rows = evaluate(cfg, model, a.samples, a.ranking)
    names = {0: "constant velocity", 1: f"{cfg.name} (reference)", 2: "recorded future"}
    table = []
    for m in (0, 1, 2):
        for split in (None, "rb", "nrb"):
            s = summary(rows, m, split)
            if s:
                table.append({"model": names[m], "split": split or "all", **s})
    if a.json:
        print(json.dumps({"ranking": a.ranking, "rows": table}, indent=1))
    else:
        print(f"{'model':<30} {'split':>5} {'agents':>6} | {'ADE1':>7} {'ADE5':>7} {'ADE10':>7} | {'FDE1':>7} {'FDE5':>7} "
              f"{'FDE10':>7} | {'MR1':>5} {'MR5':>5} {'MR10':>5} | {'ORR':>5}")
        for t in table:
            a_, f_, m_ = t["minADE"], t["minFDE"], t["MR"]
            print(f"{t['model']:<30} {t['split']:>5} {t['agents']:>6} | {a_['1']:7.3f} {a_['5']:7.3f} {a_['10']:7.3f} | "
                  f"{f_['1']:7.3f} {f_['5']:7.3f} {f_['10']:7.3f} | {m_['1']:5.3f} {m_['5']:5.3f} {m_['10']:5.3f} | {t['ORR']:5.3f}")
    if a.engine_details:
        with open(a.engine_details) as f:
            engine_rows = json.load(f)
        problems = compare(rows, engine_rows)
        for p in problems[:30]:
            print(p)
        n = len([r for r in rows if r["model"] == 1])
        print(f"engine vs reference: {n} agents, {len(problems)} differences (tolerance {TOL_M} m, mode order "
              f"by {a.ranking}, ORR aggregate {TOL_ORR})")
        return 1 if problems else 0
    return 0
