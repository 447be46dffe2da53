//! Lanelet overlap as lanelet2 decides it: `boost::geometry::relate(p1, p2, "T********")` ("the interiors
//! intersect") on the lanelets' 2D polygons, reproduced also for polygons that are not valid.
//!
//! lanelet2 builds a polygon from the left bound followed by the reversed right bound. The ring is open, its
//! polygon traits declare it clockwise, and nothing corrects it. A lanelet whose bounds cross each other
//! therefore hands boost a self-intersecting ("bow-tie") ring, and one with swapped bounds a counter-clockwise
//! ring.
//!
//! boost never works out which region such a ring encloses. It looks for the points where the two boundaries
//! meet and, at each of them, reads the interior off the declared orientation: for a clockwise ring the
//! interior is the side to the right of every directed edge, so right is what it takes, edge by edge, whatever
//! the ring really does. Only when the boundaries do not meet at all does it ask whether a point of one ring
//! lies inside the other, and that point-in-ring test counts windings, which does not depend on orientation.
//! For a simple clockwise ring the two views agree. For a bow-tie, the lobe that runs counter-clockwise has its
//! real interior on its left, so near every contact boost takes the outside of that lobe for interior: a
//! lanelet touching the lobe from outside conflicts, one touching it from inside does not, and one lying free
//! inside it conflicts through the winding test. Overlap of the true (even-odd) interiors gets the first two
//! wrong.
//!
//! [`interiors_intersect_as_boost`] models that:
//! 1. consecutive duplicate points are dropped (also the last point when it repeats the first);
//! 2. two edges crossing at a point interior to both: the interiors meet;
//! 3. at every contact point (an endpoint of one ring's edge lying on an edge of the other ring) each ring
//!    contributes the open angular sector on its right: at a vertex, swept clockwise from the edge leaving the
//!    vertex to the edge arriving at it (reversed); inside an edge, the right half-plane; a spike gives an
//!    empty sector. The interiors meet there when the two sectors overlap, except at a pure touch (no edge
//!    direction shared, boundaries not crossing at the point) where each sector holds both arms of the other
//!    ring: boost classifies that as a touch without interior contact (lanelet2 reports two counter-clockwise
//!    squares meeting at one corner as not overlapping, while the same squares sharing an edge do overlap);
//! 4. no crossing and no contact at all: the interiors meet when the first point of either ring has a non-zero
//!    winding number with respect to the other.
//!
//! Checked against lanelet2 1.2.3 (`lanelet2.geometry.overlaps2d`) on the synthesised bow-tie maps (the tests
//! below) and on about 17,500 random grid-snapped lanelet pairs, many of them bow-ties or counter-clockwise: it
//! disagrees on 35 of them (without the pure-touch exception of step 3, on 169), and all but two of those have
//! a ring that turns back on itself or visits a point twice.
//!
//! Angles around a contact point are never computed. Directions are compared with the exact sign of the 2x2
//! determinant of the direction vectors (an error-free product from `mul_add` and an exact expansion sum), so
//! two directions count as equal only when they are exactly parallel, and the results do not depend on any
//! tolerance or on how a platform rounds transcendental functions. The direction vectors themselves are the
//! rounded differences of the points, as everywhere else in the geometry code; for nearby points in a local
//! metric frame those differences are exact. The tests for contacts and proper crossings use the plain
//! floating-point cross product, the same as [`super::geometry`].

use std::cmp::Ordering;

use super::geometry::{cross, on_segment, segments_cross_properly, P2};

/// Whether the interiors of the polygons `a` and `b` intersect the way `boost::geometry::relate(a, b,
/// "T********")` decides it for rings declared clockwise, which is lanelet2's test for conflicting
/// lanelets; also when a ring is counter-clockwise or crosses itself (see the module documentation).
///
/// Both rings are open (a repeated first point at the end is dropped like any consecutive duplicate). For
/// simple clockwise rings this is the plain "interiors overlap" (touching along edges or at points does not
/// count). An empty ring intersects nothing. The result does not depend on the order of the arguments.
pub fn interiors_intersect_as_boost(a: &[P2], b: &[P2]) -> bool {
    let (a, b) = (dedup_ring(a), dedup_ring(b));
    let (Some(&a0), Some(&b0)) = (a.first(), b.first()) else {
        return false;
    };
    let (ea, eb) = (edges(&a), edges(&b));
    if ea
        .iter()
        .any(|&s| eb.iter().any(|&t| segments_cross_properly(s, t)))
    {
        return true;
    }
    let mut touched = false;
    for (i, &s) in ea.iter().enumerate() {
        for (j, &t) in eb.iter().enumerate() {
            for c in contacts(s, t) {
                touched = true;
                if interiors_meet_at(&corner(&a, i, c), &corner(&b, j, c)) {
                    return true;
                }
            }
        }
    }
    !touched && (winding(&a, b0) != 0 || winding(&b, a0) != 0)
}

/// The ring without consecutive duplicate points, the wrap-around pair (last, first) included. A ring whose
/// points are all equal becomes that single point.
fn dedup_ring(ring: &[P2]) -> Vec<P2> {
    let n = ring.len();
    let kept: Vec<P2> = (0..n)
        .filter(|&i| ring[i] != ring[(i + n - 1) % n])
        .map(|i| ring[i])
        .collect();
    if kept.is_empty() {
        ring.iter().take(1).copied().collect()
    } else {
        kept
    }
}

/// The ring's edges `ring[i] -> ring[i + 1]`, the closing edge last.
fn edges(ring: &[P2]) -> Vec<(P2, P2)> {
    let n = ring.len();
    (0..n).map(|i| (ring[i], ring[(i + 1) % n])).collect()
}

/// `q` lies on the closed segment `e` (collinear by the floating-point cross product, inside its bounding box):
/// the geometry module's predicates, so that contacts found here are the contacts found there.
fn on_edge(e: (P2, P2), q: P2) -> bool {
    let (p, r) = e;
    cross(p, r, q) == 0.0 && on_segment(p, q, r)
}

/// The points where edges `s` and `t` touch: each endpoint of either one that lies on the other. A point can
/// come up more than once (a shared vertex is an endpoint of both); examining it twice changes nothing.
fn contacts(s: (P2, P2), t: (P2, P2)) -> impl Iterator<Item = P2> {
    [(s.0, t), (s.1, t), (t.0, s), (t.1, s)]
        .into_iter()
        .filter(|&(q, e)| on_edge(e, q))
        .map(|(q, _)| q)
}

/// Winding number of the ring around `p` (counter-clockwise positive; `p` is not on the ring).
fn winding(ring: &[P2], p: P2) -> i32 {
    edges(ring)
        .into_iter()
        .map(|(a, b)| {
            if (a[1]..b[1]).contains(&p[1]) && cross(a, b, p) > 0.0 {
                1
            } else if (b[1]..a[1]).contains(&p[1]) && cross(a, b, p) < 0.0 {
                -1
            } else {
                0
            }
        })
        .sum()
}

fn sub(u: P2, v: P2) -> P2 {
    [u[0] - v[0], u[1] - v[1]]
}

fn is_zero(v: P2) -> bool {
    v[0] == 0.0 && v[1] == 0.0
}

/// Sign of `x` (`Equal` for both zeros, and for NaN, which valid input does not produce).
fn sign(x: f64) -> Ordering {
    x.partial_cmp(&0.0).unwrap_or(Ordering::Equal)
}

/// `a + b` and its rounding error, which add up to `a + b` exactly (Knuth's two-sum, for any magnitudes).
fn two_sum(a: f64, b: f64) -> (f64, f64) {
    let s = a + b;
    let bv = s - a;
    let av = s - bv;
    (s, (a - av) + (b - bv))
}

/// Exact sign of the sum of four doubles. Grow-expansion (Shewchuk) rewrites them into a non-overlapping
/// expansion ordered by increasing magnitude (zeros aside); its largest non-zero component carries the sign.
fn sum_sign(terms: [f64; 4]) -> Ordering {
    let mut e = [0.0; 4];
    for (n, &t) in terms.iter().enumerate() {
        let mut q = t;
        for ek in e.iter_mut().take(n) {
            let (s, err) = two_sum(q, *ek);
            *ek = err;
            q = s;
        }
        e[n] = q;
    }
    e.iter()
        .rev()
        .map(|&x| sign(x))
        .find(|s| s.is_ne())
        .unwrap_or(Ordering::Equal)
}

/// Exact sign of `a * b - c * d`. `mul_add` gives each product's rounding error exactly (as long as the
/// products neither overflow nor underflow, which coordinates in metres never come near); the four terms are
/// then summed exactly. With a non-finite product it falls back to the rounded difference.
fn det_sign(a: f64, b: f64, c: f64, d: f64) -> Ordering {
    let (p, q) = (a * b, c * d);
    if !p.is_finite() || !q.is_finite() {
        return sign(p - q);
    }
    let (ep, eq) = (a.mul_add(b, -p), c.mul_add(d, -q));
    sum_sign([ep, -eq, p, -q])
}

/// Exact orientation of direction `v` relative to direction `u`: `Greater` when `v` is counter-clockwise of `u`
/// (by less than half a turn), `Less` when clockwise, `Equal` when parallel (or either is zero).
fn turn(u: P2, v: P2) -> Ordering {
    det_sign(u[0], v[1], u[1], v[0])
}

/// `u` and `v` are non-zero and point exactly the same way. Exactly parallel non-zero vectors have the same
/// components zero, so equal component signs mean equal directions.
fn same_direction(u: P2, v: P2) -> bool {
    !is_zero(u)
        && !is_zero(v)
        && turn(u, v) == Ordering::Equal
        && sign(u[0]) == sign(v[0])
        && sign(u[1]) == sign(v[1])
}

/// Where direction `x` lies when sweeping clockwise from direction `s`: 0 at `s` itself, 1 within the first
/// half turn, 2 exactly opposite, 3 within the second half turn.
fn cw_class(s: P2, x: P2) -> u8 {
    match turn(s, x) {
        Ordering::Less => 1,
        Ordering::Greater => 3,
        Ordering::Equal if same_direction(s, x) => 0,
        Ordering::Equal => 2,
    }
}

/// Sweeping clockwise from `s`, direction `x` comes strictly before direction `y`. Two directions in the same
/// open half turn are less than half a turn apart, so their own orientation orders them.
fn cw_before(s: P2, x: P2, y: P2) -> bool {
    let (cx, cy) = (cw_class(s, x), cw_class(s, y));
    if cx == cy {
        matches!(cx, 1 | 3) && turn(x, y) == Ordering::Less
    } else {
        cx < cy
    }
}

/// The open set of directions swept clockwise from `from` to `to` (neither included). Never empty and never the
/// full turn: [`Sector::new`] refuses equal directions.
#[derive(Clone, Copy, Debug)]
struct Sector {
    from: P2,
    to: P2,
}

impl Sector {
    /// `None` when the sweep is empty: a zero direction, or `to` equal to `from` (a spike, where the ring turns
    /// straight back on itself and leaves nothing on its right).
    fn new(from: P2, to: P2) -> Option<Self> {
        (!is_zero(from) && !is_zero(to) && !same_direction(from, to)).then_some(Self { from, to })
    }

    /// Direction `x` lies strictly inside the sector.
    fn contains(&self, x: P2) -> bool {
        cw_class(self.from, x) != 0 && cw_before(self.from, x, self.to)
    }

    /// The two open sectors share a direction: they start together, or one starts inside the other.
    fn overlaps(&self, other: &Sector) -> bool {
        same_direction(self.from, other.from)
            || other.contains(self.from)
            || self.contains(other.from)
    }
}

/// A ring as seen from a contact point `c` on one of its edges.
#[derive(Clone, Copy, Debug)]
struct Corner {
    /// The ring's two directions away from `c`: forward along the ring, and back along it.
    arms: [P2; 2],
    /// The open sector right of the ring at `c` (what boost takes for interior); `None` at a spike.
    right: Option<Sector>,
}

/// Ring `ring` near the contact point `c` on its edge `i` (`ring[i] -> ring[i + 1]`): at either endpoint the
/// vertex's two edges bound the sector, inside the edge the sector is the right half-plane.
fn corner(ring: &[P2], i: usize, c: P2) -> Corner {
    let n = ring.len();
    let (p0, p1) = (ring[i], ring[(i + 1) % n]);
    let (forward, back) = if c == p0 {
        (sub(p1, c), sub(ring[(i + n - 1) % n], c))
    } else if c == p1 {
        (sub(ring[(i + 2) % n], c), sub(p0, c))
    } else {
        let d = sub(p1, p0);
        (d, [-d[0], -d[1]])
    };
    Corner {
        arms: [forward, back],
        right: Sector::new(forward, back),
    }
}

/// Whether boost finds the interiors of the two rings meeting at their common contact point.
fn interiors_meet_at(a: &Corner, b: &Corner) -> bool {
    let (Some(sa), Some(sb)) = (a.right, b.right) else {
        return false;
    };
    if !sa.overlaps(&sb) {
        return false;
    }
    // Boundaries running along each other: the overlap of the right-hand sides counts.
    let shared_arm = a
        .arms
        .iter()
        .any(|&u| b.arms.iter().any(|&v| same_direction(u, v)));
    if shared_arm {
        return true;
    }
    // No arm on an arm, so each arm lies strictly inside or strictly outside the other ring's sector.
    let b_in_a = b.arms.map(|v| sa.contains(v));
    let a_in_b = a.arms.map(|u| sb.contains(u));
    // Boundaries crossing at the point; else a pure touch, which counts when exactly one sector holds the
    // other ring's arms (one sector lies inside the other), not when each holds the other's.
    b_in_a[0] != b_in_a[1] || a_in_b[0] != a_in_b[1] || b_in_a[0] != a_in_b[0]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The result for `(a, b)`, after checking that `(b, a)` gives the same.
    fn conflict(a: &[P2], b: &[P2]) -> bool {
        let ab = interiors_intersect_as_boost(a, b);
        assert_eq!(ab, interiors_intersect_as_boost(b, a), "not symmetric");
        ab
    }

    /// lanelet2's polygon of a lanelet: the left bound, then the right bound reversed.
    fn polygon(left: &[P2], right: &[P2]) -> Vec<P2> {
        left.iter().chain(right.iter().rev()).copied().collect()
    }

    /// The synthesised maps' lanelet 1: bounds crossing at (6, 0); the lobe x < 6 runs clockwise, x > 6
    /// counter-clockwise.
    fn bowtie() -> Vec<P2> {
        polygon(
            &[[0.0, 1.0], [2.0, 1.0], [10.0, -1.0]],
            &[[0.0, -1.0], [2.0, -1.0], [10.0, 1.0]],
        )
    }

    /// A lanelet driving +x over `[x0, x1] x [y0, y1]` (left bound at `y1`): a clockwise rectangle.
    fn rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<P2> {
        polygon(&[[x0, y1], [x1, y1]], &[[x0, y0], [x1, y0]])
    }

    #[test]
    fn bowtie_polygon_is_left_then_reversed_right() {
        let expected: Vec<P2> = vec![
            [0.0, 1.0],
            [2.0, 1.0],
            [10.0, -1.0],
            [10.0, 1.0],
            [2.0, -1.0],
            [0.0, -1.0],
        ];
        assert_eq!(bowtie(), expected);
        let square: Vec<P2> = vec![[10.0, 1.0], [11.0, 1.0], [11.0, -1.0], [10.0, -1.0]];
        assert_eq!(rect(10.0, -1.0, 11.0, 1.0), square);
    }

    // The synthesised maps: whether lanelet2 reports lanelets 1 and 2 as conflicting.

    #[test]
    fn bowtie_touch_ccw_edge_conflicts() {
        assert!(conflict(&bowtie(), &rect(10.0, -1.0, 11.0, 1.0)));
    }

    #[test]
    fn bowtie_touch_ccw_edge_shared_nodes_conflicts() {
        // The map shares the nodes (10, 1) and (10, -1); the polygons are the same as without sharing.
        assert!(conflict(&bowtie(), &rect(10.0, -1.0, 11.0, 1.0)));
    }

    #[test]
    fn bowtie_touch_ccw_vertex_conflicts() {
        assert!(conflict(&bowtie(), &rect(10.0, 1.0, 11.0, 2.0)));
    }

    #[test]
    fn crossed_end_next_lanelet_conflicts() {
        let crossed = polygon(
            &[[0.0, 1.0], [8.0, 1.0], [10.0, -1.0]],
            &[[0.0, -1.0], [8.0, -1.0], [10.0, 1.0]],
        );
        assert!(conflict(&crossed, &rect(10.0, -1.0, 20.0, 1.0)));
    }

    #[test]
    fn bowtie_inside_ccw_touching_does_not_conflict() {
        let inside = polygon(&[[8.5, 0.2], [10.0, 1.0]], &[[8.5, -0.2], [10.0, -1.0]]);
        assert!(!conflict(&bowtie(), &inside));
    }

    #[test]
    fn bowtie_touch_cw_edge_does_not_conflict() {
        assert!(!conflict(&bowtie(), &rect(-1.0, -1.0, 0.0, 1.0)));
    }

    #[test]
    fn bowtie_touch_cw_vertex_does_not_conflict() {
        assert!(!conflict(&bowtie(), &rect(-1.0, 1.0, 0.0, 2.0)));
    }

    #[test]
    fn bowtie_disjoint_in_bbox_does_not_conflict() {
        assert!(!conflict(&bowtie(), &rect(5.5, 0.5, 6.5, 0.9)));
    }

    #[test]
    fn bowtie_inside_ccw_free_conflicts() {
        assert!(conflict(&bowtie(), &rect(8.5, -0.2, 9.5, 0.2)));
    }

    #[test]
    fn bowtie_inside_cw_touching_conflicts() {
        let inside = polygon(&[[0.0, 1.0], [2.0, 0.2]], &[[0.0, -1.0], [2.0, -0.2]]);
        assert!(conflict(&bowtie(), &inside));
    }

    #[test]
    fn bowtie_cross_ccw_edge_conflicts() {
        assert!(conflict(&bowtie(), &rect(9.5, -0.5, 11.0, 0.5)));
    }

    // Simple clockwise rings (valid lanelets): plain overlap of the interiors.

    #[test]
    fn cw_rectangles_overlapping_intersect() {
        assert!(conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(1.0, 1.0, 3.0, 3.0)
        ));
    }

    #[test]
    fn cw_rectangles_disjoint_do_not_intersect() {
        assert!(!conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(3.0, 0.0, 5.0, 2.0)
        ));
    }

    #[test]
    fn cw_rectangles_sharing_an_edge_exactly_do_not_intersect() {
        assert!(!conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(2.0, 0.0, 4.0, 2.0)
        ));
        assert!(!conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(0.0, 2.0, 2.0, 4.0)
        ));
    }

    #[test]
    fn cw_rectangles_touching_along_part_of_an_edge_do_not_intersect() {
        assert!(!conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(2.0, 1.0, 4.0, 3.0)
        ));
    }

    #[test]
    fn cw_rectangles_touching_at_a_corner_do_not_intersect() {
        assert!(!conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(2.0, 2.0, 4.0, 4.0)
        ));
    }

    #[test]
    fn cw_rectangle_inside_another_intersects() {
        assert!(conflict(
            &rect(0.0, 0.0, 4.0, 4.0),
            &rect(1.0, 1.0, 2.0, 2.0)
        ));
        // Inside and touching the outer boundary along an edge.
        assert!(conflict(
            &rect(0.0, 0.0, 4.0, 4.0),
            &rect(0.0, 1.0, 2.0, 2.0)
        ));
    }

    #[test]
    fn cw_rectangle_intersects_itself() {
        assert!(conflict(
            &rect(0.0, 0.0, 2.0, 2.0),
            &rect(0.0, 0.0, 2.0, 2.0)
        ));
    }

    // Simple counter-clockwise rings (lanelets with swapped bounds). Overlap, disjointness and containment
    // come out as the geometry says, but at contacts boost takes the outside for interior: lanelet2 1.2.3's
    // overlaps2d reports the squares sharing an edge, or part of one, as overlapping, and the squares meeting
    // at a corner as not overlapping. These tests pin lanelet2's answers.

    /// `rect` with the bounds swapped: a counter-clockwise rectangle.
    fn ccw_rect(x0: f64, y0: f64, x1: f64, y1: f64) -> Vec<P2> {
        polygon(&[[x0, y0], [x1, y0]], &[[x0, y1], [x1, y1]])
    }

    #[test]
    fn ccw_rect_is_counter_clockwise() {
        let square: Vec<P2> = vec![[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]];
        assert_eq!(ccw_rect(0.0, 0.0, 2.0, 2.0), square);
    }

    #[test]
    fn ccw_rectangles_overlapping_intersect() {
        assert!(conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(1.0, 1.0, 3.0, 3.0)
        ));
    }

    #[test]
    fn ccw_rectangles_disjoint_do_not_intersect() {
        assert!(!conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(3.0, 0.0, 5.0, 2.0)
        ));
    }

    #[test]
    fn ccw_rectangle_inside_another_intersects() {
        assert!(conflict(
            &ccw_rect(0.0, 0.0, 4.0, 4.0),
            &ccw_rect(1.0, 1.0, 2.0, 2.0)
        ));
    }

    #[test]
    fn ccw_rectangles_sharing_an_edge_exactly_intersect_as_in_lanelet2() {
        assert!(conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(2.0, 0.0, 4.0, 2.0)
        ));
        assert!(conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(0.0, 2.0, 2.0, 4.0)
        ));
    }

    #[test]
    fn ccw_rectangles_touching_along_part_of_an_edge_intersect_as_in_lanelet2() {
        assert!(conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(2.0, 1.0, 4.0, 3.0)
        ));
    }

    #[test]
    fn ccw_rectangles_touching_at_a_corner_do_not_intersect_as_in_lanelet2() {
        assert!(!conflict(
            &ccw_rect(0.0, 0.0, 2.0, 2.0),
            &ccw_rect(2.0, 2.0, 4.0, 4.0)
        ));
    }

    // Input handling and the exact predicates.

    #[test]
    fn closed_rings_give_the_same_results_as_open_ones() {
        let close = |mut r: Vec<P2>| {
            let first = r[0];
            r.push(first);
            r
        };
        let cases = [
            (bowtie(), rect(10.0, -1.0, 11.0, 1.0)),
            (bowtie(), rect(-1.0, -1.0, 0.0, 1.0)),
            (bowtie(), rect(8.5, -0.2, 9.5, 0.2)),
            (rect(0.0, 0.0, 2.0, 2.0), rect(2.0, 0.0, 4.0, 2.0)),
        ];
        for (a, b) in cases {
            let open = conflict(&a, &b);
            assert_eq!(conflict(&close(a), &close(b)), open);
        }
    }

    #[test]
    fn degenerate_rings_do_not_panic() {
        let sq = rect(0.0, 0.0, 2.0, 2.0);
        let degenerate: [Vec<P2>; 6] = [
            vec![],
            vec![[1.0, 1.0]],
            vec![[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]],
            vec![[0.0, 1.0], [3.0, 1.0]],
            vec![[2.0, 0.0], [2.0, 2.0]],
            vec![[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [1.0, 0.0]],
        ];
        for d in &degenerate {
            conflict(d, &sq);
            conflict(d, &bowtie());
            conflict(d, d);
        }
        assert!(!conflict(&[], &sq));
        assert!(!conflict(&[], &[]));
        // A ring of one repeated point behaves like that point.
        assert_eq!(conflict(&degenerate[1], &sq), conflict(&degenerate[2], &sq));
    }

    #[test]
    fn determinant_sign_is_exact() {
        let e = f64::EPSILON;
        // (1 + e)(1 - e/2) - 1 = e/2 - e^2/2 > 0, which the rounded products lose.
        assert_eq!((1.0 + e) * (1.0 - e / 2.0) - 1.0, 0.0);
        assert_eq!(
            det_sign(1.0 + e, 1.0 - e / 2.0, 1.0, 1.0),
            Ordering::Greater
        );
        assert_eq!(det_sign(1.0, 1.0, 1.0 + e, 1.0 - e / 2.0), Ordering::Less);
        assert_eq!(det_sign(3.0, 5.0, 5.0, 3.0), Ordering::Equal);
        assert_eq!(det_sign(0.1, 0.3, 0.3, 0.1), Ordering::Equal);
    }

    #[test]
    fn sectors_compare_directions_exactly() {
        // The clockwise quarter from +y to +x.
        let q = Sector::new([0.0, 1.0], [1.0, 0.0]).unwrap();
        assert!(q.contains([1.0, 1.0]));
        assert!(!q.contains([0.0, 2.0]) && !q.contains([3.0, 0.0]));
        assert!(!q.contains([-1.0, -1.0]) && !q.contains([-1.0, 1.0]));
        // The right half-plane of +x: clockwise from +x to -x.
        let h = Sector::new([1.0, 0.0], [-1.0, 0.0]).unwrap();
        assert!(h.contains([0.0, -1.0]) && !h.contains([0.0, 1.0]) && !h.contains([-1.0, -0.0]));
        // Three quarters clockwise from +x to +y.
        let r = Sector::new([1.0, 0.0], [0.0, 1.0]).unwrap();
        assert!(r.contains([-1.0, 0.0]) && r.contains([-1.0, 1.0]) && !r.contains([1.0, 1.0]));
        // Overlapping: the same start, or one start strictly inside the other sector.
        let low = Sector::new([1.0, -1.0], [-1.0, -1.0]).unwrap();
        assert!(h.overlaps(&r) && r.overlaps(&h));
        assert!(h.overlaps(&low) && low.overlaps(&h));
        // Disjoint, and complementary sectors that only share their bounding directions.
        let third = Sector::new([0.0, -1.0], [-1.0, 0.0]).unwrap();
        assert!(!q.overlaps(&h) && !q.overlaps(&low) && !q.overlaps(&third) && !third.overlaps(&q));
        assert!(!q.overlaps(&r) && !r.overlaps(&q));
        // A spike, and zero directions, leave nothing.
        assert!(Sector::new([2.0, 1.0], [4.0, 2.0]).is_none());
        assert!(Sector::new([0.0, 0.0], [1.0, 0.0]).is_none());
    }
}
