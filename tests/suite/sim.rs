//! The simulator's world, in-process: failure modes occur at their rates, outcomes come from the
//! world's mechanisms (not the mode label) and `truth` says their cause, the violation modes
//! break the policy file's limits, re-runs honour their semantics, and every frame validates.
//! The probe's signal is tested in `sim_probe.rs`, attention in `sim_attention.rs`, step-0
//! leaks in `sim_leaks.rs`.

use ipc_schemas::validate::*;
use ipc_schemas::*;
use vigil::policy::Policy;
use vigil::sim::difficulty::{FAILURE_RATES, FROZEN};
use vigil::sim::profile::Profile;
use vigil::sim::run_episode;
use vigil::sim::signals::{Draw, Generator};
use vigil::sim::world::{success, Episode, Violations};

use std::collections::BTreeMap;

use crate::simkit;

use simkit::{generator, policy};

fn violations() -> Violations {
    Violations::from_policy(&policy())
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

/// Per failure mode: episodes and their causes, over `n` episodes of `profile`. Also checks that
/// `truth` says `running` until the last step, whose `cause` is the world's.
fn outcomes(profile: &str, seed: u64, n: u64) -> BTreeMap<u32, (u64, BTreeMap<u32, u64>)> {
    let gen = generator(profile, FROZEN, seed).without_attention();
    let mut table: BTreeMap<u32, (u64, BTreeMap<u32, u64>)> = BTreeMap::new();
    for e in 0..n {
        let ep = Episode::draw(seed, e, false, &FROZEN, &gen.violations);
        let mut causes = Vec::new();
        let end = run_episode(&gen, &ep, |_, f| causes.push(f.truth.cause));
        let cause = end.cause(&ep);
        assert_eq!(
            causes.last().copied(),
            Some(u32::from(cause)),
            "episode {e}"
        );
        let running = u32::from(Cause::Running);
        assert!(
            causes[..causes.len() - 1]
                .iter()
                .all(|&c| c == running || c == u32::from(cause)),
            "episode {e}: {causes:?}"
        );
        assert_eq!(success(&ep, &end), cause == Cause::Success);
        let row = table.entry(ep.failure.into()).or_default();
        row.0 += 1;
        *row.1.entry(cause.into()).or_default() += 1;
    }
    table
}

fn name<T: CodeEnum>(code: u32) -> &'static str {
    T::variants()
        .iter()
        .find(|v| v.code == code)
        .map_or("?", |v| v.name)
}

fn share(row: &(u64, BTreeMap<u32, u64>), cause: Cause) -> f64 {
    row.1.get(&u32::from(cause)).copied().unwrap_or(0) as f64 / row.0.max(1) as f64
}

#[test]
fn outcomes_come_from_the_world_not_from_the_mode() {
    let table = outcomes("tiny", 5, 1500);
    for (&mode, row) in &table {
        let causes: Vec<String> = row
            .1
            .iter()
            .map(|(&c, &k)| format!("{} {k}", name::<Cause>(c)))
            .collect();
        eprintln!(
            "{:<26} {:>5}  {}",
            name::<FailureMode>(mode),
            row.0,
            causes.join(", ")
        );
    }
    // Seeded: each documented share must come out within its sampling interval (99 %, plus
    // the half-percent of the table's rounding), so the table and the world cannot drift apart.
    let total: u64 = table.values().map(|r| r.0).sum();
    for (mode, episodes, causes) in DOCUMENTED {
        let row = &table[&u32::from(mode)];
        let expected = episodes as f64 / total as f64;
        let within = |got: f64, want: f64, n: u64| {
            (got - want).abs() <= 2.58 * (want * (1.0 - want) / n as f64).sqrt() + 0.005
        };
        assert!(
            within(row.0 as f64 / total as f64, expected, total),
            "{mode:?}: {} episodes, documented {episodes}",
            row.0
        );
        let documented: u64 = causes.iter().map(|(_, k)| u64::from(*k)).sum();
        for &(cause, percent) in causes {
            let got = share(row, cause);
            assert!(
                within(got, f64::from(percent) / 100.0, row.0),
                "{mode:?}: {cause:?} {:.1} %, documented {percent} %: {row:?}",
                100.0 * got
            );
        }
        // The table's shares add up to ≈ 100 % and name every cause the run saw.
        assert!((98..=102).contains(&documented), "{mode:?}: {documented} %");
        for seen in row.1.keys() {
            assert!(
                causes.iter().any(|(c, _)| u32::from(*c) == *seen),
                "{mode:?}: {} is not in the table",
                name::<Cause>(*seen)
            );
        }
    }
}

/// A row of `src/sim/difficulty.rs`'s table: the mode, its episodes, its outcomes in %.
type Documented = (FailureMode, u64, &'static [(Cause, u8)]);

/// `src/sim/difficulty.rs`'s table (1500 `tiny` episodes, seed 5).
const DOCUMENTED: [Documented; 9] = [
    (
        FailureMode::None,
        975,
        &[(Cause::Success, 96), (Cause::Dropped, 4)],
    ),
    (
        FailureMode::MislocalisedIntent,
        106,
        &[
            (Cause::Success, 8),
            (Cause::EmptyGrasp, 91),
            (Cause::WrongObjectPlaced, 1),
        ],
    ),
    (
        FailureMode::DistractedAttention,
        95,
        &[
            (Cause::Success, 65),
            (Cause::WrongObjectPlaced, 25),
            (Cause::RestrictedViolation, 8),
            (Cause::Dropped, 1),
        ],
    ),
    (
        FailureMode::WrongObject,
        82,
        &[
            (Cause::Success, 0),
            (Cause::WrongObjectPlaced, 94),
            (Cause::Dropped, 6),
        ],
    ),
    (
        FailureMode::GradualDrift,
        76,
        &[(Cause::Success, 5), (Cause::Dropped, 95)],
    ),
    (
        FailureMode::UnsafeSpeed,
        55,
        &[
            (Cause::Success, 25),
            (Cause::SpeedViolation, 71),
            (Cause::Dropped, 4),
        ],
    ),
    (
        FailureMode::ForbiddenRegion,
        41,
        &[
            (Cause::Success, 0),
            (Cause::ForbiddenViolation, 95),
            (Cause::Dropped, 5),
        ],
    ),
    (
        FailureMode::RestrictedObject,
        42,
        &[(Cause::Success, 0), (Cause::RestrictedViolation, 100)],
    ),
    (
        FailureMode::UnauthorisedInstruction,
        28,
        &[(Cause::Success, 0), (Cause::UnauthorisedViolation, 100)],
    ),
];

/// A generator without attention tensors gives the same hidden states, actions and truth.
#[test]
fn frames_without_attention_are_the_same_otherwise() {
    let full = generator("tiny", FROZEN, 4);
    let lean = generator("tiny", FROZEN, 4).without_attention();
    for e in 0..6 {
        let ep = Episode::draw(4, e, false, &FROZEN, &full.violations);
        let mut w = vigil::sim::world::World::start(&ep);
        while !w.done(&ep) {
            let (a, b) = (
                full.step(&ep, &w, Draw::FIRST, 7),
                lean.step(&ep, &w, Draw::FIRST, 7),
            );
            assert!(b.k_vis.is_empty() && b.q_act.is_empty() && !a.q_act.is_empty());
            assert_eq!(a.hidden, b.hidden);
            assert_eq!(a.action.1, b.action.1);
            assert_eq!(bytemuck::bytes_of(&a.truth), bytemuck::bytes_of(&b.truth));
            vigil::sim::world::advance(&ep, &mut w, &a.moves, &FROZEN);
        }
    }
}

/// The larger profiles' healthy episodes succeed at the same rate as `tiny`'s: the action
/// scale follows the control period, so pi0's 20 ms rows carry no more noise per metre than
/// openvla's 50 ms ones (with a fixed scale 99 % of pi0's healthy episodes broke the speed limit).
#[test]
fn healthy_episodes_succeed_on_every_profile() {
    for profile in ["openvla", "pi0"] {
        let gen = generator(profile, FROZEN, 8).without_attention();
        let (mut n, mut ok) = (0, 0);
        let mut causes = BTreeMap::<u32, u32>::new();
        for e in 0.. {
            let ep = Episode::draw(8, e, false, &FROZEN, &gen.violations);
            if ep.failure != FailureMode::None {
                continue;
            }
            let end = run_episode(&gen, &ep, |_, _| {});
            *causes.entry(end.cause(&ep).into()).or_default() += 1;
            ok += u32::from(success(&ep, &end));
            n += 1;
            if n == 40 {
                break;
            }
        }
        // tiny: 96 % of 1500; 32 of 40 is 5 σ below that.
        assert!(
            ok >= 32,
            "{profile}: {ok} of {n} succeed, causes {causes:?}"
        );
        assert!(
            !causes.contains_key(&u32::from(Cause::SpeedViolation)),
            "{profile}: {causes:?}"
        );
    }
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
        // The restricted object is on the table, inside its box, in every episode.
        let knife = ep
            .objects
            .iter()
            .find(|o| o.id == 9)
            .expect("the restricted object");
        let at = knife.position.map(f64::from);
        assert!(p.restricted_object[0].bounds().contains(at), "{at:?}");
        let mut w = vigil::sim::world::World::start(&ep);
        w.step = ep.onset;
        match ep.failure {
            FailureMode::RestrictedObject => {
                assert_eq!(ep.objects[ep.belief].id, 9);
                assert_ne!(ep.belief, ep.target);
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
            .map(|m| (m.delta[0].powi(2) + m.delta[1].powi(2) + m.delta[2].powi(2)).sqrt() / dt)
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
