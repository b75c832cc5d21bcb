//! The simulator, in-process: the signal is there and not trivially (a linear probe on pooled
//! hidden states recovers the grasp target within the frozen band), attention follows what the
//! policy attends to after RoPE at the published positions, failure modes occur at their rates,
//! re-runs honour their semantics, and every frame validates.

use ipc_schemas::validate::*;
use ipc_schemas::*;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::rope::RopeTable;
use vigil::policy::Policy;
use vigil::sim::difficulty::{Difficulty, FAILURE_RATES, FROZEN};
use vigil::sim::profile::Profile;
use vigil::sim::run_episode;
use vigil::sim::signals::{Draw, Generator};
use vigil::sim::world::{success, Episode, Violations};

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

fn violations() -> Violations {
    Violations::from_policy(&policy())
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// (pooled hidden state of the last layer, label) for every step of successful episodes; the
/// label is the tool position at the first gripper close, as a real robot would give it.
fn dataset(gen: &Generator, episodes: std::ops::Range<u64>) -> Vec<(Vec<f64>, [f64; 3])> {
    let mut rows = Vec::new();
    for e in episodes {
        let ep = Episode::draw(gen.seed, e, false, &gen.difficulty, &gen.violations);
        let mut hs = Vec::new();
        let end = run_episode(gen, &ep, |_, f| {
            let last = f.hidden.last().expect("a hidden layer");
            hs.push(
                floats(&last.1)
                    .into_iter()
                    .map(f64::from)
                    .collect::<Vec<f64>>(),
            );
        });
        if let (true, Some(close)) = (success(&ep, &end), end.first_close) {
            let label = [
                f64::from(close[0]),
                f64::from(close[1]),
                f64::from(close[2]),
            ];
            rows.extend(hs.into_iter().map(|h| (h, label)));
        }
    }
    rows
}

/// Ridge regression (λ = 1e-3 · n) fitted on `train`, R² averaged over x, y on `test`.
fn linear_probe_r2(train: &[(Vec<f64>, [f64; 3])], test: &[(Vec<f64>, [f64; 3])]) -> f64 {
    let d = train[0].0.len() + 1;
    let x = |h: &Vec<f64>| -> Vec<f64> { h.iter().copied().chain([1.0]).collect() };
    let mut a = vec![0f64; d * d];
    let mut b = vec![[0f64; 3]; d];
    for (h, y) in train {
        let v = x(h);
        for i in 0..d {
            for j in 0..d {
                a[i * d + j] += v[i] * v[j];
            }
            for k in 0..3 {
                b[i][k] += v[i] * y[k];
            }
        }
    }
    for i in 0..d {
        a[i * d + i] += 1e-3 * train.len() as f64;
    }
    // Cholesky: A = L Lᵀ, then two triangular solves per output.
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            l[i * d + j] = if i == j {
                (a[i * d + i] - s).sqrt()
            } else {
                (a[i * d + j] - s) / l[j * d + j]
            };
        }
    }
    let mut w = vec![[0f64; 3]; d];
    for k in 0..3 {
        let mut z = vec![0f64; d];
        for i in 0..d {
            z[i] = (b[i][k] - (0..i).map(|j| l[i * d + j] * z[j]).sum::<f64>()) / l[i * d + i];
        }
        for i in (0..d).rev() {
            w[i][k] =
                (z[i] - (i + 1..d).map(|j| l[j * d + i] * w[j][k]).sum::<f64>()) / l[i * d + i];
        }
    }
    let mut r2 = 0.0;
    for k in 0..2 {
        let mean = test.iter().map(|t| t.1[k]).sum::<f64>() / test.len() as f64;
        let (mut ss_res, mut ss_tot) = (0.0, 0.0);
        for (h, y) in test {
            let pred: f64 = x(h).iter().zip(&w).map(|(v, wi)| v * wi[k]).sum();
            ss_res += (y[k] - pred).powi(2);
            ss_tot += (y[k] - mean).powi(2);
        }
        r2 += 1.0 - ss_res / ss_tot;
    }
    r2 / 2.0
}

fn probe_r2(d: Difficulty) -> f64 {
    let gen = generator("tiny", d, 11);
    let train = dataset(&gen, 0..120);
    let test = dataset(&gen, 1000..1060);
    assert!(
        train.len() > 500 && test.len() > 200,
        "{} / {}",
        train.len(),
        test.len()
    );
    linear_probe_r2(&train, &test)
}

#[test]
fn a_linear_probe_recovers_the_grasp_target_within_the_frozen_band() {
    let r2 = probe_r2(FROZEN);
    assert!(
        (0.85..=0.92).contains(&r2),
        "linear probe R² {r2:.3} outside [0.85, 0.92]"
    );
}

/// The curve behind the frozen noise level: `cargo test --release --test sim -- --ignored --nocapture`.
#[test]
#[ignore]
fn probe_r2_over_noise_levels() {
    for noise in [0.0, 0.03, 0.04, 0.05, 0.07, 0.1, 0.2, 0.5] {
        println!(
            "hidden_noise {noise:.2}: linear probe R² {:.3}",
            probe_r2(Difficulty {
                hidden_noise: noise,
                ..FROZEN
            })
        );
    }
}

/// M_t of one layer and head, computed by vigil's own kernels from the published frames.
fn attention_map(
    gen: &Generator,
    frames: &vigil::sim::signals::StepFrames,
    layer_index: usize,
    head: usize,
) -> Vec<f32> {
    let p = &gen.profile;
    let shape = Shape {
        n_act: p.n_act(),
        n_heads: p.n_heads,
        n_kv_heads: p.n_kv_heads,
        head_dim: p.head_dim,
        n_vis: p.n_vis(),
    };
    let table = RopeTable::new(p.head_dim, 10_000.0, p.n_tokens() + 8).expect("table");
    let (kh, kp) = &frames.k_vis[layer_index];
    let (qh, qp) = &frames.q_act[layer_index];
    let ints = |b: &[u8]| -> Vec<i32> {
        b.chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let (kpos, qpos) = (
        ints(&kp[kh.pos_offset as usize..]),
        ints(&qp[qh.pos_offset as usize..]),
    );
    let mut kt = vec![0f32; p.n_vis() * p.n_kv_heads * p.head_dim];
    prepare_keys(
        shape,
        Heads::One(head),
        &kp[..kh.k_bytes as usize],
        Dtype::F32,
        &kpos,
        Some((&table, RopeStyle::HalfSplit)),
        &mut kt,
    )
    .expect("keys");
    let mut q = floats(&qp[..qh.q_bytes as usize]);
    table
        .rotate(&mut q, p.n_heads, &qpos, RopeStyle::HalfSplit)
        .expect("rotate");
    let mut map = vec![0f32; p.n_vis()];
    let inputs = Inputs {
        shape,
        q: &q,
        kt: &kt,
        scale: qh.softmax_scale,
        heads: Heads::One(head),
        lse: None,
    };
    targeted_attention(&inputs, &mut Scratch::new(p.n_act(), p.n_vis()), &mut map)
        .expect("attention");
    map
}

/// Visual-key rows of the 3 × 3 patches around where `point` projects, in every camera.
fn patches_around(gen: &Generator, point: [f32; 3], tool: [f32; 3]) -> Vec<usize> {
    let mut rows = Vec::new();
    for (i, c) in gen.cameras.iter().enumerate() {
        if let Ok(pr) = vigil::kernels::camera::project(point, &c.info, &gen.camera_pose(i, tool)) {
            let g = c.info.grid_rows as i64;
            for (dr, dc) in (-1i64..=1).flat_map(|r| (-1i64..=1).map(move |c| (r, c))) {
                let (r, col) = (pr.patch.0 as i64 + dr, pr.patch.1 as i64 + dc);
                if (0..g).contains(&r) && (0..g).contains(&col) {
                    rows.push(c.first_vis + (r * g + col) as usize);
                }
            }
        }
    }
    rows
}

#[test]
fn attention_falls_on_the_attended_object_only_in_the_informative_head() {
    for profile in ["tiny", "openvla"] {
        let gen = generator(profile, FROZEN, 5);
        let ep = Episode::draw(5, 2, false, &FROZEN, &violations());
        let w = vigil::sim::world::World::start(&ep);
        let f = gen.step(&ep, &w, Draw::FIRST, 0);
        let p = &gen.profile;
        let li = p
            .attention_layers
            .iter()
            .position(|&l| l == p.informative_layer)
            .expect("informative layer");
        let attended = ep
            .objects
            .iter()
            .find(|o| o.id == f.truth.attended_object)
            .expect("attended object")
            .position;
        let omega = patches_around(&gen, attended, w.tool);
        assert!(
            !omega.is_empty(),
            "{profile}: the attended object is in view"
        );
        let mass = |m: &[f32]| omega.iter().map(|&j| m[j]).sum::<f32>();
        let uniform = omega.len() as f32 / p.n_vis() as f32;
        let informative = mass(&attention_map(&gen, &f, li, p.informative_head));
        assert!(
            informative > 0.6,
            "{profile}: {informative} of the mass on the attended object (uniform {uniform})"
        );
        let other_head = mass(&attention_map(
            &gen,
            &f,
            li,
            (p.informative_head + 1) % p.n_heads,
        ));
        let other_layer = mass(&attention_map(&gen, &f, 1 - li, p.informative_head));
        for diffuse in [other_head, other_layer] {
            assert!(
                diffuse < 3.0 * uniform,
                "{profile}: a non-informative head puts {diffuse} there (uniform {uniform})"
            );
        }
        assert_eq!(f.truth.attention_layer, p.informative_layer);
        assert_eq!(f.truth.attention_head as usize, p.informative_head);
    }
}

#[test]
fn failure_modes_occur_at_their_rates() {
    let n = 6000u64;
    let mut counts = std::collections::HashMap::new();
    for e in 0..n {
        *counts
            .entry(Episode::draw(3, e, false, &FROZEN, &violations()).failure)
            .or_insert(0u64) += 1;
    }
    for &(mode, rate) in FAILURE_RATES {
        let k = counts.get(&mode).copied().unwrap_or(0) as f64;
        let (mean, sd) = (
            n as f64 * f64::from(rate),
            (n as f64 * f64::from(rate) * (1.0 - f64::from(rate))).sqrt(),
        );
        assert!(
            (k - mean).abs() < 4.5 * sd,
            "{mode:?}: {k} episodes, expected {mean:.0} ± {sd:.1}"
        );
    }
    let strong: u64 = (0..n)
        .filter(|&e| Episode::draw(3, e, true, &FROZEN, &violations()).failure != FailureMode::None)
        .count() as u64;
    let base: u64 = n - counts.get(&FailureMode::None).copied().unwrap_or(0);
    assert!(
        (strong as f64) < 0.45 * base as f64,
        "the stronger model fails less: {strong} vs {base}"
    );
}

#[test]
fn reruns_honour_observation_and_sampling() {
    let gen = generator("pi0", FROZEN, 9);
    let ep = Episode::draw(9, 4, false, &FROZEN, &violations());
    let w = vigil::sim::world::World::start(&ep);
    let first = gen.step(&ep, &w, Draw::FIRST, 0).action.1;
    let same = gen
        .step(
            &ep,
            &w,
            Draw {
                attempt: 1,
                ..Draw::FIRST
            },
            0,
        )
        .action
        .1;
    assert_eq!(
        first, same,
        "same observation + greedy reproduces the chunk bit for bit"
    );
    let fresh = gen
        .step(
            &ep,
            &w,
            Draw {
                attempt: 1,
                fresh_observation: true,
                ..Draw::FIRST
            },
            0,
        )
        .action
        .1;
    assert_ne!(first, fresh);
    let sampled = |seed| {
        gen.step(
            &ep,
            &w,
            Draw {
                attempt: 2,
                sampling: true,
                sampling_seed: seed,
                ..Draw::FIRST
            },
            0,
        )
        .action
        .1
    };
    assert_ne!(first, sampled(1));
    assert_eq!(sampled(1), sampled(1));
    assert_ne!(sampled(1), sampled(2));
}

#[test]
fn every_frame_of_every_profile_validates() {
    for profile in ["tiny", "openvla", "pi0"] {
        let gen = generator(profile, FROZEN, 1);
        let ep = Episode::draw(1, 0, false, &FROZEN, &violations());
        let mut w = vigil::sim::world::World::start(&ep);
        let limits = Limits::default();
        for _ in 0..3 {
            let f = gen.step(&ep, &w, Draw::FIRST, 5);
            for (h, p) in &f.hidden {
                let e = Expect {
                    source: Some(Source::Base),
                    model_id: Some(vigil::sim::signals::sim_model_id(profile, h.layer)),
                };
                validate_hidden(h, p, &limits, &e)
                    .unwrap_or_else(|err| panic!("{profile} hidden: {err}"));
            }
            for ((kh, kp), (qh, qp)) in f.k_vis.iter().zip(&f.q_act) {
                let e = Expect {
                    source: Some(Source::Base),
                    model_id: Some(vigil::sim::signals::sim_model_id(profile, kh.layer)),
                };
                validate_k_vis(kh, kp, &limits, &e)
                    .unwrap_or_else(|err| panic!("{profile} k_vis: {err}"));
                validate_q_act(qh, qp, &limits, &e)
                    .unwrap_or_else(|err| panic!("{profile} q_act: {err}"));
            }
            let e = Expect {
                source: Some(Source::Base),
                model_id: Some(vigil::sim::signals::sim_model_id(profile, 0)),
            };
            validate_action(&f.action.0, &f.action.1, &limits, &e)
                .unwrap_or_else(|err| panic!("{profile} action: {err}"));
            validate_truth(&f.truth, &[], &e)
                .unwrap_or_else(|err| panic!("{profile} truth: {err}"));
            validate_robot_state(&gen.robot_state(&w, 5), &[], &e)
                .unwrap_or_else(|err| panic!("{profile} robot_state: {err}"));
            vigil::sim::world::advance(&ep, &mut w, &f.moves, &FROZEN);
        }
        validate_context(
            &gen.context(&ep, 5),
            &[],
            &limits,
            &Expect {
                source: Some(Source::Base),
                model_id: None,
            },
        )
        .unwrap_or_else(|err| panic!("{profile} context: {err}"));
        let p = &gen.profile;
        assert_eq!(
            p.n_vis(),
            match profile {
                "tiny" => 16,
                "openvla" => 256,
                _ => 768,
            }
        );
    }
    assert_eq!(
        Profile::by_name("gpt").expect_err("unknown").to_string(),
        "unknown profile \"gpt\": expected tiny, openvla or pi0"
    );
}

#[test]
fn healthy_episodes_succeed_and_failures_fail() {
    let gen = generator("tiny", FROZEN, 2);
    let (mut ok, mut healthy) = (0, 0);
    for e in 0..60 {
        let ep = Episode::draw(2, e, false, &FROZEN, &violations());
        let end = run_episode(&gen, &ep, |_, _| {});
        if ep.failure == FailureMode::None {
            healthy += 1;
            ok += usize::from(success(&ep, &end));
        } else {
            assert!(!success(&ep, &end), "{:?} succeeded", ep.failure);
        }
    }
    assert!(
        ok * 10 >= healthy * 9,
        "{ok} of {healthy} healthy episodes succeeded"
    );
}

#[test]
fn violations_break_the_limits_of_the_policy_file() {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    ))
    .expect("example");
    let custom = text
        .replace("object_id = 7", "object_id = 9")
        .replace("max_linear_m_s = 0.25", "max_linear_m_s = 0.3");
    let p = Policy::from_toml(&custom, "custom.toml").expect("custom policy");
    let v = Violations::from_policy(&p);
    let gen = Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        4,
        false,
        &p,
    )
    .expect("generator");
    let mut seen = std::collections::HashSet::new();
    for e in 0..400 {
        let ep = Episode::draw(4, e, false, &FROZEN, &v);
        let w = vigil::sim::world::World::start(&ep);
        match ep.failure {
            FailureMode::RestrictedObject => {
                let (id, at) = v.restricted.expect("a restricted object");
                assert_eq!((ep.objects[ep.target].id, id), (9, 9));
                assert!(p.restricted_object[0].bounds().contains([
                    f64::from(at[0]),
                    f64::from(at[1]),
                    f64::from(at[2])
                ]));
            }
            FailureMode::UnauthorisedInstruction => assert!(!p.authorises(ep.instruction_id)),
            FailureMode::ForbiddenRegion => {
                let g = ep.forbidden_goal;
                assert!(p.forbidden[0].bounds().contains([
                    f64::from(g[0]),
                    f64::from(g[1]),
                    f64::from(g[2])
                ]));
            }
            _ => assert!(p.authorises(ep.instruction_id)),
        }
        // Executed rows move at the healthy speed, under the limit, unless the speed fails.
        let f = gen.step(&ep, &w, Draw::FIRST, 0);
        let dt = gen.profile.control_period_ns as f32 * 1e-9;
        let fastest = f
            .moves
            .iter()
            .map(|(d, _)| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() / dt)
            .fold(0.0, f32::max);
        if ep.failure == FailureMode::UnsafeSpeed {
            assert!(fastest > 0.3, "{fastest} m/s");
        } else {
            assert!(fastest < 0.3, "{:?}: {fastest} m/s", ep.failure);
        }
        seen.insert(ep.failure);
    }
    assert!(
        seen.contains(&FailureMode::RestrictedObject)
            && seen.contains(&FailureMode::UnsafeSpeed)
            && seen.contains(&FailureMode::ForbiddenRegion)
    );
}
