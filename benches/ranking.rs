//! The cost of ranking modes: one frame's worth at capacity (128 agents of 10 modes, 12 steps), by probability
//! and by expected displacement ([`trajgraph::ranking`]), on fan-shaped trajectories with skewed probabilities.
//! Prints the two medians and their ratio; the frame's forward pass (docs/performance.md) is the scale to read
//! them against.

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::ranking::{expected_ade_order, probability_order, RankScratch};
use trajgraph::timing::Stats;

const AGENTS: usize = 128;
const K: usize = 10;
const STEPS: usize = 12;

/// Per agent: K modes fanning out from the origin at speeds 5-15 m/s, with softmax-like probabilities.
fn frame() -> (Vec<f32>, Vec<f32>) {
    let mut seed = 0x2545_f491_u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (seed >> 40) as f32 / (1u64 << 24) as f32
    };
    let (mut prob, mut traj) = (Vec::new(), Vec::new());
    for _ in 0..AGENTS {
        let logits: Vec<f32> = (0..K).map(|_| 3.0 * next()).collect();
        let z: f32 = logits.iter().map(|l| l.exp()).sum();
        prob.extend(logits.iter().map(|l| l.exp() / z));
        for _ in 0..K {
            let (angle, speed) = (0.8 * (next() - 0.5), 5.0 + 10.0 * next());
            for s in 1..=STEPS {
                let d = speed * 0.5 * s as f32;
                traj.extend([d * angle.cos(), d * angle.sin()]);
            }
        }
    }
    (prob, traj)
}

/// Median of 201 timed calls, ms (the project's nearest-rank statistics).
fn median_ms(mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..201)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    Stats::of(&mut t).median * 1e3
}

/// One frame: every agent's modes ranked by probability, or by expected displacement.
fn rank_frame(
    prob: &[f32],
    traj: &[f32],
    expected: bool,
    scratch: &mut RankScratch,
    order: &mut [usize; K],
) {
    for a in 0..AGENTS {
        let p = black_box(&prob[a * K..(a + 1) * K]);
        if expected {
            let t = &traj[a * K * STEPS * 2..(a + 1) * K * STEPS * 2];
            expected_ade_order(p, t, STEPS, scratch, order, None).unwrap();
        } else {
            probability_order(p, order);
        }
        black_box(&order);
    }
}

fn bench(c: &mut Criterion) {
    let (prob, traj) = frame();
    let mut scratch = RankScratch::new(K);
    let mut order = [0usize; K];
    let [p_ms, e_ms] = [false, true]
        .map(|expected| median_ms(|| rank_frame(&prob, &traj, expected, &mut scratch, &mut order)));
    println!(
        "{AGENTS} agents x {K} modes, medians of 201 frames: by probability {p_ms:.4} ms, by expected displacement \
         {e_ms:.4} ms ({:.0}x)",
        e_ms / p_ms.max(1e-9)
    );
    for (name, expected) in [
        ("by probability", false),
        ("by expected displacement", true),
    ] {
        c.bench_function(&format!("rank 128 agents {name}"), |b| {
            b.iter(|| rank_frame(&prob, &traj, expected, &mut scratch, &mut order))
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
