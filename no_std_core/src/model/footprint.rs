//! The memory one forward pass needs for a capacity, and a caller-provided byte arena carved into it: what an ECU
//! build reserves statically (`trajgraph plan --weights W --agents N --segments M` prints it for a model).
//!
//! Formula (all counts in elements of 4 bytes; each part starts 64-byte aligned in [`Footprint::split`]):
//!
//! ```text
//! bytes = 4 * (derived + arena_f32 + arena_u32 + outputs) + 3 * 64 (alignment)
//!   derived   = Model::derived_len(cfg)                  (folded weights: time tables, root sums, edge MLPs,
//!                                                         the first encoder layer's bit_conv tables)
//!   arena_f32 = Plan::new(cfg, cap).f32_len              (activations, edge hidden rows, map-encoder batch)
//!   arena_u32 = Plan::new(cfg, cap).u32_len              (sorted CSR edges, tap offsets)
//!   outputs   = sum over rb, nrb of agents * K * (2 * future_steps + 2)   (trajectories, scores, probabilities)
//! ```
//!
//! plus the weights themselves (the `.tgw` file, read in place when its tensors are f32) and a table of
//! `manifest::num_tensors(cfg)` `(start, len)` pairs that locates them.

use super::plan::Plan;
use super::Model;
use crate::config::ModelConfig;

/// Elements of each part (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Footprint {
    pub derived: usize,
    pub arena_f32: usize,
    pub arena_u32: usize,
    /// `[type][traj, score, prob]`.
    pub outputs: [[usize; 3]; 2],
}

/// Alignment of every part of a split arena, bytes.
pub const PART_ALIGN: usize = 64;

/// The caller's arena, carved by [`Footprint::split`].
pub struct ArenaParts<'a> {
    pub derived: &'a mut [f32],
    pub arena_f32: &'a mut [f32],
    pub arena_u32: &'a mut [u32],
    /// `[type][traj, score, prob]`.
    pub outputs: [[&'a mut [f32]; 3]; 2],
}

/// The arena given to [`Footprint::split`] is smaller than [`Footprint::bytes`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ArenaTooSmall {
    pub needed: usize,
    pub found: usize,
}

impl Footprint {
    pub fn new(cfg: &ModelConfig, plan: &Plan) -> Footprint {
        let lens = plan.output_lens(cfg);
        Footprint {
            derived: Model::derived_len(cfg),
            arena_f32: plan.f32_len,
            arena_u32: plan.u32_len,
            outputs: [0, 1].map(|t| [lens[t].0, lens[t].1, lens[t].1]),
        }
    }

    fn output_elems(&self) -> usize {
        self.outputs.iter().flatten().sum()
    }

    /// Bytes of an arena [`Footprint::split`] accepts, whatever its start address.
    pub fn bytes(&self) -> usize {
        4 * (self.derived + self.arena_f32 + self.arena_u32 + self.output_elems()) + 3 * PART_ALIGN
    }

    /// Carves `buf` into the parts (zeroed). Allocation-free.
    pub fn split<'a>(&self, buf: &'a mut [u8]) -> Result<ArenaParts<'a>, ArenaTooSmall> {
        let too_small = ArenaTooSmall {
            needed: self.bytes(),
            found: buf.len(),
        };
        let skip = buf.as_ptr().align_offset(PART_ALIGN);
        let f32s = self.derived + self.arena_f32 + self.output_elems();
        // f32 parts, then (64-aligned) the u32 arena.
        let f32_bytes = 4 * f32s;
        // `skip` aligns the start; offsets from there that are multiples of the alignment stay aligned.
        let u32_at = skip + f32_bytes.next_multiple_of(PART_ALIGN);
        let end = u32_at + 4 * self.arena_u32;
        if skip > buf.len() || end > buf.len() || self.bytes() > buf.len() {
            return Err(too_small);
        }
        let (head, rest) = buf.split_at_mut(u32_at);
        let floats: &mut [f32] = bytemuck::cast_slice_mut(&mut head[skip..skip + f32_bytes]);
        let ints: &mut [u32] = bytemuck::cast_slice_mut(&mut rest[..4 * self.arena_u32]);
        floats.fill(0.0);
        ints.fill(0);
        let (derived, floats) = floats.split_at_mut(self.derived);
        let (arena_f32, floats) = floats.split_at_mut(self.arena_f32);
        let [[a, b, c], [d, e, f]] = self.outputs;
        let (t0, floats) = floats.split_at_mut(a);
        let (s0, floats) = floats.split_at_mut(b);
        let (p0, floats) = floats.split_at_mut(c);
        let (t1, floats) = floats.split_at_mut(d);
        let (s1, floats) = floats.split_at_mut(e);
        let p1 = &mut floats[..f];
        Ok(ArenaParts {
            derived,
            arena_f32,
            arena_u32: ints,
            outputs: [[t0, s0, p0], [t1, s1, p1]],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::Capacity;
    use std::vec;

    #[test]
    fn an_arena_of_the_stated_size_splits_at_any_address_and_a_smaller_one_is_refused() {
        let cfg = ModelConfig::paper();
        let plan = Plan::new(&cfg, &Capacity::for_scene(&cfg, [4, 4], 200, 2, 60));
        let fp = Footprint::new(&cfg, &plan);
        let mut buf = vec![0u8; fp.bytes() + 64];
        for shift in [0usize, 1, 3, 17, 63] {
            let parts = fp.split(&mut buf[shift..shift + fp.bytes()]).unwrap();
            assert_eq!(parts.arena_f32.len(), plan.f32_len);
            assert_eq!(parts.arena_u32.len(), plan.u32_len);
            assert_eq!(parts.outputs[1][2].len(), fp.outputs[1][2]);
        }
        let short = fp.bytes() - 1;
        assert_eq!(
            fp.split(&mut buf[..short]).err(),
            Some(ArenaTooSmall {
                needed: fp.bytes(),
                found: short
            })
        );
    }
}
