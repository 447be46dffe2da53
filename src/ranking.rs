//! The order in which an agent's K modes are reported.
//!
//! The network gives K trajectories with probabilities. By default they are reported by probability, descending
//! (the paper's and the benchmarks' convention). A planner that takes one mode, or the first few, is better served
//! by another order: [`Ranking::ExpectedAde`] ranks the modes by the displacement they are expected to have if the
//! future follows the network's own mixture.
//!
//! - Rank 1 is the mode `c` with the least expected ADE to the mixture, `sum_j p_j ADE(c, j)`: the Bayes choice
//!   for a one-mode forecast under the network's distribution. A probable mode that lies far from the others can
//!   lose to a less probable one in the middle of the mass.
//! - Every next rank adds the mode that most lowers the expected minimum ADE of the modes ranked so far,
//!   `sum_j p_j min(best_j, ADE(c, j))` (greedy; `best_j` the least ADE of mode `j` to a ranked mode).
//! - ADE between two modes is the mean over steps of the Euclidean distance between their positions, in f64 from
//!   the given f32 coordinates (`sqrt(dx^2 + dy^2)`, correctly rounded); sums run over `j` ascending, so the
//!   result depends on the inputs only.
//! - Ties go to the lower mode index. Probabilities are normalised to sum 1 (uniform when their sum is not a
//!   positive finite number).
//!
//! There is no parameter to fit. The modes and their probabilities are not changed, only their order, so the
//! k = K metrics (minADE_K, minFDE_K, MR_K) and the off-road rate are the same under both rankings.
//!
//! Cost: K^2 / 2 mode pairs of `steps` distances, then K^3 / 2 multiply-adds; no allocation (the scratch is
//! made once, [`RankScratch::new`]).

/// How the modes of each agent are ordered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Ranking {
    /// By probability, descending; equal probabilities: the lower mode index first.
    #[default]
    Probability,
    /// By expected displacement under the network's own mixture (module docs).
    ExpectedAde,
}

impl Ranking {
    /// The command-line name: `probability` or `expected-ade`.
    pub fn name(self) -> &'static str {
        match self {
            Ranking::Probability => "probability",
            Ranking::ExpectedAde => "expected-ade",
        }
    }

    /// The ranking of a command-line name ([`Ranking::name`]).
    pub fn from_name(name: &str) -> Option<Ranking> {
        match name {
            "probability" => Some(Ranking::Probability),
            "expected-ade" => Some(Ranking::ExpectedAde),
            _ => None,
        }
    }
}

/// Buffers for ranking up to `k` modes without allocating.
#[derive(Clone, Debug)]
pub struct RankScratch {
    k: usize,
    /// `[c][j]`: ADE between modes c and j.
    dist: Vec<f64>,
    weight: Vec<f64>,
    best: Vec<f64>,
    taken: Vec<bool>,
}

impl RankScratch {
    /// Scratch for agents of at most `k` modes.
    pub fn new(k: usize) -> RankScratch {
        RankScratch {
            k,
            dist: vec![0.0; k * k],
            weight: vec![0.0; k],
            best: vec![0.0; k],
            taken: vec![false; k],
        }
    }

    /// The most modes this scratch ranks.
    pub fn capacity(&self) -> usize {
        self.k
    }

    /// Bytes of its buffers (what [`crate::predictor::MemoryReport::forecasts`] counts for it).
    pub fn heap_bytes(&self) -> usize {
        8 * (self.dist.capacity() + self.weight.capacity() + self.best.capacity())
            + self.taken.capacity()
    }
}

/// Why modes could not be ranked.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RankError {
    /// More modes than the scratch was made for.
    TooManyModes { modes: usize, capacity: usize },
    /// `traj` is not `modes x steps x 2` values, or `order` not `modes` long.
    Shape {
        modes: usize,
        steps: usize,
        traj: usize,
        order: usize,
    },
}

impl core::fmt::Display for RankError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match *self {
            RankError::TooManyModes { modes, capacity } => {
                write!(f, "{modes} modes to rank, the scratch holds {capacity}")
            }
            RankError::Shape {
                modes,
                steps,
                traj,
                order,
            } => write!(
                f,
                "{modes} modes of {steps} steps need {} trajectory values and an order of {modes}; got {traj} and {order}",
                modes * steps * 2
            ),
        }
    }
}

impl std::error::Error for RankError {}

/// Writes into `order` the mode indices by probability, descending; equal probabilities: the lower index first.
pub fn probability_order(prob: &[f32], order: &mut [usize]) {
    for (i, o) in order.iter_mut().enumerate() {
        *o = i;
    }
    order.sort_unstable_by(|&x, &y| prob[y].total_cmp(&prob[x]).then(x.cmp(&y)));
}

/// Writes into `order` (`prob.len()` long) the mode indices ranked by expected displacement (module docs).
/// `traj` is `[mode][step][x, y]`, any one frame for all modes. `scores`, when given (`prob.len()` long), gets
/// each ranked mode's objective at the rank it was taken: rank 0's expected ADE, then the expected minimum ADE
/// of the modes ranked so far.
pub fn expected_ade_order(
    prob: &[f32],
    traj: &[f32],
    steps: usize,
    scratch: &mut RankScratch,
    order: &mut [usize],
    mut scores: Option<&mut [f64]>,
) -> Result<(), RankError> {
    let k = prob.len();
    if k > scratch.k {
        return Err(RankError::TooManyModes {
            modes: k,
            capacity: scratch.k,
        });
    }
    let scores_len = scores.as_ref().map_or(k, |s| s.len());
    if traj.len() != k * steps * 2 || order.len() != k || scores_len != k {
        return Err(RankError::Shape {
            modes: k,
            steps,
            traj: traj.len(),
            order: order.len(),
        });
    }
    let (dist, w) = (&mut scratch.dist[..k * k], &mut scratch.weight[..k]);
    let (best, taken) = (&mut scratch.best[..k], &mut scratch.taken[..k]);
    let total: f64 = prob.iter().map(|&p| f64::from(p)).sum();
    for (wi, &p) in w.iter_mut().zip(prob) {
        *wi = if total.is_finite() && total > 0.0 {
            f64::from(p) / total
        } else {
            1.0 / k as f64
        };
    }
    for c in 0..k {
        dist[c * k + c] = 0.0;
        for j in c + 1..k {
            let (a, b) = (&traj[c * steps * 2..], &traj[j * steps * 2..]);
            let mut s = 0.0f64;
            for t in 0..steps {
                let dx = f64::from(a[2 * t]) - f64::from(b[2 * t]);
                let dy = f64::from(a[2 * t + 1]) - f64::from(b[2 * t + 1]);
                // sqrt, not hypot: correctly rounded and several times faster; positions are metres, far
                // from overflow.
                s += (dx * dx + dy * dy).sqrt();
            }
            let ade = if steps > 0 { s / steps as f64 } else { 0.0 };
            dist[c * k + j] = ade;
            dist[j * k + c] = ade;
        }
    }
    best.fill(f64::INFINITY);
    taken.fill(false);
    for r in 0..k {
        let mut pick = (usize::MAX, f64::INFINITY);
        for c in (0..k).filter(|&c| !taken[c]) {
            let row = &dist[c * k..(c + 1) * k];
            let cost: f64 = (0..k).map(|j| w[j] * best[j].min(row[j])).sum();
            // Strictly less: among equal costs the lower index, met first, stays.
            if pick.0 == usize::MAX || cost < pick.1 {
                pick = (c, cost);
            }
        }
        let c = pick.0;
        taken[c] = true;
        order[r] = c;
        if let Some(s) = scores.as_deref_mut() {
            s[r] = pick.1;
        }
        for j in 0..k {
            best[j] = best[j].min(dist[c * k + j]);
        }
    }
    Ok(())
}

/// Writes into `order` the modes ranked as `ranking` says ([`probability_order`], [`expected_ade_order`]).
pub fn rank_modes(
    ranking: Ranking,
    prob: &[f32],
    traj: &[f32],
    steps: usize,
    scratch: &mut RankScratch,
    order: &mut [usize],
) -> Result<(), RankError> {
    match ranking {
        Ranking::Probability => {
            if order.len() != prob.len() {
                return Err(RankError::Shape {
                    modes: prob.len(),
                    steps,
                    traj: traj.len(),
                    order: order.len(),
                });
            }
            probability_order(prob, order);
            Ok(())
        }
        Ranking::ExpectedAde => expected_ade_order(prob, traj, steps, scratch, order, None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Modes that stand still at the given points, `steps` poses each.
    fn standing(points: &[[f32; 2]], steps: usize) -> Vec<f32> {
        points
            .iter()
            .flat_map(|p| std::iter::repeat_n(*p, steps).flatten())
            .collect()
    }

    #[test]
    fn scratch_reports_its_buffers() {
        // 10 x 10 distances, 10 weights, 10 best values (f64) and 10 flags.
        assert_eq!(RankScratch::new(10).heap_bytes(), 8 * (100 + 10 + 10) + 10);
        assert_eq!(RankScratch::new(0).heap_bytes(), 0);
    }

    #[test]
    fn the_middle_of_the_mass_beats_a_probable_outlier() {
        // Mode 0 (p 0.4) alone at x = 10; modes 1-3 (p 0.2 each) at x = 0, 1, 2. Expected ADE: mode 0:
        // 0.2 (10 + 9 + 8) = 5.4; mode 1: 0.4*10 + 0.2*(1 + 2) = 4.6; mode 2: 0.4*9 + 0.2*(1 + 1) = 4.0;
        // mode 3: 0.4*8 + 0.2*(2 + 1) = 3.8 -> rank 1 is mode 3. Then with mode 3 taken, adding mode 0 leaves
        // 0.2*(2 + 1) = 0.6, mode 1: 0.4*8 + 0.2*1 = 3.4, mode 2: 0.4*8 + 0.2*1 = 3.4 -> mode 0. Then mode 1:
        // 0.2 * 1 = 0.2, mode 2: 0.2 * 1 = 0.2, a tie -> mode 1, then mode 2 (0).
        let traj = standing(&[[10.0, 0.0], [0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], 3);
        let prob = [0.4, 0.2, 0.2, 0.2];
        let mut s = RankScratch::new(10);
        let (mut order, mut scores) = ([0; 4], [0.0; 4]);
        expected_ade_order(&prob, &traj, 3, &mut s, &mut order, Some(&mut scores)).unwrap();
        assert_eq!(order, [3, 0, 1, 2]);
        let want = [3.8, 0.6, 0.2, 0.0];
        for (g, w) in scores.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{scores:?}");
        }
        // By probability the outlier comes first.
        probability_order(&prob, &mut order);
        assert_eq!(order, [0, 1, 2, 3]);
    }

    #[test]
    fn ties_go_to_the_lower_mode_and_history_does_not_matter() {
        // Two identical modes of equal probability: the lower first, in both rankings.
        let traj = standing(&[[5.0, 5.0], [5.0, 5.0], [0.0, 0.0]], 2);
        let prob = [0.25, 0.25, 0.5];
        let mut s = RankScratch::new(3);
        let mut order = [0; 3];
        expected_ade_order(&prob, &traj, 2, &mut s, &mut order, None).unwrap();
        // Mode 2 (p 0.5, 7.07 from both others): expected ADE 0.5 * 7.07 = 3.54 against 0.5 * 7.07 for each
        // of modes 0 and 1 too: a three-way tie -> mode 0; then mode 2 (closes the remaining half), then mode 1.
        assert_eq!(order, [0, 2, 1]);
        let first = order;
        // Another agent in between leaves no trace.
        let other = standing(&[[1.0, 2.0], [3.0, 4.0], [9.0, 9.0]], 2);
        expected_ade_order(&[0.7, 0.2, 0.1], &other, 2, &mut s, &mut order, None).unwrap();
        expected_ade_order(&prob, &traj, 2, &mut s, &mut order, None).unwrap();
        assert_eq!(order, first);
        probability_order(&prob, &mut order);
        assert_eq!(order, [2, 0, 1]);
    }

    #[test]
    fn distances_are_the_mean_over_steps() {
        // Mode 0 goes straight along x at 1 m per step; mode 1 stands at the start. ADE = (1 + 2 + 3 + 4) / 4
        // = 2.5; with p (0.5, 0.5) both expected ADEs are 1.25: a tie -> mode 0 first, then mode 1 at 0.
        let traj = [
            1.0, 0.0, 2.0, 0.0, 3.0, 0.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
        ];
        let mut s = RankScratch::new(2);
        let (mut order, mut scores) = ([0; 2], [0.0; 2]);
        expected_ade_order(&[0.5, 0.5], &traj, 4, &mut s, &mut order, Some(&mut scores)).unwrap();
        assert_eq!(order, [0, 1]);
        assert_eq!(scores, [1.25, 0.0]);
        // More weight on the standing mode puts it first.
        expected_ade_order(&[0.4, 0.6], &traj, 4, &mut s, &mut order, Some(&mut scores)).unwrap();
        assert_eq!(order, [1, 0]);
        assert!((scores[0] - 1.0).abs() < 1e-6, "{scores:?}"); // 0.4 is not exact in f32
    }

    #[test]
    fn bad_shapes_and_zero_probabilities_are_handled() {
        let mut s = RankScratch::new(2);
        let mut order = [0; 3];
        assert_eq!(
            expected_ade_order(&[0.3; 3], &[0.0; 12], 2, &mut s, &mut order, None),
            Err(RankError::TooManyModes {
                modes: 3,
                capacity: 2
            })
        );
        let mut order = [0; 2];
        let e = expected_ade_order(&[0.5; 2], &[0.0; 7], 2, &mut s, &mut order, None).unwrap_err();
        assert!(e.to_string().contains("need 8 trajectory values"), "{e}");
        assert!(rank_modes(Ranking::Probability, &[0.5; 2], &[], 0, &mut s, &mut [0; 3]).is_err());
        // Probabilities that sum to 0: uniform weights, still a permutation.
        let traj = standing(&[[0.0, 0.0], [3.0, 0.0]], 1);
        expected_ade_order(&[0.0, 0.0], &traj, 1, &mut s, &mut order, None).unwrap();
        assert_eq!(order, [0, 1]);
        assert_eq!(
            Ranking::from_name("expected-ade"),
            Some(Ranking::ExpectedAde)
        );
        assert_eq!(
            Ranking::from_name(Ranking::Probability.name()),
            Some(Ranking::Probability)
        );
        assert_eq!(Ranking::from_name("best"), None);
    }
}
