//! The parsed configuration as a fixed-length little-endian record inside the weight file.
//!
//! Encoding and decoding walk the configuration's one field list ([`FIELDS`], through `walk`), so they cannot
//! drift apart from each other or from the JSON loader and the validation. Booleans and enums
//! are one byte each and must be 0 or 1 on decode; the decoded configuration is then validated like any other.

use crate::config::fields::{Slot, FIELDS};
use crate::config::{ConvLayer, ModelConfig, Social, MAX_CONV_LAYERS};

/// Bytes of the record (checked by a test against the field walk).
pub const CONFIG_RECORD_LEN: usize = 736;

trait FieldIo {
    fn u8(&mut self, v: &mut u8);
    fn u32(&mut self, v: &mut u32);
    fn f32(&mut self, v: &mut f32);
    fn f64(&mut self, v: &mut f64);
}

fn flag(io: &mut impl FieldIo, v: &mut bool, bad: &mut bool) {
    let mut b = u8::from(*v);
    io.u8(&mut b);
    *bad |= b > 1;
    *v = b == 1;
}

/// Visits every field in record order ([`FIELDS`]). `bad` is set when a flag or pad byte is not 0 or 1 (pad: 0).
fn walk(io: &mut impl FieldIo, c: &mut ModelConfig, bad: &mut bool) {
    for f in &FIELDS {
        match (f.slot)(c) {
            Slot::U32(v) => io.u32(v),
            Slot::F32(v) => io.f32(v),
            Slot::F64(v) => io.f64(v),
            Slot::Bool(v) => flag(io, v, bad),
            Slot::Social(v) => {
                let mut ssg = *v == Social::Ssg;
                flag(io, &mut ssg, bad);
                *v = if ssg { Social::Ssg } else { Social::Full };
            }
            Slot::RecordPad => {
                let mut pad = 0u8;
                io.u8(&mut pad);
                *bad |= pad != 0;
            }
            Slot::ConvLayers(m) => {
                io.u32(&mut m.n_layers);
                for l in m.layers.iter_mut() {
                    let ConvLayer {
                        in_ch,
                        out_ch,
                        kernel,
                        stride,
                        padding,
                        in_px,
                        out_px,
                    } = l;
                    for v in [in_ch, out_ch, kernel, stride, padding, in_px, out_px] {
                        io.u32(v);
                    }
                }
            }
        }
    }
}

struct Writer<'b> {
    out: &'b mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put(&mut self, b: &[u8]) {
        self.out[self.pos..self.pos + b.len()].copy_from_slice(b);
        self.pos += b.len();
    }
}

impl FieldIo for Writer<'_> {
    fn u8(&mut self, v: &mut u8) {
        self.put(&[*v]);
    }
    fn u32(&mut self, v: &mut u32) {
        self.put(&v.to_le_bytes());
    }
    fn f32(&mut self, v: &mut f32) {
        self.put(&v.to_le_bytes());
    }
    fn f64(&mut self, v: &mut f64) {
        self.put(&v.to_le_bytes());
    }
}

struct Reader<'b> {
    inp: &'b [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&self.inp[self.pos..self.pos + N]);
        self.pos += N;
        b
    }
}

impl FieldIo for Reader<'_> {
    fn u8(&mut self, v: &mut u8) {
        *v = self.take::<1>()[0];
    }
    fn u32(&mut self, v: &mut u32) {
        *v = u32::from_le_bytes(self.take());
    }
    fn f32(&mut self, v: &mut f32) {
        *v = f32::from_le_bytes(self.take());
    }
    fn f64(&mut self, v: &mut f64) {
        *v = f64::from_le_bytes(self.take());
    }
}

/// Writes the record of `cfg`.
pub fn encode(cfg: &ModelConfig) -> [u8; CONFIG_RECORD_LEN] {
    let mut out = [0u8; CONFIG_RECORD_LEN];
    let mut c = *cfg;
    let mut bad = false;
    walk(
        &mut Writer {
            out: &mut out,
            pos: 0,
        },
        &mut c,
        &mut bad,
    );
    out
}

/// Reads a record; `None` if a flag byte is invalid. The result still needs [`ModelConfig::validate`].
pub fn decode(bytes: &[u8; CONFIG_RECORD_LEN]) -> Option<ModelConfig> {
    let mut c = ModelConfig::paper();
    c.map_encoder.layers = [ConvLayer::default(); MAX_CONV_LAYERS];
    let mut bad = false;
    walk(&mut Reader { inp: bytes, pos: 0 }, &mut c, &mut bad);
    (!bad).then_some(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Count(usize);
    impl FieldIo for Count {
        fn u8(&mut self, _: &mut u8) {
            self.0 += 1;
        }
        fn u32(&mut self, _: &mut u32) {
            self.0 += 4;
        }
        fn f32(&mut self, _: &mut f32) {
            self.0 += 4;
        }
        fn f64(&mut self, _: &mut f64) {
            self.0 += 8;
        }
    }

    #[test]
    fn record_length_matches_the_walk() {
        let mut c = Count(0);
        walk(&mut c, &mut ModelConfig::paper(), &mut false);
        assert_eq!(c.0, CONFIG_RECORD_LEN);
    }

    #[test]
    fn round_trip() {
        let mut cfg = ModelConfig::paper();
        cfg.social = Social::Full;
        cfg.anchors = false;
        cfg.graph.ssg.max_path_m = 123.25;
        assert_eq!(decode(&encode(&cfg)), Some(cfg));
        let mut bytes = encode(&cfg);
        bytes[20] = 2; // the social flag
        assert_eq!(decode(&bytes), None);
    }
}
