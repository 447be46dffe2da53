//! What the forward pass reads (a scene graph, borrowed) and writes (the predictions, into caller buffers).

use crate::schema::MAX_RELATIONS;

/// The nodes of one agent type.
#[derive(Clone, Copy, Debug, Default)]
pub struct AgentInput<'g> {
    /// `[x, y, vx, vy]` per node, scene frame, `4 * nodes` floats.
    pub x: &'g [f32],
    /// Steps before now per node (`0..history_steps`).
    pub tau: &'g [u32],
    /// Node index of each agent's tau = 0 node.
    pub cur: &'g [u32],
    /// Bit-packed map patches `[node][channel][row][px / 8]` (map-AE variant; empty otherwise).
    pub patches: &'g [u8],
    /// Map latents computed before, `[node][latent]` (map-AE variant, optional): when given they are used
    /// instead of encoding `patches`, which may then be empty. A latent depends on its patch alone and is the
    /// same bits however it was batched ([`crate::model::encode_patches`]), so a caller may cache them.
    pub z_map: &'g [f32],
}

/// The edges of one relation (any order; the engine sorts them).
#[derive(Clone, Copy, Debug, Default)]
pub struct EdgeInput<'g> {
    pub src: &'g [u32],
    pub dst: &'g [u32],
    /// Raw edge features, `edge_dim` per edge.
    pub attr: &'g [f32],
}

/// One scene's heterogeneous graph.
#[derive(Clone, Copy, Debug)]
pub struct GraphInput<'g> {
    pub rb: AgentInput<'g>,
    pub nrb: AgentInput<'g>,
    /// `[x, y, dx, dy]` per map segment.
    pub m: &'g [f32],
    /// One entry per relation of the configuration, in canonical order; the rest unused.
    pub edges: [EdgeInput<'g>; MAX_RELATIONS],
    /// `[rb agent][k]`: 1 if the agent has anchor k (anchor variant; empty otherwise).
    pub anchor_mask: &'g [u8],
}

impl Default for GraphInput<'_> {
    fn default() -> Self {
        GraphInput {
            rb: AgentInput::default(),
            nrb: AgentInput::default(),
            m: &[],
            edges: [EdgeInput::default(); MAX_RELATIONS],
            anchor_mask: &[],
        }
    }
}

impl<'g> GraphInput<'g> {
    pub fn agents(&self, t: usize) -> &AgentInput<'g> {
        if t == 0 {
            &self.rb
        } else {
            &self.nrb
        }
    }
}

/// Where predictions go: per agent type (0 = rb, 1 = nrb), sized for the capacity.
pub struct OutputBuffers<'o> {
    /// `[agent][mode][step][x, y]`, scene frame.
    pub traj: [&'o mut [f32]; 2],
    /// `[agent][mode]` raw scores.
    pub score: [&'o mut [f32]; 2],
    /// `[agent][mode]` softmax of the scores.
    pub prob: [&'o mut [f32]; 2],
}

impl OutputBuffers<'_> {
    /// Whether every buffer holds at least its length in `lens` ([`Plan::output_lens`]: trajectory and score
    /// floats per agent type; the probabilities take the scores' length). Every backend checks this first.
    ///
    /// [`Plan::output_lens`]: crate::model::Plan::output_lens
    pub fn fits(&self, lens: [(usize, usize); 2]) -> bool {
        (0..2).all(|t| {
            self.traj[t].len() >= lens[t].0
                && self.score[t].len() >= lens[t].1
                && self.prob[t].len() >= lens[t].1
        })
    }
}

/// How many agents of each type the last forward pass predicted.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct OutputCounts {
    pub agents: [usize; 2],
}

#[cfg(test)]
mod tests {
    use super::OutputBuffers;

    #[test]
    fn output_buffers_fit_only_when_every_buffer_is_long_enough() {
        let lens = [(24, 2), (12, 1)];
        let mut bufs = [[0.0f32; 24]; 6];
        let [t0, t1, s0, s1, p0, p1] = &mut bufs;
        let out = OutputBuffers {
            traj: [&mut t0[..], &mut t1[..12]],
            score: [&mut s0[..2], &mut s1[..1]],
            prob: [&mut p0[..2], &mut p1[..1]],
        };
        assert!(out.fits(lens));
        assert!(!out.fits([(25, 2), (12, 1)]));
        assert!(!out.fits([(24, 2), (12, 2)]));
        assert!(out.fits([(0, 0), (0, 0)]));
        let out = OutputBuffers {
            traj: [&mut t0[..], &mut t1[..12]],
            score: [&mut s0[..2], &mut s1[..1]],
            prob: [&mut p0[..1], &mut p1[..1]],
        };
        assert!(!out.fits(lens), "a short probability buffer");
    }
}
