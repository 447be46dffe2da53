//! Convolution by im2col + GEMM, channels-last, for the map encoder (MODEL.md 4.7, D14).
//!
//! Activations are `[px * px, ch]` (pixel-major, channels contiguous: HWC). For an output pixel `(oy, ox)` the
//! im2col row holds, for `ky, kx` in `0..k`, the `ch` channels of input pixel `(oy*s - p + ky, ox*s - p + kx)`, or
//! zeros outside the image: `k * k * ch` floats in (ky, kx, c) order, matching the weight layout `[k*k*ch, out]`
//! the converter writes. Then `out = LeakyReLU(cols . wt + b)` with BatchNorm already folded into `wt`, `b`.
//!
//! Scratch of [`conv2d`]: [`im2col_len`] floats.

use super::gemm::{Gemm, PAD};
use super::gemm::{Im2col, Mat, MatMut};
use super::linear::{linear, Act};

/// Floats of the im2col matrix of one image.
pub fn im2col_len(out_px: usize, k: usize, ch: usize) -> usize {
    out_px * out_px * k * k * ch
}

/// Writes the im2col matrix of `input` (`in_px x in_px x ch`, HWC) into `cols`.
///
/// # Panics
/// If `input` or `cols` has the wrong length.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn im2col(
    cols: &mut [f32],
    input: &[f32],
    in_px: usize,
    ch: usize,
    k: usize,
    stride: usize,
    pad: usize,
    out_px: usize,
) {
    assert!(
        input.len() == in_px * in_px * ch,
        "im2col: input of {} for {in_px}x{in_px}x{ch}",
        input.len()
    );
    assert!(
        cols.len() >= im2col_len(out_px, k, ch),
        "im2col: cols too short"
    );
    let row_len = k * k * ch;
    for oy in 0..out_px {
        for ox in 0..out_px {
            let row = &mut cols[(oy * out_px + ox) * row_len..(oy * out_px + ox + 1) * row_len];
            for ky in 0..k {
                let iy = (oy * stride + ky) as isize - pad as isize;
                for kx in 0..k {
                    let ix = (ox * stride + kx) as isize - pad as isize;
                    let dst = &mut row[(ky * k + kx) * ch..(ky * k + kx + 1) * ch];
                    if iy < 0 || ix < 0 || iy >= in_px as isize || ix >= in_px as isize {
                        dst.iter_mut().for_each(|v| *v = 0.0);
                    } else {
                        let p = (iy as usize * in_px + ix as usize) * ch;
                        dst.copy_from_slice(&input[p..p + ch]);
                    }
                }
            }
        }
    }
}

/// One convolution layer with its activation.
#[derive(Clone, Copy, Debug)]
pub struct ConvGeom {
    pub in_px: usize,
    pub in_ch: usize,
    pub out_px: usize,
    pub out_ch: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl From<&crate::config::ConvLayer> for ConvGeom {
    fn from(l: &crate::config::ConvLayer) -> ConvGeom {
        ConvGeom {
            in_px: l.in_px as usize,
            in_ch: l.in_ch as usize,
            out_px: l.out_px as usize,
            out_ch: l.out_ch as usize,
            k: l.kernel as usize,
            stride: l.stride as usize,
            pad: l.padding as usize,
        }
    }
}

/// `u32`s of the tap offsets of one layer ([`tap_offsets`]).
pub fn tap_offsets_len(out_px: usize, k: usize) -> usize {
    out_px * out_px * k * k
}

/// For every output pixel and tap `(ky, kx)`, the offset of the input pixel's channel vector in an HWC image, or
/// [`PAD`] outside the image: the indirection that lets an [`super::gemm::Im2col`] operand skip im2col. It depends only on
/// the layer geometry, so it is built once per forward pass and reused for every patch.
pub fn tap_offsets(offsets: &mut [u32], geom: &ConvGeom) {
    let ConvGeom {
        in_px,
        in_ch,
        out_px,
        k,
        stride,
        pad,
        ..
    } = *geom;
    for oy in 0..out_px {
        for ox in 0..out_px {
            for ky in 0..k {
                for kx in 0..k {
                    let iy = (oy * stride + ky) as isize - pad as isize;
                    let ix = (ox * stride + kx) as isize - pad as isize;
                    let inside = iy >= 0 && ix >= 0 && iy < in_px as isize && ix < in_px as isize;
                    offsets[((oy * out_px + ox) * k + ky) * k + kx] = if inside {
                        ((iy as usize * in_px + ix as usize) * in_ch) as u32
                    } else {
                        PAD
                    };
                }
            }
        }
    }
}

/// `out = LeakyReLU(conv(input) + b)`, HWC in and out. With kernels that prefer it, the product reads the input
/// through `offsets` (built by [`tap_offsets`] for this geometry); otherwise it materialises im2col in `cols`.
///
/// # Panics
/// On inconsistent shapes or short scratch.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn conv2d<G: Gemm>(
    g: &mut G,
    out: &mut [f32],
    input: &[f32],
    geom: &ConvGeom,
    wt: &[f32],
    b: &[f32],
    slope: f32,
    cols: &mut [f32],
    offsets: &[u32],
) {
    let ConvGeom {
        in_px,
        in_ch,
        out_px,
        out_ch,
        k,
        stride,
        pad,
    } = *geom;
    let rows = out_px * out_px;
    let kk = k * k * in_ch;
    if g.prefers_indirect() {
        let y = &mut out[..rows * out_ch];
        g.matmul(
            MatMut::dense(y, rows, out_ch),
            Im2col::new(input, offsets, rows, k * k, in_ch, rows, 0).into(),
            Mat::dense(wt, (k * k) * in_ch, out_ch),
            false,
        );
        super::act::add_bias(y, rows, out_ch, out_ch, b);
        super::linear::apply(Act::LeakyRelu(slope), y, rows, out_ch, out_ch);
    } else {
        im2col(cols, input, in_px, in_ch, k, stride, pad, out_px);
        linear(
            g,
            &mut out[..rows * out_ch],
            out_ch,
            &cols[..rows * kk],
            kk,
            rows,
            wt,
            kk,
            out_ch,
            Some(b),
            Act::LeakyRelu(slope),
        );
    }
}

/// Expands one bit-packed patch (`[ch][px][px/8]`, most significant bit = leftmost pixel) to HWC floats,
/// +1 where the bit is set and -1 elsewhere.
///
/// # Panics
/// If the lengths do not match `px x px x ch`.
#[track_caller]
pub fn unpack_patch(out: &mut [f32], bits: &[u8], ch: usize, px: usize) {
    assert!(
        px % 8 == 0 && bits.len() == ch * px * px / 8 && out.len() == px * px * ch,
        "unpack_patch: shapes"
    );
    let bpr = px / 8;
    // Pixel-major, so every output write is sequential: per 8-pixel group, fetch one byte from each channel plane.
    for y in 0..px {
        for xb in 0..bpr {
            let base = (y * px + xb * 8) * ch;
            let group = &mut out[base..base + 8 * ch];
            for c in 0..ch {
                let byte = bits[(c * px + y) * bpr + xb];
                for bit in 0..8 {
                    group[bit * ch + c] = if byte & (0x80 >> bit) != 0 { 1.0 } else { -1.0 };
                }
            }
        }
    }
}

/// Reference: direct convolution in f64 on CHW data with PyTorch's weight layout `[out][in][k][k]`.
#[allow(clippy::too_many_arguments)]
pub fn conv2d_ref_chw(
    out: &mut [f32],
    input: &[f32],
    geom: &ConvGeom,
    w_oikk: &[f32],
    b: &[f32],
    slope: f32,
) {
    let ConvGeom {
        in_px,
        in_ch,
        out_px,
        out_ch,
        k,
        stride,
        pad,
    } = *geom;
    for o in 0..out_ch {
        for oy in 0..out_px {
            for ox in 0..out_px {
                let mut s = f64::from(b[o]);
                for c in 0..in_ch {
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = (oy * stride + ky) as isize - pad as isize;
                            let ix = (ox * stride + kx) as isize - pad as isize;
                            if iy < 0 || ix < 0 || iy >= in_px as isize || ix >= in_px as isize {
                                continue;
                            }
                            let x = input[(c * in_px + iy as usize) * in_px + ix as usize];
                            s += f64::from(x)
                                * f64::from(w_oikk[((o * in_ch + c) * k + ky) * k + kx]);
                        }
                    }
                }
                let v = s as f32;
                out[(o * out_px + oy) * out_px + ox] = if v < 0.0 { v * slope } else { v };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::conv_out_px;
    use crate::kernels::gemm::{Gemm, Portable};
    use crate::kernels::testutil::{assert_close, Rng, Tol};
    use std::vec;
    use std::vec::Vec;

    #[test]
    fn matches_direct_convolution() {
        let mut rng = Rng::new(2);
        for &(in_px, in_ch, out_ch, k, stride, pad) in &[
            (8usize, 3usize, 5usize, 4usize, 2usize, 1usize),
            (7, 1, 1, 3, 1, 1),
            (17, 2, 7, 4, 2, 1),
            (4, 6, 3, 4, 1, 0),
            (1, 1, 1, 1, 1, 0),
            (16, 10, 8, 3, 2, 0),
        ] {
            let out_px =
                conv_out_px(in_px as u32, k as u32, stride as u32, pad as u32).unwrap() as usize;
            let geom = ConvGeom {
                in_px,
                in_ch,
                out_px,
                out_ch,
                k,
                stride,
                pad,
            };
            let chw = rng.vec(in_px * in_px * in_ch);
            let w = rng.vec(out_ch * in_ch * k * k);
            let b = rng.vec(out_ch);
            // HWC input and (ky, kx, c)-row weights, as the engine stores them.
            let mut hwc = vec![0.0; chw.len()];
            for c in 0..in_ch {
                for p in 0..in_px * in_px {
                    hwc[p * in_ch + c] = chw[c * in_px * in_px + p];
                }
            }
            let mut wt = vec![0.0; w.len()];
            for o in 0..out_ch {
                for c in 0..in_ch {
                    for ky in 0..k {
                        for kx in 0..k {
                            wt[((ky * k + kx) * in_ch + c) * out_ch + o] =
                                w[((o * in_ch + c) * k + ky) * k + kx];
                        }
                    }
                }
            }
            let mut cols = vec![0.0; im2col_len(out_px, k, in_ch)];
            let mut offsets = vec![0u32; tap_offsets_len(out_px, k)];
            tap_offsets(&mut offsets, &geom);
            let mut out = vec![0.0; out_px * out_px * out_ch];
            conv2d(
                &mut Portable,
                &mut out,
                &hwc,
                &geom,
                &wt,
                &b,
                0.2,
                &mut cols,
                &offsets,
            );
            // The indirect product (the reference implementation) agrees with im2col.
            let mut out2 = vec![0.0; out.len()];
            crate::kernels::gemm::Reference.matmul(
                MatMut::dense(&mut out2, out_px * out_px, out_ch),
                Im2col::new(
                    &hwc,
                    &offsets,
                    out_px * out_px,
                    k * k,
                    in_ch,
                    out_px * out_px,
                    0,
                )
                .into(),
                Mat::dense(&wt, (k * k) * in_ch, out_ch),
                false,
            );
            crate::kernels::act::add_bias(&mut out2, out_px * out_px, out_ch, out_ch, &b);
            crate::kernels::act::leaky_relu(&mut out2, 0.2);
            assert_close(
                &out2,
                &out,
                Tol::Close {
                    abs: 1e-5,
                    rel: 1e-5,
                },
                "indirect conv",
            );
            let mut want = vec![0.0; out.len()];
            conv2d_ref_chw(&mut want, &chw, &geom, &w, &b, 0.2);
            let got_chw: Vec<f32> = (0..out_ch)
                .flat_map(|o| (0..out_px * out_px).map(move |p| (o, p)))
                .map(|(o, p)| out[p * out_ch + o])
                .collect();
            assert_close(
                &got_chw,
                &want,
                Tol::Close {
                    abs: 1e-5,
                    rel: 1e-5,
                },
                "conv2d",
            );
        }
    }

    #[test]
    fn patch_bits_unpack_msb_first() {
        // Channel 0 row 0: 0b1000_0001 -> pixels 0 and 7 set; channel 1 all clear.
        let mut bits = vec![0u8; 2 * 8];
        bits[0] = 0b1000_0001;
        let mut out = vec![0.0; 8 * 8 * 2];
        unpack_patch(&mut out, &bits, 2, 8);
        assert_eq!(out[0], 1.0);
        assert_eq!(out[7 * 2], 1.0);
        assert_eq!(out[2], -1.0);
        assert_eq!(out[1], -1.0);
        assert_eq!(out.iter().filter(|&&v| v == 1.0).count(), 2);
    }
}
