//! Lanelet matching as Lanelet2's `lanelet2_matching` computes it (`getProbabilisticMatches`), plus the
//! probability conversion of `lanelet2anchors`.
//!
//! - Candidates: every lanelet whose polygon (left bound, then the right bound reversed) lies within `max_dist`
//!   of the object: its hull polygon, or its position when the hull is empty. Distance 0 when they touch or
//!   overlap; otherwise the smallest point-to-segment distance.
//! - Both directions of every candidate are matches (no traffic rules here).
//! - Squared Mahalanobis distance of a direction: project the position onto the centre line (first closest
//!   segment, clamped), take the lane direction as the chord from `s - 0.5` to `s + 0.5` (clamped to the line),
//!   then `(yaw difference * kappa)^2 + d^T Sigma^-1 d` with `d` the offset to the projected point and `Sigma`
//!   diagonal with `pos_var` (map axes). Note that Lanelet2 multiplies by `kappa^2`: `1/kappa` acts as the yaw
//!   standard deviation.
//! - Sorted by the Mahalanobis distance; ties (rare: the yaw terms differ) by lanelet index, forward first.
//!
//! The formulas follow Lanelet2's evaluation order (`sqrt(dx*dx + dy*dy)`, the interpolation rule, the angle
//! normalisation), so values agree with the `lanelet2` package to the last bits on the example map.

use super::mapgraph::MapGraph;
use crate::map::compiled::CompiledMap;
use crate::map::geometry::P2;
use crate::map::grid::Grid;
use trajgraph_core::config::AnchorConfig;

/// Parameters of the probabilistic matching.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchParams {
    /// Position variance in x and in y (m^2), no covariance.
    pub pos_var: f64,
    pub kappa: f64,
    pub max_dist: f64,
}

/// One match: a lanelet in one direction.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub lanelet: u32,
    pub inverted: bool,
    pub distance: f64,
    pub maha_sq: f64,
}

/// A grid over lanelet bounding boxes, for candidate search.
#[derive(Clone, Debug, Default)]
pub struct Matcher {
    grid: Grid,
    boxes: Vec<[f64; 4]>,
    seen: Vec<u32>,
    epoch: u32,
}

#[inline]
fn norm(dx: f64, dy: f64) -> f64 {
    (dx * dx + dy * dy).sqrt()
}

/// Boost's point-to-segment distance (`projected_point`).
fn point_segment(p: P2, a: P2, b: P2) -> f64 {
    let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
    let (wx, wy) = (p[0] - a[0], p[1] - a[1]);
    let c1 = wx * vx + wy * vy;
    if c1 <= 0.0 {
        return norm(p[0] - a[0], p[1] - a[1]);
    }
    let c2 = vx * vx + vy * vy;
    if c2 <= c1 {
        return norm(p[0] - b[0], p[1] - b[1]);
    }
    let t = c1 / c2;
    norm(p[0] - (a[0] + vx * t), p[1] - (a[1] + vy * t))
}

/// Point in polygon, boundary included.
fn inside_or_on(poly: &[P2], p: P2) -> bool {
    let n = poly.len();
    let mut inside = false;
    for i in 0..n {
        let (a, b) = (poly[i], poly[(i + 1) % n]);
        if point_segment(p, a, b) == 0.0 {
            return true;
        }
        if (a[1] > p[1]) != (b[1] > p[1])
            && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
        {
            inside = !inside;
        }
    }
    inside
}

fn segments_touch(a: P2, b: P2, c: P2, d: P2) -> bool {
    let cross = |o: P2, p: P2, q: P2| (p[0] - o[0]) * (q[1] - o[1]) - (p[1] - o[1]) * (q[0] - o[0]);
    let (d1, d2, d3, d4) = (
        cross(c, d, a),
        cross(c, d, b),
        cross(a, b, c),
        cross(a, b, d),
    );
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    point_segment(a, c, d) == 0.0
        || point_segment(b, c, d) == 0.0
        || point_segment(c, a, b) == 0.0
        || point_segment(d, a, b) == 0.0
}

/// Boost's distance between a point/polygon (`obj`, closed implicitly) and a polygon.
fn distance(obj: &[P2], poly: &[P2]) -> f64 {
    let ring = |v: &[P2], i: usize| (v[i], v[(i + 1) % v.len()]);
    if obj.len() == 1 {
        if inside_or_on(poly, obj[0]) {
            return 0.0;
        }
        return (0..poly.len())
            .map(|i| {
                let (a, b) = ring(poly, i);
                point_segment(obj[0], a, b)
            })
            .fold(f64::INFINITY, f64::min);
    }
    // Polygons: 0 if the boundaries touch or one contains the other.
    for i in 0..obj.len() {
        let (a, b) = ring(obj, i);
        for j in 0..poly.len() {
            let (c, d) = ring(poly, j);
            if segments_touch(a, b, c, d) {
                return 0.0;
            }
        }
    }
    if inside_or_on(poly, obj[0]) || inside_or_on(obj, poly[0]) {
        return 0.0;
    }
    let mut best = f64::INFINITY;
    for i in 0..obj.len() {
        let (a, b) = ring(obj, i);
        for j in 0..poly.len() {
            let (c, d) = ring(poly, j);
            best = best
                .min(point_segment(a, c, d))
                .min(point_segment(b, c, d))
                .min(point_segment(c, a, b))
                .min(point_segment(d, a, b));
        }
    }
    best
}

/// Lanelet2's `interpolatedPointAtDistance` (dist >= 0).
fn interpolated(line: &[P2], dist: f64) -> P2 {
    let mut cum = 0.0;
    for w in line.windows(2) {
        let len = norm(w[1][0] - w[0][0], w[1][1] - w[0][1]);
        cum += len;
        if cum >= dist {
            let rem = dist - (cum - len);
            if rem < 1e-8 {
                return w[0];
            }
            let t = rem / len;
            return [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
        }
    }
    line[line.len() - 1]
}

/// Lanelet2's `toArcCoordinates(line, p).length`: the first closest segment, clamped projection.
fn arc_length(line: &[P2], p: P2) -> f64 {
    let mut best = (f64::INFINITY, 0usize, [0.0, 0.0]);
    for i in 0..line.len().saturating_sub(1) {
        let (a, b) = (line[i], line[i + 1]);
        let (vx, vy) = (b[0] - a[0], b[1] - a[1]);
        let (wx, wy) = (p[0] - a[0], p[1] - a[1]);
        let c1 = wx * vx + wy * vy;
        let q = if c1 <= 0.0 {
            a
        } else {
            let c2 = vx * vx + vy * vy;
            if c2 <= c1 {
                b
            } else {
                let t = c1 / c2;
                [a[0] + vx * t, a[1] + vy * t]
            }
        };
        let d = norm(p[0] - q[0], p[1] - q[1]);
        if d < best.0 {
            best = (d, i, q);
        }
    }
    let (_, seg, q) = best;
    let mut len = 0.0;
    for j in 0..seg {
        len += norm(line[j + 1][0] - line[j][0], line[j + 1][1] - line[j][1]);
    }
    len + norm(q[0] - line[seg][0], q[1] - line[seg][1])
}

fn normalize(a: f64) -> f64 {
    let tau = 2.0 * std::f64::consts::PI;
    let f = (a + std::f64::consts::PI) % tau;
    let f = if f > 0.0 { f } else { f + tau };
    f - std::f64::consts::PI
}

/// Squared Mahalanobis distance of a pose to a centre line (in its direction).
pub fn mahalanobis_sq(line: &[P2], pose: [f64; 3], params: &MatchParams) -> f64 {
    let p = [pose[0], pose[1]];
    let s = arc_length(line, p);
    let at = interpolated(line, s);
    let before = interpolated(line, (s - 0.5).max(0.0));
    let after = interpolated(line, s + 0.5);
    let yaw_center = normalize(libm::atan2(after[1] - before[1], after[0] - before[0]));
    let yaw_obj = normalize(libm::atan2(libm::sin(pose[2]), libm::cos(pose[2])));
    let dyaw = normalize(yaw_center - yaw_obj);
    let yaw = (dyaw * dyaw) * (params.kappa * params.kappa);
    let (dx, dy) = (p[0] - at[0], p[1] - at[1]);
    // Inverse of diag(var, var) as Eigen computes it: cofactor * (1 / det).
    let det = params.pos_var * params.pos_var;
    let inv = 1.0 / det;
    let (i00, i11) = (params.pos_var * inv, params.pos_var * inv);
    let (i01, i10) = (-0.0 * inv, -0.0 * inv);
    yaw + ((dx * i00 + dy * i10) * dx + (dx * i01 + dy * i11) * dy)
}

impl Matcher {
    pub fn new(map: &CompiledMap) -> Matcher {
        let boxes: Vec<[f64; 4]> = (0..map.num_lanelets())
            .map(|i| crate::map::geometry::bbox(&[map.left(i), map.right(i)].concat()))
            .collect();
        Matcher {
            grid: Grid::build(&boxes, 25.0),
            seen: vec![0; boxes.len()],
            boxes,
            epoch: 0,
        }
    }

    pub fn is_empty(&self) -> bool {
        self.boxes.is_empty()
    }

    /// Probabilistic matches of a pose `[x, y, yaw]` with an optional hull, sorted (see the module docs), into
    /// `out` (cleared first).
    pub fn probabilistic(
        &mut self,
        map: &CompiledMap,
        mg: &MapGraph,
        pose: [f64; 3],
        hull: &[P2],
        params: &MatchParams,
        out: &mut Vec<Match>,
    ) {
        out.clear();
        let _ = mg;
        if self.boxes.is_empty() || params.max_dist < 0.0 {
            return;
        }
        let point = [[pose[0], pose[1]]];
        let obj: &[P2] = if hull.is_empty() { &point } else { hull };
        let mut q = crate::map::geometry::bbox(obj);
        if params.max_dist > 0.0 {
            q = [
                q[0] - params.max_dist,
                q[1] - params.max_dist,
                q[2] + params.max_dist,
                q[3] + params.max_dist,
            ];
        }
        self.epoch = self.epoch.wrapping_add(1);
        if self.epoch == 0 {
            self.seen.iter_mut().for_each(|s| *s = 0);
            self.epoch = 1;
        }
        let g = &self.grid;
        let (x0, y0) = g.cell_of(q[0], q[1]);
        let (x1, y1) = g.cell_of(q[2], q[3]);
        for cy in y0..=y1 {
            for cx in x0..=x1 {
                let cell = cy * g.nx + cx;
                for &l in &g.items[g.ptr[cell] as usize..g.ptr[cell + 1] as usize] {
                    let l = l as usize;
                    if self.seen[l] == self.epoch {
                        continue;
                    }
                    self.seen[l] = self.epoch;
                    let b = self.boxes[l];
                    if b[0] > q[2] || b[2] < q[0] || b[1] > q[3] || b[3] < q[1] {
                        continue;
                    }
                    let d = lanelet_distance(map, l, obj);
                    if d > params.max_dist {
                        continue;
                    }
                    let center = map.center(l);
                    // Bounded: the caller reserves room for its worst case; beyond it, further candidates are
                    // ignored rather than growing the buffer inside the prediction path.
                    if center.len() < 2 || out.len() + 2 > out.capacity() {
                        continue;
                    }
                    out.push(Match {
                        lanelet: l as u32,
                        inverted: false,
                        distance: d,
                        maha_sq: mahalanobis_sq(center, pose, params),
                    });
                    out.push(Match {
                        lanelet: l as u32,
                        inverted: true,
                        distance: d,
                        maha_sq: mahalanobis_sq_reversed(center, pose, params),
                    });
                }
            }
        }
        out.sort_unstable_by(|a, b| {
            a.maha_sq
                .total_cmp(&b.maha_sq)
                .then(a.lanelet.cmp(&b.lanelet))
                .then(a.inverted.cmp(&b.inverted))
        });
    }
}

/// Distance from an object to a lanelet's polygon without building the polygon.
fn lanelet_distance(map: &CompiledMap, l: usize, obj: &[P2]) -> f64 {
    // The polygon: left bound, then the right bound reversed (a small copy on the stack for typical lanelets).
    let (left, right) = (map.left(l), map.right(l));
    let mut buf = [[0.0f64; 2]; 128];
    let n = left.len() + right.len();
    if n <= buf.len() {
        buf[..left.len()].copy_from_slice(left);
        for (k, p) in right.iter().rev().enumerate() {
            buf[left.len() + k] = *p;
        }
        distance(obj, &buf[..n])
    } else {
        let mut poly = left.to_vec();
        poly.extend(right.iter().rev());
        distance(obj, &poly)
    }
}

fn mahalanobis_sq_reversed(center: &[P2], pose: [f64; 3], params: &MatchParams) -> f64 {
    let mut buf = [[0.0f64; 2]; 128];
    if center.len() <= buf.len() {
        for (k, p) in center.iter().rev().enumerate() {
            buf[k] = *p;
        }
        mahalanobis_sq(&buf[..center.len()], pose, params)
    } else {
        let rev: Vec<P2> = center.iter().rev().copied().collect();
        mahalanobis_sq(&rev, pose, params)
    }
}

/// `lanelet2anchors`' probabilities of matches (`_convert_distances_to_probabilities` on `maha_sq + eps` over
/// all matches, closeness below `match_closeness_min` set to 0, normalised; then one entry per lanelet: the
/// last one above `match_prob_min`, as its dict keeps). Output: (probability, match index), most probable first
/// (ties: lower lanelet index, forward first).
pub fn anchor_probabilities(matches: &[Match], cfg: &AnchorConfig, out: &mut Vec<(f64, u32)>) {
    out.clear();
    if matches.is_empty() {
        return;
    }
    let eps = f64::EPSILON;
    let dmin = matches
        .iter()
        .map(|m| m.maha_sq + eps)
        .fold(f64::INFINITY, f64::min);
    let close = |m: &Match| {
        let d = m.maha_sq + eps;
        let c = 1.0 - (d - dmin) / d;
        if c < cfg.match_closeness_min {
            0.0
        } else {
            c
        }
    };
    let total: f64 = matches.iter().map(close).sum();
    for (i, m) in matches.iter().enumerate() {
        let p = close(m) / total;
        if p <= cfg.match_prob_min {
            continue;
        }
        // A later match of the same lanelet replaces the earlier one (the package's dict), keeping its place.
        match out
            .iter_mut()
            .find(|e| matches[e.1 as usize].lanelet == m.lanelet)
        {
            Some(e) => *e = (p, i as u32),
            None => out.push((p, i as u32)),
        }
    }
    out.sort_unstable_by(|a, b| {
        let (ma, mb) = (&matches[a.1 as usize], &matches[b.1 as usize]);
        b.0.total_cmp(&a.0)
            .then(ma.lanelet.cmp(&mb.lanelet))
            .then(ma.inverted.cmp(&mb.inverted))
    });
}
