//! The engine's output file (`trajgraph forward`): a prediction, optionally with every intermediate, in the
//! PyTorch reference's layout (docs/graph-format.md). File tooling, so it lives with the command line rather than
//! in the runtime a vehicle links; [`Intermediates`] allocates per tensor.

use trajgraph::engine::Prediction;
use trajgraph_core::config::ModelConfig;
use trajgraph_core::model::Probe;

/// `format` metadata of output files (docs/graph-format.md).
pub const OUTPUT_FORMAT: &str = "trajgraph.output";

/// Records every intermediate a forward pass offers, for `forward --intermediates`.
#[derive(Default)]
pub struct Intermediates {
    pub tensors: Vec<(String, usize, usize, Vec<f32>)>,
}

impl Probe for Intermediates {
    fn wants_tensors(&self) -> bool {
        true
    }
    fn tensor(&mut self, name: &str, rows: usize, cols: usize, data: &[f32]) {
        self.tensors
            .push((name.to_string(), rows, cols, data.to_vec()));
    }
}

/// The output file of a prediction, in the reference's layout (optionally with intermediates as `stage.*`).
pub fn output_file(
    p: &Prediction<'_>,
    cfg: &ModelConfig,
    name: &str,
    inter: Option<&Intermediates>,
) -> trajgraph::tensorfile::TensorFileWriter {
    let (k, f) = (cfg.num_modes as usize, cfg.future_steps as usize);
    let mut w = trajgraph::tensorfile::TensorFileWriter::new();
    w.metadata("format", OUTPUT_FORMAT)
        .metadata("version", "1")
        .metadata("config", name);
    for (t, a) in [("rb", &p.rb), ("nrb", &p.nrb)] {
        w.f32(&format!("traj_{t}"), &[a.agents, k, f, 2], a.traj);
        w.f32(&format!("score_{t}"), &[a.agents, k], a.score);
        w.f32(&format!("prob_{t}"), &[a.agents, k], a.prob);
    }
    if let Some(inter) = inter {
        for (n, rows, cols, data) in &inter.tensors {
            if n == "z_anchor.rb" {
                w.f32(&format!("stage.{n}"), &[rows / k.max(1), k, *cols], data);
            } else {
                w.f32(&format!("stage.{n}"), &[*rows, *cols], data);
            }
        }
    }
    w
}
