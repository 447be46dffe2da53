//! GATv2 with PyTorch Geometric's exact semantics (docs/model.md 4.4: `GATv2Conv`, add_self_loops = False,
//! edge_dim = H, share_weights = False, concat, bias), fused per destination.
//!
//! For destination `i` with edges `j -> i` (CSR row `i`), per head `h` of `C` channels:
//! ```text
//! xl_j = h_j . wl + bl      (source projection, with bias: this is also the message)
//! xr_i = h_i . wr + br      (target projection)
//! ee_ji = e_ji . we         (edge projection, no bias)
//! s_ji[h]   = sum_c att[h, c] * LeakyReLU_slope(xl_j[h, c] + xr_i[h, c] + ee_ji[h, c])
//! a_ji[h]   = exp(s_ji[h] - max_j s_ji[h]) / (sum_j exp(s_ji[h] - max_j s_ji[h]) + 1e-16)
//! out_i[h]  = sum_j a_ji[h] * xl_j[h]            and then out_i += bias
//! ```
//! A destination without edges outputs `bias` alone. [`gatv2_aggregate`] runs scores, max, softmax and weighted sum
//! for one destination at a time over that destination's contiguous CSR edges (three short sweeps over the same
//! few rows, which stay in L1: scores and maxima, exponentials and sums, weighted messages), forming the attention
//! weights exactly as PyG does, `p / (sum p + 1e-16)`.
//!
//! Scratch of [`gatv2_aggregate`]: [`gatv2_scratch`] floats (one score per edge and head of the largest row).

use super::act::{add_bias, exp, leaky};
use super::gemm::Gemm;
use super::gemm::{Mat, MatMut};

/// PyG's softmax denominator guard.
pub const SOFTMAX_EPS: f32 = 1e-16;

/// Floats of scratch [`gatv2_aggregate`] needs for destinations of at most `max_degree` edges.
pub fn gatv2_scratch(max_degree: usize, heads: usize) -> usize {
    max_degree * heads
}

/// `sum_c att[c] * LeakyReLU(xl[c] + xr[c] + ee[c])`, summed in a fixed 8-lane order so that it vectorises.
#[inline]
fn head_score(att: &[f32], xl: &[f32], xr: &[f32], ee: &[f32], slope: f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let n = att.len();
    let full = n / 8 * 8;
    for base in (0..full).step_by(8) {
        for l in 0..8 {
            let i = base + l;
            acc[l] += att[i] * leaky(xl[i] + xr[i] + ee[i], slope);
        }
    }
    for (l, i) in (full..n).enumerate() {
        acc[l] += att[i] * leaky(xl[i] + xr[i] + ee[i], slope);
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// The read-only operands of one GATv2 aggregation ([`gatv2_aggregate`]).
///
/// `xl`: `n_src x h` rows addressed by `col`; `ee`: one row per CSR edge; `xr`: one row per entry of `active`
/// (the target projections of those destinations); `att`: `h = heads * c` floats. `active` lists destination
/// rows with edges in ascending order.
#[derive(Clone, Copy, Debug)]
pub struct GatOperands<'a> {
    pub xl: &'a [f32],
    pub xr: &'a [f32],
    pub ee: &'a [f32],
    pub rowptr: &'a [u32],
    pub col: &'a [u32],
    pub active: &'a [u32],
    pub att: &'a [f32],
    pub heads: usize,
    pub slope: f32,
}

impl<'a> GatOperands<'a> {
    /// The same aggregation restricted to destinations `active[from..to]` (their own `xr` rows). Each
    /// destination is computed alone, so the parts of a split aggregation hold the bits of the whole one.
    pub fn part(&self, from: usize, to: usize) -> GatOperands<'a> {
        let h = self.att.len();
        GatOperands {
            xr: &self.xr[from * h..to * h],
            active: &self.active[from..to],
            ..*self
        }
    }

    /// CSR edges into the destinations of `active`.
    pub fn edges(&self) -> usize {
        match (self.active.first(), self.active.last()) {
            (Some(&a), Some(&b)) => {
                (self.rowptr[b as usize + 1] - self.rowptr[a as usize]) as usize
            }
            _ => 0,
        }
    }

    /// The position in `active` that splits its edges most evenly in two.
    pub fn balanced_cut(&self) -> usize {
        let Some(&first) = self.active.first() else {
            return 0;
        };
        let base = self.rowptr[first as usize];
        let half = self.edges() as u32 / 2;
        self.active
            .partition_point(|&r| self.rowptr[r as usize] - base < half)
    }
}

/// Adds `sum_j a_ji xl_j` to the rows `active[p]` of `out`, whose first row is destination `first_row` (0 for
/// the whole output; a split aggregation hands each thread its own rows).
///
/// # Panics
/// On inconsistent shapes or short scratch.
#[track_caller]
pub fn gatv2_aggregate(
    out: &mut [f32],
    first_row: usize,
    ops: &GatOperands<'_>,
    scratch: &mut [f32],
) {
    let (xl, xr, ee, att) = (ops.xl, ops.xr, ops.ee, ops.att);
    let (rowptr, col, active) = (ops.rowptr, ops.col, ops.active);
    let (heads, slope) = (ops.heads, ops.slope);
    let h = att.len();
    assert!(
        heads > 0 && heads <= MAX_HEADS && h % heads == 0,
        "gatv2: {h} channels over {heads} heads"
    );
    assert!(xr.len() >= active.len() * h, "gatv2: xr too short");
    let c = h / heads;
    for (p, &row) in active.iter().enumerate() {
        let i = row as usize;
        let (a, b) = (rowptr[i] as usize, rowptr[i + 1] as usize);
        let deg = b - a;
        if deg == 0 {
            continue;
        }
        assert!(
            scratch.len() >= deg * heads,
            "gatv2: scratch for degree {deg}"
        );
        let xri = &xr[p * h..(p + 1) * h];
        // Sweep 1: scores and per-head maxima.
        let mut maxes = [f32::NEG_INFINITY; MAX_HEADS];
        for (k, e) in (a..b).enumerate() {
            let j = col[e] as usize;
            let xlj = &xl[j * h..(j + 1) * h];
            let eej = &ee[e * h..(e + 1) * h];
            for hd in 0..heads {
                let s = head_score(
                    &att[hd * c..(hd + 1) * c],
                    &xlj[hd * c..(hd + 1) * c],
                    &xri[hd * c..(hd + 1) * c],
                    &eej[hd * c..(hd + 1) * c],
                    slope,
                );
                scratch[k * heads + hd] = s;
                if s > maxes[hd] {
                    maxes[hd] = s;
                }
            }
        }
        // Sweep 2: exponentials and their sums (kept in the scratch).
        let mut sums = [0.0f32; MAX_HEADS];
        for k in 0..deg {
            for hd in 0..heads {
                let w = exp(scratch[k * heads + hd] - maxes[hd]);
                scratch[k * heads + hd] = w;
                sums[hd] += w;
            }
        }
        // Sweep 3: attention weights, as PyG forms them, times the messages.
        let o = &mut out[(i - first_row) * h..(i - first_row + 1) * h];
        for (k, e) in (a..b).enumerate() {
            let j = col[e] as usize;
            let xlj = &xl[j * h..(j + 1) * h];
            for hd in 0..heads {
                let alpha = scratch[k * heads + hd] / (sums[hd] + SOFTMAX_EPS);
                for ch in hd * c..(hd + 1) * c {
                    o[ch] += alpha * xlj[ch];
                }
            }
        }
    }
}

/// Most heads [`gatv2_aggregate`] supports (its per-head maxima and sums live on the stack).
pub const MAX_HEADS: usize = 64;

/// Weights of one GATv2 relation, transposed (`[in, out]`).
#[derive(Clone, Copy, Debug)]
pub struct GatWeights<'w> {
    pub wl: &'w [f32],
    pub bl: &'w [f32],
    pub wr: &'w [f32],
    pub br: &'w [f32],
    pub we: &'w [f32],
    pub att: &'w [f32],
    pub bias: &'w [f32],
}

/// Floats of scratch [`gatv2`] needs.
pub fn gatv2_full_scratch(
    n_src: usize,
    n_dst: usize,
    n_edges: usize,
    max_degree: usize,
    h: usize,
    heads: usize,
) -> usize {
    (n_src + n_dst + n_edges) * h + gatv2_scratch(max_degree, heads)
}

/// The whole relation: projections, aggregation over every destination, bias. Overwrites `out` (`n_dst x h`).
/// `e` holds one embedded edge feature per CSR edge; `active` must list every row `0..n_dst`.
///
/// # Panics
/// On inconsistent shapes or short scratch.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn gatv2<G: Gemm>(
    g: &mut G,
    out: &mut [f32],
    h_src: &[f32],
    h_dst: &[f32],
    e: &[f32],
    rowptr: &[u32],
    col: &[u32],
    active: &[u32],
    w: &GatWeights<'_>,
    heads: usize,
    slope: f32,
    scratch: &mut [f32],
) {
    let h = w.bias.len();
    let (n_src, n_dst, ne) = (h_src.len() / h.max(1), rowptr.len() - 1, col.len());
    let (xl, rest) = scratch.split_at_mut(n_src * h);
    let (xr, rest) = rest.split_at_mut(n_dst * h);
    let (ee, rest) = rest.split_at_mut(ne * h);
    g.matmul(
        MatMut::dense(xl, n_src, h),
        Mat::dense(h_src, n_src, h).into(),
        Mat::dense(w.wl, h, h),
        false,
    );
    add_bias(xl, n_src, h, h, w.bl);
    g.matmul(
        MatMut::dense(xr, n_dst, h),
        Mat::dense(h_dst, n_dst, h).into(),
        Mat::dense(w.wr, h, h),
        false,
    );
    add_bias(xr, n_dst, h, h, w.br);
    g.matmul(
        MatMut::dense(ee, ne, h),
        Mat::dense(e, ne, h).into(),
        Mat::dense(w.we, h, h),
        false,
    );
    out[..n_dst * h].iter_mut().for_each(|v| *v = 0.0);
    let ops = GatOperands {
        xl,
        xr,
        ee,
        rowptr,
        col,
        active,
        att: w.att,
        heads,
        slope,
    };
    g.gat_aggregate(out, &ops, rest);
    add_bias(out, n_dst, h, h, w.bias);
}

/// Reference in f64, straight from the formula (edges in input order, no CSR).
#[allow(clippy::too_many_arguments)]
pub fn gatv2_ref(
    out: &mut [f32],
    h_src: &[f32],
    h_dst: &[f32],
    e: &[f32],
    src: &[u32],
    dst: &[u32],
    w: &GatWeights<'_>,
    heads: usize,
    slope: f32,
    n_dst: usize,
) {
    let h = w.bias.len();
    let c = h / heads;
    let proj = |x: &[f32], wt: &[f32], b: Option<&[f32]>, o: usize| -> f64 {
        let mut s = b.map_or(0.0, |b| f64::from(b[o]));
        for k in 0..h {
            s += f64::from(x[k]) * f64::from(wt[k * h + o]);
        }
        s
    };
    let score = |k: usize, i: usize, hd: usize| -> f64 {
        let j = src[k] as usize;
        let mut s = 0.0f64;
        for ch in hd * c..(hd + 1) * c {
            let z = proj(&h_src[j * h..], w.wl, Some(w.bl), ch)
                + proj(&h_dst[i * h..], w.wr, Some(w.br), ch)
                + proj(&e[k * h..], w.we, None, ch);
            let z = if z < 0.0 { z * f64::from(slope) } else { z };
            s += f64::from(w.att[ch]) * z;
        }
        s
    };
    for i in 0..n_dst {
        let edges = || (0..src.len()).filter(move |&k| dst[k] as usize == i);
        for hd in 0..heads {
            let m = edges()
                .map(|k| score(k, i, hd))
                .fold(f64::NEG_INFINITY, f64::max);
            let denom: f64 = edges().map(|k| libm::exp(score(k, i, hd) - m)).sum::<f64>() + 1e-16;
            for ch in hd * c..(hd + 1) * c {
                let v: f64 = edges()
                    .map(|k| {
                        libm::exp(score(k, i, hd) - m) / denom
                            * proj(&h_src[src[k] as usize * h..], w.wl, Some(w.bl), ch)
                    })
                    .sum();
                out[i * h + ch] = (v + f64::from(w.bias[ch])) as f32;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::csr::{build_csr, csr_scratch};
    use crate::kernels::gemm::Portable;
    use crate::kernels::testutil::{assert_close, edge_cases, Rng, Tol, ODD_SIZES};
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn matches_the_formula_on_edge_cases() {
        let mut rng = Rng::new(9);
        for &(h, heads) in &[(8usize, 4usize), (16, 4), (6, 1)] {
            for &n_dst in &ODD_SIZES {
                for &n_src in &[1usize, 7, 17] {
                    for (src, dst) in edge_cases(&mut rng, n_src, n_dst) {
                        let hs = rng.vec(n_src * h);
                        let hd = rng.vec(n_dst * h);
                        let e_in = rng.vec(src.len() * h);
                        let ws: Vec<Vec<f32>> = vec![
                            rng.vec(h * h),
                            rng.vec(h),
                            rng.vec(h * h),
                            rng.vec(h),
                            rng.vec(h * h),
                            rng.vec(h).iter().map(|v| v * 4.0).collect(),
                            rng.vec(h),
                        ];
                        let w = GatWeights {
                            wl: &ws[0],
                            bl: &ws[1],
                            wr: &ws[2],
                            br: &ws[3],
                            we: &ws[4],
                            att: &ws[5],
                            bias: &ws[6],
                        };
                        let mut rowptr = vec![0u32; n_dst + 1];
                        let mut perm = vec![0u32; src.len()];
                        let mut s = vec![0u32; csr_scratch(n_src, n_dst, src.len())];
                        build_csr(&mut rowptr, &mut perm, &src, &dst, n_src, n_dst, &mut s);
                        let col: Vec<u32> = perm.iter().map(|&p| src[p as usize]).collect();
                        let e_csr: Vec<f32> = perm
                            .iter()
                            .flat_map(|&p| e_in[p as usize * h..(p as usize + 1) * h].to_vec())
                            .collect();
                        let active: Vec<u32> = (0..n_dst as u32).collect();
                        let max_deg = (0..n_dst)
                            .map(|i| (rowptr[i + 1] - rowptr[i]) as usize)
                            .max()
                            .unwrap_or(0);
                        let mut scratch =
                            vec![
                                0.0;
                                gatv2_full_scratch(n_src, n_dst, src.len(), max_deg, h, heads)
                            ];
                        let mut out = vec![0.0; n_dst * h];
                        gatv2(
                            &mut Portable,
                            &mut out,
                            &hs,
                            &hd,
                            &e_csr,
                            &rowptr,
                            &col,
                            &active,
                            &w,
                            heads,
                            0.2,
                            &mut scratch,
                        );
                        let mut want = vec![0.0; n_dst * h];
                        gatv2_ref(
                            &mut want, &hs, &hd, &e_in, &src, &dst, &w, heads, 0.2, n_dst,
                        );
                        assert_close(
                            &out,
                            &want,
                            Tol::Close {
                                abs: 1e-5,
                                rel: 1e-4,
                            },
                            "gatv2",
                        );
                        // Isolated destinations output exactly the bias.
                        for i in 0..n_dst {
                            if rowptr[i] == rowptr[i + 1] {
                                assert_close(
                                    &out[i * h..(i + 1) * h],
                                    w.bias,
                                    Tol::Exact,
                                    "isolated",
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
