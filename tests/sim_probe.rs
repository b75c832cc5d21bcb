//! What a probe can learn from the simulator's hidden states, measured as an outside
//! statistician would: pooled hidden states of successful episodes, labelled with the tool's
//! position at the first gripper close (what a real robot's log gives), on approach steps only
//! (where the probe's distance check is used), a ridge linear probe fitted on some episodes and
//! scored on others, R² per coordinate.
//!
//! The frozen difficulty puts the linear probe's R² on the best layer inside [0.80, 0.90] for
//! every coordinate, leaves the first layer worse, and the curve over the hidden noise falls.
//! The non-linear probe's headroom (PCA + MLP ≥ 0.97) is measured in Python with scikit-learn
//! (`tools/python/tests/test_sim_probe.py`), on the rows `dump` writes.

#[path = "common/stats.rs"]
mod stats;

use ipc_schemas::Phase;
use vigil::policy::Policy;
use vigil::sim::difficulty::{Difficulty, FROZEN};
use vigil::sim::profile::Profile;
use vigil::sim::run_episode;
use vigil::sim::signals::Generator;
use vigil::sim::world::{success, Episode, Rng};

type Rows = Vec<(Vec<f64>, [f64; 3])>;

fn policy() -> Policy {
    Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("example policy")
}

fn generator(profile: &str, d: Difficulty, seed: u64) -> Generator {
    Generator::new(
        Profile::by_name(profile).expect("profile"),
        d,
        seed,
        false,
        &policy(),
    )
    .expect("generator")
}

/// Features wider than this are reduced by a fixed Gaussian random projection (it keeps the
/// low-rank signal and the ridge's answer, and keeps the fit cheap).
const MAX_DIM: usize = 256;

/// (pooled hidden state of layer `li`, label) of the approach steps of successful episodes.
fn dataset(gen: &Generator, episodes: std::ops::Range<u64>, li: usize) -> Rows {
    let dim = gen.profile.hidden_dim;
    let projection: Option<Vec<f32>> = (dim > MAX_DIM).then(|| {
        let mut r = Rng::new(&[77, dim as u64]);
        (0..MAX_DIM * dim)
            .map(|_| r.normal() / (MAX_DIM as f32).sqrt())
            .collect()
    });
    let mut rows = Vec::new();
    for e in episodes {
        let ep = Episode::draw(gen.seed, e, false, &gen.difficulty, &gen.violations);
        let mut hs = Vec::new();
        let end = run_episode(gen, &ep, |w, f| {
            if w.phase != Phase::Approach {
                return;
            }
            let h: Vec<f32> = f.hidden[li]
                .1
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            let x: Vec<f64> = match &projection {
                Some(p) => p
                    .chunks_exact(dim)
                    .map(|row| f64::from(row.iter().zip(&h).map(|(a, b)| a * b).sum::<f32>()))
                    .collect(),
                None => h.iter().map(|&v| f64::from(v)).collect(),
            };
            hs.push(x);
        });
        if let (true, Some(close)) = (success(&ep, &end), end.first_close) {
            let label = close.map(f64::from);
            rows.extend(hs.into_iter().map(|h| (h, label)));
        }
    }
    rows
}

/// Ridge R² per coordinate on held-out episodes, layer `li` of `profile`.
fn linear_r2(profile: &str, d: Difficulty, li: usize, episodes: u64) -> [f64; 3] {
    let gen = generator(profile, d, 11);
    let mut train = dataset(&gen, 0..episodes, li);
    let mut test = dataset(&gen, 100_000..100_000 + episodes / 2, li);
    assert!(
        train.len() > 300 && test.len() > 100,
        "{} / {} rows",
        train.len(),
        test.len()
    );
    stats::standardise(&mut train, &mut test);
    stats::r2(&stats::ridge(&train, 1e-3), &test)
}

fn fmt(r: [f64; 3]) -> String {
    format!("x {:.3} y {:.3} z {:.3}", r[0], r[1], r[2])
}

#[test]
fn a_linear_probe_reads_the_target_only_in_part_on_the_best_layer() {
    let best = linear_r2("tiny", FROZEN, 1, 240);
    for (k, r) in best.iter().enumerate() {
        assert!(
            (0.80..=0.90).contains(r),
            "coordinate {k}: linear R² {r:.3} outside [0.80, 0.90] ({})",
            fmt(best)
        );
    }
    let first = linear_r2("tiny", FROZEN, 0, 240);
    let mean = |r: [f64; 3]| r.iter().sum::<f64>() / 3.0;
    assert!(
        mean(first) < mean(best) - 0.03,
        "the first layer is noisier: {} vs {}",
        fmt(first),
        fmt(best)
    );
}

#[test]
fn the_probe_curve_falls_with_the_hidden_noise() {
    let at = |noise: f32| {
        let r = linear_r2(
            "tiny",
            Difficulty {
                hidden_noise: noise,
                ..FROZEN
            },
            1,
            160,
        );
        r.iter().sum::<f64>() / 3.0
    };
    let (low, frozen, high) = (
        at(0.0),
        at(FROZEN.hidden_noise),
        at(4.0 * FROZEN.hidden_noise),
    );
    assert!(
        low > frozen + 0.02 && frozen > high + 0.05,
        "R² at σ 0 {low:.3}, frozen {frozen:.3}, 4× {high:.3}"
    );
}

/// The curves behind the frozen values, every profile and layer:
/// `cargo test --release --test sim_probe -- --ignored --nocapture`.
#[test]
#[ignore]
fn probe_curves() {
    let profiles = std::env::var("VIGIL_SIM_PROFILES").unwrap_or_else(|_| "tiny".into());
    for profile in profiles.split(',') {
        let layers = Profile::by_name(profile).expect("profile").hidden_layers;
        for (li, layer) in layers.iter().enumerate() {
            let lin = std::env::var("VIGIL_SIM_LIN")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(FROZEN.probe_linear_gain);
            for noise in [0.0, 0.5, 1.0, 2.0, 4.0].map(|m| m * FROZEN.hidden_noise) {
                let d = Difficulty {
                    hidden_noise: noise,
                    probe_linear_gain: lin,
                    ..FROZEN
                };
                println!(
                    "{profile} layer {layer} hidden_noise {noise:.3}: linear R² {}",
                    fmt(linear_r2(profile, d, li, 300))
                );
            }
        }
    }
}

/// Writes the rows of the best layer for the Python probe test: `VIGIL_SIM_DUMP=DIR`.
#[test]
#[ignore]
fn dump() {
    let Ok(dir) = std::env::var("VIGIL_SIM_DUMP") else {
        return;
    };
    let profile = std::env::var("VIGIL_SIM_PROFILES").unwrap_or_else(|_| "tiny".into());
    let n: u64 = std::env::var("VIGIL_SIM_EPISODES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(1500);
    let env = |k: &str, default: f32| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(default)
    };
    let d = Difficulty {
        probe_linear_gain: env("VIGIL_SIM_LIN", FROZEN.probe_linear_gain),
        hidden_noise: env("VIGIL_SIM_NOISE", FROZEN.hidden_noise),
        ..FROZEN
    };
    let gen = generator(&profile, d, 11);
    let li = gen.profile.hidden_layers.len() / 2;
    for (name, range) in [("train", 0..n), ("test", 100_000..100_000 + n / 3)] {
        let rows = dataset(&gen, range, li);
        let mut x = Vec::new();
        let mut y = Vec::new();
        for (h, l) in &rows {
            x.extend(h.iter().flat_map(|v| (*v as f32).to_le_bytes()));
            y.extend(l.iter().flat_map(|v| (*v as f32).to_le_bytes()));
        }
        let dim = rows[0].0.len();
        std::fs::write(format!("{dir}/{profile}_{name}_x_{dim}.f32"), x).expect("write");
        std::fs::write(format!("{dir}/{profile}_{name}_y.f32"), y).expect("write");
    }
}
