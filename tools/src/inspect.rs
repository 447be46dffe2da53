//! Human-readable summaries of configurations and graphs.

use std::fmt::Write;

use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;
use trajgraph_core::config::Social;
use trajgraph_core::schema::{NodeType, Op, Stage};

pub fn config_summary(cfg: &ConfigFile) -> String {
    let c = &cfg.config;
    let mut s = String::new();
    let social = match c.social {
        Social::Ssg => "SSG",
        Social::Full => "fully connected (HG)",
    };
    let _ = writeln!(s, "config {}: hidden {}, {} modes, {} history / {} future steps of {} s", cfg.name, c.hidden,
        c.num_modes, c.history_steps, c.future_steps, c.step_s);
    let _ = writeln!(s, "variant: social {social}, anchors {}, map autoencoder {}", c.anchors, c.map_ae);
    let _ = writeln!(s, "GATv2: {} heads x {} channels; relations: {}", c.gat_heads, c.gat_channels(), c.num_relations());
    for stage in Stage::ALL {
        let _ = writeln!(s, "  {:<7} {} layer(s), {} relations", stage.name(), c.stage_layers(stage),
            c.stage_relations(stage).len());
    }
    if c.map_ae {
        let macs: u64 = c.map_encoder.layers().iter().map(|l| l.macs()).sum();
        let _ = writeln!(s, "map encoder: {} layers, {}x{}x{} -> {} latent, {:.3} G multiply-adds per patch",
            c.map_encoder.n_layers, c.map_encoder.channels, c.map_encoder.patch_px, c.map_encoder.patch_px,
            c.latent_dim(), macs as f64 * 1e-9);
    }
    s
}

pub fn graph_summary(cfg: &ConfigFile, g: &Graph) -> String {
    let c = &cfg.config;
    let mut s = String::new();
    let _ = writeln!(s, "rb: {} agents, {} nodes; nrb: {} agents, {} nodes; m: {} segments", g.rb.num_agents(),
        g.rb.num_nodes(), g.nrb.num_agents(), g.nrb.num_nodes(), g.m.len());
    for (r, e) in c.relations().zip(&g.edges) {
        let op = match r.op() {
            Op::Egcn => "eGCN",
            Op::Gatv2 => "GATv2",
        };
        let _ = writeln!(s, "  {:<24} {:>5} {:>7} edges", r.key().to_string(), op, e.len());
    }
    if let Some(a) = &g.anchors {
        let with = (0..g.rb.num_agents()).filter(|&i| a.mask[i * c.num_modes as usize..][..c.num_modes as usize].iter().any(|&m| m == 1)).count();
        let _ = writeln!(s, "anchors: {with} of {} rb agents, {} polyline points", g.rb.num_agents(), a.xy.len());
    }
    for t in NodeType::AGENTS {
        if g.agents(t).gt.is_some() {
            let _ = writeln!(s, "{}: ground truth attached", t.name());
        }
    }
    if let Some(o) = g.origin {
        let _ = writeln!(s, "scene origin: ({:.3}, {:.3})", o[0], o[1]);
    }
    s
}
