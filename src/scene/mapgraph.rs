//! What the graph builder derives from a compiled map once, at start-up: the segment successor relation and its
//! dilations (docs/model.md: `suc-i`, segment -> its i-th successor along the driving direction, across lanelet
//! boundaries, branches fanning out), the left/right neighbour segments, centre-line arc lengths for
//! projections, and per-vertex routing adjacency.

use crate::map::compiled::CompiledMap;
pub use crate::map::geometry::{point_at, project};
use crate::map::routing::relation_from_code;
use crate::map::routing::Relation;

/// Compressed rows: the items of row `i` are `items[ptr[i]..ptr[i + 1]]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Csr {
    pub ptr: Vec<u32>,
    pub items: Vec<u32>,
}

impl Csr {
    pub fn row(&self, i: usize) -> &[u32] {
        &self.items[self.ptr[i] as usize..self.ptr[i + 1] as usize]
    }

    fn from_rows(rows: &[Vec<u32>]) -> Csr {
        let mut c = Csr {
            ptr: Vec::with_capacity(rows.len() + 1),
            items: Vec::new(),
        };
        c.ptr.push(0);
        for r in rows {
            c.items.extend_from_slice(r);
            c.ptr.push(c.items.len() as u32);
        }
        c
    }
}

/// No segment / no vertex.
pub const NONE: u32 = u32::MAX;

/// The derived tables (see the module docs).
#[derive(Clone, Debug)]
pub struct MapGraph {
    /// `succ[i - 1]`: the i-th successors of every segment, ascending.
    pub succ: Vec<Csr>,
    /// Nearest segment of the left / right neighbour lanelet, or [`NONE`].
    pub left: Vec<u32>,
    pub right: Vec<u32>,
    /// Routing vertex of each lanelet in its own direction / inverted, or [`NONE`].
    pub vertex: Vec<u32>,
    pub vertex_inv: Vec<u32>,
    /// Arc length at every point of every centre line (parallel to the centre-line points in the pool).
    pub center_s: Vec<f64>,
    /// Offset of each lanelet's centre line in `center_s`.
    pub center_at: Vec<u32>,
    /// Largest number of i-th successors of one segment, per dilation.
    pub max_fanout: Vec<u32>,
}

impl MapGraph {
    pub fn new(c: &CompiledMap, dilations: usize) -> MapGraph {
        let nl = c.num_lanelets();
        let mut vertex = vec![NONE; nl];
        let mut vertex_inv = vec![NONE; nl];
        for (v, &[l, inv]) in c.vertex.iter().enumerate() {
            if inv == 1 {
                vertex_inv[l as usize] = v as u32;
            } else {
                vertex[l as usize] = v as u32;
            }
        }
        let related = |v: u32, rel: Relation| -> Vec<u32> {
            let (a, b) = (
                c.edge_ptr[v as usize] as usize,
                c.edge_ptr[v as usize + 1] as usize,
            );
            c.edge[a..b]
                .iter()
                .filter(|e| relation_from_code(e[1]) == Some(rel))
                .map(|e| e[0] as u32)
                .collect()
        };
        let ns = c.segment.len();
        // One step: next segment of the lanelet, or the first segments of the successor lanelets (driven in their
        // own direction; segments follow the centre line's direction).
        let mut next: Vec<Vec<u32>> = vec![Vec::new(); ns];
        for l in 0..nl {
            let (a, b) = (c.segment_ptr[l] as usize, c.segment_ptr[l + 1] as usize);
            if a == b {
                continue;
            }
            for s in a..b - 1 {
                next[s].push(s as u32 + 1);
            }
            if vertex[l] != NONE {
                let mut targets: Vec<u32> = related(vertex[l], Relation::Successor)
                    .into_iter()
                    .filter_map(|u| {
                        let [tl, inv] = c.vertex[u as usize];
                        let (ta, tb) = (c.segment_ptr[tl as usize], c.segment_ptr[tl as usize + 1]);
                        (inv == 0 && ta < tb).then_some(ta as u32)
                    })
                    .collect();
                targets.sort_unstable();
                targets.dedup();
                next[b - 1] = targets;
            }
        }
        let mut succ = Vec::with_capacity(dilations);
        let mut max_fanout = Vec::with_capacity(dilations);
        let mut cur: Vec<Vec<u32>> = next.clone();
        for i in 0..dilations {
            if i > 0 {
                cur = cur
                    .iter()
                    .map(|set| {
                        let mut n: Vec<u32> = set
                            .iter()
                            .flat_map(|&t| next[t as usize].iter().copied())
                            .collect();
                        n.sort_unstable();
                        n.dedup();
                        n
                    })
                    .collect();
            }
            max_fanout.push(cur.iter().map(|r| r.len() as u32).max().unwrap_or(0));
            succ.push(Csr::from_rows(&cur));
        }
        // Left/right neighbours: the lanelet's Left or AdjacentLeft (Right, AdjacentRight) vertex.
        let mut left = vec![NONE; ns];
        let mut right = vec![NONE; ns];
        for l in 0..nl {
            if vertex[l] == NONE {
                continue;
            }
            for (rels, out) in [
                ([Relation::Left, Relation::AdjacentLeft], &mut left),
                ([Relation::Right, Relation::AdjacentRight], &mut right),
            ] {
                let Some(u) = rels
                    .iter()
                    .find_map(|&r| related(vertex[l], r).first().copied())
                else {
                    continue;
                };
                let nl_ = c.vertex[u as usize][0] as usize;
                let (ta, tb) = (c.segment_ptr[nl_] as usize, c.segment_ptr[nl_ + 1] as usize);
                if ta == tb {
                    continue;
                }
                for s in c.segment_ptr[l] as usize..c.segment_ptr[l + 1] as usize {
                    let p = c.segment[s];
                    let d = |t: usize| libm::hypot(c.segment[t][0] - p[0], c.segment[t][1] - p[1]);
                    out[s] = (ta..tb)
                        .min_by(|&x, &y| d(x).total_cmp(&d(y)).then(x.cmp(&y)))
                        .map_or(NONE, |t| t as u32);
                }
            }
        }
        let mut center_s = Vec::new();
        let mut center_at = Vec::with_capacity(nl + 1);
        for l in 0..nl {
            center_at.push(center_s.len() as u32);
            let pts = c.center(l);
            let mut acc = 0.0;
            for (k, p) in pts.iter().enumerate() {
                if k > 0 {
                    acc += libm::hypot(p[0] - pts[k - 1][0], p[1] - pts[k - 1][1]);
                }
                center_s.push(acc);
            }
        }
        center_at.push(center_s.len() as u32);
        MapGraph {
            succ,
            left,
            right,
            vertex,
            vertex_inv,
            center_s,
            center_at,
            max_fanout,
        }
    }

    /// Arc lengths of the centre-line points of lanelet `l`.
    pub fn center_s(&self, l: usize) -> &[f64] {
        &self.center_s[self.center_at[l] as usize..self.center_at[l + 1] as usize]
    }
}
