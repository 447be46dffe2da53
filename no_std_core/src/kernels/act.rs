//! Element-wise activations, bias addition, and the PyTorch-compatible exp/sqrt used everywhere.
//!
//! `libm` supplies the transcendental functions: `core` has none, and using one implementation on every target
//! keeps the ECU build and the host build bit-identical.

/// ReLU in place: `x = max(x, 0)` (NaN stays NaN, like PyTorch).
pub fn relu(x: &mut [f32]) {
    for v in x {
        if *v < 0.0 {
            *v = 0.0;
        }
    }
}

/// LeakyReLU in place: `x = x` if `x >= 0`, else `slope * x`.
pub fn leaky_relu(x: &mut [f32], slope: f32) {
    for v in x {
        if *v < 0.0 {
            *v *= slope;
        }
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
