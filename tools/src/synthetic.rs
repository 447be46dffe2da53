//! Synthetic scene graphs for benchmarks and tests, without a map or tracks: lanes of chained segments with
//! branching successors and neighbour lanes, agents mostly driving along them, and every relation built by the
//! configuration's rules (radii, neighbour counts, SSG-like pairs within 50 m, full social connection for HG,
//! anchor paths along successor chains, random blocky map patches). Deterministic for a seed.
//!
//! These are not the graph builder's output (that needs a Lanelet2 map); they have the same sizes and edge
//! densities, which is what latency and allocation tests need.

use crate::rng::Rng;
use trajgraph_core::config::ModelConfig;
use trajgraph_core::schema::{NodeType, RelKind};

use trajgraph::graph::file::{Anchors, EdgeList, Graph};

/// Size of a synthetic scene.
#[derive(Clone, Copy, Debug)]
pub struct SceneSpec {
    pub agents: usize,
    pub segments: usize,
    pub seed: u64,
}

/// The benchmark scenes of the CPU-inference issue: small, typical and capacity.
pub const SCENES: [(&str, usize, usize); 3] = [
    ("small", 8, 300),
    ("typical", 32, 1500),
    ("capacity", 128, 6000),
];

fn geom(p_src: [f32; 2], p_dst: [f32; 2]) -> [f32; 3] {
    let (dx, dy) = (p_src[0] - p_dst[0], p_src[1] - p_dst[1]);
    [(dx * dx + dy * dy).sqrt(), dx, dy]
}

fn push_geom(e: &mut EdgeList, s: usize, d: usize, ps: [f32; 2], pd: [f32; 2]) {
    e.src.push(s as u32);
    e.dst.push(d as u32);
    e.attr.extend_from_slice(&geom(ps, pd));
}

/// A synthetic graph for `cfg`.
pub fn synthetic_graph(cfg: &ModelConfig, spec: SceneSpec) -> Graph {
    let mut rng = Rng::new(spec.seed);
    let half = 0.5 * cfg.graph.crop_m * 0.8;
    let seg = cfg.graph.segment_max_m;
    let th = cfg.history_steps as usize;
    let dt = f64::from(cfg.step_s);

    // Lanes.
    let n = spec.segments;
    let mut mid = vec![[0f32; 2]; n];
    let mut dir = vec![[0f32; 2]; n];
    let mut lanes: Vec<std::ops::Range<usize>> = Vec::new();
    let mut s = 0;
    while s < n {
        let len = (20 + rng.below(31)).min(n - s);
        let (mut x, mut y) = (rng.range(-half, half), rng.range(-half, half));
        let mut hd = rng.range(-std::f64::consts::PI, std::f64::consts::PI);
        let curv = rng.range(-0.02, 0.02);
        for i in s..s + len {
            let (c, sn) = (hd.cos(), hd.sin());
            mid[i] = [(x + 0.5 * seg * c) as f32, (y + 0.5 * seg * sn) as f32];
            dir[i] = [c as f32, sn as f32];
            x += seg * c;
            y += seg * sn;
            hd += curv * seg;
        }
        lanes.push(s..s + len);
        s += len;
    }
    let mut succ: Vec<Vec<u32>> = vec![Vec::new(); n];
    for l in &lanes {
        for i in l.start..l.end.saturating_sub(1) {
            succ[i].push(i as u32 + 1);
        }
    }
    if lanes.len() > 1 {
        for li in 0..lanes.len() {
            for _ in 0..rng.below(3) {
                let lj = rng.below(lanes.len());
                if lj != li {
                    let (end, start) = (lanes[li].end - 1, lanes[lj].start as u32);
                    if !succ[end].contains(&start) {
                        succ[end].push(start);
                    }
                }
            }
        }
    }

    let mut g = Graph {
        m: (0..n)
            .map(|i| [mid[i][0], mid[i][1], dir[i][0], dir[i][1]])
            .collect(),
        ..Graph::default()
    };
    g.edges = cfg
        .relations()
        .map(|r| EdgeList {
            dim: r.edge_dim(),
            ..EdgeList::default()
        })
        .collect();

    // Agents and their history.
    let mut agent_seg: [Vec<Option<usize>>; 2] = [Vec::new(), Vec::new()];
    let mut heading: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for a in 0..spec.agents {
        let t = if rng.unit() < 0.7 { 0 } else { 1 };
        let on_lane = n > 0 && rng.unit() < 0.8;
        let (p0, hd, segi) = if on_lane {
            let si = rng.below(n);
            (
                [
                    f64::from(mid[si][0]) + rng.range(-0.5, 0.5),
                    f64::from(mid[si][1]) + rng.range(-0.5, 0.5),
                ],
                f64::from(dir[si][1]).atan2(f64::from(dir[si][0])),
                Some(si),
            )
        } else {
            (
                [rng.range(-half, half), rng.range(-half, half)],
                rng.range(-3.1, 3.1),
                None,
            )
        };
        let speed = if t == 0 {
            rng.range(0.0, 15.0)
        } else {
            rng.range(0.0, 2.5)
        };
        let steps = if rng.unit() < 0.8 {
            th
        } else {
            1 + rng.below(th)
        };
        let nodes = if t == 0 { &mut g.rb } else { &mut g.nrb };
        let ai = nodes.cur.len() as u32;
        let (vx, vy) = (speed * hd.cos(), speed * hd.sin());
        for k in (0..steps).rev() {
            let tau = k as f64;
            nodes.x.push([
                (p0[0] - vx * dt * tau) as f32,
                (p0[1] - vy * dt * tau) as f32,
                vx as f32,
                vy as f32,
            ]);
            nodes.tau.push(k as u32);
            nodes.agent.push(ai);
        }
        nodes.cur.push(nodes.x.len() as u32 - 1);
        nodes.track_id.push(a as i64);
        agent_seg[t].push(segi);
        heading[t].push(hd);
    }

    let pos = |g: &Graph, t: NodeType, i: usize| -> [f32; 2] {
        match t {
            NodeType::M => [g.m[i][0], g.m[i][1]],
            _ => {
                let x = g.agents(t).x[i];
                [x[0], x[1]]
            }
        }
    };
    let node_heading = |g: &Graph, t: usize, i: usize| -> f64 {
        heading[t][g.agents(NodeType::AGENTS[t]).agent[i] as usize]
    };

    for ri in 0..cfg.num_relations() {
        let r = cfg.relation(ri);
        let mut e = std::mem::take(&mut g.edges[ri]);
        let (ts, td) = (r.src, r.dst);
        match r.kind {
            RelKind::Suc | RelKind::Pre => {
                let a = g.agents(ts).clone();
                for i in 0..a.num_nodes().saturating_sub(1) {
                    if a.agent[i] == a.agent[i + 1] {
                        let (s, d) = if r.kind == RelKind::Suc {
                            (i, i + 1)
                        } else {
                            (i + 1, i)
                        };
                        push_geom(&mut e, s, d, pos(&g, ts, s), pos(&g, td, d));
                    }
                }
            }
            RelKind::Social { ssg } => {
                let (na, nb) = (g.agents(ts).clone(), g.agents(td).clone());
                for i in 0..na.num_nodes() {
                    for j in 0..nb.num_nodes() {
                        if na.tau[i] != nb.tau[j] || (ts == td && na.agent[i] == nb.agent[j]) {
                            continue;
                        }
                        let (pi, pj) = (pos(&g, ts, i), pos(&g, td, j));
                        if !ssg {
                            push_geom(&mut e, i, j, pi, pj);
                            continue;
                        }
                        let dist = geom(pi, pj)[0];
                        // SSG-like: related pairs are near each other; one relation per pair, both directions
                        // (the reverse edge lands in the mirrored relation, so here both orders appear).
                        if dist < 50.0 && rng.unit() < 0.5 {
                            let kind = rng.below(3);
                            let mut f = [0f32; 5];
                            f[kind] = 1.0;
                            f[3] = if i < j { dist } else { -dist };
                            f[4] = if i < j { 0.0 } else { 1.0 };
                            e.src.push(i as u32);
                            e.dst.push(j as u32);
                            e.attr.extend_from_slice(&f);
                        }
                    }
                }
            }
            RelKind::MapSuc(k) | RelKind::MapPre(k) => {
                for s0 in 0..n {
                    let mut frontier = vec![s0 as u32];
                    for _ in 0..k {
                        let mut next: Vec<u32> = frontier
                            .iter()
                            .flat_map(|&f| succ[f as usize].iter().copied())
                            .collect();
                        next.sort_unstable();
                        next.dedup();
                        frontier = next;
                    }
                    for &d in &frontier {
                        let (s, d) = if matches!(r.kind, RelKind::MapSuc(_)) {
                            (s0, d as usize)
                        } else {
                            (d as usize, s0)
                        };
                        push_geom(&mut e, s, d, pos(&g, ts, s), pos(&g, td, d));
                    }
                }
            }
            RelKind::Left | RelKind::Right => {
                for (li, l) in lanes.iter().enumerate() {
                    if lanes.len() < 2 || (li + usize::from(r.kind == RelKind::Right)) % 3 != 0 {
                        continue;
                    }
                    let other = &lanes[(li + 1) % lanes.len()];
                    for s in l.clone() {
                        let near = other.clone().min_by(|&x, &y| {
                            geom(mid[s], mid[x])[0].total_cmp(&geom(mid[s], mid[y])[0])
                        });
                        if let Some(d) = near {
                            push_geom(&mut e, s, d, mid[s], mid[d]);
                        }
                    }
                }
            }
            RelKind::DrivesOn | RelKind::TrafficInfo => {
                let agent_t = if r.kind == RelKind::DrivesOn { ts } else { td };
                let ti = agent_t.index();
                let nodes = g.agents(agent_t).num_nodes();
                let (radius, max) = if r.kind == RelKind::DrivesOn {
                    (
                        cfg.graph.drives_on.radius_m as f32,
                        cfg.graph.drives_on.max_edges as usize,
                    )
                } else {
                    (
                        cfg.graph.traffic_info.radius_m as f32,
                        cfg.graph.traffic_info.max_edges as usize,
                    )
                };
                let cos_lim = cfg.graph.drives_on.max_heading_diff_deg.to_radians().cos() as f32;
                let mut near: Vec<(f32, usize)> = Vec::new();
                for i in 0..nodes {
                    let p = pos(&g, agent_t, i);
                    let hd = node_heading(&g, ti, i);
                    near.clear();
                    for (s, m) in mid.iter().enumerate() {
                        let d = geom(p, *m)[0];
                        let heading_ok = r.kind != RelKind::DrivesOn
                            || agent_t != NodeType::Rb
                            || (hd.cos() as f32 * dir[s][0] + hd.sin() as f32 * dir[s][1])
                                >= cos_lim;
                        if d <= radius && heading_ok {
                            near.push((d, s));
                        }
                    }
                    near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    for &(_, s) in near.iter().take(max) {
                        if r.kind == RelKind::DrivesOn {
                            push_geom(&mut e, i, s, p, mid[s]);
                        } else {
                            push_geom(&mut e, s, i, mid[s], p);
                        }
                    }
                }
            }
            RelKind::Merge => {
                let a = g.agents(ts).clone();
                for i in 0..a.num_nodes() {
                    let c = a.cur[a.agent[i] as usize] as usize;
                    push_geom(&mut e, i, c, pos(&g, ts, i), pos(&g, td, c));
                }
            }
            RelKind::Anchor(_) => {
                let rb = g.rb.clone();
                for (a, segi) in agent_seg[0].iter().enumerate() {
                    let Some(mut s) = *segi else { continue };
                    let c = rb.cur[a] as usize;
                    for _ in 0..50 {
                        push_geom(&mut e, s, c, mid[s], pos(&g, NodeType::Rb, c));
                        if succ[s].is_empty() {
                            break;
                        }
                        s = succ[s][rng.below(succ[s].len())] as usize;
                    }
                }
            }
        }
        g.edges[ri] = e;
    }

    if cfg.anchors {
        let k = cfg.num_modes as usize;
        let mut an = Anchors::default();
        an.ptr.push(0);
        for seg in &agent_seg[0] {
            for _ in 0..k {
                an.mask.push(u8::from(seg.is_some()));
                if let Some(s) = seg {
                    an.xy.push(mid[*s]);
                    an.xy.push([
                        mid[*s][0] + 100.0 * dir[*s][0],
                        mid[*s][1] + 100.0 * dir[*s][1],
                    ]);
                }
                an.ptr.push(an.xy.len() as u32);
            }
        }
        g.anchors = Some(an);
    }
    if cfg.map_ae {
        let me = &cfg.map_encoder;
        let (ch, px) = (me.channels as usize, me.patch_px as usize);
        let block = (px / 16).max(1);
        for t in NodeType::AGENTS {
            let nodes = g.agents(t).num_nodes();
            let mut bits = vec![0u8; nodes * ch * px * px / 8];
            for node in 0..nodes {
                for c in 0..ch {
                    let density = rng.unit();
                    for by in 0..px / block {
                        for bx in 0..px / block {
                            if rng.unit() < density {
                                for y in by * block..(by + 1) * block {
                                    for x in bx * block..(bx + 1) * block {
                                        let bit = ((node * ch + c) * px + y) * px + x;
                                        bits[bit / 8] |= 0x80 >> (bit % 8);
                                    }
                                }
                            }
                        }
                    }
                }
            }
            match t {
                NodeType::Rb => g.rb.patches = Some(bits),
                _ => g.nrb.patches = Some(bits),
            }
        }
    }
    g.origin = Some([0.0, 0.0]);
    g.metadata.insert(
        "generator".into(),
        format!(
            "trajgraph synthetic agents={} segments={} seed={}",
            spec.agents, spec.segments, spec.seed
        ),
    );
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn synthetic_graphs_are_valid_graph_files() {
        let mut cfg = ModelConfig::paper();
        cfg.map_encoder.patch_px = 16;
        cfg.map_encoder.n_layers = 1;
        cfg.map_encoder.layers[0] = trajgraph_core::config::ConvLayer {
            in_ch: 10,
            out_ch: 4,
            kernel: 16,
            stride: 1,
            padding: 0,
            in_px: 16,
            out_px: 1,
        };
        cfg.validate().unwrap();
        for (agents, segments) in [(0, 0), (1, 0), (0, 30), (9, 120)] {
            let g = synthetic_graph(
                &cfg,
                SceneSpec {
                    agents,
                    segments,
                    seed: 3,
                },
            );
            let back = Graph::from_bytes(&g.to_bytes(&cfg), &cfg).unwrap();
            assert_eq!(back, g);
        }
        let a = synthetic_graph(
            &cfg,
            SceneSpec {
                agents: 9,
                segments: 120,
                seed: 4,
            },
        );
        let b = synthetic_graph(
            &cfg,
            SceneSpec {
                agents: 9,
                segments: 120,
                seed: 4,
            },
        );
        assert_eq!(a, b);
    }
}

/// Deterministic weights of the right shapes for `cfg`, scaled like a trained network's (uniform in
/// `±1/sqrt(fan_in)`), so activations stay normal: for benchmarks of paper-sized models, which time the
/// arithmetic and ignore the values.
pub fn synthetic_weights(cfg: &trajgraph::config::ConfigFile) -> trajgraph::weights::Weights {
    use trajgraph::weights::{encode_weight_file, EngineTensor, Weights};
    let mut tensors = Vec::new();
    let mut state = 0x1234_5678_9abc_def0u64;
    trajgraph_core::manifest::visit::<()>(&cfg.config, &mut |s| {
        let n = s.shape.numel().expect("manifest shapes are finite") as usize;
        let fan_in = s.shape.dims()[0].max(1) as f32;
        let values = (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5) * 2.0 / fan_in.sqrt()
            })
            .collect();
        tensors.push(EngineTensor {
            name: s.name.as_str().into(),
            shape: s.shape.dims().to_vec(),
            values,
        });
        Ok(())
    })
    .expect("the manifest visits every tensor");
    let bytes = encode_weight_file(cfg, &tensors, trajgraph_core::format::Dtype::F32)
        .expect("synthetic tensors have the manifest's shapes");
    Weights::from_bytes(&bytes).expect("a freshly encoded weight file is valid")
}
