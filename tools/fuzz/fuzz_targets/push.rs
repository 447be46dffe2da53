//! `Predictor::push` and `predict` on frames decoded from arbitrary bytes: any ids, classes, times and raw f64 bit
//! patterns (NaN, infinities, subnormals, huge values), on the shipped demo map and model. Each input starts from
//! a reset predictor, so a crash reproduces from its input alone.
#![no_main]
use std::sync::{Mutex, OnceLock};

use trajgraph::predictor::{Predictor, PredictorOptions};
use trajgraph::scene::{AgentState, Frame};

const CLASSES: [&str; 6] = [
    "car",
    "truck",
    "pedestrian",
    "bicycle",
    "pedestrian/bicycle",
    "unknown",
];

fn predictor() -> &'static Mutex<Predictor> {
    static P: OnceLock<Mutex<Predictor>> = OnceLock::new();
    P.get_or_init(|| {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
        let weights = trajgraph::weights::Weights::open(&root.join("weights/demo.tgw")).unwrap();
        let anchors = weights.config().graph.anchors;
        let map =
            trajgraph::map::open_for_model(&root.join("weights/demo-map.osm"), None, &anchors)
                .unwrap();
        let opts = PredictorOptions {
            max_agents: [8, 8],
            ..PredictorOptions::default()
        };
        Mutex::new(Predictor::new(map, weights, opts).unwrap())
    })
}

struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn take<const N: usize>(&mut self) -> Option<[u8; N]> {
        let (head, rest) = self.0.split_first_chunk::<N>()?;
        self.0 = rest;
        Some(*head)
    }
    fn f64(&mut self) -> Option<f64> {
        // Half the time a plausible map-frame value (so that agents land on the map), else raw bits.
        let b = self.take::<8>()?;
        Some(if b[0] & 1 == 0 {
            f64::from(i16::from_le_bytes([b[1], b[2]])) / 100.0
        } else {
            f64::from_le_bytes(b)
        })
    }
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let mut p = predictor().lock().unwrap();
    p.reset();
    let mut b = Bytes(data);
    let mut agents: Vec<AgentState<'static>> = Vec::new();
    let mut t = 0i64;
    while let Some([n, dt]) = b.take::<2>() {
        agents.clear();
        for _ in 0..n % 24 {
            let Some([id, class]) = b.take::<2>() else {
                break;
            };
            let v: Option<Vec<f64>> = (0..7).map(|_| b.f64()).collect();
            let Some(v) = v else { break };
            agents.push(AgentState {
                id: i64::from(id % 32),
                class: CLASSES[class as usize % CLASSES.len()],
                x: v[0],
                y: v[1],
                vx: v[2],
                vy: v[3],
                yaw: v[4],
                length: v[5],
                width: v[6],
            });
        }
        // dt = 0 repeats a timestamp (refused); otherwise 50 ms steps.
        t += i64::from(dt) * 50_000;
        let frame = Frame {
            timestamp_us: t,
            agents: &agents,
        };
        if p.push(&frame).is_ok() {
            if let Ok(f) = p.predict() {
                // A forecast is finite, or it is an error.
                for a in f.iter() {
                    for m in a.modes() {
                        assert!(m.probability.is_finite());
                        assert!(m
                            .path
                            .iter()
                            .all(|q| q.x.is_finite() && q.y.is_finite() && q.heading.is_finite()));
                    }
                }
            }
        }
    }
});
