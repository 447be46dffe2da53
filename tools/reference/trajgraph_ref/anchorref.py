"""Anchor parity: the engine's lanelet matching and anchor paths against the `lanelet2anchors` package.

    python -m trajgraph_ref anchorparity --engine target/release/trajgraph --osm MAP.osm --origin 49,8.4 \
        --poses 120 --seed 1 --workdir DIR

Random poses on vehicle lanelets (a point of the centre line, a small lateral offset, the lane direction with a
few degrees of noise, a 4.5 m x 1.9 m box). For each pose: the matched lanelets and their probabilities
(`AnchorGenerator.match_vehicle_onto_lanelets_probabilistically`); for each matched vehicle lanelet the anchors
(`create_anchors_for_lanelet`, 100 m): the lanelet sequences and their diversity order must be identical, the
polylines (`anchor2linestring(anchor, 'center')`) within 5 cm (symmetric Hausdorff distance).

Diversity order and its tie rule: the package orders anchors by repeatedly removing the anchor whose summed IoU
distance to the remaining ones is smallest (GEOS buffers with 16-segment quarter circles). The engine integrates
exact round buffers, so its distances differ from GEOS's by about 1e-4, and where two candidates' sums are that
close the two can remove different anchors. An order that differs is accepted only if it is a valid greedy order
under the package's own distances within TIE_TOLERANCE: at every removal, the anchor the engine removed has a sum
within TIE_TOLERANCE of the package's minimum. Every such near-tie is counted and its largest gap printed.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import time

from .l2ref import hausdorff

# Largest accepted gap between the summed distance of the anchor the engine removes and the package's minimum.
TIE_TOLERANCE = 5e-4
# Largest accepted difference of a match probability (relative). Both sides compute in double precision but in
# different orders (Eigen in lanelet2 vs the engine's sums); at parity seed 1797404039 two poses near (1118, 565)
# on the example map differed by 6e-9 relative (0.501627115 vs 0.501627118), beyond the former absolute 1e-9. A
# rule difference moves probabilities by orders of magnitude more.
PROB_TOLERANCE = 1e-7


def greedy_gap(lanelet_seqs, engine_order, distance) -> float:
    """Largest amount by which the engine's removal choice exceeds the package's minimum summed distance."""
    n = len(lanelet_seqs)
    d = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            d[i][j] = d[j][i] = distance(i, j)
    index = {tuple(s): i for i, s in enumerate(lanelet_seqs)}
    removal = [index[tuple(s)] for s in reversed(engine_order)][:-1]
    alive = set(range(n))
    gap = 0.0
    for r in removal:
        w = {i: sum(d[i][j] for j in alive if j != i) for i in alive}
        gap = max(gap, w[r] - min(w.values()))
        alive.remove(r)
    return gap


def signed(ll) -> int:
    return -ll.id if ll.inverted() else ll.id


def make_poses(gen, rules, n: int, seed: int) -> list[list[float]]:
    rng = random.Random(seed)
    lanelets = sorted((ll for ll in gen.lanelet_map.laneletLayer if rules.canPass(ll)), key=lambda x: x.id)
    poses = []
    while len(poses) < n:
        ll = rng.choice(lanelets)
        c = [(p.x, p.y) for p in ll.centerline]
        if len(c) < 2:
            continue
        i = rng.randrange(len(c) - 1)
        t = rng.uniform(0.1, 0.9)
        (x0, y0), (x1, y1) = c[i], c[i + 1]
        yaw = math.atan2(y1 - y0, x1 - x0)
        lat = rng.gauss(0.0, 0.3)
        x = x0 + t * (x1 - x0) - lat * math.sin(yaw)
        y = y0 + t * (y1 - y0) + lat * math.cos(yaw)
        poses.append([x, y, yaw + math.radians(rng.gauss(0.0, 3.0)), 4.5, 1.9])
    return poses


def bbox(x, y, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2), (length / 2, width / 2)]
    return [[x + dl * c - dw * s, y + dl * s + dw * c] for dl, dw in pts]


def main(a) -> int:
    import lanelet2
    from lanelet2anchors import AnchorGenerator
    from lanelet2anchors.anchor_tools.anchor2linestring import anchor2linestring
    from lanelet2anchors.anchor_tools.lanelet_matching import VehiclePose
    from lanelet2anchors.anchor_generation.sort_anchors import _line_distance
    from lanelet2anchors.anchor_tools.anchor2linestring import _anchor2linestring

    os.makedirs(a.workdir, exist_ok=True)
    lat, lon = (float(v) for v in a.origin.split(","))
    gen = AnchorGenerator(a.osm, lat, lon)
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle)
    poses = make_poses(gen, rules, a.poses, a.seed)
    pack = os.path.join(a.workdir, "map.tgm")
    subprocess.run([a.engine, "map", "compile", a.osm, "--origin", a.origin, "-o", pack], check=True, capture_output=True)
    pose_file = os.path.join(a.workdir, "poses.json")
    with open(pose_file, "w") as f:
        json.dump(poses, f)
    out = os.path.join(a.workdir, "engine.json")
    t0 = time.time()
    subprocess.run([a.engine, "anchors", "--map", pack, "--poses", pose_file, "--json", "-o", out], check=True)
    t_engine = time.time() - t0
    with open(out) as f:
        engine = json.load(f)

    problems = []
    cache = {}
    lines = {}
    n_identical = n_ties = 0
    worst_gap = 0.0
    t_ref = 0.0
    n_matches = n_starts = n_anchors = 0
    worst = 0.0
    for pose, got in zip(poses, engine):
        x, y, yaw, length, width = pose
        vp = VehiclePose(x=x, y=y, psi=yaw, bbox=bbox(x, y, yaw, length, width), length=length, width=width)
        t0 = time.time()
        ref = gen.match_vehicle_onto_lanelets_probabilistically(vp)
        t_ref += time.time() - t0
        ref_m = {int(k): (bool(v.lanelet_match.lanelet.inverted()), float(v.probability)) for k, v in ref.items()}
        got_m = {m["lanelet"]: (m["inverted"], m["probability"]) for m in got["matches"]}
        tag = f"pose ({x:.2f}, {y:.2f}, {yaw:.3f})"
        if set(ref_m) != set(got_m):
            problems.append(f"{tag}: matched lanelets {sorted(got_m)} vs {sorted(ref_m)}")
        for lid in set(ref_m) & set(got_m):
            n_matches += 1
            if ref_m[lid][0] != got_m[lid][0] or abs(ref_m[lid][1] - got_m[lid][1]) > PROB_TOLERANCE * ref_m[lid][1]:
                problems.append(f"{tag}: lanelet {lid} match {got_m[lid]} vs {ref_m[lid]}")
        for lid_s, anchors in got["anchors"].items():
            lid = int(lid_s)
            if lid not in ref_m:
                continue
            if lid not in cache:
                t0 = time.time()
                ra = gen.create_anchors_for_lanelet(lid, anchor_length=100)
                cache[lid] = [([signed(ll) for ll in an.lanelets], list(anchor2linestring(an, "center").coords)) for an in ra]
                lines[lid] = [_anchor2linestring(an.lanelets, "centerline") for an in ra]
                t_ref += time.time() - t0
            ref_a = cache[lid]
            n_starts += 1
            ref_seq = [s for s, _ in ref_a]
            got_seq = [g["lanelets"] for g in anchors]
            if sorted(map(tuple, ref_seq)) != sorted(map(tuple, got_seq)):
                problems.append(f"lanelet {lid}: anchor sets differ: {len(got_seq)} vs {len(ref_seq)}")
                continue
            if ref_seq == got_seq:
                n_identical += 1
            else:
                ls = lines[lid]
                gap = greedy_gap(ref_seq, got_seq, lambda i, j: _line_distance(ls[i], ls[j], "iou"))
                if gap > TIE_TOLERANCE:
                    problems.append(f"lanelet {lid}: diversity order differs beyond a near-tie (gap {gap:.2e}): "
                                    f"{got_seq} vs {ref_seq}")
                else:
                    n_ties += 1
                    worst_gap = max(worst_gap, gap)
            by_seq = {tuple(s): line for s, line in ref_a}
            for g in anchors:
                n_anchors += 1
                d = hausdorff(by_seq[tuple(g["lanelets"])], g["polyline"])
                worst = max(worst, d)
                if d > 0.05:
                    problems.append(f"lanelet {lid} anchor {g['lanelets']}: polyline Hausdorff {d:.3f} m")
    # Report each start lanelet's problems once.
    problems = list(dict.fromkeys(problems))
    for p in problems[:40]:
        print(p)
    print(f"{len(poses)} poses, {n_matches} matches, {n_starts} start lanelets checked ({len(cache)} distinct), "
          f"{n_anchors} anchors; diversity order identical for {n_identical}, differing only at near-ties for "
          f"{n_ties} (largest gap {worst_gap:.2e}, tolerance {TIE_TOLERANCE:.0e}); polyline Hausdorff max {worst * 100:.2f} cm; engine {t_engine:.1f} s, "
          f"lanelet2anchors {t_ref:.1f} s: {len(problems)} differences")
    return 1 if problems else 0
