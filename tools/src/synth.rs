//! Procedural Lanelet2 maps (`trajgraph map synth`): a four-way intersection with traffic lights, a T-junction
//! with right of way, a roundabout, and a highway with an on-ramp merging through an acceleration lane.
//!
//! The maps are designed in a local metric frame (x east, y north, metres) and written as OSM with `lat`/`lon`
//! obtained by inverting the UTM projection about the origin, so that `lanelet2.io.load(path,
//! UtmProjector(Origin(origin)))` reproduces the designed coordinates (to micrometres). Every node also carries
//! `local_x`/`local_y` tags with the designed coordinates, so the map can be compiled without an origin.
//!
//! What the maps contain, so that every part of the pipeline has something to chew on:
//! - vehicle lanelets in both directions sharing their centre divider (`line_thin solid`), lanes of one direction
//!   separated by `line_thin dashed` (lane changes allowed), outer edges `curbstone` or `road_border`;
//! - connector lanelets through junctions with `virtual` bounds (they overlap, so the routing graph has
//!   conflicting relations), joined to the arms by shared nodes (successor relations);
//! - stop lines, traffic lights and right-of-way regulatory elements; crosswalks, walkways, a bicycle lane, a
//!   parking area and a traffic island (the raster layers of docs/model.md D15).
//!
//! The seed varies lane counts, lane widths, arm angles and lengths, the roundabout's radius and arm count and the
//! highway's curvature. Same kind and seed, same file, byte for byte.

use std::f64::consts::{FRAC_PI_2, PI, TAU};
use std::fmt::Write as _;

use crate::rng::Rng;
use trajgraph::map::geometry::P2;
use trajgraph::map::projection::UtmProjector;

/// The origin used when none is given (Karlsruhe, like Lanelet2's example map).
pub const DEFAULT_ORIGIN: (f64, f64) = (49.0, 8.4);

/// Which map to make.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SynthKind {
    Intersection,
    TJunction,
    Roundabout,
    HighwayMerge,
}

impl SynthKind {
    pub const ALL: [SynthKind; 4] = [
        SynthKind::Intersection,
        SynthKind::TJunction,
        SynthKind::Roundabout,
        SynthKind::HighwayMerge,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SynthKind::Intersection => "intersection",
            SynthKind::TJunction => "t-junction",
            SynthKind::Roundabout => "roundabout",
            SynthKind::HighwayMerge => "highway-merge",
        }
    }

    pub fn parse(s: &str) -> Option<SynthKind> {
        SynthKind::ALL.into_iter().find(|k| k.name() == s)
    }
}

type Tags = Vec<(&'static str, String)>;

struct Way {
    id: i64,
    nodes: Vec<i64>,
    tags: Tags,
}

/// A relation member: (OSM type, ref, role).
type Member = (&'static str, i64, &'static str);

struct Rel {
    id: i64,
    members: Vec<Member>,
    tags: Tags,
}

/// The map under construction: OSM primitives with one id counter for all of them.
#[derive(Default)]
struct Builder {
    next: i64,
    nodes: Vec<(i64, P2)>,
    ways: Vec<Way>,
    rels: Vec<Rel>,
    /// Connector bounds by (first node, last node): a connector whose bound runs between the same two nodes the
    /// other way round reuses the way (the two lanelets are then neighbours, as Lanelet2 models them, rather
    /// than two polygons touching along numerically identical curves).
    curves: std::collections::HashMap<(i64, i64), i64>,
}

fn tags(kv: &[(&'static str, &str)]) -> Tags {
    kv.iter().map(|(k, v)| (*k, (*v).to_string())).collect()
}

impl Builder {
    fn id(&mut self) -> i64 {
        self.next += 1;
        self.next
    }

    fn node(&mut self, p: P2) -> i64 {
        let id = self.id();
        self.nodes.push((id, p));
        id
    }

    fn pos(&self, node: i64) -> P2 {
        // Ids are handed out in increasing order, so the node list is sorted by id.
        let i = self
            .nodes
            .binary_search_by_key(&node, |n| n.0)
            .expect("node of this builder");
        self.nodes[i].1
    }

    /// A line string through `pts`; its end nodes are `first` / `last` when given (shared with other ways),
    /// otherwise new. Returns (way, first node, last node).
    fn line(
        &mut self,
        pts: &[P2],
        first: Option<i64>,
        last: Option<i64>,
        kind: &[(&'static str, &str)],
    ) -> (i64, i64, i64) {
        let n = pts.len();
        let mut ids = Vec::with_capacity(n);
        for (i, &p) in pts.iter().enumerate() {
            ids.push(match (i, first, last) {
                (0, Some(f), _) => f,
                (i, _, Some(l)) if i + 1 == n => l,
                _ => self.node(p),
            });
        }
        let id = self.id();
        let (f, l) = (ids[0], ids[n - 1]);
        self.ways.push(Way {
            id,
            nodes: ids,
            tags: tags(kind),
        });
        (id, f, l)
    }

    fn lanelet(&mut self, left: i64, right: i64, kind: &[(&'static str, &str)]) -> i64 {
        let id = self.id();
        let mut t = tags(&[("type", "lanelet")]);
        t.extend(tags(kind));
        self.rels.push(Rel {
            id,
            members: vec![("way", left, "left"), ("way", right, "right")],
            tags: t,
        });
        id
    }

    /// A regulatory element; each lanelet in `affected` gets a `regulatory_element` member pointing at it.
    fn regulatory(&mut self, subtype: &str, members: Vec<Member>, affected: &[i64]) -> i64 {
        let id = self.id();
        self.rels.push(Rel {
            id,
            members,
            tags: tags(&[("type", "regulatory_element"), ("subtype", subtype)]),
        });
        for &l in affected {
            let r = self
                .rels
                .iter_mut()
                .find(|r| r.id == l)
                .expect("lanelet of this builder");
            r.members.push(("relation", id, "regulatory_element"));
        }
        id
    }

    /// A closed way as the outer ring of a multipolygon area.
    fn area(&mut self, ring: &[P2], subtype: &str) -> i64 {
        let mut ids: Vec<i64> = ring.iter().map(|&p| self.node(p)).collect();
        ids.push(ids[0]);
        let way = self.id();
        self.ways.push(Way {
            id: way,
            nodes: ids,
            tags: Tags::new(),
        });
        let id = self.id();
        self.rels.push(Rel {
            id,
            members: vec![("way", way, "outer")],
            tags: tags(&[
                ("type", "multipolygon"),
                ("subtype", subtype),
                ("area", "yes"),
            ]),
        });
        id
    }

    fn osm(&self, kind: SynthKind, seed: u64, origin: (f64, f64)) -> String {
        let proj = UtmProjector::new(origin.0, origin.1);
        let mut s = String::new();
        s.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
        let _ = writeln!(
            s,
            "<!-- trajgraph map synth --kind {} --seed {seed}; UTM origin {:?},{:?} -->",
            kind.name(),
            origin.0,
            origin.1
        );
        s.push_str("<osm version=\"0.6\" generator=\"trajgraph map synth\">\n");
        for &(id, p) in &self.nodes {
            let (lat, lon) = proj.inverse(p[0], p[1]);
            let _ = writeln!(
                s,
                "  <node id=\"{id}\" lat=\"{lat:.11}\" lon=\"{lon:.11}\">"
            );
            let _ = writeln!(
                s,
                "    <tag k=\"local_x\" v=\"{:.6}\"/>\n    <tag k=\"local_y\" v=\"{:.6}\"/>",
                p[0], p[1]
            );
            s.push_str("  </node>\n");
        }
        let put_tags = |s: &mut String, t: &Tags| {
            for (k, v) in t {
                let _ = writeln!(s, "    <tag k=\"{k}\" v=\"{v}\"/>");
            }
        };
        for w in &self.ways {
            let _ = writeln!(s, "  <way id=\"{}\">", w.id);
            for n in &w.nodes {
                let _ = writeln!(s, "    <nd ref=\"{n}\"/>");
            }
            put_tags(&mut s, &w.tags);
            s.push_str("  </way>\n");
        }
        for r in &self.rels {
            let _ = writeln!(s, "  <relation id=\"{}\">", r.id);
            for (t, id, role) in &r.members {
                let _ = writeln!(s, "    <member type=\"{t}\" ref=\"{id}\" role=\"{role}\"/>");
            }
            put_tags(&mut s, &r.tags);
            s.push_str("  </relation>\n");
        }
        s.push_str("</osm>\n");
        s
    }
}

// ---- geometry ----

fn add(a: P2, b: P2) -> P2 {
    [a[0] + b[0], a[1] + b[1]]
}

fn scale(a: P2, k: f64) -> P2 {
    [a[0] * k, a[1] * k]
}

fn unit(theta: f64) -> P2 {
    [theta.cos(), theta.sin()]
}

fn left_normal(u: P2) -> P2 {
    [-u[1], u[0]]
}

fn dist(a: P2, b: P2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Points every `step` metres (at least two) from `a` to `b`.
fn straight(a: P2, b: P2, step: f64) -> Vec<P2> {
    let n = (dist(a, b) / step).ceil().max(1.0) as usize;
    (0..=n)
        .map(|i| add(a, scale([b[0] - a[0], b[1] - a[1]], i as f64 / n as f64)))
        .collect()
}

/// A cubic Bézier from `p0` leaving along unit `t0` to `p1` arriving along unit `t1`, sampled about every 2 m.
fn bezier(p0: P2, t0: P2, p1: P2, t1: P2) -> Vec<P2> {
    let k = 0.4 * dist(p0, p1);
    let (c0, c1) = (add(p0, scale(t0, k)), add(p1, scale(t1, -k)));
    let n = (dist(p0, p1) / 2.0).ceil().max(3.0) as usize;
    (0..=n)
        .map(|i| {
            let t = i as f64 / n as f64;
            let (a, b, c, d) = (
                (1.0 - t).powi(3),
                3.0 * (1.0 - t).powi(2) * t,
                3.0 * (1.0 - t) * t * t,
                t.powi(3),
            );
            [
                a * p0[0] + b * c0[0] + c * c1[0] + d * p1[0],
                a * p0[1] + b * c0[1] + c * c1[1] + d * p1[1],
            ]
        })
        .collect()
}

/// Points of a circle arc of radius `r` about `c` from angle `a0` to `a1` (counter-clockwise), about every 2 m.
fn arc(c: P2, r: f64, a0: f64, a1: f64) -> Vec<P2> {
    let n = ((a1 - a0) * r / 2.0).ceil().max(2.0) as usize;
    (0..=n)
        .map(|i| add(c, scale(unit(a0 + (a1 - a0) * i as f64 / n as f64), r)))
        .collect()
}

fn wrap(a: f64) -> f64 {
    let a = a.rem_euclid(TAU);
    if a > PI {
        a - TAU
    } else {
        a
    }
}

// ---- junction arms ----

/// One road leaving a junction at angle `theta`: `lanes_in` lanes towards the junction (on the left of the
/// outward direction), `lanes_out` away from it, from radius `r0` to `r0 + len`.
struct Arm {
    theta: f64,
    lanes_in: usize,
    lanes_out: usize,
    len: f64,
    width: f64,
    /// Boundary `i` lies at lateral offset `(lanes_in - i) * width` (left of the outward direction positive):
    /// its way and the nodes at the junction end and the far end.
    bounds: Vec<(i64, i64, i64)>,
    lanelets_in: Vec<i64>,
    lanelets_out: Vec<i64>,
}

impl Arm {
    fn u(&self) -> P2 {
        unit(self.theta)
    }

    fn at(&self, r: f64, offset: f64) -> P2 {
        add(scale(self.u(), r), scale(left_normal(self.u()), offset))
    }

    fn offset(&self, i: usize) -> f64 {
        (self.lanes_in as f64 - i as f64) * self.width
    }

    /// Boundary index of lateral offset `k * width`.
    fn bound(&self, k: isize) -> (i64, i64, i64) {
        self.bounds[(self.lanes_in as isize - k) as usize]
    }

    /// (left, right) junction-end nodes of incoming lane `j` (0 = next to the centre line).
    fn in_ends(&self, j: usize) -> (i64, i64) {
        (self.bound(j as isize).1, self.bound(j as isize + 1).1)
    }

    fn out_starts(&self, k: usize) -> (i64, i64) {
        (self.bound(-(k as isize)).1, self.bound(-(k as isize) - 1).1)
    }

    fn half_widths(&self) -> (f64, f64) {
        (
            self.lanes_in as f64 * self.width,
            self.lanes_out as f64 * self.width,
        )
    }
}

/// Builds an arm's boundaries and lane lanelets (curbstones outside, a solid centre line, dashed lines between
/// lanes of one direction) and, with `sidewalk`, walkways along both curbs.
fn build_arm(b: &mut Builder, arm: &mut Arm, r0: f64, subtype: &str, sidewalk: bool) {
    let nb = arm.lanes_in + arm.lanes_out + 1;
    for i in 0..nb {
        let o = arm.offset(i);
        let pts = straight(arm.at(r0, o), arm.at(r0 + arm.len, o), 5.0);
        let kind: &[(&'static str, &str)] = if i == 0 || i + 1 == nb {
            &[("type", "curbstone"), ("subtype", "high")]
        } else if i == arm.lanes_in {
            &[("type", "line_thin"), ("subtype", "solid")]
        } else {
            &[("type", "line_thin"), ("subtype", "dashed")]
        };
        arm.bounds.push(b.line(&pts, None, None, kind));
    }
    for j in 0..arm.lanes_in {
        let (l, r) = (arm.bound(j as isize).0, arm.bound(j as isize + 1).0);
        arm.lanelets_in.push(b.lanelet(
            l,
            r,
            &[
                ("subtype", subtype),
                ("location", "urban"),
                ("one_way", "yes"),
            ],
        ));
    }
    for k in 0..arm.lanes_out {
        let (l, r) = (arm.bound(-(k as isize)).0, arm.bound(-(k as isize) - 1).0);
        arm.lanelets_out.push(b.lanelet(
            l,
            r,
            &[
                ("subtype", subtype),
                ("location", "urban"),
                ("one_way", "yes"),
            ],
        ));
    }
    if sidewalk {
        let (hi, ho) = arm.half_widths();
        for (curb, outer) in [(0usize, hi + 2.5), (nb - 1, -ho - 2.5)] {
            let pts = straight(arm.at(r0, outer), arm.at(r0 + arm.len, outer), 5.0);
            let (w, _, _) = b.line(
                &pts,
                None,
                None,
                &[("type", "curbstone"), ("subtype", "low")],
            );
            b.lanelet(
                arm.bounds[curb].0,
                w,
                &[("subtype", "walkway"), ("location", "urban")],
            );
        }
    }
}

/// A connector lanelet through the junction from incoming lane `j` of `a` to outgoing lane `k` of `o`.
fn connector(b: &mut Builder, a: &Arm, j: usize, o: &Arm, k: usize, subtype: &str) -> i64 {
    let (al, ar) = a.in_ends(j);
    let (ol, or) = o.out_starts(k);
    let (ua, uo) = (scale(a.u(), -1.0), o.u());
    let left = bezier(b.pos(al), ua, b.pos(ol), uo);
    let right = bezier(b.pos(ar), ua, b.pos(or), uo);
    let lw = curve(b, &left, al, ol);
    let rw = curve(b, &right, ar, or);
    b.lanelet(
        lw,
        rw,
        &[
            ("subtype", subtype),
            ("location", "urban"),
            ("one_way", "yes"),
            ("turn_direction", turn_name(a, o)),
        ],
    )
}

/// A virtual connector bound from node `first` to `last` through `pts`, or the existing way between them.
fn curve(b: &mut Builder, pts: &[P2], first: i64, last: i64) -> i64 {
    if let Some(&w) = b.curves.get(&(last, first)) {
        return w;
    }
    let (w, _, _) = b.line(pts, Some(first), Some(last), &[("type", "virtual")]);
    b.curves.insert((first, last), w);
    w
}

/// The turn from arm `a` into arm `o`: signed angle between the heading in and the heading out.
fn turn(a: &Arm, o: &Arm) -> f64 {
    wrap(o.theta - (a.theta + PI))
}

fn turn_name(a: &Arm, o: &Arm) -> &'static str {
    let t = turn(a, o);
    if t > 0.5 {
        "left"
    } else if t < -0.5 {
        "right"
    } else {
        "straight"
    }
}

/// Connectors between every pair of arms: straight on from every lane, right turns from the rightmost lane,
/// left turns from the leftmost. Returns (from arm, to arm, lanelet).
fn connect_all(b: &mut Builder, arms: &[Arm]) -> Vec<(usize, usize, i64)> {
    let mut out = Vec::new();
    for (ai, a) in arms.iter().enumerate() {
        for (oi, o) in arms.iter().enumerate() {
            if ai == oi || a.lanes_in == 0 || o.lanes_out == 0 {
                continue;
            }
            let lanes: Vec<(usize, usize)> = match turn_name(a, o) {
                "straight" => (0..a.lanes_in)
                    .map(|j| (j, j.min(o.lanes_out - 1)))
                    .collect(),
                "right" => vec![(a.lanes_in - 1, o.lanes_out - 1)],
                _ => vec![(0, 0)],
            };
            for (j, k) in lanes {
                out.push((ai, oi, connector(b, a, j, o, k, "road")));
            }
        }
    }
    out
}

/// A stop line across all incoming lanes of an arm, one metre before the junction end.
fn stop_line(b: &mut Builder, a: &Arm, r0: f64) -> i64 {
    let pts: Vec<P2> = (0..=a.lanes_in)
        .map(|j| a.at(r0 + 1.0, j as f64 * a.width))
        .collect();
    b.line(&pts, None, None, &[("type", "stop_line")]).0
}

/// A zebra crossing across the whole arm between radii `r` and `r + 4`.
fn crosswalk(b: &mut Builder, a: &Arm, r: f64) -> i64 {
    let (hi, ho) = a.half_widths();
    let k = [("type", "zebra_marking")];
    let (l, _, _) = b.line(&[a.at(r + 4.0, -ho), a.at(r + 4.0, hi)], None, None, &k);
    let (rr, _, _) = b.line(&[a.at(r, -ho), a.at(r, hi)], None, None, &k);
    b.lanelet(
        l,
        rr,
        &[
            ("subtype", "crosswalk"),
            ("location", "urban"),
            ("one_way", "no"),
        ],
    )
}

fn new_arm(theta: f64, lanes_in: usize, lanes_out: usize, len: f64, width: f64) -> Arm {
    Arm {
        theta,
        lanes_in,
        lanes_out,
        len,
        width,
        bounds: Vec::new(),
        lanelets_in: Vec::new(),
        lanelets_out: Vec::new(),
    }
}

fn intersection(b: &mut Builder, rng: &mut Rng) {
    let width = rng.range(3.0, 3.75);
    let r0 = 18.0;
    let mut arms: Vec<Arm> = (0..4)
        .map(|k| {
            let theta = k as f64 * FRAC_PI_2 + rng.range(-0.2, 0.2);
            new_arm(
                theta,
                1 + rng.below(2),
                1 + rng.below(2),
                rng.range(45.0, 80.0),
                width,
            )
        })
        .collect();
    for a in &mut arms {
        build_arm(b, a, r0, "road", true);
    }
    connect_all(b, &arms);
    for a in &arms {
        crosswalk(b, a, r0 + 3.0);
        // One traffic light per arm, at the right curb, for all its incoming lanes.
        let (hi, _) = a.half_widths();
        let light = b
            .line(
                &[a.at(r0, hi + 0.5), a.at(r0, hi + 1.0)],
                None,
                None,
                &[("type", "traffic_light"), ("subtype", "red_yellow_green")],
            )
            .0;
        let members = vec![
            ("way", light, "refers"),
            ("way", stop_line(b, a, r0), "ref_line"),
        ];
        b.regulatory("traffic_light", members, &a.lanelets_in);
    }
    // A car park in the corner between the first two arms.
    let phi = arms[0].theta + wrap(arms[1].theta - arms[0].theta) / 2.0;
    let c = scale(unit(phi), 45.0);
    let (u, n) = (unit(phi), left_normal(unit(phi)));
    let corner = |du: f64, dn: f64| add(c, add(scale(u, du), scale(n, dn)));
    b.area(
        &[
            corner(-6.0, -4.0),
            corner(6.0, -4.0),
            corner(6.0, 4.0),
            corner(-6.0, 4.0),
        ],
        "parking",
    );
}

fn t_junction(b: &mut Builder, rng: &mut Rng) {
    let width = rng.range(3.0, 3.75);
    let r0 = 16.0;
    let main_lanes = 1 + rng.below(2);
    let mut arms = vec![
        new_arm(
            rng.range(-0.15, 0.15),
            main_lanes,
            main_lanes,
            rng.range(50.0, 80.0),
            width,
        ),
        new_arm(
            PI + rng.range(-0.15, 0.15),
            main_lanes,
            main_lanes,
            rng.range(50.0, 80.0),
            width,
        ),
        new_arm(
            -FRAC_PI_2 + rng.range(-0.3, 0.3),
            1,
            1,
            rng.range(40.0, 60.0),
            width,
        ),
    ];
    for a in &mut arms {
        build_arm(b, a, r0, "road", false);
    }
    // A bicycle lane along the outside of the first arm's outgoing carriageway, behind a solid line.
    {
        let a = &arms[0];
        let (_, ho) = a.half_widths();
        let pts = straight(a.at(r0, -ho - 1.8), a.at(r0 + a.len, -ho - 1.8), 5.0);
        let (w, _, _) = b.line(
            &pts,
            None,
            None,
            &[("type", "curbstone"), ("subtype", "high")],
        );
        let curb = a.bounds[a.bounds.len() - 1].0;
        b.lanelet(
            curb,
            w,
            &[
                ("subtype", "bicycle_lane"),
                ("location", "urban"),
                ("one_way", "yes"),
            ],
        );
    }
    let conns = connect_all(b, &arms);
    crosswalk(b, &arms[2], r0 + 2.0);
    // The side road yields to the main road.
    let side = &arms[2];
    let stop = stop_line(b, side, r0);
    let mut members: Vec<Member> = Vec::new();
    let mut affected = Vec::new();
    for &(from, _, l) in &conns {
        members.push((
            "relation",
            l,
            if from == 2 { "yield" } else { "right_of_way" },
        ));
        affected.push(l);
    }
    members.push(("way", stop, "ref_line"));
    b.regulatory("right_of_way", members, &affected);
}

fn roundabout(b: &mut Builder, rng: &mut Rng) {
    let width = rng.range(3.5, 4.5);
    let radius = rng.range(14.0, 20.0);
    let n_arms = 3 + rng.below(3);
    let (ri, ro) = (radius - width / 2.0, radius + width / 2.0);
    let ra = ro + 10.0;
    let mut arms: Vec<Arm> = (0..n_arms)
        .map(|k| {
            new_arm(
                k as f64 * TAU / n_arms as f64 + rng.range(-0.15, 0.15),
                1,
                1,
                rng.range(40.0, 60.0),
                rng.range(3.0, 3.5),
            )
        })
        .collect();
    for a in &mut arms {
        build_arm(b, a, ra, "road", false);
    }
    // Key angles on the ring: an exit before every arm, an entry after it (counter-clockwise traffic).
    let delta = (width / 2.0 + 3.0) / radius;
    let mut keys: Vec<(f64, usize, bool)> = Vec::new(); // (angle, arm, is entry)
    for (k, a) in arms.iter().enumerate() {
        keys.push((a.theta - delta, k, false));
        keys.push((a.theta + delta, k, true));
    }
    keys.sort_by(|x, y| x.0.total_cmp(&y.0));
    let inner: Vec<i64> = keys.iter().map(|k| b.node(scale(unit(k.0), ri))).collect();
    let outer: Vec<i64> = keys.iter().map(|k| b.node(scale(unit(k.0), ro))).collect();
    let mut ring = Vec::new();
    for i in 0..keys.len() {
        let j = (i + 1) % keys.len();
        let (a0, mut a1) = (keys[i].0, keys[j].0);
        if a1 <= a0 {
            a1 += TAU;
        }
        // The outer edge is a curb except across an arm's mouth (exit to entry of the same arm).
        let mouth = keys[i].1 == keys[j].1 && !keys[i].2 && keys[j].2;
        let outer_kind: &[(&'static str, &str)] = if mouth {
            &[("type", "virtual")]
        } else {
            &[("type", "curbstone"), ("subtype", "high")]
        };
        let (lw, _, _) = b.line(
            &arc([0.0, 0.0], ri, a0, a1),
            Some(inner[i]),
            Some(inner[j]),
            &[("type", "curbstone"), ("subtype", "high")],
        );
        let (rw, _, _) = b.line(
            &arc([0.0, 0.0], ro, a0, a1),
            Some(outer[i]),
            Some(outer[j]),
            outer_kind,
        );
        ring.push(b.lanelet(
            lw,
            rw,
            &[
                ("subtype", "road"),
                ("location", "urban"),
                ("one_way", "yes"),
            ],
        ));
    }
    let mut entries = Vec::new();
    for (i, &(angle, k, entry)) in keys.iter().enumerate() {
        let a = &arms[k];
        let tangent = unit(angle + FRAC_PI_2);
        let v = [("type", "virtual")];
        let l = if entry {
            let (al, ar) = a.in_ends(0);
            let left = bezier(b.pos(al), scale(a.u(), -1.0), b.pos(inner[i]), tangent);
            let right = bezier(b.pos(ar), scale(a.u(), -1.0), b.pos(outer[i]), tangent);
            let (lw, _, _) = b.line(&left, Some(al), Some(inner[i]), &v);
            let (rw, _, _) = b.line(&right, Some(ar), Some(outer[i]), &v);
            b.lanelet(
                lw,
                rw,
                &[
                    ("subtype", "road"),
                    ("location", "urban"),
                    ("one_way", "yes"),
                ],
            )
        } else {
            let (ol, or) = a.out_starts(0);
            let left = bezier(b.pos(inner[i]), tangent, b.pos(ol), a.u());
            let right = bezier(b.pos(outer[i]), tangent, b.pos(or), a.u());
            let (lw, _, _) = b.line(&left, Some(inner[i]), Some(ol), &v);
            let (rw, _, _) = b.line(&right, Some(outer[i]), Some(or), &v);
            b.lanelet(
                lw,
                rw,
                &[
                    ("subtype", "road"),
                    ("location", "urban"),
                    ("one_way", "yes"),
                ],
            )
        };
        if entry {
            entries.push(l);
        }
    }
    // Traffic in the ring has right of way over entering traffic.
    let mut members: Vec<Member> = ring
        .iter()
        .map(|&l| ("relation", l, "right_of_way"))
        .collect();
    members.extend(entries.iter().map(|&l| ("relation", l, "yield")));
    let affected: Vec<i64> = ring.iter().chain(&entries).copied().collect();
    b.regulatory("right_of_way", members, &affected);
    // The central island.
    let island = arc([0.0, 0.0], ri - 1.0, 0.0, TAU - 0.2);
    b.area(&island, "traffic_island");
}

fn highway_merge(b: &mut Builder, rng: &mut Rng) {
    let w = rng.range(3.5, 3.75);
    let h0 = rng.range(-PI, PI);
    // Curvature: straight or a gentle bend either way.
    let kappa = [
        0.0,
        1.0 / rng.range(600.0, 1500.0),
        -1.0 / rng.range(600.0, 1500.0),
    ][rng.below(3)];
    let pos = |s: f64, d: f64| -> P2 {
        let h = h0 + kappa * s;
        let p = if kappa == 0.0 {
            scale(unit(h0), s)
        } else {
            [(h.sin() - h0.sin()) / kappa, (h0.cos() - h.cos()) / kappa]
        };
        add(p, scale(left_normal(unit(h)), d))
    };
    let dir = |s: f64| unit(h0 + kappa * s);
    let (sa, sb) = (rng.range(100.0, 150.0), 0.0);
    let sb = sb + sa + rng.range(120.0, 180.0);
    let sc = sb + rng.range(100.0, 150.0);
    let sample = |s0: f64, s1: f64, d: f64| -> Vec<P2> {
        let n = ((s1 - s0) / 5.0).ceil() as usize;
        (0..=n)
            .map(|i| pos(s0 + (s1 - s0) * i as f64 / n as f64, d))
            .collect()
    };
    let border = [("type", "road_border")];
    let dashed = [("type", "line_thin"), ("subtype", "dashed")];
    // Nodes shared between sections, per offset index 0..=3 (offset -k w) at sa and sb.
    let mut at_a: Vec<i64> = (0..=3).map(|k| b.node(pos(sa, -(k as f64) * w))).collect();
    let at_b: Vec<i64> = (0..=3).map(|k| b.node(pos(sb, -(k as f64) * w))).collect();
    // Section A (two lanes), B (two lanes and the acceleration lane), C (two lanes).
    let mut lanes: Vec<Vec<i64>> = Vec::new();
    for (s0, s1, n_lanes, start, end) in [
        (0.0, sa, 2, None, Some(&at_a)),
        (sa, sb, 3, Some(&at_a), Some(&at_b)),
        (sb, sc, 2, Some(&at_b), None),
    ] {
        let mut bounds = Vec::new();
        for k in 0..=n_lanes {
            let kind: &[(&'static str, &str)] = if k == 0 || k == n_lanes {
                &border
            } else {
                &dashed
            };
            let first = start.map(|v: &Vec<i64>| v[k]);
            let last = end.map(|v: &Vec<i64>| v[k]);
            bounds.push(
                b.line(&sample(s0, s1, -(k as f64) * w), first, last, kind)
                    .0,
            );
        }
        lanes.push(
            (0..n_lanes)
                .map(|k| {
                    b.lanelet(
                        bounds[k],
                        bounds[k + 1],
                        &[
                            ("subtype", "highway"),
                            ("location", "nonurban"),
                            ("one_way", "yes"),
                        ],
                    )
                })
                .collect(),
        );
    }
    // The ramp joins the acceleration lane's start from the right.
    let back = rng.range(70.0, 100.0);
    let lateral = rng.range(18.0, 30.0);
    let start_dir = unit(h0 + kappa * (sa - back) - rng.range(0.15, 0.3));
    let (l0, r0) = (
        pos(sa - back, -2.0 * w - lateral),
        pos(sa - back, -3.0 * w - lateral),
    );
    let left = bezier(l0, start_dir, b.pos(at_a[2]), dir(sa));
    let right = bezier(r0, start_dir, b.pos(at_a[3]), dir(sa));
    let (lw, _, _) = b.line(&left, None, Some(at_a[2]), &border);
    let (rw, _, _) = b.line(&right, None, Some(at_a[3]), &border);
    b.lanelet(
        lw,
        rw,
        &[
            ("subtype", "highway"),
            ("location", "nonurban"),
            ("one_way", "yes"),
        ],
    );
    at_a.clear();
}

/// The OSM text of a synthetic map.
pub fn synth_osm(kind: SynthKind, seed: u64, origin: (f64, f64)) -> String {
    let mut b = Builder::default();
    let mut rng = Rng::new(seed ^ (kind as u64) << 32);
    match kind {
        SynthKind::Intersection => intersection(&mut b, &mut rng),
        SynthKind::TJunction => t_junction(&mut b, &mut rng),
        SynthKind::Roundabout => roundabout(&mut b, &mut rng),
        SynthKind::HighwayMerge => highway_merge(&mut b, &mut rng),
    }
    b.osm(kind, seed, origin)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trajgraph::map::{compile_osm, CompileOptions};

    #[test]
    fn every_kind_compiles_with_the_structure_it_promises() {
        for kind in SynthKind::ALL {
            for seed in 0..4 {
                let osm = synth_osm(kind, seed, DEFAULT_ORIGIN);
                assert_eq!(osm, synth_osm(kind, seed, DEFAULT_ORIGIN), "deterministic");
                let c = compile_osm(
                    osm.as_bytes(),
                    Some(DEFAULT_ORIGIN),
                    &CompileOptions::default(),
                )
                .unwrap_or_else(|e| panic!("{} seed {seed}: {e}", kind.name()));
                let local = compile_osm(osm.as_bytes(), None, &CompileOptions::default()).unwrap();
                // The UTM frame reproduces the designed (local_x/local_y) coordinates.
                for (p, q) in c.point_xy.iter().zip(&local.point_xy) {
                    assert!(
                        (p[0] - q[0]).abs() < 1e-5 && (p[1] - q[1]).abs() < 1e-5,
                        "{p:?} vs {q:?}"
                    );
                }
                let rel = |code: i64| c.edge.iter().filter(|e| e[1] == code).count();
                assert!(rel(0) > 0, "{}: successors", kind.name());
                match kind {
                    SynthKind::Intersection | SynthKind::TJunction | SynthKind::Roundabout => {
                        assert!(rel(5) > 0, "{}: conflicts", kind.name())
                    }
                    SynthKind::HighwayMerge => assert!(rel(1) > 0 && rel(2) > 0, "lane changes"),
                }
            }
        }
    }
}
