//! Edge-enhanced graph convolution (docs/model.md 4.3, D2) over destination-sorted CSR edges.
//!
//! Contract, for destination `i` with incoming edges `j -> i`:
//! `out_i = W_root h_i + [deg_i > 0] (mean_j (W_m [h_j ; e_ji]) + b_m)`.
//!
//! The message is linear, so the mean moves inside: `mean_j W_m [h_j ; e_ji] = W_h mean_j h_j + W_e mean_j e_ji`.
//! Exact in real arithmetic, it replaces a per-edge matrix product (E x 2H x H) by one per destination (N x 2H x H)
//! plus a gather-sum. The engine goes further (see `model`): edge embeddings never change between layers, so
//! `mean_j e_ji` is taken once per forward pass, and the embedding MLP's last layer is folded into `W_e` at init.
//!
//! Weights are stored transposed, `[in, out]`: `wh`, `we`, `wroot` are `[H x H]`, `b` is `[H]`.
//! Scratch of [`egcn`]: [`egcn_scratch`] floats.

use super::gemm::Gemm;
use super::gemm::{Mat, MatMut};

/// `out[i] = mean over CSR row i of x[col[e]]` (rows of width `w`, output row stride `ld >= w`); rows without
/// edges are zero.
///
/// # Panics
/// On inconsistent shapes or a column index beyond `x`.
#[track_caller]
pub fn mean_gather(out: &mut [f32], ld: usize, x: &[f32], rowptr: &[u32], col: &[u32], w: usize) {
    let n = rowptr.len().saturating_sub(1);
    mean_gather_rows(out, ld, x, rowptr, col, w, 0..n);
}

/// `out[j] = mean over CSR row rows[j] of x[col[e]]`: [`mean_gather`] for chosen rows, packed (the same sums in
/// the same order per row).
///
/// # Panics
/// On inconsistent shapes, a row beyond `rowptr` or a column index beyond `x`.
#[track_caller]
pub fn mean_gather_rows<I: Iterator<Item = usize> + Clone>(
    out: &mut [f32],
    ld: usize,
    x: &[f32],
    rowptr: &[u32],
    col: &[u32],
    w: usize,
    rows: I,
) {
    let n = rows.clone().count();
    assert!(
        ld >= w && (n == 0 || out.len() >= (n - 1) * ld + w),
        "mean_gather: output too short"
    );
    for (j, i) in rows.enumerate() {
        let row = &mut out[j * ld..j * ld + w];
        row.iter_mut().for_each(|v| *v = 0.0);
        let (a, b) = (rowptr[i] as usize, rowptr[i + 1] as usize);
        for &c in &col[a..b] {
            let src = &x[c as usize * w..(c as usize + 1) * w];
            for (o, &s) in row.iter_mut().zip(src) {
                *o += s;
            }
        }
        if b > a {
            let inv = 1.0 / (b - a) as f32;
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

/// `out[i] = mean over CSR row i of xe[e]`, where `xe` holds one row per edge in CSR order (output row stride
/// `ld >= w`).
///
/// # Panics
/// On inconsistent shapes.
#[track_caller]
pub fn mean_rows(out: &mut [f32], ld: usize, xe: &[f32], rowptr: &[u32], w: usize) {
    let n = rowptr.len().saturating_sub(1);
    assert!(
        ld >= w && (n == 0 || out.len() >= (n - 1) * ld + w),
        "mean_rows: output too short"
    );
    assert!(
        xe.len() >= rowptr.last().copied().unwrap_or(0) as usize * w,
        "mean_rows: edge rows too short"
    );
    for i in 0..n {
        let row = &mut out[i * ld..i * ld + w];
        row.iter_mut().for_each(|v| *v = 0.0);
        let (a, b) = (rowptr[i] as usize, rowptr[i + 1] as usize);
        for e in a..b {
            for (o, &s) in row.iter_mut().zip(&xe[e * w..(e + 1) * w]) {
                *o += s;
            }
        }
        if b > a {
            let inv = 1.0 / (b - a) as f32;
            row.iter_mut().for_each(|v| *v *= inv);
        }
    }
}

/// Adds `b` to every row `i` with at least one incoming edge.
pub fn add_bias_where_edges(out: &mut [f32], rowptr: &[u32], b: &[f32]) {
    let w = b.len();
    for i in 0..rowptr.len().saturating_sub(1) {
        if rowptr[i + 1] > rowptr[i] {
            for (o, &v) in out[i * w..(i + 1) * w].iter_mut().zip(b) {
                *o += v;
            }
        }
    }
}

/// Floats of scratch [`egcn`] needs.
pub fn egcn_scratch(n_dst: usize, h: usize) -> usize {
    2 * n_dst * h
}

/// Weights of one eGCN relation, transposed (`[in, out]`).
#[derive(Clone, Copy, Debug)]
pub struct EgcnWeights<'w> {
    pub wh: &'w [f32],
    pub we: &'w [f32],
    pub b: &'w [f32],
    pub wroot: &'w [f32],
}

/// `out = eGCN(h_src, h_dst, e)` for one relation, overwriting `out` (`n_dst x h`). `e` holds one embedded edge
/// feature row per edge in CSR order; `col` the source of each CSR edge.
///
/// # Panics
/// On inconsistent shapes or short scratch.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn egcn<G: Gemm>(
    g: &mut G,
    out: &mut [f32],
    h_src: &[f32],
    h_dst: &[f32],
    e: &[f32],
    rowptr: &[u32],
    col: &[u32],
    w: &EgcnWeights<'_>,
    h: usize,
    scratch: &mut [f32],
) {
    let n = rowptr.len() - 1;
    assert!(
        scratch.len() >= egcn_scratch(n, h),
        "egcn: scratch too short"
    );
    let (mh, me) = scratch.split_at_mut(n * h);
    mean_gather(mh, h, h_src, rowptr, col, h);
    mean_rows(&mut me[..n * h], h, e, rowptr, h);
    g.matmul(
        MatMut::dense(out, n, h),
        Mat::dense(h_dst, n, h).into(),
        Mat::dense(w.wroot, h, h),
        false,
    );
    g.matmul(
        MatMut::dense(out, n, h),
        Mat::dense(mh, n, h).into(),
        Mat::dense(w.wh, h, h),
        true,
    );
    g.matmul(
        MatMut::dense(out, n, h),
        Mat::dense(&me[..n * h], n, h).into(),
        Mat::dense(w.we, h, h),
        true,
    );
    add_bias_where_edges(out, rowptr, w.b);
}

/// Reference: the contract literally, one message per edge (`m = [h_j ; e_ji] . [wh ; we] + b`), then the mean.
#[allow(clippy::too_many_arguments)]
pub fn egcn_ref(
    out: &mut [f32],
    h_src: &[f32],
    h_dst: &[f32],
    e: &[f32],
    src: &[u32],
    dst: &[u32],
    w: &EgcnWeights<'_>,
    h: usize,
    n_dst: usize,
) {
    for i in 0..n_dst {
        let mut acc = [0.0f64; 512];
        let mut deg = 0usize;
        for (k, (&s, &d)) in src.iter().zip(dst).enumerate() {
            if d as usize != i {
                continue;
            }
            deg += 1;
            for (o, a) in acc.iter_mut().enumerate().take(h) {
                let mut m = f64::from(w.b[o]);
                for c in 0..h {
                    m += f64::from(h_src[s as usize * h + c]) * f64::from(w.wh[c * h + o]);
                    m += f64::from(e[k * h + c]) * f64::from(w.we[c * h + o]);
                }
                *a += m;
            }
        }
        for o in 0..h {
            let mut root = 0.0f64;
            for c in 0..h {
                root += f64::from(h_dst[i * h + c]) * f64::from(w.wroot[c * h + o]);
            }
            let mean = if deg > 0 { acc[o] / deg as f64 } else { 0.0 };
            out[i * h + o] = (root + mean) as f32;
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
    fn mean_gather_rows_packs_the_chosen_rows_of_mean_gather() {
        // 4 destinations over 3 sources of width 2; rows 1 and 3 have edges, 0 and 2 none.
        let x = [1.0f32, 2.0, 3.5, -4.0, 0.25, 8.0];
        let rowptr = [0u32, 0, 2, 2, 5];
        let col = [0u32, 2, 1, 1, 0];
        let mut full = vec![f32::NAN; 4 * 3];
        mean_gather(&mut full, 3, &x, &rowptr, &col, 2);
        let mut packed = vec![f32::NAN; 2 * 3];
        mean_gather_rows(
            &mut packed,
            3,
            &x,
            &rowptr,
            &col,
            2,
            [3usize, 1].into_iter(),
        );
        for (j, i) in [3usize, 1].into_iter().enumerate() {
            let (p, f) = (&packed[j * 3..j * 3 + 2], &full[i * 3..i * 3 + 2]);
            assert_eq!(
                p.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                f.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            );
        }
        assert_eq!(&full[..2], &[0.0, 0.0]);
        assert_eq!(
            &packed[..2],
            &[(3.5 + 3.5 + 1.0) / 3.0, (-4.0 - 4.0 + 2.0) / 3.0]
        );
        // The stride's gap is left alone.
        assert!(packed[2].is_nan() && packed[5].is_nan());
    }

    #[test]
    fn matches_per_edge_reference() {
        let mut rng = Rng::new(5);
        let h = 8;
        for &n_dst in &ODD_SIZES {
            for &n_src in &[1usize, 7, 17] {
                for (src, dst) in edge_cases(&mut rng, n_src, n_dst) {
                    let hs = rng.vec(n_src * h);
                    let hd = rng.vec(n_dst * h);
                    let (wh, we, b, wroot) =
                        (rng.vec(h * h), rng.vec(h * h), rng.vec(h), rng.vec(h * h));
                    let w = EgcnWeights {
                        wh: &wh,
                        we: &we,
                        b: &b,
                        wroot: &wroot,
                    };
                    let e_in = rng.vec(src.len() * h);
                    let mut rowptr = vec![0u32; n_dst + 1];
                    let mut perm = vec![0u32; src.len()];
                    let mut s = vec![0u32; csr_scratch(n_src, n_dst, src.len())];
                    build_csr(&mut rowptr, &mut perm, &src, &dst, n_src, n_dst, &mut s);
                    let col: Vec<u32> = perm.iter().map(|&p| src[p as usize]).collect();
                    let e_csr: Vec<f32> = perm
                        .iter()
                        .flat_map(|&p| e_in[p as usize * h..(p as usize + 1) * h].to_vec())
                        .collect();
                    let mut out = vec![0.0; n_dst * h];
                    let mut scratch = vec![0.0; egcn_scratch(n_dst, h)];
                    egcn(
                        &mut Portable,
                        &mut out,
                        &hs,
                        &hd,
                        &e_csr,
                        &rowptr,
                        &col,
                        &w,
                        h,
                        &mut scratch,
                    );
                    let mut want = vec![0.0; n_dst * h];
                    egcn_ref(&mut want, &hs, &hd, &e_in, &src, &dst, &w, h, n_dst);
                    assert_close(
                        &out,
                        &want,
                        Tol::Close {
                            abs: 1e-5,
                            rel: 1e-5,
                        },
                        "egcn",
                    );
                }
            }
        }
    }
}
