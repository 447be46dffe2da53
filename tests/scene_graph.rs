//! The graph builder on the real map with simulated traffic and on constructed scenes: graph invariants, validity
//! as an interchange file, the engine running on built graphs, independence of the agent order, determinism,
//! hostile frames, and semantic-scene-graph relations with known answers.

use std::path::PathBuf;
use std::sync::OnceLock;

use trajgraph::config::ConfigFile;
use trajgraph::engine::{graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::routing::{relation_from_code, Relation};
use trajgraph::map::{compile_osm, compile_osm_file, CompileOptions};
use trajgraph::scene::anchors::AnchorTable;
use trajgraph::scene::builder::{BuilderOptions, GraphBuilder};
use trajgraph::scene::mapgraph::{point_at, MapGraph};
use trajgraph::scene::{AgentState, Frame, SceneError};
use trajgraph::weights::Weights;
use trajgraph_core::schema::{NodeType, RelKind};
use trajgraph_tools::simulate::{simulate, TrafficSpec};
use trajgraph_tools::synth::{synth_osm, SynthKind, DEFAULT_ORIGIN};
use trajgraph_tools::tracks::{frame, Tracks};

#[path = "support/data.rs"]
mod data;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn config() -> ConfigFile {
    ConfigFile::load(&root().join("tools/reference/configs/golden_full.json")).unwrap()
}

/// The example map with its derived tables, made once for all tests of this file.
fn example() -> &'static (CompiledMap, MapGraph, AnchorTable) {
    static M: OnceLock<(CompiledMap, MapGraph, AnchorTable)> = OnceLock::new();
    M.get_or_init(|| {
        let map = compile_osm_file(
            &data::example_map().expect("the caller checked for the example map"),
            Some((49.0, 8.4)),
            &CompileOptions::default(),
        )
        .unwrap();
        let cfg = config();
        let mg = MapGraph::new(&map, cfg.config.map_dilations as usize);
        let table = AnchorTable::build(&map, &cfg.config.graph.anchors, 2);
        (map, mg, table)
    })
}

fn example_builder(cfg: &ConfigFile, agents: usize) -> GraphBuilder {
    let (map, mg, table) = example();
    GraphBuilder::with_anchor_table(
        map.clone(),
        mg.clone(),
        table.clone(),
        cfg,
        BuilderOptions {
            agents: [agents, agents],
            map_nodes: 4096,
            ..BuilderOptions::default()
        },
    )
    .unwrap()
}

fn traffic(seed: u64, vehicles: usize, pedestrians: usize) -> Tracks {
    let (map, mg, _) = example();
    let centers = [[1800.0, 330.0], [1150.0, 580.0], [1750.0, 1050.0]];
    simulate(
        map,
        mg,
        &TrafficSpec {
            vehicles,
            pedestrians,
            cyclists: 0,
            seed,
            duration_s: 3.0,
            rate_hz: 10.0,
            center: centers[seed as usize % 3],
            radius_m: 60.0,
        },
    )
}

/// Feeds every frame of `t` and builds at every `every`-th; returns the graphs' bytes.
fn run(
    b: &mut GraphBuilder,
    t: &Tracks,
    every: usize,
    shuffle: bool,
    cfg: &ConfigFile,
) -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    let mut states: Vec<AgentState> = Vec::new();
    for (i, &ms) in t.timestamps().iter().enumerate() {
        t.states_at(ms, &mut states);
        if shuffle {
            states.reverse();
            let n = states.len();
            if n > 2 {
                states.swap(0, n / 2);
            }
        }
        b.push(&frame(ms, &states)).unwrap();
        if i % every == every - 1 {
            out.push(b.build().unwrap().to_bytes(&cfg.config));
        }
    }
    out
}

#[test]
fn built_graphs_are_valid_and_run_through_the_engine() {
    let Some(_) = data::example_map() else {
        return;
    };
    let cfg = config();
    let mut b = example_builder(&cfg, 48);
    let w = Weights::open(&root().join("weights/golden/golden_full.tgw")).unwrap();
    let mut engine = Engine::new(w, b.capacity()).unwrap();
    let mut graphs = 0;
    for seed in 0..3 {
        b.reset();
        for bytes in run(&mut b, &traffic(seed, 24, 10), 5, false, &cfg) {
            let g = Graph::from_bytes(&bytes, &cfg.config).expect("a valid graph file");
            let half = cfg.config.graph.crop_m / 2.0;
            assert!(
                g.m.iter().all(|m| f64::from(m[0]).abs() <= half + 1e-3
                    && f64::from(m[1]).abs() <= half + 1e-3),
                "map nodes in the crop"
            );
            let cap = b.capacity();
            for (ri, e) in g.edges.iter().enumerate() {
                let r = cfg.config.relation(ri);
                assert!(
                    e.len() <= cap.edges[ri] as usize,
                    "{} within capacity",
                    r.key()
                );
                let limit = match r.kind {
                    RelKind::DrivesOn => Some(
                        g.agents(r.src).num_nodes() * cfg.config.graph.drives_on.max_edges as usize,
                    ),
                    RelKind::TrafficInfo => Some(
                        g.agents(r.dst).num_nodes()
                            * cfg.config.graph.traffic_info.max_edges as usize,
                    ),
                    RelKind::Merge => Some(g.agents(r.src).num_nodes()),
                    _ => None,
                };
                if let Some(l) = limit {
                    assert!(e.len() <= l, "{}: {} edges, limit {l}", r.key(), e.len());
                }
                // Agent-map edges stay within their radius.
                if matches!(r.kind, RelKind::DrivesOn | RelKind::TrafficInfo) {
                    let radius = if r.kind == RelKind::DrivesOn {
                        cfg.config.graph.drives_on.radius_m
                    } else {
                        cfg.config.graph.traffic_info.radius_m
                    };
                    assert!(e.attr.chunks(3).all(|a| f64::from(a[0]) <= radius + 1e-4));
                }
                if let RelKind::Social { .. } = r.kind {
                    // Social edges join nodes of the same step.
                    for (&s, &d) in e.src.iter().zip(&e.dst) {
                        assert_eq!(
                            g.agents(r.src).tau[s as usize],
                            g.agents(r.dst).tau[d as usize]
                        );
                    }
                }
            }
            let p = engine.forward(&graph_input(&g, &cfg.config)).unwrap();
            assert!(p
                .rb
                .traj
                .iter()
                .chain(p.nrb.traj.iter())
                .all(|v| v.is_finite()));
            graphs += 1;
        }
    }
    assert!(graphs >= 15);
}

#[test]
fn graphs_do_not_depend_on_agent_order_or_history() {
    let Some(_) = data::example_map() else {
        return;
    };
    let cfg = config();
    let t = traffic(1, 20, 8);
    let mut a = example_builder(&cfg, 32);
    let mut b = example_builder(&cfg, 32);
    let ga = run(&mut a, &t, 3, false, &cfg);
    let gb = run(&mut b, &t, 3, true, &cfg);
    assert_eq!(ga, gb, "agent order changed the graph");
    // A builder that saw other traffic before (and was reset) gives the same graphs.
    a.reset();
    let _ = run(&mut a, &traffic(2, 10, 3), 7, false, &cfg);
    a.reset();
    assert_eq!(
        run(&mut a, &t, 3, false, &cfg),
        ga,
        "history leaked between drives"
    );
}

#[test]
fn hostile_frames_get_typed_errors_or_the_documented_policy() {
    let Some(_) = data::example_map() else {
        return;
    };
    let cfg = config();
    let mut b = example_builder(&cfg, 4);
    // Around (1800, 330), a busy part of the example map (every car within the off-map distance of a segment).
    let car = |id: i64, x: f64| AgentState {
        id,
        class: "car",
        x: x + 300.0,
        y: 330.0,
        vx: 5.0,
        vy: 0.0,
        yaw: 0.0,
        length: 4.5,
        width: 1.8,
    };
    let ok = [car(1, 1500.0), car(2, 1510.0)];
    assert!(matches!(b.build(), Err(SceneError::NoFrame)));
    b.push(&Frame {
        timestamp_us: 1_000_000,
        agents: &ok,
    })
    .unwrap();
    // Time going backwards or standing still: refused, the history unchanged.
    assert!(matches!(
        b.push(&Frame {
            timestamp_us: 1_000_000,
            agents: &ok
        }),
        Err(SceneError::TimeNotIncreasing { .. })
    ));
    assert!(matches!(
        b.push(&Frame {
            timestamp_us: 500_000,
            agents: &ok
        }),
        Err(SceneError::TimeNotIncreasing { .. })
    ));
    // Duplicate ids: refused.
    let dup = [car(1, 1500.0), car(1, 1505.0)];
    assert_eq!(
        b.push(&Frame {
            timestamp_us: 1_100_000,
            agents: &dup
        }),
        Err(SceneError::DuplicateId { id: 1 })
    );
    // Non-finite, huge or absurdly fast agents are dropped, the rest of the frame is used.
    let mut bad = vec![car(1, 1501.0), car(2, 1511.0)];
    for (i, x) in [f64::NAN, f64::INFINITY, 1e300, -1e12]
        .into_iter()
        .enumerate()
    {
        bad.push(car(10 + i as i64, x));
    }
    let mut fast = car(20, 1500.0);
    fast.vx = 1e6;
    bad.push(fast);
    let mut neg = car(21, 1500.0);
    neg.length = -1.0;
    bad.push(neg);
    let mut unknown = car(22, 1500.0);
    unknown.class = "animal";
    bad.push(unknown);
    // Valid, but kilometres from every lanelet: left out and counted as off the map.
    let mut far = car(23, 1500.0);
    far.y += 5_000.0;
    bad.push(far);
    let r = b
        .push(&Frame {
            timestamp_us: 1_200_000,
            agents: &bad,
        })
        .unwrap();
    assert_eq!(
        (r.accepted, r.invalid, r.unknown_class, r.off_map),
        (2, 6, 1, 1)
    );
    assert_eq!((r.interval_us, r.implausible_interval), (200_000, false));
    let g = b.build().unwrap();
    assert_eq!(g.rb.num_agents(), 2);
    assert!(g.rb.x.iter().flatten().all(|v| v.is_finite()));
    // More agents than the capacity: the nearest to the scene centre are kept, the rest counted.
    let many: Vec<AgentState> = (0..20)
        .map(|i| car(100 + i, 1480.0 + 3.0 * i as f64))
        .collect();
    b.push(&Frame {
        timestamp_us: 1_300_000,
        agents: &many,
    })
    .unwrap();
    let g = b.build().unwrap();
    assert_eq!(g.rb.num_agents(), 4);
    assert_eq!(b.report().dropped_agents, 16);
    // A frame with no modelled agent.
    let none = [unknown];
    b.push(&Frame {
        timestamp_us: 1_400_000,
        agents: &none,
    })
    .unwrap();
    assert!(matches!(b.build(), Err(SceneError::NoAgents { .. })));
    // Timestamps in milliseconds read as microseconds: 10 Hz frames 100 "µs" apart are used, but flagged.
    let r = b
        .push(&Frame {
            timestamp_us: 1_400_100,
            agents: &ok,
        })
        .unwrap();
    assert_eq!(
        (r.accepted, r.interval_us, r.implausible_interval),
        (2, 100, true)
    );
}

/// A single-frame scene of cars at (lanelet index, arc length) positions on `map`; returns the SSG rb->rb edges
/// as (src agent, dst agent, relation one-hot index, distance, reverse flag).
fn ssg_edges(map: &CompiledMap, cars: &[(usize, f64)]) -> Vec<(u32, u32, usize, f32, f32)> {
    let cfg = config();
    let mg = MapGraph::new(map, cfg.config.map_dilations as usize);
    let mut b = GraphBuilder::with_anchor_table(
        map.clone(),
        mg.clone(),
        AnchorTable::default(),
        &cfg,
        BuilderOptions {
            agents: [8, 8],
            map_nodes: 4096,
            ..BuilderOptions::default()
        },
    )
    .unwrap();
    let states: Vec<AgentState> = cars
        .iter()
        .enumerate()
        .map(|(i, &(l, s))| {
            let (p, d) = point_at(map.center(l), mg.center_s(l), s);
            AgentState {
                id: i as i64,
                class: "car",
                x: p[0],
                y: p[1],
                vx: 5.0 * d[0],
                vy: 5.0 * d[1],
                yaw: d[1].atan2(d[0]),
                length: 4.5,
                width: 1.8,
            }
        })
        .collect();
    b.push(&Frame {
        timestamp_us: 0,
        agents: &states,
    })
    .unwrap();
    let g = b.build().unwrap();
    let ri = (0..cfg.config.num_relations())
        .find(|&i| {
            let r = cfg.config.relation(i);
            matches!(r.kind, RelKind::Social { .. })
                && r.src == NodeType::Rb
                && r.dst == NodeType::Rb
        })
        .unwrap();
    let e = &g.edges[ri];
    (0..e.len())
        .map(|k| {
            let a = &e.attr[k * 5..k * 5 + 5];
            (
                g.rb.agent[e.src[k] as usize],
                g.rb.agent[e.dst[k] as usize],
                a[..3].iter().position(|&v| v == 1.0).unwrap(),
                a[3],
                a[4],
            )
        })
        .collect()
}

fn related(map: &CompiledMap, l: usize, rel: Relation) -> Option<usize> {
    let v = map
        .vertex
        .iter()
        .position(|v| v[0] == l as i64 && v[1] == 0)?;
    let (a, b) = (map.edge_ptr[v] as usize, map.edge_ptr[v + 1] as usize);
    map.edge[a..b]
        .iter()
        .find(|e| relation_from_code(e[1]) == Some(rel))
        .map(|e| map.vertex[e[0] as usize][0] as usize)
}

#[test]
fn ssg_relations_of_constructed_scenes() {
    let hw = compile_osm(
        synth_osm(SynthKind::HighwayMerge, 2, DEFAULT_ORIGIN).as_bytes(),
        Some(DEFAULT_ORIGIN),
        &CompileOptions::default(),
    )
    .unwrap();
    // A lanelet with a left neighbour (lane change allowed) and a successor.
    let l = (0..hw.num_lanelets())
        .find(|&l| {
            related(&hw, l, Relation::Left).is_some()
                && related(&hw, l, Relation::Successor).is_some()
        })
        .expect("a two-lane section");
    let left = related(&hw, l, Relation::Left).unwrap();
    let next = related(&hw, l, Relation::Successor).unwrap();
    let len = hw.lanelet_length[l];

    // Followers on one lane: one longitudinal edge rear -> front with the distance along the lane, and its reverse.
    let e = ssg_edges(&hw, &[(l, 10.0), (l, 30.0)]);
    assert_eq!(e.len(), 2, "{e:?}");
    assert!(
        e.contains(&(0, 1, 0, 20.0, 0.0))
            || e.iter().any(|x| x.0 == 0
                && x.1 == 1
                && x.2 == 0
                && (x.3 - 20.0).abs() < 1e-3
                && x.4 == 0.0),
        "{e:?}"
    );
    assert!(
        e.iter().any(|x| x.0 == 1
            && x.1 == 0
            && x.2 == 0
            && (x.3 + 20.0).abs() < 1e-3
            && x.4 == 1.0),
        "{e:?}"
    );
    // Across a lanelet boundary: the rest of the first lanelet plus the way into the next.
    let e = ssg_edges(&hw, &[(l, len - 5.0), (next, 7.0)]);
    assert!(
        e.iter().any(|x| x.0 == 0
            && x.1 == 1
            && x.2 == 0
            && (f64::from(x.3) - 12.0).abs() < 0.05
            && x.4 == 0.0),
        "{e:?}"
    );
    // Neighbours on adjacent lanes: lateral, both ways.
    let e = ssg_edges(&hw, &[(l, 40.0), (left, 45.0)]);
    assert!(
        e.iter()
            .any(|x| x.0 == 0 && x.1 == 1 && x.2 == 1 && x.4 == 0.0),
        "{e:?}"
    );
    assert!(
        e.iter()
            .any(|x| x.0 == 1 && x.1 == 0 && x.2 == 1 && x.4 == 0.0),
        "{e:?}"
    );

    // Crossing paths at an intersection: two conflicting connectors, cars on the arms before them.
    let ix = compile_osm(
        synth_osm(SynthKind::Intersection, 4, DEFAULT_ORIGIN).as_bytes(),
        Some(DEFAULT_ORIGIN),
        &CompileOptions::default(),
    )
    .unwrap();
    let pred = |c: usize| {
        (0..ix.num_lanelets()).find(|&l| related(&ix, l, Relation::Successor) == Some(c))
    };
    let (c1, c2, p1, p2) = (0..ix.num_lanelets())
        .find_map(|c1| {
            let v = ix
                .vertex
                .iter()
                .position(|v| v[0] == c1 as i64 && v[1] == 0)?;
            let (a, b) = (ix.edge_ptr[v] as usize, ix.edge_ptr[v + 1] as usize);
            ix.edge[a..b]
                .iter()
                .filter(|e| relation_from_code(e[1]) == Some(Relation::Conflicting))
                .find_map(|e| {
                    let c2 = ix.vertex[e[0] as usize][0] as usize;
                    let (p1, p2) = (pred(c1)?, pred(c2)?);
                    // Cars on different arms.
                    (p1 != p2).then_some((c1, c2, p1, p2))
                })
        })
        .expect("conflicting connectors from two arms");
    let _ = (c1, c2);
    let s1 = ix.lanelet_length[p1] - 8.0;
    let s2 = ix.lanelet_length[p2] - 8.0;
    let e = ssg_edges(&ix, &[(p1, s1), (p2, s2)]);
    let int = e
        .iter()
        .find(|x| x.0 == 0 && x.1 == 1 && x.4 == 0.0)
        .unwrap_or_else(|| panic!("no edge: {e:?}"));
    assert_eq!(int.2, 2, "intersecting: {e:?}");
    // The distance is the 8 m to the end of the arm plus the way along the connector to the crossing point.
    assert!(
        int.3 > 8.0 && int.3 < 8.0 + ix.lanelet_length[c1] as f32 + 0.01,
        "{e:?}"
    );
}
