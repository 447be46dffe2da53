//! Convolution by im2col + GEMM, channels-last, for the map encoder (docs/model.md 4.7, D14).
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

/// Floats of the tables of [`bit_conv`] for layer `geom`: `2 W` (`k * k * in_ch x out_ch`), then the per-pixel
/// start value (`out_px * out_px x out_ch`).
pub fn bit_conv_tables_len(geom: &ConvGeom) -> usize {
    (geom.k * geom.k * geom.in_ch + geom.out_px * geom.out_px) * geom.out_ch
}

/// Fills the tables of [`bit_conv`] from the layer's weight `wt` (`[k * k * in_ch][out_ch]`, BatchNorm folded)
/// and bias: `2 W` (exact), and per output pixel `b - S(pixel)`, where `S` is the sum of the weight rows of the
/// pixel's taps inside the image, subtracted from `b` one row at a time in `(ky, kx, c)` order.
///
/// # Panics
/// If a length does not match `geom`.
#[track_caller]
pub fn bit_conv_tables(tables: &mut [f32], geom: &ConvGeom, wt: &[f32], bias: &[f32]) {
    let ConvGeom {
        in_px,
        in_ch,
        out_px,
        out_ch,
        k,
        stride,
        pad,
    } = *geom;
    let kkc = k * k * in_ch;
    assert!(
        tables.len() == bit_conv_tables_len(geom)
            && wt.len() == kkc * out_ch
            && bias.len() == out_ch,
        "bit_conv_tables: shapes"
    );
    let (w2, base) = tables.split_at_mut(kkc * out_ch);
    for (d, &w) in w2.iter_mut().zip(wt) {
        *d = w + w;
    }
    for oy in 0..out_px {
        for ox in 0..out_px {
            let row = &mut base[(oy * out_px + ox) * out_ch..][..out_ch];
            row.copy_from_slice(bias);
            for ky in 0..k {
                let iy = (oy * stride + ky) as isize - pad as isize;
                for kx in 0..k {
                    let ix = (ox * stride + kx) as isize - pad as isize;
                    if iy < 0 || ix < 0 || iy >= in_px as isize || ix >= in_px as isize {
                        continue;
                    }
                    for c in 0..in_ch {
                        let w = &wt[((ky * k + kx) * in_ch + c) * out_ch..][..out_ch];
                        for (r, &v) in row.iter_mut().zip(w) {
                            *r -= v;
                        }
                    }
                }
            }
        }
    }
}

/// The first map-encoder layer, before its activation, straight from one bit-packed patch (`[ch][px][px / 8]`,
/// [`unpack_patch`]'s layout): HWC `out` (`out_px * out_px x out_ch`) = `conv(x) + b` for the image `x` that is
/// +1 where a bit is set, -1 where it is clear and 0 in the padding.
///
/// With `x = 2 bits - inside`, `conv(x) + b = (b - S) + 2 conv(bits)`: each output starts from its `b - S`
/// ([`bit_conv_tables`]) and adds the row of `2 W` of every set bit under its window, in the order of the input's
/// rows, then channels, then columns (for one output: `ky`, then `c`, then `kx` ascending). The work is
/// proportional to the set bits (3-8% of a rendered map patch's), and a patch's output depends on that patch alone. Different rounding from the dense product over
/// the unpacked image (the same sum in another order), as close to the real-arithmetic value.
///
/// # Panics
/// If a length does not match `geom`, the patch width is not a multiple of 8 or the stride is not in 1..=16
/// (the configuration's range).
#[inline(always)]
#[track_caller]
pub fn bit_conv(out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
    let ConvGeom {
        in_px,
        in_ch,
        out_px,
        out_ch,
        k,
        stride,
        pad,
    } = *geom;
    let kkc = k * k * in_ch;
    assert!(
        in_px % 8 == 0
            && (1..=16).contains(&stride)
            && bits.len() == in_ch * in_px * in_px / 8
            && out.len() == out_px * out_px * out_ch
            && tables.len() == bit_conv_tables_len(geom),
        "bit_conv: shapes"
    );
    let (w2, base) = tables.split_at(kkc * out_ch);
    out.copy_from_slice(base);
    let bpr = in_px / 8;
    // Column divisions without a divide per bit: column tx = 8 xb + pad + lz splits as (q0 + d[r0 + lz].0, d[r0 +
    // lz].1), with (q0, r0) = divmod(8 xb + pad, stride) stepped per byte and d a small table (stride <= 16).
    let mut d = [(0usize, 0usize); 24];
    for (t, e) in d.iter_mut().enumerate().take(8 + stride) {
        *e = (t / stride, t % stride);
    }
    let (step_q, step_r) = (8 / stride, 8 % stride);
    for iy in 0..in_px {
        let ty = iy + pad;
        // The output rows whose window holds input row iy: oy = (ty - ky) / stride for the ky that divide.
        let (qy, ry) = (ty / stride, ty % stride);
        for c in 0..in_ch {
            let row = &bits[(c * in_px + iy) * bpr..][..bpr];
            let (mut q0, mut r0) = (pad / stride, pad % stride);
            for (xb, &byte) in row.iter().enumerate() {
                let mut m = byte;
                while m != 0 {
                    let lz = m.leading_zeros() as usize;
                    m &= !(0x80u8 >> lz);
                    let tx = xb * 8 + lz + pad;
                    let (dq, rx) = d[r0 + lz];
                    let qx = q0 + dq;
                    // ky = ry + j * stride for output row qy - j (while ky <= ty, so qy >= j).
                    let (mut ky, mut oy) = (ry, qy);
                    while ky < k && ky <= ty {
                        if oy < out_px {
                            let (mut kx, mut ox) = (rx, qx);
                            while kx < k && kx <= tx {
                                if ox < out_px {
                                    let w = &w2[((ky * k + kx) * in_ch + c) * out_ch..][..out_ch];
                                    let o = &mut out[(oy * out_px + ox) * out_ch..][..out_ch];
                                    add_row(o, w);
                                }
                                kx += stride;
                                ox = ox.wrapping_sub(1);
                            }
                        }
                        ky += stride;
                        oy = oy.wrapping_sub(1);
                    }
                }
                q0 += step_q;
                r0 += step_r;
                if r0 >= stride {
                    r0 -= stride;
                    q0 += 1;
                }
            }
        }
    }
}

/// `o += w` element by element, in blocks of 8 that compile to whole vector additions.
#[inline(always)]
fn add_row(o: &mut [f32], w: &[f32]) {
    let mut oc = o.chunks_exact_mut(8);
    let mut wc = w.chunks_exact(8);
    for (o8, w8) in (&mut oc).zip(&mut wc) {
        for j in 0..8 {
            o8[j] += w8[j];
        }
    }
    for (a, &v) in oc.into_remainder().iter_mut().zip(wc.remainder()) {
        *a += v;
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

    fn test_geom(
        in_px: usize,
        in_ch: usize,
        out_ch: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> ConvGeom {
        let out_px =
            conv_out_px(in_px as u32, k as u32, stride as u32, pad as u32).unwrap() as usize;
        ConvGeom {
            in_px,
            in_ch,
            out_px,
            out_ch,
            k,
            stride,
            pad,
        }
    }

    /// PyTorch's `[out][in][k][k]` weight as the engine stores it: `(ky, kx, c)` rows of `out` columns.
    fn engine_layout(w: &[f32], geom: &ConvGeom) -> Vec<f32> {
        let (in_ch, out_ch, k) = (geom.in_ch, geom.out_ch, geom.k);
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
        wt
    }

    /// LeakyReLU(0.2) of the reference implementation's indirect product over HWC `hwc`, plus the bias.
    fn reference_indirect(
        hwc: &[f32],
        offsets: &[u32],
        wt: &[f32],
        b: &[f32],
        geom: &ConvGeom,
    ) -> Vec<f32> {
        let (rows, kk) = (geom.out_px * geom.out_px, geom.k * geom.k);
        let mut out = vec![0.0; rows * geom.out_ch];
        crate::kernels::gemm::Reference.matmul(
            MatMut::dense(&mut out, rows, geom.out_ch),
            Im2col::new(hwc, offsets, rows, kk, geom.in_ch, rows, 0).into(),
            Mat::dense(wt, kk * geom.in_ch, geom.out_ch),
            false,
        );
        crate::kernels::act::add_bias(&mut out, rows, geom.out_ch, geom.out_ch, b);
        crate::kernels::act::leaky_relu(&mut out, 0.2);
        out
    }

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
            let geom = test_geom(in_px, in_ch, out_ch, k, stride, pad);
            let out_px = geom.out_px;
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
            let wt = engine_layout(&w, &geom);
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
            let out2 = reference_indirect(&hwc, &offsets, &wt, &b, &geom);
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

    /// `bit_conv` against the f64 direct convolution of the unpacked +-1 image and against the dense product
    /// over it, for several geometries and bit densities (none, sparse, half, all set).
    #[test]
    fn bit_conv_matches_the_convolution_of_the_unpacked_patch() {
        let mut rng = Rng::new(7);
        for &(in_px, in_ch, out_ch, k, stride, pad) in &[
            (16usize, 3usize, 8usize, 4usize, 2usize, 1usize),
            (8, 2, 5, 3, 1, 1),
            (16, 1, 3, 4, 1, 0),
            (24, 4, 6, 5, 2, 2),
            (8, 10, 4, 2, 2, 0),
            (16, 2, 3, 3, 3, 2),
            (8, 1, 2, 8, 1, 0),
        ] {
            let geom = test_geom(in_px, in_ch, out_ch, k, stride, pad);
            let out_px = geom.out_px;
            let w = rng.vec(out_ch * in_ch * k * k);
            let b = rng.vec(out_ch);
            let wt = engine_layout(&w, &geom);
            let mut tables = vec![0.0; bit_conv_tables_len(&geom)];
            bit_conv_tables(&mut tables, &geom, &wt, &b);
            let mut offsets = vec![0u32; tap_offsets_len(out_px, k)];
            tap_offsets(&mut offsets, &geom);
            for percent in [0u64, 10, 50, 100] {
                let bits: Vec<u8> = (0..in_ch * in_px * in_px / 8)
                    .map(|_| {
                        (0..8).fold(0u8, |byte, i| {
                            byte | (u8::from(rng.next_u64() % 100 < percent) << i)
                        })
                    })
                    .collect();
                let mut hwc = vec![0.0; in_px * in_px * in_ch];
                unpack_patch(&mut hwc, &bits, in_ch, in_px);
                let mut chw = vec![0.0; hwc.len()];
                for c in 0..in_ch {
                    for p in 0..in_px * in_px {
                        chw[c * in_px * in_px + p] = hwc[p * in_ch + c];
                    }
                }
                let mut got = vec![0.0; out_px * out_px * out_ch];
                bit_conv(&mut got, &bits, &geom, &tables);
                crate::kernels::act::leaky_relu(&mut got, 0.2);
                let dense = reference_indirect(&hwc, &offsets, &wt, &b, &geom);
                let tol = Tol::Close {
                    abs: 1e-5,
                    rel: 1e-5,
                };
                let what = std::format!("bit_conv {geom:?} {percent}% set");
                assert_close(&got, &dense, tol, &what);
                let mut want = vec![0.0; got.len()];
                conv2d_ref_chw(&mut want, &chw, &geom, &w, &b, 0.2);
                let got_chw: Vec<f32> = (0..out_ch)
                    .flat_map(|o| (0..out_px * out_px).map(move |p| (o, p)))
                    .map(|(o, p)| got[p * out_ch + o])
                    .collect();
                assert_close(&got_chw, &want, tol, &what);
            }
        }
    }

    /// Every output adds its set bits' rows in one fixed order (`ky`, `c`, `kx`): the same bits as a scalar
    /// gather in that order from the tables' start value.
    #[test]
    fn bit_conv_adds_in_the_documented_order() {
        let mut rng = Rng::new(11);
        let geom = ConvGeom {
            in_px: 16,
            in_ch: 3,
            out_px: 8,
            out_ch: 4,
            k: 4,
            stride: 2,
            pad: 1,
        };
        let wt = rng.vec(geom.k * geom.k * geom.in_ch * geom.out_ch);
        let b = rng.vec(geom.out_ch);
        let mut tables = vec![0.0; bit_conv_tables_len(&geom)];
        bit_conv_tables(&mut tables, &geom, &wt, &b);
        let bits: Vec<u8> = (0..geom.in_ch * 16 * 2)
            .map(|_| rng.next_u64() as u8)
            .collect();
        let mut got = vec![0.0; geom.out_px * geom.out_px * geom.out_ch];
        bit_conv(&mut got, &bits, &geom, &tables);
        let bit =
            |c: usize, y: usize, x: usize| bits[(c * 16 + y) * 2 + x / 8] & (0x80 >> (x % 8)) != 0;
        for oy in 0..geom.out_px {
            for ox in 0..geom.out_px {
                for o in 0..geom.out_ch {
                    let mut acc = tables[geom.k * geom.k * geom.in_ch * geom.out_ch
                        + (oy * geom.out_px + ox) * geom.out_ch
                        + o];
                    for ky in 0..geom.k {
                        let iy = (oy * 2 + ky) as isize - 1;
                        for c in 0..geom.in_ch {
                            for kx in 0..geom.k {
                                let ix = (ox * 2 + kx) as isize - 1;
                                if iy < 0 || ix < 0 || iy >= 16 || ix >= 16 {
                                    continue;
                                }
                                if bit(c, iy as usize, ix as usize) {
                                    acc += 2.0
                                        * wt[((ky * geom.k + kx) * geom.in_ch + c) * geom.out_ch
                                            + o];
                                }
                            }
                        }
                    }
                    let g = got[(oy * geom.out_px + ox) * geom.out_ch + o];
                    assert_eq!(
                        g.to_bits(),
                        acc.to_bits(),
                        "output ({oy}, {ox}) channel {o}"
                    );
                }
            }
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
