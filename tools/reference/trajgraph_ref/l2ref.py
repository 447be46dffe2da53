"""Reference dumps from the `lanelet2` package, for the map compiler's parity tests.

    python -m trajgraph_ref l2dump MAP.osm --origin LAT,LON -o ref.json

Dumps the projected points, every lanelet (bounds, centre line, length, passability per participant) and, for every
lanelet passable by vehicles in each direction it can be driven (an inverted bidirectional lanelet has a negative
id), its routing relations under German vehicle rules and its `possiblePaths` of 100 m with and without lane
changes. The engine's `trajgraph map inspect --json` writes the same layout; `compare_dumps` checks one against the
other with the tolerances of the maps issue.
"""

from __future__ import annotations

import json
import math

PATH_LENGTH_M = 100.0


def signed(ll) -> int:
    return -ll.id if ll.inverted() else ll.id


def dump(osm: str, origin: tuple[float, float]) -> dict:
    import lanelet2
    import lanelet2.io as lio
    from lanelet2.io import Origin
    from lanelet2.projection import UtmProjector

    m = lio.load(osm, UtmProjector(Origin(*origin)))
    tr = lanelet2.traffic_rules
    rules = {p: tr.create(tr.Locations.Germany, getattr(tr.Participants, p.capitalize()))
             for p in ("vehicle", "pedestrian", "bicycle")}
    graph = lanelet2.routing.RoutingGraph(m, rules["vehicle"])
    out = {"origin": list(origin), "points": {}, "lanelets": []}
    for p in m.pointLayer:
        out["points"][str(p.id)] = [p.x, p.y]
    for ll in sorted(m.laneletLayer, key=lambda x: x.id):
        entry = {
            "id": ll.id,
            "left": ll.leftBound.id,
            "right": ll.rightBound.id,
            "centerline": [[p.x, p.y] for p in ll.centerline],
            "length": lanelet2.geometry.length2d(ll),
            "passable": {k: bool(r.canPass(ll)) for k, r in rules.items()},
            "passable_inverted": {k: bool(r.canPass(ll.invert())) for k, r in rules.items()},
            "routing": {},
        }
        for direction in (ll, ll.invert()):
            if not rules["vehicle"].canPass(direction):
                continue
            ids = lambda xs: sorted(signed(x) for x in xs)
            opt = lambda x: None if x is None else signed(x)
            entry["routing"][str(signed(direction))] = {
                "following": ids(graph.following(direction)),
                "previous": ids(graph.previous(direction)),
                "left": opt(graph.left(direction)),
                "right": opt(graph.right(direction)),
                "adjacent_left": opt(graph.adjacentLeft(direction)),
                "adjacent_right": opt(graph.adjacentRight(direction)),
                "conflicting": ids(graph.conflicting(direction)),
                "paths": sorted([signed(x) for x in p] for p in graph.possiblePaths(direction, PATH_LENGTH_M, 0, True)),
                "paths_no_lane_change": sorted([signed(x) for x in p] for p in graph.possiblePaths(direction, PATH_LENGTH_M, 0, False)),
            }
        out["lanelets"].append(entry)
    return out


def hausdorff(a, b) -> float:
    """Symmetric Hausdorff distance between two polylines (point-to-segment distances)."""
    def point_seg(p, s0, s1):
        dx, dy = s1[0] - s0[0], s1[1] - s0[1]
        l2 = dx * dx + dy * dy
        t = 0.0 if l2 == 0 else max(0.0, min(1.0, ((p[0] - s0[0]) * dx + (p[1] - s0[1]) * dy) / l2))
        return math.hypot(p[0] - s0[0] - t * dx, p[1] - s0[1] - t * dy)

    def directed(u, v):
        if len(v) == 1:
            return max(math.hypot(p[0] - v[0][0], p[1] - v[0][1]) for p in u)
        return max(min(point_seg(p, v[i], v[i + 1]) for i in range(len(v) - 1)) for p in u)

    return max(directed(a, b), directed(b, a))


def compare_dumps(ref: dict, got: dict, point_tol=1e-3, centerline_tol=0.05) -> list[str]:
    """Differences between a reference dump and the engine's, as readable lines (empty when they agree)."""
    problems = []
    for pid, xy in ref["points"].items():
        g = got["points"].get(pid)
        if g is None:
            problems.append(f"point {pid} missing")
        elif math.hypot(g[0] - xy[0], g[1] - xy[1]) > point_tol:
            problems.append(f"point {pid}: {g} vs {xy}")
    rl = {l["id"]: l for l in ref["lanelets"]}
    gl = {l["id"]: l for l in got["lanelets"]}
    if set(rl) != set(gl):
        problems.append(f"lanelet sets differ: missing {sorted(set(rl) - set(gl))[:10]}, extra {sorted(set(gl) - set(rl))[:10]}")
    for lid, r in rl.items():
        g = gl.get(lid)
        if g is None:
            continue
        for k in ("left", "right", "passable", "passable_inverted"):
            if r[k] != g[k]:
                problems.append(f"lanelet {lid} {k}: {g[k]} vs {r[k]}")
        d = hausdorff(r["centerline"], g["centerline"])
        if d > centerline_tol:
            problems.append(f"lanelet {lid} centre line: Hausdorff {d:.3f} m")
        if abs(r["length"] - g["length"]) > 2 * centerline_tol:
            problems.append(f"lanelet {lid} length {g['length']:.3f} vs {r['length']:.3f}")
        if set(r["routing"]) != set(g["routing"]):
            problems.append(f"lanelet {lid}: routable directions {sorted(g['routing'])} vs {sorted(r['routing'])}")
        for direction, rr in r["routing"].items():
            gr = g["routing"].get(direction)
            if gr is None:
                continue
            for k, v in rr.items():
                if gr.get(k) != v:
                    problems.append(f"lanelet {direction} {k}: {gr.get(k)} vs {v}")
    return problems


def main_dump(a) -> None:
    lat, lon = (float(v) for v in a.origin.split(","))
    with open(a.output, "w") as f:
        json.dump(dump(a.osm, (lat, lon)), f)


def main_compare(a) -> int:
    with open(a.reference) as f:
        ref = json.load(f)
    with open(a.engine) as f:
        got = json.load(f)
    problems = compare_dumps(ref, got)
    n_rel = sum(len(l["routing"]) for l in ref["lanelets"])
    for p in problems[:50]:
        print(p)
    print(f"{len(ref['lanelets'])} lanelets, {len(ref['points'])} points, {n_rel} routable directions: "
          f"{len(problems)} differences")
    return 1 if problems else 0


SYNTH_KINDS = ("intersection", "t-junction", "roundabout", "highway-merge")


def main_parity(a) -> int:
    """Engine vs lanelet2 on the given maps and on freshly synthesised ones: compile with the engine, dump with
    `map inspect --json`, dump with lanelet2, compare. Exit status 1 on any difference."""
    import os
    import subprocess

    os.makedirs(a.workdir, exist_ok=True)
    run = lambda *args: subprocess.run([a.engine, *args], check=True, capture_output=True, text=True)
    maps = []
    for spec in a.osm or []:
        path, _, origin = spec.partition("@")
        maps.append((path, origin or "49,8.4"))
    for kind in SYNTH_KINDS:
        for seed in range(a.seed, a.seed + a.synth_seeds):
            path = os.path.join(a.workdir, f"{kind}-{seed}.osm")
            run("map", "synth", "--kind", kind, "--seed", str(seed), "-o", path)
            maps.append((path, "49,8.4"))
    failed = 0
    for path, origin in maps:
        stem = os.path.join(a.workdir, os.path.basename(path))
        run("map", "compile", path, "--origin", origin, "-o", stem + ".tgm")
        run("map", "inspect", stem + ".tgm", "--json", "-o", stem + ".engine.json")
        lat, lon = (float(v) for v in origin.split(","))
        ref = dump(path, (lat, lon))
        with open(stem + ".engine.json") as f:
            got = json.load(f)
        problems = compare_dumps(ref, got)
        n_rel = sum(len(l["routing"]) for l in ref["lanelets"])
        n_paths = sum(len(r["paths"]) + len(r["paths_no_lane_change"]) for l in ref["lanelets"] for r in l["routing"].values())
        print(f"{os.path.basename(path)}: {len(ref['lanelets'])} lanelets, {len(ref['points'])} points, "
              f"{n_rel} routable directions, {n_paths} paths: {len(problems)} differences")
        for p in problems[:20]:
            print("   ", p)
        failed += bool(problems)
    print(f"{len(maps)} maps, {failed} with differences")
    return 1 if failed else 0
