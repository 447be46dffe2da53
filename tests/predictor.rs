//! The streaming [`Predictor`] on real INTERACTION traffic (read from the data folder, never committed): every frame's
//! network output equals, bit for bit, a from-scratch computation of that frame (a separate graph builder that
//! renders every patch, and a separate engine that encodes them all); no allocation in push + predict after the
//! first frames (counted per thread); typed errors and documented policies for bad frames and bad set-ups.

#[path = "support/counting.rs"]
mod counting;

#[path = "support/data.rs"]
mod data;

#[global_allocator]
static A: counting::Counting = counting::Counting;

use std::path::{Path, PathBuf};

use trajgraph::backend::{Backend, BackendError};
use trajgraph::config::ConfigFile;
use trajgraph::engine::{graph_input, Engine, EngineError, Prediction};
use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::{compile_osm_file, CompileOptions};
use trajgraph::predictor::{Predictor, PredictorError, PredictorOptions};
use trajgraph::scene::builder::{BuilderOptions, GraphBuilder};
use trajgraph::scene::history::HistoryOptions;
use trajgraph::scene::{AgentState, Frame, SceneError};
use trajgraph::weights::Weights;
use trajgraph_core::config::ModelConfig;
use trajgraph_core::schema::NodeType;
use trajgraph_tools::tracks::{frame, Tracks};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn interaction() -> PathBuf {
    data::data_dir().join("interaction")
}

/// An INTERACTION map compiled as `map compile` does (anchor table with the paper settings).
fn map(location: &str) -> CompiledMap {
    compile_osm_file(
        &interaction().join(format!("maps/{location}.osm")),
        Some((0.0, 0.0)),
        &CompileOptions {
            anchors: Some(ModelConfig::paper().graph.anchors),
            ..CompileOptions::default()
        },
    )
    .unwrap()
}

fn golden(name: &str) -> Weights {
    Weights::open(&root().join(format!("weights/golden/{name}.tgw"))).unwrap()
}

fn options() -> PredictorOptions {
    PredictorOptions {
        max_agents: [64, 64],
        max_tracks: 256,
        max_map_nodes: 4096,
        ..PredictorOptions::default()
    }
}

fn bits(p: &Prediction<'_>) -> Vec<u32> {
    [p.rb, p.nrb]
        .iter()
        .flat_map(|a| a.traj.iter().chain(a.prob).chain(a.score))
        .map(|v| v.to_bits())
        .collect()
}

/// The network's large products cut by rows, and its large GATv2 aggregations by destinations, between two threads
/// (`threads: 2`) give the one-thread bits, with the shipped INTERACTION model (hidden 128: the golden models'
/// products are below the split threshold), and the calling thread allocates nothing.
#[test]
fn row_split_products_are_bit_identical_to_one_thread() {
    let Some(_) =
        data::interaction("recorded_trackfiles/DR_USA_Roundabout_SR/pedestrian_tracks_000.csv")
    else {
        return;
    };
    let weights = || Weights::open(&root().join("weights/interaction.tgw")).unwrap();
    let anchors = weights().config().graph.anchors;
    let location = "DR_USA_Roundabout_SR";
    let m = compile_osm_file(
        &interaction().join(format!("maps/{location}.osm")),
        Some((0.0, 0.0)),
        &CompileOptions {
            anchors: Some(anchors),
            ..CompileOptions::default()
        },
    )
    .unwrap();
    let dir = interaction().join(format!("recorded_trackfiles/{location}"));
    let tracks = Tracks::read_list(&format!(
        "{},{}",
        dir.join("vehicle_tracks_000.csv").display(),
        dir.join("pedestrian_tracks_000.csv").display()
    ))
    .unwrap();
    let opts = options();
    let mut one = Predictor::new(m.clone(), weights(), opts).unwrap();
    let mut two = Predictor::new(m, weights(), PredictorOptions { threads: 2, ..opts }).unwrap();
    assert_eq!((one.threads(), two.threads()), (1, 2));
    // set_threads stops and restarts the helpers; a count other than 1 or 2 is refused and changes nothing.
    two.set_threads(1).unwrap();
    assert_eq!(two.threads(), 1);
    assert!(matches!(
        two.set_threads(3),
        Err(PredictorError::Options(_))
    ));
    assert_eq!(two.threads(), 1);
    two.set_threads(2).unwrap();
    assert_eq!(two.threads(), 2);
    let mut states: Vec<AgentState> = Vec::with_capacity(1024);
    let (mut compared, mut allocs) = (0, 0);
    for (i, &t) in tracks.timestamps().iter().take(300).enumerate() {
        tracks.states_at(t, &mut states);
        let f = frame(t, &states);
        one.push(&f).unwrap();
        let a = one.predict().map(|_| ());
        let before = counting::thread_allocations();
        two.push(&f).unwrap();
        let b = two.predict().map(|_| ());
        if i >= 30 {
            allocs += counting::thread_allocations() - before;
        }
        assert_eq!(a.is_ok(), b.is_ok(), "frame at {t} ms: {a:?} vs {b:?}");
        if a.is_ok() {
            assert_eq!(
                bits(&one.engine().prediction()),
                bits(&two.engine().prediction()),
                "frame at {t} ms: two threads differ from one"
            );
            compared += 1;
        }
    }
    let split = two.engine().split_stats().jobs;
    let gat = two.engine().split_stats().aggregations;
    println!(
        "{compared} frames compared; {split} products split, {gat} of them GATv2 aggregations"
    );
    assert!(compared >= 250, "only {compared} frames with agents");
    assert!(
        split > gat,
        "no matrix product was split: the test checks nothing"
    );
    assert!(
        gat > 0,
        "no GATv2 aggregation was split: the test checks nothing"
    );
    assert_eq!(one.engine().split_stats().jobs, 0);
    assert_eq!(
        allocs, 0,
        "the two-thread predictor allocated after warm-up"
    );
}

#[test]
fn streamed_forecasts_equal_from_scratch_bit_for_bit_and_do_not_allocate() {
    let Some(_) =
        data::interaction("recorded_trackfiles/DR_USA_Intersection_EP0/pedestrian_tracks_000.csv")
    else {
        return;
    };
    let dir = interaction().join("recorded_trackfiles/DR_USA_Intersection_EP0");
    let tracks = Tracks::read_list(&format!(
        "{},{}",
        dir.join("vehicle_tracks_000.csv").display(),
        dir.join("pedestrian_tracks_000.csv").display()
    ))
    .unwrap();
    let m = map("DR_USA_Intersection_EP0");
    let cfg = ConfigFile::load(&root().join("tools/reference/configs/golden_full.json")).unwrap();
    let opts = options();
    let mut p = Predictor::new(m.clone(), golden("golden_full"), opts).unwrap();
    // Two threads: the helper encodes half of each frame's new patches; the bits must not change.
    let mut p2 = Predictor::new(
        m.clone(),
        golden("golden_full"),
        PredictorOptions { threads: 2, ..opts },
    )
    .unwrap();
    // From scratch: its own builder (every patch rendered into the graph) and its own engine.
    let mut b = GraphBuilder::new(
        m,
        &cfg,
        BuilderOptions {
            agents: opts.max_agents,
            map_nodes: opts.max_map_nodes,
            history: HistoryOptions {
                max_tracks: opts.max_tracks,
                ..HistoryOptions::default()
            },
            ..BuilderOptions::default()
        },
    )
    .unwrap();
    let mut e = Engine::new(golden("golden_full"), b.capacity()).unwrap();
    let mut states: Vec<AgentState> = Vec::with_capacity(1024);
    let (mut frames, mut compared, mut nodes, mut hits, mut allocs) = (0, 0, 0, 0, 0);
    for &t in tracks.timestamps().iter().take(1200) {
        tracks.states_at(t, &mut states);
        let f = frame(t, &states);
        let before = counting::thread_allocations();
        p.push(&f).unwrap();
        let got = p.predict().map(|_| ());
        p2.push(&f).unwrap();
        let got2 = p2.predict().map(|_| ());
        assert_eq!(
            got.is_ok(),
            got2.is_ok(),
            "frame at {t} ms: 1 thread {got:?}, 2 threads {got2:?}"
        );
        if frames >= 30 {
            allocs += counting::thread_allocations() - before;
        }
        frames += 1;
        b.push(&f).unwrap();
        let want = b.build().map(|g| graph_input(g, &cfg.config));
        match (got, want) {
            (Ok(()), Ok(input)) => {
                let reference = bits(&e.forward(&input).unwrap());
                assert_eq!(
                    bits(&p.engine().prediction()),
                    reference,
                    "frame at {t} ms differs from the from-scratch computation"
                );
                assert_eq!(
                    bits(&p2.engine().prediction()),
                    reference,
                    "frame at {t} ms: two threads differ from the from-scratch computation"
                );
                compared += 1;
                nodes += p.cache_stats().nodes;
                hits += p.cache_stats().hits;
                check_forecasts(&p, &e);
                // The work counted: the helper's share of the encoding is included, and the frame's products
                // are the from-scratch pass's less the map encoder on the patches the cache served (all of
                // them when it served none).
                let (w, scratch) = (p.work(), e.last_macs().unwrap().forward);
                assert_eq!(p2.work(), w, "frame at {t} ms: work of two threads");
                assert!(w.forward_macs > 0 && w.forward_macs <= scratch);
                assert_eq!(
                    p.cache_stats().hits < p.cache_stats().nodes,
                    w.encode_macs > 0,
                    "frame at {t} ms: {:?}, {w:?}",
                    p.cache_stats()
                );
                if p.cache_stats().hits == 0 {
                    assert_eq!(w.encode_macs + w.forward_macs, scratch, "frame at {t} ms");
                } else {
                    assert!(w.encode_macs + w.forward_macs < scratch, "frame at {t} ms");
                }
            }
            (
                Err(PredictorError::Scene(SceneError::NoAgents { .. })),
                Err(SceneError::NoAgents { .. }),
            ) => {}
            (got, want) => panic!(
                "frame at {t} ms: predictor {got:?}, from scratch {:?}",
                want.err()
            ),
        }
    }
    println!(
        "{compared} of {frames} frames compared; latent cache: {hits} of {nodes} agent nodes ({:.0}%)",
        100.0 * hits as f64 / nodes.max(1) as f64
    );
    assert!(compared >= 1000, "only {compared} frames with agents");
    assert!(
        hits * 2 > nodes,
        "the cache should serve most nodes at 10 Hz: {hits} of {nodes}"
    );
    assert_eq!(
        allocs, 0,
        "{allocs} allocations in push + predict after warm-up"
    );
}

/// Forecasts are the engine's output in the map frame, modes by probability, anchors from the table.
fn check_forecasts(p: &Predictor, e: &Engine) {
    let f = p.forecasts();
    let g = p.builder().graph();
    let o = g.origin.unwrap();
    let pred = e.prediction();
    let (k, (steps, _)) = (f.num_modes(), f.steps());
    assert_eq!(f.len(), g.rb.num_agents() + g.nrb.num_agents());
    for (i, a) in f.iter().enumerate() {
        let (t, j) = if i < g.rb.num_agents() {
            (NodeType::Rb, i)
        } else {
            (NodeType::Nrb, i - g.rb.num_agents())
        };
        assert_eq!(a.kind(), t);
        assert_eq!(a.track_id(), g.agents(t).track_id[j]);
        assert!(!a.class().is_empty());
        let pr = if t == NodeType::Rb { pred.rb } else { pred.nrb };
        let mut last = f32::INFINITY;
        for (r, mode) in a.modes().enumerate() {
            assert!(
                mode.probability <= last,
                "rank {r} more probable than rank {}",
                r - 1
            );
            last = mode.probability;
            let m = mode.model_mode;
            assert_eq!(mode.probability, pr.prob[j * k + m]);
            let s = steps - 1;
            let q = &pr.traj[((j * k + m) * steps + s) * 2..][..2];
            assert_eq!(mode.path[s].x, f64::from(q[0]) + o[0]);
            assert_eq!(mode.path[s].y, f64::from(q[1]) + o[1]);
            assert!(mode.path.iter().all(|q| q.heading.is_finite()));
            if t == NodeType::Nrb {
                assert!(mode.anchor_lanelets.is_empty());
            }
        }
        let sum: f32 = a.modes().map(|m| m.probability).sum();
        assert!((sum - 1.0).abs() < 1e-4, "probabilities sum to {sum}");
    }
}

fn agent(id: i64, class: &'static str, x: f64, y: f64) -> AgentState<'static> {
    AgentState {
        id,
        class,
        x,
        y,
        vx: 1.0,
        vy: 0.0,
        yaw: 0.0,
        length: 4.5,
        width: 1.8,
    }
}

#[test]
fn bad_frames_and_set_ups_get_typed_errors() {
    let Some(_) = data::interaction("maps/DR_DEU_Merging_MT.osm") else {
        return;
    };
    let m = map("DR_DEU_Merging_MT");
    let (x, y) = {
        let s = m.segment[m.segment.len() / 2];
        (s[0], s[1])
    };
    let mut p = Predictor::new(m.clone(), golden("golden_full"), options()).unwrap();
    assert!(matches!(
        p.predict(),
        Err(PredictorError::Scene(SceneError::NoFrame))
    ));
    let a = [agent(1, "car", x, y), agent(2, "car", x + 8.0, y)];
    p.push(&Frame {
        timestamp_us: 1_000_000,
        agents: &a,
    })
    .unwrap();
    // Time not increasing: refused, nothing changes.
    let e = p
        .push(&Frame {
            timestamp_us: 1_000_000,
            agents: &a,
        })
        .unwrap_err();
    assert!(
        matches!(
            e,
            PredictorError::Scene(SceneError::TimeNotIncreasing { .. })
        ),
        "{e}"
    );
    // A repeated id: refused.
    let dup = [agent(1, "car", x, y), agent(1, "car", x + 3.0, y)];
    let e = p
        .push(&Frame {
            timestamp_us: 1_100_000,
            agents: &dup,
        })
        .unwrap_err();
    assert!(
        matches!(e, PredictorError::Scene(SceneError::DuplicateId { id: 1 })),
        "{e}"
    );
    // Non-finite and absurd values: the agent is left out and counted; unknown classes are counted.
    let mut bad = [
        agent(1, "car", x + 0.1, y),
        agent(2, "car", f64::NAN, y),
        agent(3, "car", 1e30, y),
        agent(4, "spaceship", x, y),
        agent(5, "pedestrian/bicycle", x + 2.0, y + 2.0),
    ];
    bad[4].yaw = f64::NAN; // walkers may come without heading or size
    bad[4].length = f64::NAN;
    bad[4].width = f64::NAN;
    let r = p
        .push(&Frame {
            timestamp_us: 1_100_000,
            agents: &bad,
        })
        .unwrap();
    assert_eq!((r.accepted, r.invalid, r.unknown_class), (2, 2, 1));
    let f = p.predict().unwrap();
    assert_eq!(f.len(), 2);
    let walker = f.iter().find(|a| a.track_id() == 5).unwrap();
    assert_eq!(walker.kind(), NodeType::Nrb);
    assert_eq!(walker.class(), "pedestrian/bicycle");
    // A pack without an anchor table (or for other settings) is refused with a hint to recompile.
    let mut plain = m.clone();
    plain.anchors = Default::default();
    let e = Predictor::new(plain, golden("golden_full"), options())
        .err()
        .unwrap();
    assert!(
        matches!(e, PredictorError::AnchorTable { pack: None, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("map compile"), "{e}");
    let e = Predictor::new(
        m.clone(),
        golden("golden_full"),
        PredictorOptions {
            max_agents: [0, 0],
            ..options()
        },
    )
    .err()
    .unwrap();
    assert!(matches!(e, PredictorError::Options(_)), "{e}");
    for threads in [0, 3] {
        let e = Predictor::new(
            m.clone(),
            golden("golden_full"),
            PredictorOptions {
                threads,
                ..options()
            },
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("threads must be 1 or 2"), "{e}");
    }
    // Without the wgpu feature that backend is a typed error that names it, not a panic or a silent CPU run;
    // with it, two threads are refused (the second thread's work is the CPU backend's).
    let wgpu = |threads| {
        Predictor::new(
            m.clone(),
            golden("golden_full"),
            PredictorOptions {
                backend: Backend::Wgpu,
                threads,
                ..options()
            },
        )
        .err()
    };
    if cfg!(feature = "wgpu") {
        let e = wgpu(2).unwrap();
        assert!(
            e.to_string().contains("threads 2 is for the cpu backend"),
            "{e}"
        );
    } else {
        let e = wgpu(1).unwrap();
        assert!(
            matches!(
                e,
                PredictorError::Engine(EngineError::Backend(BackendError::NotBuilt {
                    backend: Backend::Wgpu,
                    ..
                }))
            ),
            "{e}"
        );
        assert!(
            e.to_string()
                .contains("the wgpu backend is not in this build"),
            "{e}"
        );
    }
    assert_eq!(Backend::parse("wgpu"), Some(Backend::Wgpu));
    assert_eq!(Backend::parse("cpu"), Some(Backend::Cpu));
    assert_eq!(Backend::parse("gpu"), None);
    // The weights are read first (an OSM map is compiled with their anchor settings), then the map.
    let e = Predictor::open(Path::new("/nonexistent.tgm"), Path::new("x.tgw"), options())
        .err()
        .unwrap();
    assert!(matches!(e, PredictorError::Weights(_)), "{e}");
    let golden_path = root().join("weights/golden/golden_full.tgw");
    let e = Predictor::open(Path::new("/nonexistent.tgm"), &golden_path, options())
        .err()
        .unwrap();
    assert!(matches!(e, PredictorError::Map(_)), "{e}");
}

#[test]
fn over_capacity_the_agents_nearest_the_focus_are_kept() {
    let Some(_) = data::interaction("maps/DR_DEU_Merging_MT.osm") else {
        return;
    };
    let m = map("DR_DEU_Merging_MT");
    let s = m.segment[m.segment.len() / 2];
    let mut p = Predictor::new(
        m,
        golden("golden_full"),
        PredictorOptions {
            max_agents: [3, 1],
            ..options()
        },
    )
    .unwrap();
    let agents: Vec<AgentState> = (0..8)
        .map(|i| agent(i, "car", s[0] + 6.0 * i as f64, s[1]))
        .collect();
    p.set_focus(Some([s[0] + 42.0, s[1]]));
    p.push(&Frame {
        timestamp_us: 0,
        agents: &agents,
    })
    .unwrap();
    let f = p.predict().unwrap();
    assert_eq!(f.dropped(), 5);
    let ids: Vec<i64> = f.iter().map(|a| a.track_id()).collect();
    assert_eq!(ids, [5, 6, 7]);
    let mem = p.memory();
    assert!(mem.engine > 0 && mem.latents > 0 && mem.anchor_table > 0 && mem.total() > mem.engine);
}

#[test]
fn a_predictor_can_move_to_another_thread() {
    fn is_send<T: Send>() {}
    is_send::<Predictor>();
}

/// Ranking by expected displacement: every agent's modes are the probability ranking's, reordered; each rank is
/// the mode that, computed here independently from the map-frame forecasts, most lowers the expected minimum ADE
/// under the network's mixture; switching the ranking mid-stream takes effect at the next frame; no allocation.
#[test]
fn expected_displacement_ranking_reorders_modes_without_allocating() {
    let Some(_) =
        data::interaction("recorded_trackfiles/DR_USA_Intersection_EP0/vehicle_tracks_000.csv")
    else {
        return;
    };
    use trajgraph::Ranking;
    let dir = interaction().join("recorded_trackfiles/DR_USA_Intersection_EP0");
    let tracks = Tracks::read(&dir.join("vehicle_tracks_000.csv")).unwrap();
    let m = map("DR_USA_Intersection_EP0");
    let opts = options();
    let mut by_p = Predictor::new(m.clone(), golden("golden_full"), opts).unwrap();
    let mut by_e = Predictor::new(
        m,
        golden("golden_full"),
        PredictorOptions {
            ranking: Ranking::ExpectedAde,
            ..opts
        },
    )
    .unwrap();
    assert_eq!(by_e.ranking(), Ranking::ExpectedAde);
    let mut states: Vec<AgentState> = Vec::with_capacity(1024);
    let (mut frames, mut allocs, mut agents, mut reordered) = (0, 0, 0, 0);
    for &t in tracks.timestamps().iter().take(400) {
        tracks.states_at(t, &mut states);
        let f = frame(t, &states);
        if frames == 300 {
            by_e.set_ranking(Ranking::Probability);
        }
        by_p.push(&f).unwrap();
        let want = by_p.predict().map(|_| ());
        let before = counting::thread_allocations();
        by_e.push(&f).unwrap();
        let got = by_e.predict().map(|_| ());
        if frames >= 30 {
            allocs += counting::thread_allocations() - before;
        }
        frames += 1;
        match (got, want) {
            (Ok(()), Ok(())) => {}
            (Err(_), Err(_)) => continue,
            (got, want) => panic!("frame at {t} ms: {got:?} vs {want:?}"),
        }
        let (fp, fe) = (by_p.forecasts(), by_e.forecasts());
        assert_eq!(fp.len(), fe.len());
        for (a, b) in fp.iter().zip(fe.iter()) {
            assert_eq!(a.track_id(), b.track_id());
            let k = fp.num_modes();
            // The same modes: per model mode the same probability, path and anchor.
            let mut seen = vec![false; k];
            for mb in b.modes() {
                let ma = a.modes().find(|x| x.model_mode == mb.model_mode).unwrap();
                assert!(!std::mem::replace(&mut seen[mb.model_mode], true));
                assert_eq!(ma.probability.to_bits(), mb.probability.to_bits());
                assert_eq!(ma.path, mb.path);
                assert_eq!(ma.anchor_lanelets, mb.anchor_lanelets);
            }
            if frames > 300 {
                let same = a
                    .modes()
                    .zip(b.modes())
                    .all(|(x, y)| x.model_mode == y.model_mode);
                assert!(same, "frame at {t} ms: switched back to probability");
                continue;
            }
            agents += 1;
            reordered += usize::from(a.mode(0).model_mode != b.mode(0).model_mode);
            // Independently: ADE between modes from the map-frame poses, greedy expected minimum.
            let modes: Vec<_> = b.modes().collect();
            let total: f64 = modes.iter().map(|m| f64::from(m.probability)).sum();
            let ade = |x: usize, y: usize| {
                let (p, q) = (modes[x].path, modes[y].path);
                p.iter()
                    .zip(q)
                    .map(|(u, v)| (u.x - v.x).hypot(u.y - v.y))
                    .sum::<f64>()
                    / p.len() as f64
            };
            let mut best = vec![f64::INFINITY; k];
            for r in 0..k {
                let cost = |c: usize| -> f64 {
                    (0..k)
                        .map(|j| f64::from(modes[j].probability) / total * best[j].min(ade(c, j)))
                        .sum()
                };
                let chosen = cost(r);
                for c in r + 1..k {
                    assert!(
                        chosen <= cost(c) + 1e-9,
                        "frame at {t} ms, track {}: rank {r} costs {chosen}, the mode at rank {c} {}",
                        b.track_id(),
                        cost(c)
                    );
                }
                for (j, bj) in best.iter_mut().enumerate() {
                    *bj = bj.min(ade(r, j));
                }
            }
        }
    }
    println!(
        "{agents} agent forecasts ranked; {reordered} with another first mode than by probability"
    );
    assert!(agents > 1000, "only {agents} agent forecasts");
    assert!(reordered > 0, "the ranking never changed the first mode");
    assert_eq!(
        allocs, 0,
        "{allocs} allocations in push + predict after warm-up"
    );
}
