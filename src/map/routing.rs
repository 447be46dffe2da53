//! The vehicle routing graph as Lanelet2 builds it (`RoutingGraph(map, GermanVehicle rules)` with the default
//! distance costs: successor = mean of the two lanelets' approximated lengths, lane change = 10), and its
//! `possiblePaths` search.
//!
//! Everything that decides ties follows Lanelet2: vertices in the order Lanelet2's lanelet layer iterates
//! (libstdc++'s `unordered_map` order for lanelets inserted in ascending id), inverted copies of two-way lanelets
//! after all forward ones, out-edges in insertion order (successors by vertex, then the left and the right lane
//! change), and Dijkstra on boost's 4-ary heap with strict improvements. The path search is therefore the
//! same one, tie for tie.

use std::collections::BTreeMap;

use super::geometry::{approximated_length2d, bbox, bboxes_overlap, P2};
use super::lanelet::LaneletMap;
use super::overlap::interiors_intersect_as_boost;
use super::rules::{bounds, can_change_lane, can_pass, left_of, LaneletRef, Participant};

/// Relation of a routing-graph edge.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Relation {
    Successor,
    Left,
    Right,
    AdjacentLeft,
    AdjacentRight,
    Conflicting,
}

#[derive(Clone, Copy, Debug)]
pub struct Edge {
    pub to: u32,
    pub cost: f64,
    pub relation: Relation,
}

/// Lane change cost of the default distance module (metres).
pub const LANE_CHANGE_COST: f64 = 10.0;

/// Iteration order of libstdc++'s `std::unordered_map<Id, T>` after inserting `keys` one by one (identity hash,
/// max load factor 1), which is how Lanelet2's layers iterate on a GCC build.
pub fn libstdcxx_order(keys: &[i64]) -> Vec<i64> {
    const PRIMES: [u64; 27] = [
        13, 29, 59, 127, 257, 541, 1109, 2357, 5087, 10273, 20753, 42043, 85229, 172933, 351061,
        712697, 1447153, 2938679, 5967347, 12105013, 24567599, 49857187, 101176949, 205316173,
        416663201, 845551021, 1715926133,
    ];
    let bucket = |k: i64, n: u64| (k as u64) % n;
    // The list with, per bucket, the position of its first node (buckets are contiguous runs in the list).
    let mut list: Vec<i64> = Vec::with_capacity(keys.len());
    let mut nb: u64 = 1;
    let mut next_prime = 0usize;
    let insert = |list: &mut Vec<i64>, k: i64, nb: u64| {
        let b = bucket(k, nb);
        match list.iter().position(|&x| bucket(x, nb) == b) {
            Some(pos) => list.insert(pos, k),
            None => list.insert(0, k),
        }
    };
    let mut seen = std::collections::BTreeSet::new();
    for &k in keys {
        if !seen.insert(k) {
            continue;
        }
        let count = seen.len() as u64;
        if count > if nb == 1 { 0 } else { nb } {
            nb = PRIMES[next_prime.min(PRIMES.len() - 1)];
            next_prime += 1;
            let old = std::mem::take(&mut list);
            for x in old {
                insert(&mut list, x, nb);
            }
        }
        insert(&mut list, k, nb);
    }
    list
}

/// A built routing graph.
pub struct RoutingGraph {
    /// Vertex -> lanelet direction.
    pub vertices: Vec<LaneletRef>,
    pub index: BTreeMap<LaneletRef, u32>,
    /// Out-edges per vertex, in Lanelet2's insertion order.
    pub out: Vec<Vec<Edge>>,
    /// Approximated 2D length per vertex (the routing cost basis).
    pub length: Vec<f64>,
}

/// Most conflicting (overlapping) lanelets one routing vertex may have. Real intersections stay far below it;
/// 3,000 stacked lanelets made 9 million conflicting edges (a 219 MB pack, 913 MB of memory).
pub const MAX_CONFLICTS_PER_LANELET: usize = 512;

impl RoutingGraph {
    /// Lanelet2's vehicle routing graph of `map`; refused when a lanelet has more than
    /// [`MAX_CONFLICTS_PER_LANELET`] conflicting lanelets.
    pub fn build(map: &LaneletMap) -> Result<RoutingGraph, super::MapError> {
        let ids: Vec<i64> = map.lanelets.iter().map(|l| l.id).collect();
        let order = libstdcxx_order(&ids);
        let veh = Participant::Vehicle;
        let mut vertices: Vec<LaneletRef> = order
            .iter()
            .map(|id| LaneletRef {
                index: map.lanelet_index[id],
                inverted: false,
            })
            .filter(|&r| can_pass(map, r, veh))
            .collect();
        let forward = vertices.clone();
        vertices.extend(
            forward
                .iter()
                .map(|r| r.invert())
                .filter(|&r| can_pass(map, r, veh)),
        );
        let index: BTreeMap<LaneletRef, u32> = vertices
            .iter()
            .enumerate()
            .map(|(i, r)| (*r, i as u32))
            .collect();
        let length: Vec<f64> = vertices
            .iter()
            .map(|&r| approximated_length2d(&map.bound_xy(bounds(map, r).0)))
            .collect();
        // The point-pair search index: (min, max) point ids -> vertices, in insertion (vertex) order.
        let mut by_pair: BTreeMap<(i64, i64), Vec<u32>> = BTreeMap::new();
        let pair = |a: i64, b: i64| (a.min(b), a.max(b));
        for (v, &r) in vertices.iter().enumerate() {
            let (lb, rb) = bounds(map, r);
            let (lf, lback) = map.bound_ends(lb);
            let (rf, rback) = map.bound_ends(rb);
            for key in [
                pair(lf, rf),
                pair(lback, rback),
                pair(lf, lback),
                pair(rf, rback),
            ] {
                by_pair.entry(key).or_default().push(v as u32);
            }
        }
        let n = vertices.len();
        let mut out: Vec<Vec<Edge>> = vec![Vec::new(); n];
        let has_edge =
            |out: &Vec<Vec<Edge>>, a: u32, b: u32| out[a as usize].iter().any(|e| e.to == b);
        let follows = |a: LaneletRef, b: LaneletRef| {
            let (al, ar) = bounds(map, a);
            let (bl, br) = bounds(map, b);
            map.bound_ends(al).1 == map.bound_ends(bl).0
                && map.bound_ends(ar).1 == map.bound_ends(br).0
        };
        let polygons: Vec<Vec<P2>> = vertices
            .iter()
            .map(|&r| {
                let (lb, rb) = bounds(map, r);
                let mut p = map.bound_xy(lb);
                p.extend(map.bound_xy(rb).into_iter().rev());
                p
            })
            .collect();
        let boxes: Vec<[f64; 4]> = polygons.iter().map(|p| bbox(p)).collect();
        let forward_count = forward.len();
        let two_way: std::collections::BTreeSet<u32> =
            vertices[forward_count..].iter().map(|r| r.index).collect();
        let mut lane_changes: [Vec<(u32, u32)>; 2] = [Vec::new(), Vec::new()];
        for v in 0..n as u32 {
            let r = vertices[v as usize];
            let (lb, rb) = bounds(map, r);
            // Successors.
            let ends = pair(map.bound_ends(lb).1, map.bound_ends(rb).1);
            let following: Vec<u32> = by_pair
                .get(&ends)
                .into_iter()
                .flatten()
                .copied()
                .filter(|&c| follows(r, vertices[c as usize]))
                .collect();
            for c in following {
                out[v as usize].push(Edge {
                    to: c,
                    cost: (length[v as usize] + length[c as usize]) / 2.0,
                    relation: Relation::Successor,
                });
            }
            // Sideways: left neighbour shares our left bound as its right bound, and vice versa.
            for (side, bound) in [(0usize, lb), (1, rb)] {
                let key = pair(map.bound_ends(bound).0, map.bound_ends(bound).1);
                for &c in by_pair.get(&key).into_iter().flatten() {
                    let cr = vertices[c as usize];
                    let directly = if side == 0 {
                        left_of(map, cr, r)
                    } else {
                        left_of(map, r, cr)
                    };
                    if c == v || has_edge(&out, v, c) || !directly {
                        continue;
                    }
                    if can_change_lane(map, r, cr) {
                        if !lane_changes[side].iter().any(|&(f, _)| f == v) {
                            lane_changes[side].push((v, c));
                        }
                    } else {
                        let relation = if side == 0 {
                            Relation::AdjacentLeft
                        } else {
                            Relation::AdjacentRight
                        };
                        out[v as usize].push(Edge {
                            to: c,
                            cost: 1.0,
                            relation,
                        });
                    }
                }
            }
            // Conflicting: overlapping forward lanelets (and a two-way lanelet with its own inverse).
            for c in 0..forward_count as u32 {
                if !bboxes_overlap(&boxes[v as usize], &boxes[c as usize]) {
                    continue;
                }
                let cr = vertices[c as usize];
                if two_way.contains(&r.index) && cr.index == r.index && !r.inverted {
                    let inv = index[&r.invert()];
                    out[v as usize].push(Edge {
                        to: inv,
                        cost: 1.0,
                        relation: Relation::Conflicting,
                    });
                    out[inv as usize].push(Edge {
                        to: v,
                        cost: 1.0,
                        relation: Relation::Conflicting,
                    });
                    continue;
                }
                if has_edge(&out, v, c) || cr == r {
                    continue;
                }
                if overlaps2d(map, r, cr, &polygons[v as usize], &polygons[c as usize]) {
                    for (x, y) in [(v, cr), (c, r)] {
                        let n = out[x as usize]
                            .iter()
                            .filter(|e| e.relation == Relation::Conflicting)
                            .count();
                        if n >= MAX_CONFLICTS_PER_LANELET {
                            let ll = vertices[x as usize];
                            return Err(super::MapError::Unsupported {
                                what: format!(
                                    "lanelet {} overlaps more than {MAX_CONFLICTS_PER_LANELET} other lanelets \
                                     (the conflicting-relation limit; lanelet {} is one of them)",
                                    map.lanelets[ll.index as usize].id,
                                    map.lanelets[y.index as usize].id
                                ),
                            });
                        }
                    }
                    out[v as usize].push(Edge {
                        to: c,
                        cost: 1.0,
                        relation: Relation::Conflicting,
                    });
                    out[c as usize].push(Edge {
                        to: v,
                        cost: 1.0,
                        relation: Relation::Conflicting,
                    });
                }
            }
        }
        for (side, relation) in [(0usize, Relation::Left), (1, Relation::Right)] {
            for &(f, t) in &lane_changes[side] {
                out[f as usize].push(Edge {
                    to: t,
                    cost: LANE_CHANGE_COST,
                    relation,
                });
            }
        }
        Ok(RoutingGraph {
            vertices,
            index,
            out,
            length,
        })
    }

    /// The graph as a compiled map stores it (`CompiledMap::{vertex, edge_ptr, edge, edge_cost}`: vertices as
    /// (lanelet index, inverted), CSR edges as (target, relation code), costs as built).
    pub fn from_stored(
        vertex: &[[i64; 2]],
        edge_ptr: &[i64],
        edge: &[[i64; 2]],
        edge_cost: &[f64],
    ) -> RoutingGraph {
        let vertices: Vec<LaneletRef> = vertex
            .iter()
            .map(|v| LaneletRef {
                index: v[0] as u32,
                inverted: v[1] == 1,
            })
            .collect();
        let index = vertices
            .iter()
            .enumerate()
            .map(|(i, r)| (*r, i as u32))
            .collect();
        let out = (0..vertices.len())
            .map(|v| {
                (edge_ptr[v] as usize..edge_ptr[v + 1] as usize)
                    .map(|e| Edge {
                        to: edge[e][0] as u32,
                        cost: edge_cost[e],
                        relation: relation_from_code(edge[e][1]).unwrap_or(Relation::Conflicting),
                    })
                    .collect()
            })
            .collect();
        RoutingGraph {
            vertices,
            index,
            out,
            length: Vec::new(),
        }
    }

    pub fn vertex(&self, r: LaneletRef) -> Option<u32> {
        self.index.get(&r).copied()
    }

    /// Targets of `v`'s edges of one relation.
    pub fn related(&self, v: u32, relation: Relation) -> impl Iterator<Item = u32> + '_ {
        self.out[v as usize]
            .iter()
            .filter(move |e| e.relation == relation)
            .map(|e| e.to)
    }

    /// Sources of edges of one relation into `v`.
    pub fn previous(&self, v: u32) -> Vec<u32> {
        (0..self.out.len() as u32)
            .filter(|&u| {
                self.out[u as usize]
                    .iter()
                    .any(|e| e.to == v && e.relation == Relation::Successor)
            })
            .collect()
    }

    /// Lanelet2's `possiblePaths(start, minRoutingCost, 0, allowLaneChanges)`: the branches of the shortest-path
    /// tree that end at the first lanelet reaching the cost, in Lanelet2's result order.
    pub fn possible_paths(&self, start: u32, min_cost: f64, lane_changes: bool) -> Vec<Vec<u32>> {
        if min_cost <= 0.0 {
            return vec![vec![start]];
        }
        let n = self.out.len();
        let mut cost = vec![f64::INFINITY; n];
        let mut pred = vec![u32::MAX; n];
        let mut predicate = vec![true; n];
        let mut leaf = vec![true; n];
        let mut seen = vec![false; n];
        cost[start as usize] = 0.0;
        pred[start as usize] = start;
        seen[start as usize] = true;
        let mut heap = Heap4::new(n);
        heap.push(start, &cost);
        while let Some(u) = heap.pop(&cost) {
            let ui = u as usize;
            predicate[ui] = cost[ui] < min_cost;
            leaf[pred[ui] as usize] = u == pred[ui];
            if !predicate[ui] {
                continue;
            }
            for e in &self.out[ui] {
                let usable = match e.relation {
                    Relation::Successor => true,
                    Relation::Left | Relation::Right => lane_changes,
                    _ => false,
                };
                if !usable {
                    continue;
                }
                let v = e.to as usize;
                let nd = cost[ui] + e.cost;
                if nd < cost[v] {
                    let undiscovered = !cost[v].is_finite();
                    cost[v] = nd;
                    pred[v] = u;
                    if !seen[v] {
                        seen[v] = true;
                    }
                    if undiscovered {
                        heap.push(e.to, &cost);
                    } else {
                        heap.update(e.to, &cost);
                    }
                }
            }
        }
        let mut paths = Vec::new();
        for v in 0..n {
            if seen[v] && leaf[v] && !predicate[v] {
                let mut path = vec![v as u32];
                let mut x = v as u32;
                while pred[x as usize] != x {
                    x = pred[x as usize];
                    path.push(x);
                }
                path.reverse();
                paths.push(path);
            }
        }
        paths
    }
}

/// Lanelet2's `overlaps2d`: neighbours (shared bounds, successors either way) never overlap; otherwise the
/// polygons' interiors must intersect as boost.geometry decides it, also for self-intersecting bounds.
fn overlaps2d(map: &LaneletMap, a: LaneletRef, b: LaneletRef, pa: &[P2], pb: &[P2]) -> bool {
    let (al, ar) = bounds(map, a);
    let (bl, br) = bounds(map, b);
    let follows = |x: LaneletRef, y: LaneletRef| {
        let (xl, xr) = bounds(map, x);
        let (yl, yr) = bounds(map, y);
        map.bound_ends(xl).1 == map.bound_ends(yl).0 && map.bound_ends(xr).1 == map.bound_ends(yr).0
    };
    if ar == bl
        || al == br
        || al.invert() == bl
        || ar.invert() == br
        || follows(a, b)
        || follows(b, a)
        || follows(a.invert(), b)
        || follows(b.invert(), a)
    {
        return false;
    }
    interiors_intersect_as_boost(pa, pb)
}

/// boost's `d_ary_heap_indirect` with arity 4, ordered by `cost` with strict comparisons.
struct Heap4 {
    data: Vec<u32>,
    pos: Vec<usize>,
}

impl Heap4 {
    fn new(n: usize) -> Heap4 {
        Heap4 {
            data: Vec::new(),
            pos: vec![usize::MAX; n],
        }
    }

    fn push(&mut self, v: u32, cost: &[f64]) {
        self.data.push(v);
        self.pos[v as usize] = self.data.len() - 1;
        self.sift_up(self.data.len() - 1, cost);
    }

    fn update(&mut self, v: u32, cost: &[f64]) {
        let i = self.pos[v as usize];
        self.sift_up(i, cost);
    }

    fn pop(&mut self, cost: &[f64]) -> Option<u32> {
        let top = *self.data.first()?;
        self.pos[top as usize] = usize::MAX;
        let last = self.data.pop().expect("non-empty");
        if !self.data.is_empty() {
            self.data[0] = last;
            self.pos[last as usize] = 0;
            self.sift_down(cost);
        }
        Some(top)
    }

    fn sift_up(&mut self, mut i: usize, cost: &[f64]) {
        let v = self.data[i];
        let d = cost[v as usize];
        while i > 0 {
            let p = (i - 1) / 4;
            if d < cost[self.data[p] as usize] {
                self.data[i] = self.data[p];
                self.pos[self.data[i] as usize] = i;
                i = p;
            } else {
                break;
            }
        }
        self.data[i] = v;
        self.pos[v as usize] = i;
    }

    fn sift_down(&mut self, cost: &[f64]) {
        let n = self.data.len();
        let mut i = 0;
        let v = self.data[0];
        let d = cost[v as usize];
        loop {
            let first = 4 * i + 1;
            if first >= n {
                break;
            }
            let mut best = first;
            for c in first + 1..(first + 4).min(n) {
                if cost[self.data[c] as usize] < cost[self.data[best] as usize] {
                    best = c;
                }
            }
            if cost[self.data[best] as usize] < d {
                self.data[i] = self.data[best];
                self.pos[self.data[i] as usize] = i;
                i = best;
            } else {
                break;
            }
        }
        self.data[i] = v;
        self.pos[v as usize] = i;
    }
}

/// Relation codes stored in the pack.
pub fn relation_code(r: Relation) -> i64 {
    match r {
        Relation::Successor => 0,
        Relation::Left => 1,
        Relation::Right => 2,
        Relation::AdjacentLeft => 3,
        Relation::AdjacentRight => 4,
        Relation::Conflicting => 5,
    }
}

pub fn relation_from_code(c: i64) -> Option<Relation> {
    Some(match c {
        0 => Relation::Successor,
        1 => Relation::Left,
        2 => Relation::Right,
        3 => Relation::AdjacentLeft,
        4 => Relation::AdjacentRight,
        5 => Relation::Conflicting,
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn libstdcxx_order_matches_observed_gcc_order() {
        // Observed with the lanelet2 1.2.3 wheel (GCC): ids 1..8 iterate 8..1; 101..116 as below.
        assert_eq!(
            libstdcxx_order(&(1..=8).collect::<Vec<_>>()),
            (1..=8).rev().collect::<Vec<_>>()
        );
        let o = libstdcxx_order(&(101..=116).collect::<Vec<_>>());
        assert_eq!(&o[..5], &[116, 115, 114, 101, 102]);
        assert_eq!(o.len(), 16);
    }
}
