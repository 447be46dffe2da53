//! Row softmax (mode probabilities): `p_k = exp(s_k - max) / sum_j exp(s_j - max)`. Scratch: none.

use super::act::exp;

/// Softmax of each row of `x` (`rows x w`) into `out`.
///
/// # Panics
/// If the slices are not `rows * w` long.
#[track_caller]
pub fn softmax_rows(out: &mut [f32], x: &[f32], rows: usize, w: usize) {
    assert!(
        out.len() == rows * w && x.len() == rows * w,
        "softmax_rows: shapes"
    );
    if w == 0 {
        return;
    }
    for (o, r) in out.chunks_exact_mut(w).zip(x.chunks_exact(w)) {
        let m = r.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0f32;
        for (ov, &v) in o.iter_mut().zip(r) {
            *ov = exp(v - m);
            sum += *ov;
        }
        for ov in o.iter_mut() {
            *ov /= sum;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_to_one_and_is_shift_invariant() {
        let x = [1.0f32, 2.0, 3.0, 1000.0, 1001.0, 1002.0];
        let mut p = [0.0f32; 6];
        softmax_rows(&mut p, &x, 2, 3);
        assert!((p[0] + p[1] + p[2] - 1.0).abs() < 1e-6);
        for i in 0..3 {
            assert!((p[i] - p[i + 3]).abs() < 1e-6);
        }
        let mut e: [f32; 0] = [];
        softmax_rows(&mut e, &[], 0, 3);
    }
}
