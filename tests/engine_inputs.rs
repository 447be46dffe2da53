//! The engine on edge-case and malformed inputs: typed errors before any work, never a panic.

use std::path::PathBuf;

use trajgraph::config::ConfigFile;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::weights::Weights;
use trajgraph_core::model::{Capacity, ForwardError};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn load(name: &str, graph: usize) -> (ConfigFile, Graph, Weights) {
    let cfg =
        ConfigFile::load(&root().join(format!("tools/reference/configs/{name}.json"))).unwrap();
    let g = Graph::read(
        &root().join(format!("weights/golden/{name}.graph{graph}.safetensors")),
        &cfg.config,
    )
    .unwrap();
    let w = Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap();
    (cfg, g, w)
}

/// Regression (hostile files): a weight file with finite but huge weights (3e38; the format only refuses NaN and
/// infinity) made `forward` return 720 of 936 outputs non-finite with success, and `predict --json` write bare
/// NaN. A non-finite output is now a typed error.
#[test]
fn huge_finite_weights_give_a_non_finite_output_error_not_a_forecast() {
    use trajgraph_core::format::{crc64::crc64, CONFIG_RECORD_LEN, ENTRY_LEN, PREAMBLE_LEN};
    let (cfg, g, _) = load("golden_hg", 1);
    let mut b = std::fs::read(root().join("weights/golden/golden_hg.tgw")).unwrap();
    let u64_at = |b: &[u8], o: usize| u64::from_le_bytes(b[o..o + 8].try_into().unwrap());
    // Elements 0 and 1 of tensor 3 (an embedding bias) set to +-3e38, the file resealed.
    let entry = PREAMBLE_LEN + CONFIG_RECORD_LEN + 3 * ENTRY_LEN;
    let start = (u64_at(&b, 24) + u64_at(&b, entry + 24)) as usize;
    b[start..start + 4].copy_from_slice(&3e38f32.to_le_bytes());
    b[start + 4..start + 8].copy_from_slice(&(-3e38f32).to_le_bytes());
    let n = b.len();
    let crc = crc64(&b[..n - 8]);
    b[n - 8..].copy_from_slice(&crc.to_le_bytes());
    let w = Weights::from_bytes(&b).expect("finite weights pass the format's checks");
    let mut engine = Engine::new(w, capacity_for(&g, &cfg.config)).unwrap();
    match engine.forward(&graph_input(&g, &cfg.config)) {
        Err(e @ ForwardError::NonFiniteOutput { agent, .. }) => {
            assert!(agent < g.rb.num_agents().max(g.nrb.num_agents()), "{e}");
            assert!(e.to_string().contains("are not finite"), "{e}");
        }
        Err(other) => panic!("wrong error: {other}"),
        Ok(_) => panic!("non-finite outputs returned as a prediction"),
    }
}

/// Regression: with no rb agent (capacity 0) the decoder sliced the empty anchor buffer at mode k's offset.
#[test]
fn scenes_without_agents_of_a_type_or_without_anything() {
    for name in ["golden_full", "golden_hg", "golden_mixed"] {
        let (cfg, g, w) = load(name, 1);
        let mut only_nrb = g.clone();
        only_nrb.rb = Default::default();
        for e in only_nrb.edges.iter_mut() {
            e.src.clear();
            e.dst.clear();
            e.attr.clear();
        }
        if let Some(a) = only_nrb.anchors.as_mut() {
            a.mask.clear();
            a.ptr = vec![0];
            a.xy.clear();
        }
        let mut engine = Engine::new(w, capacity_for(&only_nrb, &cfg.config)).unwrap();
        let p = engine
            .forward(&graph_input(&only_nrb, &cfg.config))
            .unwrap();
        assert_eq!((p.rb.agents, p.nrb.agents), (0, g.nrb.num_agents()));
        assert!(p.nrb.traj.iter().all(|v| v.is_finite()));
        let empty = Graph {
            edges: only_nrb.edges.clone(),
            anchors: only_nrb.anchors.clone(),
            ..Graph::default()
        };
        let p = engine.forward(&graph_input(&empty, &cfg.config)).unwrap();
        assert_eq!((p.rb.agents, p.nrb.agents), (0, 0));
    }
}

#[test]
fn graphs_over_capacity_are_refused_before_any_work() {
    let (cfg, g, w) = load("golden_full", 1);
    let mut cap = capacity_for(&g, &cfg.config);
    cap.agents[1] -= 1;
    let mut engine = Engine::new(w, cap).unwrap();
    match engine.forward(&graph_input(&g, &cfg.config)) {
        Err(ForwardError::Capacity {
            what: "nrb.cur", ..
        }) => {}
        other => panic!("{other:?}"),
    }
    let (cfg, g, w) = load("golden_full", 1);
    let mut cap = capacity_for(&g, &cfg.config);
    cap.edges[8] -= 1;
    let mut engine = Engine::new(w, cap).unwrap();
    match engine.forward(&graph_input(&g, &cfg.config)) {
        Err(ForwardError::Capacity {
            what: "edges",
            relation: Some(8),
            ..
        }) => {}
        other => panic!("{other:?}"),
    }
}

#[test]
fn malformed_views_give_typed_errors() {
    let (cfg, g, w) = load("golden_mixed", 1);
    let cap = Capacity::uniform([64, 64], 1000, 10_000);
    let mut engine = Engine::new(w, cap).unwrap();
    let good = graph_input(&g, &cfg.config);
    engine.forward(&good).unwrap();

    let bad_src: Vec<u32> = g.edges[0].src.iter().map(|_| 10_000).collect();
    let mut v = good;
    v.edges[0].src = &bad_src;
    assert!(matches!(
        engine.forward(&v),
        Err(ForwardError::Index {
            what: "edge src",
            relation: Some(0),
            ..
        })
    ));

    let short_attr = &g.edges[2].attr[..g.edges[2].attr.len().saturating_sub(1)];
    let mut v = good;
    v.edges[2].attr = short_attr;
    if !g.edges[2].is_empty() {
        assert!(matches!(
            engine.forward(&v),
            Err(ForwardError::Shape {
                what: "edge attr",
                ..
            })
        ));
    }

    let mut x = g.rb.x.as_flattened().to_vec();
    x[5] = f32::NAN;
    let mut v = good;
    v.rb.x = &x;
    assert!(matches!(
        engine.forward(&v),
        Err(ForwardError::NotFinite {
            what: "rb.x",
            index: 5,
            ..
        })
    ));

    let tau: Vec<u32> = g.rb.tau.iter().map(|_| 99).collect();
    let mut v = good;
    v.rb.tau = &tau;
    assert!(matches!(
        engine.forward(&v),
        Err(ForwardError::Index { what: "rb.tau", .. })
    ));

    let mut v = good;
    v.rb.patches = &g.rb.patches.as_ref().unwrap()[1..];
    assert!(matches!(
        engine.forward(&v),
        Err(ForwardError::Shape {
            what: "rb.patch",
            ..
        })
    ));

    let mut v = good;
    v.anchor_mask = &[];
    assert!(matches!(
        engine.forward(&v),
        Err(ForwardError::Shape {
            what: "rb.anchor_mask",
            ..
        })
    ));

    // After refusals the engine still predicts the good graph exactly as before.
    let first: Vec<f32> = engine.forward(&good).unwrap().rb.traj.to_vec();
    assert_eq!(engine.forward(&good).unwrap().rb.traj, &first[..]);
}

/// The CPU pass keeps per-destination eGCN means and rebuilds GATv2 rows (`Plan::new`); the wgpu executor reads
/// per-edge rows (`Plan::for_device`). Each refuses the other's arena layout with a typed error instead of
/// reading rows that are not there; with its own layout the CPU pass gives the engine's bits.
#[test]
fn each_executor_refuses_the_other_executors_arena_layout() {
    use trajgraph_core::kernels::gemm::Portable;
    use trajgraph_core::model::{device, forward, Model, NoProbe, OutputBuffers, Plan};
    let (cfg, g, w) = load("golden_full", 0);
    let c = &cfg.config;
    let input = graph_input(&g, c);
    let cap = capacity_for(&g, c);
    let (flat, ranges) = w.flat();
    let binding = Model::bind(c, flat, &ranges, |i| w.name(i)).unwrap();
    let mut derived = vec![0.0f32; Model::derived_len(c)];
    Model::fill_derived(c, &binding, flat, &ranges, &mut derived, &mut Portable).unwrap();
    let model = Model::from_parts(c, &binding, flat, &ranges, &derived);
    let run = |plan: &Plan| {
        let lens = plan.output_lens(c);
        let mut bufs: Vec<Vec<f32>> = (0..2)
            .flat_map(|t| [lens[t].0, lens[t].1, lens[t].1])
            .map(|n| vec![0.0; n])
            .collect();
        let (mut arena, mut iarena) = (vec![0.0f32; plan.f32_len], vec![0u32; plan.u32_len]);
        let [t0, s0, p0, t1, s1, p1] = &mut bufs[..] else {
            unreachable!()
        };
        let mut out = OutputBuffers {
            traj: [t0, t1],
            score: [s0, s1],
            prob: [p0, p1],
        };
        // As the engine runs it: subnormals flushed.
        let _fp = trajgraph::cpu::fpmode::FlushSubnormals::new();
        let r = forward(
            &model,
            plan,
            &input,
            &mut arena,
            &mut iarena,
            &mut Portable,
            &mut out,
            &mut NoProbe,
        );
        r.map(|_| bufs[0].clone())
    };
    let (cpu, dev) = (Plan::new(c, &cap), Plan::for_device(c, &cap));
    assert!(matches!(run(&dev), Err(ForwardError::Arena)));
    let mut iarena = vec![0u32; cpu.u32_len.max(dev.u32_len)];
    assert!(matches!(
        device::prepare(&model, &cpu, &input, &mut iarena),
        Err(ForwardError::Arena)
    ));
    assert!(device::prepare(&model, &dev, &input, &mut iarena).is_ok());
    let (_, _, w2) = load("golden_full", 0);
    let mut engine = Engine::with_kernels(w2, cap, trajgraph::cpu::GemmKind::Portable).unwrap();
    let want = engine.forward(&input).unwrap().rb.traj.to_vec();
    let got = run(&cpu).unwrap();
    assert_eq!(
        got[..want.len()]
            .iter()
            .map(|v| v.to_bits())
            .collect::<Vec<_>>(),
        want.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    );
}
