//! Element-wise activations, bias addition, and the PyTorch-compatible exp/sqrt used everywhere.
//!
//! `libm` supplies the transcendental functions: `core` has none, and using one implementation on every target
//! keeps the ECU build and the host build bit-identical.

/// ReLU in place: `x = max(x, 0)` (NaN stays NaN, like PyTorch). A select rather than a conditional store, so
/// the loop vectorises; the same bits as `if x < 0 { x = 0 }` for every input, -0 and NaN included.
pub fn relu(x: &mut [f32]) {
    for v in x {
        *v = if *v < 0.0 { 0.0 } else { *v };
    }
}

/// LeakyReLU in place: `x = x` if `x >= 0`, else `slope * x`; branch-free ([`leaky`]), the same bits as the
/// conditional form.
pub fn leaky_relu(x: &mut [f32], slope: f32) {
    for v in x {
        *v = leaky(*v, slope);
    }
}

/// The scalar LeakyReLU, branch-free so that loops over it vectorise.
#[inline]
pub fn leaky(x: f32, slope: f32) -> f32 {
    let neg = x * slope;
    if x < 0.0 {
        neg
    } else {
        x
    }
}

/// Adds `bias` (length `w`) to every row of `x` (`rows x w`, row stride `ld`).
///
/// # Panics
/// If `bias.len() != w`, `ld < w`, or `x` is too short.
#[track_caller]
pub fn add_bias(x: &mut [f32], rows: usize, w: usize, ld: usize, bias: &[f32]) {
    assert!(
        bias.len() == w && ld >= w,
        "add_bias: bias {} for width {w}, stride {ld}",
        bias.len()
    );
    assert!(
        rows == 0 || x.len() >= (rows - 1) * ld + w,
        "add_bias: x too short"
    );
    for r in 0..rows {
        for (v, &b) in x[r * ld..r * ld + w].iter_mut().zip(bias) {
            *v += b;
        }
    }
}

#[inline]
pub fn exp(x: f32) -> f32 {
    libm::expf(x)
}

#[inline]
pub fn sqrt(x: f32) -> f32 {
    libm::sqrtf(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn branch_free_activations_give_the_bits_of_the_conditional_forms() {
        let special = [
            0.0f32,
            -0.0,
            1.5,
            -2.25,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-40,
            -1e-40,
            f32::NAN,
            -f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
        ];
        let mut vals = [0.0f32; 4096];
        let mut s = 0x2545_f491_4f6c_dd1du64;
        for (i, v) in vals.iter_mut().enumerate() {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            *v = special.get(i).copied().unwrap_or(f32::from_bits(s as u32));
        }
        let (mut r, mut l) = (vals, vals);
        relu(&mut r);
        leaky_relu(&mut l, 0.2);
        for (i, &v) in vals.iter().enumerate() {
            let want_r: f32 = if v < 0.0 { 0.0 } else { v };
            let want_l: f32 = if v < 0.0 { v * 0.2 } else { v };
            assert_eq!(r[i].to_bits(), want_r.to_bits(), "relu({v:e})");
            assert_eq!(l[i].to_bits(), want_l.to_bits(), "leaky_relu({v:e})");
        }
    }

    #[test]
    fn activations() {
        let mut x = [-2.0f32, -0.0, 0.0, 3.0];
        relu(&mut x);
        assert_eq!(x, [0.0, -0.0, 0.0, 3.0]);
        let mut y = [-2.0f32, 1.0];
        leaky_relu(&mut y, 0.2);
        assert_eq!(y, [-0.4, 1.0]);
        let mut z = [1.0f32, 2.0, 9.0, 3.0, 4.0, 9.0];
        add_bias(&mut z, 2, 2, 3, &[10.0, 20.0]);
        assert_eq!(z, [11.0, 22.0, 9.0, 13.0, 24.0, 9.0]);
        assert!((exp(1.0) - core::f32::consts::E).abs() < 1e-6);
        assert_eq!(sqrt(16.0), 4.0);
    }
}
