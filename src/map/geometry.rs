//! Lanelet geometry as Lanelet2 computes it: bound alignment, centre lines, lengths, and 2D overlap.
//!
//! The algorithms follow Lanelet2's (lanelet2_core `Lanelet.cpp`, `geometry/impl/*.h`) step by step so that the
//! results agree with the lanelet2 package (centre lines within 5 cm Hausdorff is the contract; on the real map
//! they agree to floating-point rounding). One known difference: when several bound points are at exactly the
//! same distance on a bound of more than 16 points, Lanelet2's R-tree returns them in an order that depends on
//! its packing; this code takes the lowest index, as Lanelet2 does for up to 16 points.

pub type P2 = [f64; 2];
pub type P3 = [f64; 3];

/// `sqrt(dx^2 + dy^2)`, as boost's pythagoras strategy (not `hypot`, which rounds differently).
#[inline]
pub fn dist2(a: P2, b: P2) -> f64 {
    let (dx, dy) = (a[0] - b[0], a[1] - b[1]);
    (dx * dx + dy * dy).sqrt()
}

/// `(a - o) x (b - o)`: positive when `b` lies left of the directed line `o -> a`.
#[inline]
pub(crate) fn cross(o: P2, a: P2, b: P2) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// `p` strictly left of the directed line `a -> b`.
#[inline]
pub fn point_is_left_of(a: P2, b: P2, p: P2) -> bool {
    cross(a, b, p) > 0.0
}

/// `q` inside the bounding box of segment `p`-`r` (with `cross == 0`: on the closed segment).
pub(crate) fn on_segment(p: P2, q: P2, r: P2) -> bool {
    p[0].min(r[0]) <= q[0]
        && q[0] <= p[0].max(r[0])
        && p[1].min(r[1]) <= q[1]
        && q[1] <= p[1].max(r[1])
}

/// Closed segment intersection (touching counts).
pub fn segments_intersect(s: (P2, P2), t: (P2, P2)) -> bool {
    let (p1, p2) = s;
    let (p3, p4) = t;
    let d1 = cross(p3, p4, p1);
    let d2 = cross(p3, p4, p2);
    let d3 = cross(p1, p2, p3);
    let d4 = cross(p1, p2, p4);
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on_segment(p3, p1, p4))
        || (d2 == 0.0 && on_segment(p3, p2, p4))
        || (d3 == 0.0 && on_segment(p1, p3, p2))
        || (d4 == 0.0 && on_segment(p1, p4, p2))
}

/// Segments cross at a point interior to both (no touching, no collinear overlap).
pub fn segments_cross_properly(s: (P2, P2), t: (P2, P2)) -> bool {
    let d1 = cross(t.0, t.1, s.0);
    let d2 = cross(t.0, t.1, s.1);
    let d3 = cross(s.0, s.1, t.0);
    let d4 = cross(s.0, s.1, t.1);
    ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
}

/// Result of projecting a point onto a 3D line string: distance, the segment, the projected point.
struct Projection {
    dist: f64,
    seg: (P3, P3),
    proj: P3,
}

fn project3(ls: &[P3], p: P3) -> Projection {
    let mut best: Option<Projection> = None;
    for w in ls.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let ap = [p[0] - a[0], p[1] - a[1], p[2] - a[2]];
        let l2 = ab[0] * ab[0] + ab[1] * ab[1] + ab[2] * ab[2];
        let t = if l2 == 0.0 {
            0.0
        } else {
            ((ap[0] * ab[0] + ap[1] * ab[1] + ap[2] * ab[2]) / l2).clamp(0.0, 1.0)
        };
        let q = if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            [a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2]]
        };
        let d = ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt();
        if best.as_ref().is_none_or(|b| d < b.dist) {
            best = Some(Projection {
                dist: d,
                seg: (a, b),
                proj: q,
            });
        }
    }
    best.unwrap_or(Projection {
        dist: 0.0,
        seg: (p, p),
        proj: p,
    })
}

fn left3(a: P3, b: P3, p: P3) -> bool {
    point_is_left_of([a[0], a[1]], [b[0], b[1]], [p[0], p[1]])
}

/// Lanelet2's `signedDistance(lineString3d, point3d)`: positive left of the line string.
pub(crate) fn signed_distance3(ls: &[P3], p: P3) -> f64 {
    let pr = project3(ls, p);
    let (s1, s2) = pr.seg;
    let mut is_left = left3(s1, s2, p);
    if s2 == pr.proj {
        // The projection is the segment's end point: the next segment may decide the side.
        if let Some(i) = ls.iter().position(|q| *q == s2) {
            if let Some(&next) = ls.get(i + 1) {
                if is_left != left3(s2, next, p) && is_left == left3(s1, s2, next) {
                    is_left = !is_left;
                }
            }
        }
    }
    if is_left {
        pr.dist
    } else {
        -pr.dist
    }
}

/// Lanelet2's centre line of bounds `left`, `right` (3D points with their ids), see the module docs.
pub fn centerline(left: &[(i64, P3)], right: &[(i64, P3)]) -> Vec<P3> {
    let (nl, nr) = (left.len(), right.len());
    if nl == 0 || nr == 0 {
        return Vec::new();
    }
    let l2: Vec<P2> = left.iter().map(|(_, p)| [p[0], p[1]]).collect();
    let r2: Vec<P2> = right.iter().map(|(_, p)| [p[0], p[1]]).collect();
    let lseg: Vec<(P2, P2)> = l2.windows(2).map(|w| (w[0], w[1])).collect();
    let rseg: Vec<(P2, P2)> = r2.windows(2).map(|w| (w[0], w[1])).collect();
    let entry = (r2[0], l2[0]);
    let exit = (l2[nl - 1], r2[nr - 1]);
    let mid3 = |a: P3, b: P3| {
        [
            (a[0] + b[0]) * 0.5,
            (a[1] + b[1]) * 0.5,
            (a[2] + b[2]) * 0.5,
        ]
    };
    let intersects = |seg: (P2, P2), cp: P2| -> bool {
        let side = |segs: &[(P2, P2)]| {
            segs.iter()
                .any(|s| segments_intersect(*s, seg) && s.0 != seg.0)
        };
        side(&lseg)
            || side(&rseg)
            || (segments_intersect(seg, entry) && point_is_left_of(entry.0, entry.1, cp))
            || (segments_intersect(seg, exit) && point_is_left_of(exit.0, exit.1, cp))
    };
    let second_crosses = |seg: (P2, P2), is_left: bool| -> bool {
        let segs = if is_left { &lseg } else { &rseg };
        segs.iter()
            .any(|s| segments_intersect(*s, seg) && s.0 != seg.1 && s.1 != seg.1)
    };
    let mut cl = vec![mid3(left[0].1, right[0].1)];
    // Best candidate on `side` (left if is_left) at index >= cur for the other bound's point `other`.
    let closest = |cl: &[P3], cur: usize, other: P2, is_left: bool| -> Option<(usize, f64)> {
        let pts = if is_left { &l2 } else { &r2 };
        let last = [cl[cl.len() - 1][0], cl[cl.len() - 1][1]];
        let d_last = dist2(other, last);
        // Points before `cur` are never candidates: leaving them out of the sort keeps the order of the rest.
        let mut order: Vec<usize> = (cur.min(pts.len())..pts.len()).collect();
        order.sort_by(|&a, &b| {
            dist2(pts[a], other)
                .total_cmp(&dist2(pts[b], other))
                .then(a.cmp(&b))
        });
        let mut best: Option<(usize, f64)> = None;
        for c in order {
            if let Some((_, bd)) = best {
                if dist2(other, pts[c]) / 2.0 - d_last > bd {
                    break;
                }
            }
            let cd = dist2(pts[c], other) / 2.0;
            if best.is_some_and(|(_, bd)| bd <= cd) {
                continue;
            }
            let cp = [(other[0] + pts[c][0]) * 0.5, (other[1] + pts[c][1]) * 0.5];
            if !intersects((last, cp), cp)
                && !second_crosses((other, pts[c]), is_left)
                && !second_crosses((pts[c], other), !is_left)
            {
                best = Some((c, cd));
            }
        }
        best
    };
    let (mut lc, mut rc) = (0usize, 0usize);
    if left[0].0 == right[0].0 {
        lc += 1;
    }
    // Bounded by the points of both bounds: every step advances lc or rc.
    while lc != nl || rc != nr {
        if lc >= nl || rc >= nr {
            break;
        }
        let lcand = closest(&cl, lc + 1, r2[rc], true);
        let rcand = closest(&cl, rc + 1, l2[lc], false);
        match (lcand, rcand) {
            (Some((li, ld)), r) if r.is_none_or(|(_, rd)| ld <= rd) => {
                cl.push(mid3(left[li].1, right[rc].1));
                lc = li;
            }
            (_, Some((ri, _))) => {
                cl.push(mid3(left[lc].1, right[ri].1));
                rc = ri;
            }
            _ => break,
        }
    }
    if !(lc == nl - 1 && rc == nr - 1) {
        cl.push(mid3(left[nl - 1].1, right[nr - 1].1));
    }
    cl
}

/// 2D length of a polyline.
pub fn length2d(pts: &[P2]) -> f64 {
    pts.windows(2).map(|w| dist2(w[0], w[1])).sum()
}

/// Lanelet2's `approximatedLength2d`: the left bound, sampled every `max(1, n / 10)` points.
pub fn approximated_length2d(left: &[P2]) -> f64 {
    let n = left.len();
    let step = (n / 10).max(1);
    let mut length = 0.0;
    let (mut i1, mut i2) = (0usize, step);
    while i2 < n {
        length += dist2(left[i1], left[i2]);
        if i2 + step >= n {
            length += dist2(left[i2], left[n - 1]);
        }
        i1 += step;
        i2 += step;
    }
    length
}

/// Axis-aligned bounding box.
pub fn bbox(pts: &[P2]) -> [f64; 4] {
    let mut b = [
        f64::INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::NEG_INFINITY,
    ];
    for p in pts {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

pub fn bboxes_overlap(a: &[f64; 4], b: &[f64; 4]) -> bool {
    a[0] <= b[2] && b[0] <= a[2] && a[1] <= b[3] && b[1] <= a[3]
}

/// Projection of `p` onto a polyline: (arc length, signed lateral offset (left positive), distance, segment
/// index). The nearest point over all segments; ties go to the earlier segment.
pub fn project(line: &[P2], s: &[f64], p: P2) -> (f64, f64, f64, usize) {
    if line.len() == 1 {
        let d = libm::hypot(p[0] - line[0][0], p[1] - line[0][1]);
        return (0.0, 0.0, d, 0);
    }
    let mut best = (0.0, 0.0, f64::INFINITY, 0);
    for i in 0..line.len() - 1 {
        let (a, b) = (line[i], line[i + 1]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let l2 = dx * dx + dy * dy;
        let t = if l2 > 0.0 {
            (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = [a[0] + t * dx, a[1] + t * dy];
        let d = libm::hypot(p[0] - q[0], p[1] - q[1]);
        if d < best.2 {
            let cross = dx * (p[1] - a[1]) - dy * (p[0] - a[0]);
            best = (
                s[i] + t * (s[i + 1] - s[i]),
                if cross >= 0.0 { d } else { -d },
                d,
                i,
            );
        }
    }
    best
}

/// The point at arc length `at` of a polyline (clamped to its ends) and the direction there.
pub fn point_at(line: &[P2], s: &[f64], at: f64) -> (P2, P2) {
    let n = line.len();
    if n == 1 {
        return (line[0], [1.0, 0.0]);
    }
    let i = s.partition_point(|&v| v <= at).clamp(1, n - 1) - 1;
    let (a, b) = (line[i], line[i + 1]);
    let len = s[i + 1] - s[i];
    let t = if len > 0.0 {
        ((at - s[i]) / len).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let d = if len > 0.0 {
        [(b[0] - a[0]) / len, (b[1] - a[1]) / len]
    } else {
        [1.0, 0.0]
    };
    ([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centerline_of_a_straight_lane() {
        let left: Vec<(i64, P3)> = (0..5).map(|i| (i, [i as f64 * 2.0, 3.5, 0.0])).collect();
        let right: Vec<(i64, P3)> = (0..3)
            .map(|i| (10 + i, [i as f64 * 4.0, 0.0, 0.0]))
            .collect();
        let c = centerline(&left, &right);
        assert_eq!(c.first().unwrap(), &[0.0, 1.75, 0.0]);
        assert_eq!(c.last().unwrap(), &[8.0, 1.75, 0.0]);
        assert!(c.iter().all(|p| (p[1] - 1.75).abs() < 1e-12));
        assert!(c.windows(2).all(|w| w[1][0] > w[0][0]));
    }

    #[test]
    fn approximated_length_samples_long_bounds() {
        let short: Vec<P2> = (0..5).map(|i| [i as f64, 0.0]).collect();
        assert_eq!(approximated_length2d(&short), 4.0);
        let long: Vec<P2> = (0..25)
            .map(|i| [i as f64, if i % 2 == 0 { 0.0 } else { 1.0 }])
            .collect();
        assert!(approximated_length2d(&long) < length2d(&long));
    }
}
