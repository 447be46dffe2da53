//! Building the anchor table (`super::anchor_table`) from a compiled map: enumeration, polylines and the
//! diversity order (the rules are in the table's module docs), and the anchors' map-derived fields.

use trajgraph_core::config::AnchorConfig;

use super::anchor_table::{Anchor, AnchorTable};
use super::compiled::CompiledMap;
use super::geometry::{project, P2};
use super::routing::relation_from_code;
use super::routing::Relation;

impl Anchor {
    /// An anchor from its vertices and polyline; the lanelet ids, arc lengths and segment projections are derived
    /// from the map (the same way at compile time and when a pack is opened, so both give the same bits).
    pub fn new(map: &CompiledMap, vertices: Vec<u32>, line: Vec<P2>) -> Anchor {
        let mut a = Self::with_segment_projections(map, vertices, line, Vec::new());
        for &v in &a.vertices {
            let l = map.vertex[v as usize][0] as usize;
            for sg in &map.segment[map.segment_ptr[l] as usize..map.segment_ptr[l + 1] as usize] {
                a.seg_s.push(project(&a.line, &a.s, [sg[0], sg[1]]).0);
            }
        }
        a
    }

    /// An anchor whose segment projections were computed before (a pack stores them).
    pub fn with_segment_projections(
        map: &CompiledMap,
        vertices: Vec<u32>,
        line: Vec<P2>,
        seg_s: Vec<f64>,
    ) -> Anchor {
        let s = arc_lengths(&line);
        let lanelet_ids = vertices
            .iter()
            .map(|&v| {
                let [l, inv] = map.vertex[v as usize];
                if inv == 1 {
                    -map.lanelet_id[l as usize]
                } else {
                    map.lanelet_id[l as usize]
                }
            })
            .collect();
        Anchor {
            vertices,
            lanelet_ids,
            line,
            s,
            seg_s,
        }
    }
}

impl AnchorTable {
    /// Anchors of every routing vertex, the vertices shared out over `threads` threads (the result does not
    /// depend on the thread count: each vertex's anchors are computed alone and concatenated in vertex order).
    pub fn build(map: &CompiledMap, cfg: &AnchorConfig, threads: usize) -> AnchorTable {
        let nv = map.vertex.len();
        let threads = threads.clamp(1, nv.max(1));
        let chunk = nv.div_ceil(threads).max(1);
        let per_vertex: Vec<Vec<Anchor>> = std::thread::scope(|sc| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    sc.spawn(move || {
                        (t * chunk..((t + 1) * chunk).min(nv))
                            .map(|v| anchors_for_vertex(map, cfg, v as u32))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("anchor worker panicked"))
                .collect()
        });
        Self::from_vertices(cfg, per_vertex)
    }

    /// Anchors of the routing vertices `keep` accepts (the others have none): for tools that look at one area.
    pub fn build_where(
        map: &CompiledMap,
        cfg: &AnchorConfig,
        keep: impl Fn(u32) -> bool,
    ) -> AnchorTable {
        let per_vertex = (0..map.vertex.len() as u32)
            .map(|v| {
                if keep(v) {
                    anchors_for_vertex(map, cfg, v)
                } else {
                    Vec::new()
                }
            })
            .collect();
        Self::from_vertices(cfg, per_vertex)
    }
}

/// Out-edges of `v` with lane changes (Successor, Left, Right), in the graph's order: (target, relation).
fn following(map: &CompiledMap, v: u32) -> impl Iterator<Item = (u32, Relation)> + '_ {
    let (a, b) = (
        map.edge_ptr[v as usize] as usize,
        map.edge_ptr[v as usize + 1] as usize,
    );
    map.edge[a..b]
        .iter()
        .filter_map(|e| match relation_from_code(e[1]) {
            Some(r @ (Relation::Successor | Relation::Left | Relation::Right)) => {
                Some((e[0] as u32, r))
            }
            _ => None,
        })
}

fn centre(map: &CompiledMap, v: u32) -> Vec<P2> {
    let [l, inv] = map.vertex[v as usize];
    let mut c = map.center(l as usize).to_vec();
    if inv == 1 {
        c.reverse();
    }
    c
}

/// The anchors of one start vertex in the package's discovery order (depth first; see the module docs), as
/// vertex sequences.
pub fn enumerate(map: &CompiledMap, cfg: &AnchorConfig, start: u32) -> Vec<Vec<u32>> {
    fn visit(
        map: &CompiledMap,
        cfg: &AnchorConfig,
        path: &mut Vec<(u32, Option<Relation>)>,
        leaves: &mut Vec<Vec<u32>>,
    ) {
        let after_start: Vec<u32> = path[1..].iter().map(|p| p.0).collect();
        let len = length(&combined(map, &after_start, cfg));
        let mut children = 0;
        if len <= cfg.length_m {
            let cur = path.last().expect("non-empty").0;
            let next: Vec<(u32, Relation)> = following(map, cur).collect();
            for (u, rel) in next {
                path.push((u, Some(rel)));
                let left = path.iter().any(|p| p.1 == Some(Relation::Left));
                let right = path.iter().any(|p| p.1 == Some(Relation::Right));
                if left && right {
                    path.pop();
                    continue;
                }
                children += 1;
                visit(map, cfg, path, leaves);
                path.pop();
            }
        }
        // The package lists leaves in node-creation order; a leaf is created before anything visited after it,
        // so this is the order in which the walk finishes them.
        if children == 0 {
            leaves.push(path.iter().map(|p| p.0).collect());
        }
    }
    let mut leaves = Vec::new();
    visit(map, cfg, &mut vec![(start, None)], &mut leaves);
    leaves
}

/// The anchors of one start vertex in diversity order.
pub fn anchors_for_vertex(map: &CompiledMap, cfg: &AnchorConfig, start: u32) -> Vec<Anchor> {
    let leaves = enumerate(map, cfg, start);
    let mut lines: Vec<Vec<P2>> = leaves.iter().map(|a| combined(map, a, cfg)).collect();
    let order = diversity_order(&lines);
    order
        .into_iter()
        .map(|i| Anchor::new(map, leaves[i].clone(), std::mem::take(&mut lines[i])))
        .collect()
}

pub fn arc_lengths(line: &[P2]) -> Vec<f64> {
    let mut s = Vec::with_capacity(line.len());
    let mut acc = 0.0;
    for (i, p) in line.iter().enumerate() {
        if i > 0 {
            acc += libm::hypot(p[0] - line[i - 1][0], p[1] - line[i - 1][1]);
        }
        s.push(acc);
    }
    s
}

fn length(line: &[P2]) -> f64 {
    line.windows(2)
        .map(|w| libm::hypot(w[1][0] - w[0][0], w[1][1] - w[0][1]))
        .sum()
}

/// The point at fraction `alpha` of a polyline's length (shapely `interpolate(normalized=True)`).
fn at_fraction(line: &[P2], alpha: f64) -> P2 {
    let total = length(line);
    let target = alpha * total;
    let mut acc = 0.0;
    for w in line.windows(2) {
        let l = libm::hypot(w[1][0] - w[0][0], w[1][1] - w[0][1]);
        if acc + l >= target && l > 0.0 {
            let t = ((target - acc) / l).clamp(0.0, 1.0);
            return [
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ];
        }
        acc += l;
    }
    *line.last().expect("non-empty line")
}

/// The combined polyline of a sequence of vertices (see the module docs).
pub fn combined(map: &CompiledMap, vertices: &[u32], cfg: &AnchorConfig) -> Vec<P2> {
    let lines: Vec<Vec<P2>> = vertices.iter().map(|&v| centre(map, v)).collect();
    let n = lines.len();
    let gap = |a: &[P2], b: &[P2]| {
        let (e, s) = (a[a.len() - 1], b[0]);
        libm::hypot(e[0] - s[0], e[1] - s[1]) > cfg.lane_change_gap_m
    };
    // Consecutive pairs (i, i+1), the last paired with nothing; runs of lane changes collapse to (first, last).
    let mut pairs: Vec<(usize, Option<usize>, bool)> = Vec::new();
    let mut i = 0;
    while i < n {
        let change = i + 1 < n && gap(&lines[i], &lines[i + 1]);
        if change {
            let start = i;
            while i + 1 < n && gap(&lines[i], &lines[i + 1]) {
                i += 1;
            }
            pairs.push((start, Some(i), true));
        } else {
            pairs.push((i, (i + 1 < n).then_some(i + 1), false));
            i += 1;
        }
    }
    let mut out: Vec<P2> = Vec::new();
    let mut k = 0;
    let samples = cfg.blend_samples.max(2) as usize;
    while k < pairs.len() {
        let (a, b, change) = pairs[k];
        if change {
            let (l1, l2) = (&lines[a], &lines[b.expect("a change has two lines")]);
            for j in 0..samples {
                let alpha = j as f64 / (samples - 1) as f64;
                let w = alpha * alpha * (3.0 - 2.0 * alpha);
                let (p, q) = (at_fraction(l1, alpha), at_fraction(l2, alpha));
                out.push([p[0] * (1.0 - w) + q[0] * w, p[1] * (1.0 - w) + q[1] * w]);
            }
            // The pair that starts with the change's last line is covered by the blend.
            k += 2;
        } else {
            out.extend_from_slice(&lines[a]);
            k += 1;
        }
    }
    simplify(&out, cfg.simplify_tol_m)
}

/// Douglas-Peucker simplification (end points kept).
pub fn simplify(line: &[P2], tol: f64) -> Vec<P2> {
    if line.len() < 3 {
        return line.to_vec();
    }
    let mut keep = vec![false; line.len()];
    keep[0] = true;
    keep[line.len() - 1] = true;
    let mut stack = vec![(0usize, line.len() - 1)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let (p, q) = (line[a], line[b]);
        let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
        let l2 = dx * dx + dy * dy;
        let mut best = (0.0, a);
        for (i, r) in line.iter().enumerate().take(b).skip(a + 1) {
            let d = if l2 == 0.0 {
                libm::hypot(r[0] - p[0], r[1] - p[1])
            } else {
                let t = (((r[0] - p[0]) * dx + (r[1] - p[1]) * dy) / l2).clamp(0.0, 1.0);
                libm::hypot(r[0] - p[0] - t * dx, r[1] - p[1] - t * dy)
            };
            if d > best.0 {
                best = (d, i);
            }
        }
        if best.0 > tol {
            keep[best.1] = true;
            stack.push((a, best.1));
            stack.push((best.1, b));
        }
    }
    line.iter()
        .zip(&keep)
        .filter(|(_, &k)| k)
        .map(|(p, _)| *p)
        .collect()
}

/// The first `len` metres of a polyline.
fn truncate(line: &[P2], len: f64) -> Vec<P2> {
    let mut out = vec![line[0]];
    let mut acc = 0.0;
    for w in line.windows(2) {
        let l = libm::hypot(w[1][0] - w[0][0], w[1][1] - w[0][1]);
        if acc + l >= len {
            let t = if l > 0.0 {
                ((len - acc) / l).clamp(0.0, 1.0)
            } else {
                0.0
            };
            out.push([
                w[0][0] + t * (w[1][0] - w[0][0]),
                w[0][1] + t * (w[1][1] - w[0][1]),
            ]);
            return out;
        }
        acc += l;
        out.push(w[1]);
    }
    out
}

/// Greedy diversity order of polylines (see the module docs); returns indices, most distinct first.
pub fn diversity_order(lines: &[Vec<P2>]) -> Vec<usize> {
    diversity_order_with(lines, &|a, b| buffer_iou(a, b, 1.0))
}

/// [`diversity_order`] with another IoU function (for accuracy checks).
pub fn diversity_order_with(lines: &[Vec<P2>], iou: &dyn Fn(&[P2], &[P2]) -> f64) -> Vec<usize> {
    let n = lines.len();
    let mut dist = vec![0.0f64; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let m = length(&lines[i]).min(length(&lines[j]));
            let d = 1.0 - iou(&truncate(&lines[i], m), &truncate(&lines[j], m));
            dist[i * n + j] = d;
            dist[j * n + i] = d;
        }
    }
    let mut alive: Vec<usize> = (0..n).collect();
    let mut removed = Vec::with_capacity(n);
    while alive.len() > 1 {
        // The smallest sum; ties: the earliest in the current order (Python's `min` over the dict).
        let sums: Vec<f64> = alive
            .iter()
            .map(|&i| {
                alive
                    .iter()
                    .filter(|&&j| j != i)
                    .map(|&j| dist[i * n + j])
                    .sum()
            })
            .collect();
        let mut best = 0;
        for k in 1..alive.len() {
            if sums[k] < sums[best] {
                best = k;
            }
        }
        removed.push(alive.remove(best));
    }
    removed.extend(alive);
    removed.reverse();
    removed
}

/// Interval of x where the horizontal line at `y` meets the capsule of radius `r` around segment p-q.
fn capsule_interval(p: P2, q: P2, r: f64, y: f64) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for c in [p, q] {
        let dy = y - c[1];
        if dy.abs() <= r {
            let w = (r * r - dy * dy).sqrt();
            lo = lo.min(c[0] - w);
            hi = hi.max(c[0] + w);
        }
    }
    // The swept rectangle: 0 <= (x - p) . d <= L and |(x - p) . n| <= r, for x = (X, y).
    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
    let l = libm::hypot(dx, dy);
    if l > 0.0 {
        let (ux, uy) = (dx / l, dy / l);
        let (nx, ny) = (-uy, ux);
        // Constraint a*X + b in [lo_c, hi_c] for the two directions.
        let mut xl = f64::NEG_INFINITY;
        let mut xh = f64::INFINITY;
        let mut ok = true;
        for (a, b, cl, ch) in [
            (ux, (y - p[1]) * uy - p[0] * ux, 0.0, l),
            (nx, (y - p[1]) * ny - p[0] * nx, -r, r),
        ] {
            if a.abs() < 1e-15 {
                if b < cl || b > ch {
                    ok = false;
                }
            } else {
                let (x1, x2) = ((cl - b) / a, (ch - b) / a);
                xl = xl.max(x1.min(x2));
                xh = xh.min(x1.max(x2));
            }
        }
        if ok && xl <= xh {
            lo = lo.min(xl);
            hi = hi.max(xh);
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// Intervals of one buffered polyline on the scanline `y`, merged and sorted, into `out`.
fn line_intervals(line: &[P2], r: f64, y: f64, active: &[usize], out: &mut Vec<(f64, f64)>) {
    out.clear();
    for &i in active {
        if let Some(iv) = capsule_interval(line[i], line[i + 1], r, y) {
            out.push(iv);
        }
    }
    if line.len() == 1 {
        if let Some(iv) = capsule_interval(line[0], line[0], r, y) {
            out.push(iv);
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut m = 0;
    for k in 0..out.len() {
        if m > 0 && out[k].0 <= out[m - 1].1 {
            out[m - 1].1 = out[m - 1].1.max(out[k].1);
        } else {
            out[m] = out[k];
            m += 1;
        }
    }
    out.truncate(m);
}

/// Area of intersection over area of union of two polylines buffered by `r` (round caps and joins), by exact
/// per-scanline intervals integrated with the midpoint rule (`r / IOU_ROWS_PER_RADIUS` apart). The lines are first rotated so that
/// their overall direction (first point to farthest point) runs along the scanlines, which keeps the number of
/// scanlines small.
pub fn buffer_iou(a: &[P2], b: &[P2], r: f64) -> f64 {
    let rotated = |l: &[P2], c: f64, s: f64| -> Vec<P2> {
        l.iter()
            .map(|p| [p[0] * c + p[1] * s, -p[0] * s + p[1] * c])
            .collect()
    };
    let o = a[0];
    let far = a
        .iter()
        .chain(b)
        .copied()
        .max_by(|p, q| {
            libm::hypot(p[0] - o[0], p[1] - o[1]).total_cmp(&libm::hypot(q[0] - o[0], q[1] - o[1]))
        })
        .unwrap_or(o);
    let ang = libm::atan2(far[1] - o[1], far[0] - o[0]);
    let (c, s) = (libm::cos(ang), libm::sin(ang));
    buffer_iou_scan(
        &rotated(a, c, s),
        &rotated(b, c, s),
        r,
        r / IOU_ROWS_PER_RADIUS,
    )
}

/// Scanlines per buffer radius of [`buffer_iou`]: 20 keeps the distances within about 1e-4 of the exact value
/// (the unit test below checks 1e-4 against a 50x finer step), the size of the difference between exact circles
/// and GEOS's 16-segment arcs. Near-ties can order differently at any step (docs/scene.md, tie rule).
pub const IOU_ROWS_PER_RADIUS: f64 = 20.0;

fn buffer_iou_scan(a: &[P2], b: &[P2], r: f64, h: f64) -> f64 {
    let ymin = a
        .iter()
        .chain(b)
        .map(|p| p[1])
        .fold(f64::INFINITY, f64::min)
        - r;
    let ymax = a
        .iter()
        .chain(b)
        .map(|p| p[1])
        .fold(f64::NEG_INFINITY, f64::max)
        + r;
    let rows = ((ymax - ymin) / h).ceil() as usize;
    let segs = |l: &[P2]| -> Vec<(f64, f64, usize)> {
        let mut v: Vec<(f64, f64, usize)> = (0..l.len().saturating_sub(1))
            .map(|i| {
                (
                    l[i][1].min(l[i + 1][1]) - r,
                    l[i][1].max(l[i + 1][1]) + r,
                    i,
                )
            })
            .collect();
        v.sort_by(|x, y| x.0.total_cmp(&y.0));
        v
    };
    let (sa, sb) = (segs(a), segs(b));
    let (mut ia, mut ib) = (0, 0);
    let (mut act_a, mut act_b): (Vec<(f64, usize)>, Vec<(f64, usize)>) = (Vec::new(), Vec::new());
    let (mut ua, mut ub) = (Vec::new(), Vec::new());
    let (mut ka, mut kb) = (Vec::new(), Vec::new());
    let (mut inter, mut union) = (0.0, 0.0);
    for row in 0..rows {
        let y = ymin + (row as f64 + 0.5) * h;
        for (s, i, act) in [(&sa, &mut ia, &mut act_a), (&sb, &mut ib, &mut act_b)] {
            while *i < s.len() && s[*i].0 <= y {
                act.push((s[*i].1, s[*i].2));
                *i += 1;
            }
            act.retain(|e| e.0 >= y);
        }
        ka.clear();
        ka.extend(act_a.iter().map(|e| e.1));
        kb.clear();
        kb.extend(act_b.iter().map(|e| e.1));
        line_intervals(a, r, y, &ka, &mut ua);
        line_intervals(b, r, y, &kb, &mut ub);
        let la: f64 = ua.iter().map(|i| i.1 - i.0).sum();
        let lb: f64 = ub.iter().map(|i| i.1 - i.0).sum();
        // Intersection length of two sorted disjoint interval lists.
        let (mut i, mut j, mut li) = (0, 0, 0.0);
        while i < ua.len() && j < ub.len() {
            let lo = ua[i].0.max(ub[j].0);
            let hi = ua[i].1.min(ub[j].1);
            if hi > lo {
                li += hi - lo;
            }
            if ua[i].1 < ub[j].1 {
                i += 1;
            } else {
                j += 1;
            }
        }
        inter += li * h;
        union += (la + lb - li) * h;
    }
    if union > 0.0 {
        inter / union
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffered_iou_of_simple_shapes() {
        // Two parallel 10 m lines 1 m apart, buffered by 1 m: each is a 10 x 2 rectangle plus a disk (area 20 + pi);
        // the overlap is a 10 x 1 rectangle plus lens-shaped caps.
        let a = [[0.0, 0.0], [10.0, 0.0]];
        let b = [[0.0, 1.0], [10.0, 1.0]];
        let area = 20.0 + std::f64::consts::PI;
        // Overlap of the two disks of radius 1 at distance 1 (each cap pair): 2 r^2 acos(d / 2r) - d/2 sqrt(4 r^2 - d^2).
        let lens = 2.0 * libm::acos(0.5f64) - 0.5 * 3.0f64.sqrt();
        let inter = 10.0 + lens;
        let want = inter / (2.0 * area - inter);
        let got = buffer_iou(&a, &b, 1.0);
        assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        // Identical lines: 1; far apart: 0; rotation does not matter.
        assert!((buffer_iou(&a, &a, 1.0) - 1.0).abs() < 1e-12);
        assert_eq!(buffer_iou(&a, &[[0.0, 5.0], [10.0, 5.0]], 1.0), 0.0);
        let rot = |l: &[P2]| -> Vec<P2> {
            l.iter()
                .map(|p| [p[0] * 0.6 - p[1] * 0.8 + 3.0, p[0] * 0.8 + p[1] * 0.6 - 7.0])
                .collect()
        };
        assert!((buffer_iou(&rot(&a), &rot(&b), 1.0) - got).abs() < 1e-6);
        // The coarse step (h = r/20, midpoint rule) agrees with a fine one to well below the order's tie scale.
        let c = [[0.0, 0.0], [20.0, 0.0], [40.0, 15.0], [45.0, 40.0]];
        let d = [[0.0, 0.5], [20.0, 1.0], [42.0, 10.0], [60.0, 12.0]];
        let fine = buffer_iou_scan(&c, &d, 1.0, 1.0 / 1000.0);
        assert!(
            (buffer_iou(&c, &d, 1.0) - fine).abs() < 1e-4,
            "{} vs {fine}",
            buffer_iou(&c, &d, 1.0)
        );
    }

    #[test]
    fn simplify_keeps_shape_within_tolerance() {
        let line: Vec<P2> = (0..=100)
            .map(|i| [i as f64, libm::sin(i as f64 * 0.1)])
            .collect();
        let s = simplify(&line, 0.01);
        assert!(s.len() < line.len() && s.len() > 10);
        assert_eq!(s[0], line[0]);
        assert_eq!(*s.last().unwrap(), line[100]);
    }
}
