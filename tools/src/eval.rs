//! Prediction metrics of docs/model.md section 8, with the nuScenes devkit's semantics (`eval/prediction/metrics.py`,
//! config `predict_2020_icra.json`): minADE_k, minFDE_k, MR_2,k for any k and the off-road rate.
//!
//! - Modes are sorted by probability, descending (the devkit's `argsort` then flip: among equal probabilities the
//!   higher mode index comes first), or in another order the caller gives ([`trajgraph::ranking`]'s expected
//!   displacement); the value for k is the running minimum of the per-mode metric at position `min(k, M) - 1`.
//! - A mode misses if its largest pointwise distance is >= 2 m; a sample misses at k if all top-k modes miss.
//! - Off-road rate: all modes; a mode violates if any point of its (smoothed, resampled) path lies outside the
//!   drivable mask (10 px/m, pixel row `floor(10 y)`, column `floor(10 x)`, map frame) or outside the mask's area;
//!   the sample's value is the violating fraction of its modes.
//!   The devkit smooths each path with FITPACK (`splprep`, k = 3, s = 0.1) and resamples 200 points; this module
//!   uses the interpolating natural cubic spline over the same chord-length parameter (FITPACK's smoothing lets the
//!   curve move up to about sqrt(0.1 / 12) = 9 cm from the points, so a path within centimetres of the drivable
//!   edge can be judged differently). The reference evaluation uses scipy; the two are compared in CI.
//! - Every metric is averaged over samples (agents with a complete ground-truth horizon).

use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::geometry::P2;

/// The drivable layer of a map area at 10 px/m on the devkit's pixel grid (see the module docs).
#[derive(Clone, Debug)]
pub struct DrivableMask {
    /// Map coordinates of the first column's / row's lower edge (multiples of 0.1 m).
    pub x0: f64,
    pub y0: f64,
    pub rows: usize,
    pub cols: usize,
    px0: i64,
    py0: i64,
    bits: Vec<u8>,
}

/// Pixels per metre of the mask.
pub const MASK_PX_PER_M: f64 = 10.0;
/// Largest mask [`DrivableMask::build`] makes (200 MB of bits).
pub const MASK_MAX_PIXELS: usize = 1_600_000_000;

impl DrivableMask {
    /// The mask over `bbox` = [xmin, ymin, xmax, ymax] (map frame), from the map's drivable primitives (vehicle
    /// lanelets and drivable areas; a pixel is drivable if its centre lies inside one). At most
    /// [`MASK_MAX_PIXELS`] pixels (an area of 4 km x 4 km).
    pub fn build(map: &CompiledMap, bbox: [f64; 4]) -> Result<DrivableMask, String> {
        if !bbox.iter().all(|v| v.is_finite()) || bbox[2] < bbox[0] || bbox[3] < bbox[1] {
            return Err(format!("bad area {bbox:?}"));
        }
        let (w, h) = (
            (bbox[2] - bbox[0]) * MASK_PX_PER_M,
            (bbox[3] - bbox[1]) * MASK_PX_PER_M,
        );
        if w * h > MASK_MAX_PIXELS as f64 {
            return Err(format!(
                "area of {:.0} m x {:.0} m is over the {} pixel limit of the drivable mask",
                w / MASK_PX_PER_M,
                h / MASK_PX_PER_M,
                MASK_MAX_PIXELS
            ));
        }
        let px0 = (bbox[0] * MASK_PX_PER_M).floor() as i64;
        let py0 = (bbox[1] * MASK_PX_PER_M).floor() as i64;
        let cols =
            (((bbox[2] * MASK_PX_PER_M).ceil() as i64 - px0).max(1) as usize).next_multiple_of(8);
        let rows = ((bbox[3] * MASK_PX_PER_M).ceil() as i64 - py0).max(1) as usize;
        let mut bits = vec![0u8; rows * cols / 8];
        let prims = map.primitives();
        let mut xs = Vec::new();
        for i in 0..prims.len() {
            if prims.layers[i] & 1 == 0 {
                continue;
            }
            let pts: Vec<P2> = prims
                .points(i)
                .iter()
                .map(|p| {
                    [
                        p[0] * MASK_PX_PER_M - px0 as f64,
                        p[1] * MASK_PX_PER_M - py0 as f64,
                    ]
                })
                .collect();
            if prims.polygon[i] == 1 {
                trajgraph::map::raster::fill_polygon(&mut bits, cols, rows, &pts, &mut xs);
            } else {
                let half = (prims.width[i] * 0.5 * MASK_PX_PER_M).max(0.5);
                for w in pts.windows(2) {
                    trajgraph::map::raster::fill_polygon(
                        &mut bits,
                        cols,
                        rows,
                        &trajgraph::map::raster::segment_quad(w[0], w[1], half),
                        &mut xs,
                    );
                }
            }
        }
        Ok(DrivableMask {
            x0: px0 as f64 / MASK_PX_PER_M,
            y0: py0 as f64 / MASK_PX_PER_M,
            rows,
            cols,
            px0,
            py0,
            bits,
        })
    }

    /// Rows of `cols / 8` bytes, one bit per pixel, most significant bit first (`cols` is a multiple of 8).
    pub fn packed(&self) -> &[u8] {
        &self.bits
    }

    /// A mask from [`DrivableMask::packed`] rows, lower-left corner at (`x0`, `y0`), which must lie on the
    /// 0.1 m grid.
    pub fn from_packed(
        x0: f64,
        y0: f64,
        rows: usize,
        cols: usize,
        bits: &[u8],
    ) -> Result<DrivableMask, String> {
        if cols % 8 != 0
            || rows.saturating_mul(cols) > MASK_MAX_PIXELS
            || bits.len() != rows * cols / 8
        {
            return Err(format!("{} bytes for {rows} x {cols} pixels (columns a multiple of 8, at most {MASK_MAX_PIXELS} pixels)", bits.len()));
        }
        let (px0, py0) = (
            (x0 * MASK_PX_PER_M).round() as i64,
            (y0 * MASK_PX_PER_M).round() as i64,
        );
        if ((px0 as f64) / MASK_PX_PER_M - x0).abs() > 1e-6
            || ((py0 as f64) / MASK_PX_PER_M - y0).abs() > 1e-6
        {
            return Err(format!("corner ({x0}, {y0}) is not on the 0.1 m grid"));
        }
        Ok(DrivableMask {
            x0,
            y0,
            rows,
            cols,
            px0,
            py0,
            bits: bits.to_vec(),
        })
    }

    pub fn pixel(&self, row: usize, col: usize) -> bool {
        row < self.rows
            && col < self.cols
            && self.bits[row * self.cols / 8 + col / 8] & (0x80 >> (col % 8)) != 0
    }

    /// Whether the map point lies on a drivable pixel (false outside the mask).
    pub fn contains(&self, x: f64, y: f64) -> bool {
        let (c, r) = (
            (x * MASK_PX_PER_M).floor() as i64 - self.px0,
            (y * MASK_PX_PER_M).floor() as i64 - self.py0,
        );
        r >= 0 && c >= 0 && self.pixel(r as usize, c as usize)
    }
}

/// Per-sample metrics at the requested k values.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleMetrics {
    pub ade: Vec<f64>,
    pub fde: Vec<f64>,
    pub miss: Vec<f64>,
    /// Off-road fraction of the modes (when a mask was given).
    pub orr: Option<f64>,
}

/// Modes sorted by probability, descending, ties to the higher index (numpy's argsort then flip).
pub fn mode_order(prob: &[f64], out: &mut Vec<usize>) {
    out.clear();
    out.extend(0..prob.len());
    out.sort_by(|&a, &b| prob[b].total_cmp(&prob[a]).then(b.cmp(&a)));
}

/// Metrics of one agent: `modes[m][t]` predicted and `gt[t]` true positions (map frame for the off-road rate),
/// `order` the modes' ranking (a permutation of `0..modes.len()`; [`mode_order`] for the devkit's by probability).
pub fn sample_metrics(
    modes: &[Vec<P2>],
    order: &[usize],
    gt: &[P2],
    ks: &[usize],
    mask: Option<&DrivableMask>,
    miss_m: f64,
) -> SampleMetrics {
    let dist = |m: usize| -> Vec<f64> {
        modes[m]
            .iter()
            .zip(gt)
            .map(|(p, g)| (p[0] - g[0]).hypot(p[1] - g[1]))
            .collect()
    };
    let (mut ade_run, mut fde_run, mut miss_run) = (Vec::new(), Vec::new(), Vec::new());
    let (mut a, mut f, mut mi) = (f64::INFINITY, f64::INFINITY, 1.0f64);
    for &m in order {
        let d = dist(m);
        a = a.min(d.iter().sum::<f64>() / d.len().max(1) as f64);
        f = f.min(*d.last().unwrap_or(&0.0));
        mi = mi.min(if d.iter().copied().fold(0.0, f64::max) >= miss_m {
            1.0
        } else {
            0.0
        });
        ade_run.push(a);
        fde_run.push(f);
        miss_run.push(mi);
    }
    let at = |run: &[f64], k: usize| run[k.min(run.len()).max(1) - 1];
    SampleMetrics {
        ade: ks.iter().map(|&k| at(&ade_run, k)).collect(),
        fde: ks.iter().map(|&k| at(&fde_run, k)).collect(),
        miss: ks.iter().map(|&k| at(&miss_run, k)).collect(),
        orr: mask.map(|mk| {
            modes.iter().filter(|m| off_road(m, mk)).count() as f64 / modes.len().max(1) as f64
        }),
    }
}

/// Whether a path leaves the drivable mask (see the module docs for the smoothing).
pub fn off_road(path: &[P2], mask: &DrivableMask) -> bool {
    let mut pts: Vec<P2> = Vec::with_capacity(path.len());
    for p in path {
        if !pts.contains(p) {
            pts.push(*p);
        }
    }
    let check = if pts.len() > 3 {
        resample_spline(&pts, 200)
    } else {
        pts
    };
    check.iter().any(|p| !mask.contains(p[0], p[1]))
}

/// `n` points of the natural cubic spline through `pts` (parameter: cumulative chord length, normalised to
/// [0, 1]), at equally spaced parameter values.
pub fn resample_spline(pts: &[P2], n: usize) -> Vec<P2> {
    let m = pts.len();
    let mut u = vec![0.0; m];
    for i in 1..m {
        u[i] = u[i - 1] + (pts[i][0] - pts[i - 1][0]).hypot(pts[i][1] - pts[i - 1][1]);
    }
    let total = u[m - 1];
    if total <= 0.0 {
        return vec![pts[0]; n];
    }
    for v in &mut u {
        *v /= total;
    }
    let coord = |k: usize| -> Vec<f64> { pts.iter().map(|p| p[k]).collect() };
    let (sx, sy) = (
        natural_second_derivatives(&u, &coord(0)),
        natural_second_derivatives(&u, &coord(1)),
    );
    let (xs, ys) = (coord(0), coord(1));
    (0..n)
        .map(|j| {
            let t = if n > 1 {
                j as f64 / (n - 1) as f64
            } else {
                0.0
            };
            let i = u.partition_point(|&v| v <= t).clamp(1, m - 1) - 1;
            [
                spline_eval(&u, &xs, &sx, i, t),
                spline_eval(&u, &ys, &sy, i, t),
            ]
        })
        .collect()
}

fn natural_second_derivatives(u: &[f64], y: &[f64]) -> Vec<f64> {
    let m = u.len();
    let mut z = vec![0.0; m];
    if m < 3 {
        return z;
    }
    // Tridiagonal system for the interior second derivatives (Thomas algorithm).
    let (mut c, mut d) = (vec![0.0; m], vec![0.0; m]);
    for i in 1..m - 1 {
        let (h0, h1) = (u[i] - u[i - 1], u[i + 1] - u[i]);
        let a = h0;
        let b = 2.0 * (h0 + h1);
        let cc = h1;
        let r = 6.0 * ((y[i + 1] - y[i]) / h1 - (y[i] - y[i - 1]) / h0);
        let den = b - a * c[i - 1];
        c[i] = cc / den;
        d[i] = (r - a * d[i - 1]) / den;
    }
    for i in (1..m - 1).rev() {
        z[i] = d[i] - c[i] * z[i + 1];
    }
    z
}

fn spline_eval(u: &[f64], y: &[f64], z: &[f64], i: usize, t: f64) -> f64 {
    let h = u[i + 1] - u[i];
    let (a, b) = ((u[i + 1] - t) / h, (t - u[i]) / h);
    a * y[i] + b * y[i + 1] + ((a * a * a - a) * z[i] + (b * b * b - b) * z[i + 1]) * h * h / 6.0
}

/// Means of per-sample metrics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Summary {
    pub samples: usize,
    pub ade: Vec<f64>,
    pub fde: Vec<f64>,
    pub miss: Vec<f64>,
    pub orr: Option<f64>,
}

impl Summary {
    pub fn of(items: &[SampleMetrics], nk: usize) -> Summary {
        let n = items.len();
        let mean = |f: &dyn Fn(&SampleMetrics) -> f64| {
            if n == 0 {
                f64::NAN
            } else {
                items.iter().map(f).sum::<f64>() / n as f64
            }
        };
        Summary {
            samples: n,
            ade: (0..nk).map(|k| mean(&|s| s.ade[k])).collect(),
            fde: (0..nk).map(|k| mean(&|s| s.fde[k])).collect(),
            miss: (0..nk).map(|k| mean(&|s| s.miss[k])).collect(),
            orr: items
                .iter()
                .all(|s| s.orr.is_some())
                .then(|| mean(&|s| s.orr.unwrap_or(0.0))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn running_minimum_over_modes_sorted_by_probability() {
        let gt: Vec<P2> = (1..=12).map(|t| [t as f64, 0.0]).collect();
        let shift = |dy: f64| -> Vec<P2> { gt.iter().map(|p| [p[0], p[1] + dy]).collect() };
        // Mode 0: 3 m off (miss), mode 1: 1 m off (hit), mode 2: exact; probabilities rank 0 > 1 > 2.
        let modes = vec![shift(3.0), shift(1.0), shift(0.0)];
        let mut o = Vec::new();
        mode_order(&[0.5, 0.3, 0.2], &mut o);
        let m = sample_metrics(&modes, &o, &gt, &[1, 2, 5], None, 2.0);
        assert_eq!(m.ade, vec![3.0, 1.0, 0.0]);
        assert_eq!(m.fde, vec![3.0, 1.0, 0.0]);
        assert_eq!(m.miss, vec![1.0, 0.0, 0.0]);
        // Another order changes k < M only: the exact mode first.
        let m = sample_metrics(&modes, &[2, 0, 1], &gt, &[1, 2, 5], None, 2.0);
        assert_eq!(m.ade, vec![0.0, 0.0, 0.0]);
        let m = sample_metrics(&modes, &[0, 1, 2], &gt, &[1, 2, 5], None, 2.0);
        assert_eq!((m.ade[0], m.ade[2]), (3.0, 0.0));
        // Exactly 2 m counts as a miss (the devkit's >=).
        let m = sample_metrics(&[shift(2.0)], &[0], &gt, &[1, 10], None, 2.0);
        assert_eq!(m.miss, vec![1.0, 1.0]);
        // Equal probabilities: the higher index ranks first.
        mode_order(&[0.25, 0.5, 0.25], &mut o);
        assert_eq!(o, vec![1, 2, 0]);
    }

    #[test]
    fn drivable_mask_follows_the_lanes_round_trips_and_refuses_huge_areas() {
        use crate::synth::{synth_osm, SynthKind, DEFAULT_ORIGIN};
        use trajgraph::map::compiled::CompileOptions;
        let osm = synth_osm(SynthKind::Intersection, 2, DEFAULT_ORIGIN);
        let map = trajgraph::map::compile_osm(
            osm.as_bytes(),
            Some(DEFAULT_ORIGIN),
            &CompileOptions::default(),
        )
        .unwrap();
        let m = DrivableMask::build(&map, [-60.0, -60.0, 60.0, 60.0]).unwrap();
        assert_eq!((m.x0, m.y0), (-60.0, -60.0));
        // Centre-line points of vehicle lanelets are drivable; far outside the mask is not.
        let mut on = 0;
        for l in 0..map.num_lanelets() {
            if map.lanelet_pass[l]
                & trajgraph::map::compiled::pass_bit(
                    trajgraph::map::rules::Participant::Vehicle,
                    false,
                )
                != 0
            {
                for p in map
                    .center(l)
                    .iter()
                    .filter(|p| p[0].abs() < 55.0 && p[1].abs() < 55.0)
                {
                    assert!(m.contains(p[0], p[1]), "{p:?}");
                    on += 1;
                }
            }
        }
        assert!(on > 20);
        assert!(!m.contains(500.0, 0.0) && !m.contains(-60.5, 0.0));
        let r = DrivableMask::from_packed(m.x0, m.y0, m.rows, m.cols, m.packed()).unwrap();
        assert_eq!(r.packed(), m.packed());
        assert!(DrivableMask::from_packed(0.05, 0.0, m.rows, m.cols, m.packed()).is_err());
        assert!(DrivableMask::from_packed(m.x0, m.y0, m.rows, m.cols, &m.packed()[1..]).is_err());
        assert!(DrivableMask::build(&map, [0.0, 0.0, 1e5, 1e5]).is_err());
        assert!(DrivableMask::build(&map, [0.0, f64::NAN, 1.0, 1.0]).is_err());
    }

    #[test]
    fn spline_passes_through_points_and_follows_a_circle() {
        let pts: Vec<P2> = (0..12)
            .map(|i| {
                let a = i as f64 * 0.1;
                [10.0 * a.cos(), 10.0 * a.sin()]
            })
            .collect();
        let r = resample_spline(&pts, 200);
        assert_eq!(r.len(), 200);
        assert!((r[0][0] - pts[0][0]).abs() < 1e-9 && (r[199][1] - pts[11][1]).abs() < 1e-9);
        for p in &r {
            assert!((p[0].hypot(p[1]) - 10.0).abs() < 5e-3, "{p:?}");
        }
    }
}
