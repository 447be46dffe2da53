//! The cost of ranking modes: one frame's worth at capacity (128 agents of 10 modes, 12 steps), by probability
//! and by expected displacement ([`trajgraph::ranking`]), on fan-shaped trajectories with skewed probabilities.
//! Prints the two medians and their ratio; the frame's forward pass (docs/performance.md) is the scale to read
//! them against.

use std::hint::black_box;
use std::time::Instant;

use criterion::{criterion_group, criterion_main, Criterion};
use trajgraph::ranking::{expected_ade_order, probability_order, RankScratch};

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

fn median_ms(mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..201)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

fn bench(c: &mut Criterion) {
    let (prob, traj) = frame();
    let mut scratch = RankScratch::new(K);
    let mut order = [0usize; K];
    let mut by_probability = || {
        for a in 0..AGENTS {
            probability_order(black_box(&prob[a * K..(a + 1) * K]), &mut order);
            black_box(&order);
        }
    };
    let p_ms = median_ms(&mut by_probability);
    let mut scratch2 = RankScratch::new(K);
    let mut order2 = [0usize; K];
    let mut by_expected_ade = || {
        for a in 0..AGENTS {
            let t = &traj[a * K * STEPS * 2..(a + 1) * K * STEPS * 2];
            expected_ade_order(
                black_box(&prob[a * K..(a + 1) * K]),
                t,
                STEPS,
                &mut scratch2,
                &mut order2,
                None,
            )
            .unwrap();
            black_box(&order2);
        }
    };
    let e_ms = median_ms(&mut by_expected_ade);
    println!(
        "{AGENTS} agents x {K} modes, medians of 201 frames: by probability {p_ms:.4} ms, by expected displacement \
         {e_ms:.4} ms ({:.0}x)",
        e_ms / p_ms.max(1e-9)
    );
    c.bench_function("rank 128 agents by probability", |b| {
        b.iter(&mut by_probability)
    });
    c.bench_function("rank 128 agents by expected displacement", |b| {
        b.iter(|| {
            for a in 0..AGENTS {
                let t = &traj[a * K * STEPS * 2..(a + 1) * K * STEPS * 2];
                expected_ade_order(
                    &prob[a * K..(a + 1) * K],
                    t,
                    STEPS,
                    &mut scratch,
                    &mut order,
                    None,
                )
                .unwrap();
            }
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
