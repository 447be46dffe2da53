//! Linear layer with bias and activation: `y = act(x . wt + b)`.
//!
//! Shapes: `x [rows x din]` (stride `ldx`), `wt [din x dout]` (a PyTorch weight transposed), `b [dout]`,
//! `y [rows x dout]` (stride `ldy`). With `accumulate`, `y += x . wt` (bias and activation are then the caller's
//! business: they apply to the sum). Scratch: none.

use super::act::{add_bias, leaky_relu, relu};
use super::gemm::Gemm;
use super::gemm::{Mat, MatMut};

/// Activation applied after the bias.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Act {
    None,
    Relu,
    LeakyRelu(f32),
}

/// Applies `act` in place to `rows x w` (stride `ld`).
pub fn apply(act: Act, y: &mut [f32], rows: usize, w: usize, ld: usize) {
    match act {
        Act::None => {}
        Act::Relu => {
            for r in 0..rows {
                relu(&mut y[r * ld..r * ld + w]);
            }
        }
        Act::LeakyRelu(s) => {
            for r in 0..rows {
                leaky_relu(&mut y[r * ld..r * ld + w], s);
            }
        }
    }
}

/// `y = act(x . wt + b)`.
///
/// # Panics
/// On a shape mismatch (see [`Gemm::matmul`]) or if `b.len() != dout`.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn linear<G: Gemm>(
    g: &mut G,
    y: &mut [f32],
    ldy: usize,
    x: &[f32],
    ldx: usize,
    rows: usize,
    wt: &[f32],
    din: usize,
    dout: usize,
    b: Option<&[f32]>,
    act: Act,
) {
    assert!(
        wt.len() == din * dout,
        "linear: weight has {} elements, expected {din} x {dout}",
        wt.len()
    );
    g.matmul(
        MatMut::new(y, rows, dout, ldy),
        Mat::new(x, rows, din, ldx).into(),
        Mat::dense(wt, din, dout),
        false,
    );
    if let Some(b) = b {
        add_bias(y, rows, dout, ldy, b);
    }
    apply(act, y, rows, dout, ldy);
}

/// Reference: per element `act(b + sum_k x[k] wt[k])`, the sum one FMA chain in `k` order (the matrix
/// product's definition, [`super::gemm::fma`]), the bias added after it.
#[allow(clippy::too_many_arguments)]
pub fn linear_ref(
    y: &mut [f32],
    ldy: usize,
    x: &[f32],
    ldx: usize,
    rows: usize,
    wt: &[f32],
    din: usize,
    dout: usize,
    b: Option<&[f32]>,
    act: Act,
) {
    for r in 0..rows {
        for o in 0..dout {
            let mut s = 0.0f32;
            for k in 0..din {
                s = super::gemm::fma(x[r * ldx + k], wt[k * dout + o], s);
            }
            if let Some(b) = b {
                s += b[o];
            }
            y[r * ldy + o] = match act {
                Act::None => s,
                Act::Relu => {
                    if s < 0.0 {
                        0.0
                    } else {
                        s
                    }
                }
                Act::LeakyRelu(sl) => super::act::leaky(s, sl),
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::gemm::Portable;
    use crate::kernels::testutil::{assert_close, Rng, Tol, ODD_SIZES};
    use std::vec;

    #[test]
    fn matches_reference_over_odd_sizes() {
        let mut rng = Rng::new(7);
        for &rows in &ODD_SIZES {
            for &(din, dout) in &[(4usize, 16usize), (3, 7), (17, 129), (128, 24), (256, 1)] {
                for act in [Act::None, Act::Relu, Act::LeakyRelu(0.2)] {
                    let x = rng.vec(rows * din);
                    let wt = rng.vec(din * dout);
                    let b = rng.vec(dout);
                    let mut y1 = vec![0.0; rows * dout];
                    let mut y2 = vec![0.0; rows * dout];
                    linear(
                        &mut Portable,
                        &mut y1,
                        dout,
                        &x,
                        din,
                        rows,
                        &wt,
                        din,
                        dout,
                        Some(&b),
                        act,
                    );
                    linear_ref(&mut y2, dout, &x, din, rows, &wt, din, dout, Some(&b), act);
                    // Bias added after the sum in both: identical.
                    assert_close(&y1, &y2, Tol::Exact, "linear");
                }
            }
        }
    }
}
