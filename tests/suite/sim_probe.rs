//! What a probe can learn from the simulator's hidden states, measured as an outside
//! statistician would: pooled hidden states of successful episodes, labelled with the tool's
//! position at the first gripper close (what a real robot's log gives), on approach steps only
//! (where the probe's distance check is used), a ridge linear probe fitted on some episodes and
//! scored on others, R² per coordinate.
//!
//! The frozen difficulty puts the linear probe's R² on the best layer inside [0.80, 0.90] for
//! every coordinate (2000 training episodes), leaves the first layer worse, lets a non-linear
//! probe reach ≥ 0.97 with enough episodes (a fixed-seed MLP in `mlp.rs`; scikit-learn's PCA +
//! MLP agrees, see `src/sim/difficulty.rs`), and the curve over the hidden noise falls on every
//! coordinate.

use crate::mlp;
use crate::simkit;
use crate::stats;

use simkit::generator;
use std::sync::OnceLock;

use ipc_schemas::Phase;
use vigil::sim::difficulty::{Difficulty, FROZEN};
use vigil::sim::run_episode;
use vigil::sim::signals::Generator;
use vigil::sim::world::{success, Episode};

type Rows = Vec<(Vec<f64>, [f64; 3])>;

/// Features wider than this are reduced to their top principal components before the ridge
/// fit (`stats::pca_scores`: it keeps the latent's directions, and keeps the fit cheap).
const MAX_DIM: usize = 256;
/// Components kept: the hidden states' latent is 64 wide (`sim::hidden`), twice that leaves room.
const COMPONENTS: usize = 128;

type Raw = Vec<(Vec<f32>, [f64; 3])>;

/// (pooled hidden state of layer `li`, label) of the approach steps of successful episodes.
fn dataset(gen: &Generator, episodes: std::ops::Range<u64>, li: usize) -> Raw {
    let mut rows = Vec::new();
    for e in episodes {
        let ep = Episode::draw(gen.seed, e, false, &gen.difficulty, &gen.violations);
        let mut hs = Vec::new();
        let end = run_episode(gen, &ep, |w, f| {
            if w.phase == Phase::Approach {
                hs.push(simkit::floats(&f.hidden[li].1));
            }
        });
        if let (true, Some(close)) = (success(&ep, &end), end.first_close) {
            let label = close.map(f64::from);
            rows.extend(hs.into_iter().map(|h| (h, label)));
        }
    }
    rows
}

/// The rows as f64 features: as they are up to `MAX_DIM`, principal-component scores beyond.
fn features(train: Raw, test: Raw) -> (Rows, Rows) {
    if train[0].0.len() <= MAX_DIM {
        let wide = |r: Raw| -> Rows {
            r.into_iter()
                .map(|(h, y)| (h.into_iter().map(f64::from).collect(), y))
                .collect()
        };
        return (wide(train), wide(test));
    }
    let (xs, ys): (Vec<_>, Vec<_>) = train.into_iter().unzip();
    let (xt, yt): (Vec<_>, Vec<_>) = test.into_iter().unzip();
    let (a, b) = stats::pca_scores(&xs, &xt, COMPONENTS, 1);
    (
        a.into_iter().zip(ys).collect(),
        b.into_iter().zip(yt).collect(),
    )
}

/// Training episodes (seed 11, episodes 0..TRAIN) and held-out ones (from 100 000) of the
/// band tests: the band holds at this count; smaller training sets read lower (≈ 0.08 at 300).
const TRAIN: u64 = 2000;
const TEST: u64 = 1000;

/// Standardised (train, test) rows of layer `li` of `profile`.
fn rows(profile: &str, d: Difficulty, li: usize, train: u64, test: u64) -> (Rows, Rows) {
    let gen = generator(profile, d, 11).without_attention();
    let (mut tr, mut te) = features(
        dataset(&gen, 0..train, li),
        dataset(&gen, 100_000..100_000 + test, li),
    );
    assert!(
        tr.len() > 300 && te.len() > 100,
        "{} / {} rows",
        tr.len(),
        te.len()
    );
    stats::standardise(&mut tr, &mut te);
    (tr, te)
}

/// Ridge R² per coordinate on held-out episodes.
fn linear_r2((train, test): &(Rows, Rows)) -> [f64; 3] {
    stats::r2(&stats::ridge(train, 1e-3), test)
}

/// The rows of the band tests, layer `li` of `tiny` at the frozen difficulty, built once.
fn frozen_rows(li: usize) -> &'static (Rows, Rows) {
    static ROWS: [OnceLock<(Rows, Rows)>; 2] = [OnceLock::new(), OnceLock::new()];
    ROWS[li].get_or_init(|| rows("tiny", FROZEN, li, TRAIN, TEST))
}

fn fmt(r: [f64; 3]) -> String {
    format!("x {:.3} y {:.3} z {:.3}", r[0], r[1], r[2])
}

fn mean(r: [f64; 3]) -> f64 {
    r.iter().sum::<f64>() / 3.0
}

#[test]
fn a_linear_probe_reads_the_target_only_in_part_on_the_best_layer() {
    // tiny publishes two layers: the first (noisier) and the middle one.
    let r: Vec<[f64; 3]> = (0..2).map(|li| linear_r2(frozen_rows(li))).collect();
    eprintln!(
        "linear R², first and middle layer: {}",
        r.iter().map(|r| fmt(*r)).collect::<Vec<_>>().join(" | ")
    );
    for (k, v) in r[1].iter().enumerate() {
        assert!(
            (0.80..=0.90).contains(v),
            "coordinate {k}: linear R² {v:.3} outside [0.80, 0.90] ({})",
            fmt(r[1])
        );
    }
    assert!(
        mean(r[0]) < mean(r[1]) - 0.03,
        "the first layer is noisier: {} | {}",
        fmt(r[0]),
        fmt(r[1])
    );
}

/// The wide profiles hold what `tiny` holds and no more: their states embed the same latent in
/// D dimensions (`sim::hidden`), so a ridge probe on their middle layer reads about as much as
/// on tiny's at the same episode count — a little less, for the nuisance dimensions it must
/// learn to ignore. (A map straight into D let openvla's ridge read y at 0.96.) Measured, 600 /
/// 300 episodes, x / y / z: tiny 0.855 / 0.882 / 0.856, openvla 0.787 / 0.778 / 0.845, pi0
/// 0.798 / 0.801 / 0.845; scikit-learn's RidgeCV on openvla's full 4096 dimensions from a
/// `vigil sim --offline` log, 2000 training episodes: 0.872 / 0.879 / 0.839.
#[test]
fn the_wide_profiles_read_no_more_than_tiny() {
    let (train, test) = (600, 300);
    let r: Vec<[f64; 3]> = std::thread::scope(|s| {
        let runs: Vec<_> = ["tiny", "openvla", "pi0"]
            .map(|p| s.spawn(move || linear_r2(&rows(p, FROZEN, 1, train, test))))
            .into_iter()
            .collect();
        runs.into_iter().map(|h| h.join().expect("probe")).collect()
    });
    eprintln!(
        "middle layer, tiny | openvla | pi0: {}",
        r.iter().map(|r| fmt(*r)).collect::<Vec<_>>().join(" | ")
    );
    for (name, wide) in [("openvla", r[1]), ("pi0", r[2])] {
        for k in 0..3 {
            assert!(
                wide[k] <= r[0][k] + 0.03 && (0.70..=0.90).contains(&wide[k]),
                "{name} coordinate {k}: {} against tiny's {}",
                fmt(wide),
                fmt(r[0])
            );
        }
    }
}

/// A non-linear probe (a fixed-seed MLP, one tanh layer of 64) on the middle layer, with
/// enough episodes: 6000 training episodes, every fourth approach step (labels are per episode,
/// so more episodes matter more than more steps). Measured: linear 0.879 / 0.892 / 0.862, MLP
/// 0.973 / 0.969 / 0.983 (17 k rows); with 10 000 episodes every sixth step, MLP 0.980 / 0.977 /
/// 0.989.
#[test]
fn a_non_linear_probe_reads_it_nearly_all_with_enough_episodes() {
    let (train, test) = rows("tiny", FROZEN, 1, 6000, TEST);
    let train: Rows = train.into_iter().step_by(4).collect();
    let linear = linear_r2(&(train.clone(), test.clone()));
    let net = mlp::Mlp::fit(&train, 64, 40, 7).r2(&test);
    eprintln!(
        "{} rows: linear {} | MLP(64) {}",
        train.len(),
        fmt(linear),
        fmt(net)
    );
    for k in 0..3 {
        assert!(
            net[k] > 0.95 && net[k] > linear[k] + 0.05,
            "coordinate {k}: MLP {} vs linear {}",
            fmt(net),
            fmt(linear)
        );
    }
    assert!(mean(net) >= 0.97, "MLP {}", fmt(net));
}

#[test]
fn the_probe_curve_falls_with_the_hidden_noise() {
    let at = |noise: f32| {
        let d = Difficulty {
            hidden_noise: noise,
            ..FROZEN
        };
        linear_r2(&rows("tiny", d, 1, 500, 250))
    };
    let (low, frozen, high) = (
        at(0.0),
        at(FROZEN.hidden_noise),
        at(4.0 * FROZEN.hidden_noise),
    );
    eprintln!(
        "σ 0: {} | frozen: {} | 4×: {}",
        fmt(low),
        fmt(frozen),
        fmt(high)
    );
    assert!(
        mean(low) > mean(frozen) + 0.03 && mean(frozen) > mean(high) + 0.08,
        "σ 0 {} | frozen {} | 4× {}",
        fmt(low),
        fmt(frozen),
        fmt(high)
    );
    for k in 0..3 {
        assert!(
            low[k] > frozen[k] + 0.01 && frozen[k] > high[k] + 0.03,
            "coordinate {k}: σ 0 {} | frozen {} | 4× {}",
            fmt(low),
            fmt(frozen),
            fmt(high)
        );
    }
}
