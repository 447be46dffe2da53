//! Lanelet2 primitives built from an OSM document, with Lanelet2's conventions: points projected to the local
//! frame (z from the `ele` tag), every way a line string, `type=lanelet` relations with exactly one left and one
//! right bound (oriented by `align`, which may invert a bound), `type=multipolygon` areas, and regulatory
//! elements. Identity, not coordinates, decides topology: bounds are compared as (line string, orientation).
//!
//! Unlike Lanelet2's loader, which records problems and still returns a partial map (and whose `load` then
//! raises), this one stops at the first problem with an error naming the element.

use std::collections::BTreeMap;

use super::geometry::{centerline, signed_distance3, P3};
use super::osm::{tag, MapError, MemberKind, OsmDoc, Tags};
use super::projection::UtmProjector;

/// A point in the local frame (metres).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Point {
    pub id: i64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// A line string: indices into the point list, in OSM order.
#[derive(Clone, Debug, PartialEq)]
pub struct LineString {
    pub id: i64,
    pub points: Vec<u32>,
    pub tags: Tags,
}

impl LineString {
    pub fn kind(&self) -> (&str, &str) {
        (
            tag(&self.tags, "type").unwrap_or(""),
            tag(&self.tags, "subtype").unwrap_or(""),
        )
    }
}

/// A line string used in one orientation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Bound {
    pub ls: u32,
    pub inverted: bool,
}

impl Bound {
    pub fn invert(self) -> Bound {
        Bound {
            ls: self.ls,
            inverted: !self.inverted,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Lanelet {
    pub id: i64,
    pub left: Bound,
    pub right: Bound,
    /// A custom centre line (role `centerline`), used as given.
    pub centerline_ls: Option<u32>,
    pub tags: Tags,
    /// Indices of the regulatory elements it refers to, in member order.
    pub regulatory: Vec<u32>,
}

/// A multipolygon area: its outer ring as closed point indices.
#[derive(Clone, Debug, PartialEq)]
pub struct Area {
    pub id: i64,
    pub outer: Vec<u32>,
    pub inners: Vec<Vec<u32>>,
    pub tags: Tags,
}

/// A regulatory element and its members by role.
#[derive(Clone, Debug, PartialEq)]
pub struct RegulatoryElement {
    pub id: i64,
    pub subtype: String,
    /// (role, member kind, member id).
    pub members: Vec<(String, MemberKind, i64)>,
    pub tags: Tags,
}

/// How coordinates were obtained.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Frame {
    /// UTM in the origin's zone minus the origin (Lanelet2's `UtmProjector`).
    Utm { lat: f64, lon: f64 },
    /// The map's own `local_x`/`local_y` node tags.
    LocalTags,
}

/// A loaded Lanelet2 map.
#[derive(Clone, Debug)]
pub struct LaneletMap {
    pub frame: Frame,
    pub points: Vec<Point>,
    pub linestrings: Vec<LineString>,
    pub lanelets: Vec<Lanelet>,
    pub areas: Vec<Area>,
    pub regulatory: Vec<RegulatoryElement>,
    pub point_index: BTreeMap<i64, u32>,
    pub ls_index: BTreeMap<i64, u32>,
    pub lanelet_index: BTreeMap<i64, u32>,
}

/// Largest distance of a point from the origin accepted (a UTM zone is about 670 km wide).
pub const MAX_EXTENT_M: f64 = 500_000.0;

/// Most points of one lanelet bound. The real maps at hand have at most 40; a 20,000-point bound took 53 s to
/// compile (the centre line's candidate search is quadratic).
pub const MAX_BOUND_POINTS: usize = 4096;

fn lerr(id: i64, problem: impl Into<String>) -> MapError {
    MapError::Element {
        kind: "relation",
        id,
        problem: problem.into(),
    }
}

/// The consistency rules Lanelet2's regulatory element constructors enforce (a map that breaks one does not load
/// in Lanelet2, so it does not load here either).
fn check_regulatory(
    doc: &OsmDoc,
    id: i64,
    subtype: &str,
    tags: &Tags,
    members: &[super::osm::Member],
) -> Result<(), MapError> {
    let count = |r: &str| members.iter().filter(|m| m.role == r).count();
    let fail = |m: &str| Err(lerr(id, format!("{subtype} regulatory element: {m}")));
    match subtype {
        "traffic_light" => {
            if count("refers") == 0 {
                return fail("no traffic light (refers) defined");
            }
            if count("ref_line") > 1 {
                return fail("more than one stop line (ref_line)");
            }
        }
        "right_of_way" => {
            if count("right_of_way") == 0 {
                return fail("no lanelet with right of way");
            }
            if count("yield") == 0 {
                return fail("no lanelet that has to yield");
            }
        }
        "traffic_sign" | "speed_limit" => match members.iter().find(|m| m.role == "refers") {
            Some(m)
                if m.kind == MemberKind::Way && tag(&doc.way(m.id).tags, "subtype").is_none() =>
            {
                return fail("a traffic sign without subtype")
            }
            Some(_) => {}
            None if tag(tags, "sign_type").is_none() => {
                return fail(
                    "the type of the traffic sign cannot be determined (no refers, no sign_type)",
                )
            }
            None => {}
        },
        "all_way_stop" => {
            if count("right_of_way") > 0 {
                return fail("an all-way stop must not have a lanelet with right of way");
            }
            let lines = count("ref_line");
            if lines > 0 && lines != count("yield") {
                return fail("one stop line per lanelet, or none");
            }
        }
        _ => {}
    }
    Ok(())
}

impl LaneletMap {
    /// Builds the map. `origin` selects the UTM frame; `None` requires `local_x`/`local_y` tags on every node.
    pub fn from_osm(doc: &OsmDoc, origin: Option<(f64, f64)>) -> Result<LaneletMap, MapError> {
        let frame = match origin {
            Some((lat, lon)) => {
                if !(-80.0..84.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
                    return Err(MapError::Unsupported {
                        what: format!("origin ({lat}, {lon}) is outside the UTM range"),
                    });
                }
                Frame::Utm { lat, lon }
            }
            None => Frame::LocalTags,
        };
        let proj = origin.map(|(lat, lon)| UtmProjector::new(lat, lon));
        let mut map = LaneletMap {
            frame,
            points: Vec::with_capacity(doc.nodes.len()),
            linestrings: Vec::new(),
            lanelets: Vec::new(),
            areas: Vec::new(),
            regulatory: Vec::new(),
            point_index: BTreeMap::new(),
            ls_index: BTreeMap::new(),
            lanelet_index: BTreeMap::new(),
        };
        // Points in ascending id (Lanelet2 iterates its std::map).
        let mut nodes: Vec<_> = doc.nodes.iter().collect();
        nodes.sort_by_key(|n| n.id);
        for n in nodes {
            let num = |k: &str| -> Result<Option<f64>, MapError> {
                match tag(&n.tags, k) {
                    None => Ok(None),
                    Some(v) => v
                        .trim()
                        .parse::<f64>()
                        .ok()
                        .filter(|x| x.is_finite())
                        .map(Some)
                        .ok_or_else(|| MapError::Element {
                            kind: "node",
                            id: n.id,
                            problem: format!("tag {k}={v:?} is not a finite number"),
                        }),
                }
            };
            let z = num("ele")?.unwrap_or(0.0);
            let (x, y) = match &proj {
                Some(p) => p.forward(n.lat, n.lon),
                None => match (num("local_x")?, num("local_y")?) {
                    (Some(x), Some(y)) => (x, y),
                    _ => {
                        return Err(MapError::Element {
                            kind: "node",
                            id: n.id,
                            problem: "no local_x/local_y tags (give an origin to project lat/lon)"
                                .into(),
                        })
                    }
                },
            };
            if x.abs() > MAX_EXTENT_M || y.abs() > MAX_EXTENT_M {
                return Err(MapError::Element {
                    kind: "node",
                    id: n.id,
                    problem: format!(
                        "position ({x:.0}, {y:.0}) m is more than {MAX_EXTENT_M} m from the origin"
                    ),
                });
            }
            map.point_index.insert(n.id, map.points.len() as u32);
            map.points.push(Point { id: n.id, x, y, z });
        }
        let mut ways: Vec<_> = doc.ways.iter().collect();
        ways.sort_by_key(|w| w.id);
        for w in ways {
            if w.nodes.is_empty() {
                return Err(MapError::Element {
                    kind: "way",
                    id: w.id,
                    problem: "has no nodes".into(),
                });
            }
            let points = w.nodes.iter().map(|n| map.point_index[n]).collect();
            map.ls_index.insert(w.id, map.linestrings.len() as u32);
            map.linestrings.push(LineString {
                id: w.id,
                points,
                tags: w.tags.clone(),
            });
        }
        let mut rels: Vec<_> = doc.relations.iter().collect();
        rels.sort_by_key(|r| r.id);
        let mut reg_index = BTreeMap::new();
        for r in &rels {
            if tag(&r.tags, "type") == Some("regulatory_element") {
                let subtype = tag(&r.tags, "subtype")
                    .ok_or_else(|| lerr(r.id, "regulatory element has no subtype tag"))?;
                check_regulatory(doc, r.id, subtype, &r.tags, &r.members)?;
                reg_index.insert(r.id, map.regulatory.len() as u32);
                map.regulatory.push(RegulatoryElement {
                    id: r.id,
                    subtype: subtype.to_string(),
                    members: r
                        .members
                        .iter()
                        .map(|m| (m.role.clone(), m.kind, m.id))
                        .collect(),
                    tags: r.tags.clone(),
                });
            }
        }
        for r in &rels {
            match tag(&r.tags, "type") {
                Some("lanelet") => {
                    let bound = |role: &str| -> Result<u32, MapError> {
                        let ms: Vec<_> = r.members.iter().filter(|m| m.role == role).collect();
                        match ms[..] {
                            [m] if m.kind == MemberKind::Way => Ok(map.ls_index[&m.id]),
                            [_] => Err(lerr(r.id, format!("lanelet {role} bound is not a way"))),
                            _ => Err(lerr(
                                r.id,
                                format!(
                                    "lanelet has {} {role} bounds, expected exactly one",
                                    ms.len()
                                ),
                            )),
                        }
                    };
                    let (left, right) = (bound("left")?, bound("right")?);
                    for (ls, role) in [(left, "left"), (right, "right")] {
                        let n = map.linestrings[ls as usize].points.len();
                        if n > MAX_BOUND_POINTS {
                            return Err(lerr(
                                r.id,
                                format!(
                                    "lanelet {role} bound (way {}) has {n} points, more than the limit of \
                                     {MAX_BOUND_POINTS} (Lanelet2's centre-line construction grows with the \
                                     square of it)",
                                    map.linestrings[ls as usize].id
                                ),
                            ));
                        }
                        if n < 2 {
                            return Err(lerr(
                                r.id,
                                format!(
                                    "lanelet {role} bound (way {}) has fewer than 2 points",
                                    map.linestrings[ls as usize].id
                                ),
                            ));
                        }
                    }
                    let (left, right) = align(
                        &map,
                        Bound {
                            ls: left,
                            inverted: false,
                        },
                        Bound {
                            ls: right,
                            inverted: false,
                        },
                    );
                    let centerline_ls = match r.members.iter().find(|m| m.role == "centerline") {
                        Some(m) if m.kind == MemberKind::Way => Some(map.ls_index[&m.id]),
                        Some(_) => return Err(lerr(r.id, "lanelet centerline is not a way")),
                        None => None,
                    };
                    let regulatory = r
                        .members
                        .iter()
                        .filter(|m| m.role == "regulatory_element")
                        .map(|m| reg_index.get(&m.id).copied().ok_or_else(|| lerr(r.id, format!("regulatory element {} is not a regulatory_element relation", m.id))))
                        .collect::<Result<Vec<_>, _>>()?;
                    map.lanelet_index.insert(r.id, map.lanelets.len() as u32);
                    map.lanelets.push(Lanelet {
                        id: r.id,
                        left,
                        right,
                        centerline_ls,
                        tags: r.tags.clone(),
                        regulatory,
                    });
                }
                Some("multipolygon") => {
                    let ring = |role: &str| -> Vec<i64> {
                        r.members
                            .iter()
                            .filter(|m| m.role == role && m.kind == MemberKind::Way)
                            .map(|m| m.id)
                            .collect()
                    };
                    let outer = ring("outer");
                    if outer.is_empty() {
                        return Err(lerr(r.id, "area has no outer bound"));
                    }
                    let outer = assemble_ring(&map, doc, r.id, &outer)?;
                    let inners = if ring("inner").is_empty() {
                        Vec::new()
                    } else {
                        vec![assemble_ring(&map, doc, r.id, &ring("inner"))?]
                    };
                    map.areas.push(Area {
                        id: r.id,
                        outer,
                        inners,
                        tags: r.tags.clone(),
                    });
                }
                _ => {}
            }
        }
        Ok(map)
    }

    /// Points of a bound in its orientation.
    pub fn bound_points(
        &self,
        b: Bound,
    ) -> impl DoubleEndedIterator<Item = &Point> + ExactSizeIterator + '_ {
        let pts = &self.linestrings[b.ls as usize].points;
        let inv = b.inverted;
        (0..pts.len())
            .map(move |i| &self.points[pts[if inv { pts.len() - 1 - i } else { i }] as usize])
    }

    pub fn bound_xy(&self, b: Bound) -> Vec<[f64; 2]> {
        self.bound_points(b).map(|p| [p.x, p.y]).collect()
    }

    /// First and last point ids of a bound in its orientation.
    pub fn bound_ends(&self, b: Bound) -> (i64, i64) {
        let mut it = self.bound_points(b);
        let first = it.next().map_or(0, |p| p.id);
        let last = it.next_back().map_or(first, |p| p.id);
        (first, last)
    }
}

/// Chains ways into one closed ring by shared end points (inverting ways as needed).
fn assemble_ring(
    map: &LaneletMap,
    doc: &OsmDoc,
    area: i64,
    ways: &[i64],
) -> Result<Vec<u32>, MapError> {
    let _ = doc;
    let mut left: Vec<Vec<u32>> = ways
        .iter()
        .map(|w| map.linestrings[map.ls_index[w] as usize].points.clone())
        .collect();
    let mut ring = left.remove(0);
    while !left.is_empty() {
        let end = *ring.last().expect("non-empty");
        let pos = left
            .iter()
            .position(|w| w[0] == end || *w.last().expect("non-empty") == end);
        let Some(pos) = pos else {
            if ring.first() == ring.last() {
                break;
            }
            return Err(lerr(area, "area outer ways do not form a closed ring"));
        };
        let mut w = left.remove(pos);
        if w[0] != end {
            w.reverse();
        }
        ring.extend_from_slice(&w[1..]);
    }
    // Lanelet2 needs exactly one closed outer ring.
    if ring.len() < 2 || ring.first() != ring.last() {
        return Err(lerr(area, "area outer ways do not form a closed ring"));
    }
    ring.pop();
    if ring.len() < 3 {
        return Err(lerr(area, "area ring has fewer than 3 points"));
    }
    Ok(ring)
}

/// Orients a lanelet's bounds as Lanelet2's `geometry::align` does (the right bound must lie right of the left
/// bound and vice versa; a bound that does not is inverted).
fn align(map: &LaneletMap, left: Bound, right: Bound) -> (Bound, Bound) {
    let pts3 = |b: Bound| -> Vec<P3> { map.bound_points(b).map(|p| [p.x, p.y, p.z]).collect() };
    let (mut l, mut r) = (left, right);
    let (lp, rp) = (pts3(l), pts3(r));
    if (lp.len() <= 1 && rp.len() <= 1) || lp.is_empty() || rp.is_empty() {
        return (l, r);
    }
    let mid = |v: &[P3]| -> P3 {
        if v.len() > 2 {
            v[v.len() / 2]
        } else {
            let (a, b) = (v[0], v[v.len() - 1]);
            [
                (a[0] + b[0]) * 0.5,
                (a[1] + b[1]) * 0.5,
                (a[2] + b[2]) * 0.5,
            ]
        }
    };
    let right_of_left = signed_distance3(&lp, mid(&rp)) < 0.0;
    if !right_of_left && lp.len() > 1 {
        l = l.invert();
    }
    let lp = pts3(l);
    let left_of_right = signed_distance3(&rp, mid(&lp)) > 0.0;
    if !left_of_right && rp.len() > 1 {
        r = r.invert();
    }
    (l, r)
}

/// The centre line of a lanelet in its own direction (custom centre line if the map has one).
pub fn lanelet_centerline(map: &LaneletMap, index: u32) -> Vec<P3> {
    let l = &map.lanelets[index as usize];
    if let Some(ls) = l.centerline_ls {
        return map.linestrings[ls as usize]
            .points
            .iter()
            .map(|&p| {
                let q = &map.points[p as usize];
                [q.x, q.y, q.z]
            })
            .collect();
    }
    let pts = |b| {
        map.bound_points(b)
            .map(|p| (p.id, [p.x, p.y, p.z]))
            .collect::<Vec<_>>()
    };
    centerline(&pts(l.left), &pts(l.right))
}
