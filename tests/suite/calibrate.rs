//! `vigil calibrate` from recorded logs, end to end: the simulator's episodes written to a log
//! with `--tensors all`, replayed through the monitors (`vigil replay --out`), calibrated from
//! that log — the same thresholds as the in-process `--sim` path gives on the same episodes
//! (one fitting over two sources of the same frames) — then a monitor loaded with them, as the
//! sidecar loads them, holds the promised rates on fresh episodes of another seed. Bad input
//! (not a log, a log without results, mixed models, α outside (0, 1), too few episodes) is a
//! usage error that says what is needed.

#![cfg(feature = "heads")]

use std::path::Path;

use ipc_schemas::{MonitorHeader, Source, Validity};
use serde_json::Value;
use vigil::heads::Backend;
use vigil::offline::in_process::InProcessRun;
use vigil::policy::Policy;
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::{MapView, Monitor, ResultSink, Settings, Timing};
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

use crate::closed_loop::MODELS;
use crate::common::Env;

const SEED: &str = "8181";
const EPISODES: &str = "160";

fn ok(env: &Env, args: &[&str]) -> String {
    let o = env.vigil(args).output().expect("run");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn usage_error(env: &Env, args: &[&str], says: &str) {
    let o = env.vigil(args).output().expect("run");
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert!(err.contains(says), "{args:?} should say {says:?}: {err}");
}

/// A simulated log of `episodes`, replayed: the replay's log (results, truth, outcomes).
fn replayed(env: &Env, profile: &str, episodes: &str, seed: &str) -> String {
    let raw = format!("{}/{profile}-{seed}.mcap", env.root);
    let out = format!("{}/{profile}-{seed}-replayed.mcap", env.root);
    ok(
        env,
        &[
            "sim",
            "--offline",
            "--profile",
            profile,
            "--episodes",
            episodes,
            "--seed",
            seed,
            "--tensors",
            "all",
            "--out",
            &raw,
        ],
    );
    ok(
        env,
        &["replay", &raw, "--models", MODELS, "--out", &out, "--json"],
    );
    out
}

fn thresholds(path: &str) -> Value {
    let text = std::fs::read_to_string(path).expect("thresholds");
    let v: toml::Value = toml::from_str(&text).expect("TOML");
    serde_json::to_value(v).expect("JSON")
}

#[test]
fn thresholds_from_a_replayed_log_equal_the_in_process_ones_and_hold_on_fresh_episodes() {
    let env = Env::new("calibrate_logs");
    std::fs::create_dir_all(&env.root).expect("root");
    let log = replayed(&env, "tiny", EPISODES, SEED);
    let (from_log, from_sim) = (
        format!("{}/log.toml", env.root),
        format!("{}/sim.toml", env.root),
    );
    let plots = format!("{}/plots", env.root);
    let common = [
        "--models",
        MODELS,
        "--alpha",
        "0.3",
        "--miss",
        "0.3",
        "--safe-rule",
        "band",
    ];
    let mut args = vec![
        "calibrate",
        &log,
        "--holdout",
        "0",
        "--out",
        &from_log,
        "--plots",
        &plots,
        "--json",
    ];
    args.extend(common);
    let report: Value = serde_json::from_str(ok(&env, &args).trim()).expect("report");
    let mut args = vec![
        "calibrate",
        "--sim",
        "tiny",
        "--episodes",
        EPISODES,
        "--eval-episodes",
        "0",
        "--seed",
        SEED,
        "--out",
        &from_sim,
    ];
    args.extend(common);
    ok(&env, &args);
    // The same frames, scored by replay from a log or in-process: the same thresholds, bit
    // for bit (the recipes differ: the data's run names and the command).
    let (a, b) = (thresholds(&from_log), thresholds(&from_sim));
    assert_eq!(a["thresholds"], b["thresholds"], "log {a} sim {b}");
    assert_eq!(a["recipe"]["clean_episodes"], b["recipe"]["clean_episodes"]);
    assert_eq!(a["recipe"]["methods"]["min_lift"], "conformal_risk_control");
    assert_eq!(
        a["recipe"]["methods"]["safe_alarm"],
        "split_conformal_episode_extreme"
    );
    assert_eq!(a["recipe"]["data_hash"], report["calibration"]["data_hash"]);
    assert!(!a["thresholds"]["safe_band"]
        .as_array()
        .expect("band")
        .is_empty());
    // The miss side is reported, from the failed episodes.
    for t in report["triggers"].as_array().expect("triggers") {
        assert!(t["miss"]["episodes"].as_u64().unwrap_or(0) > 10, "{t}");
    }
    // Plots render: every chart in both formats, the PNG of its stated size.
    for name in [
        "roc",
        "safe_over_time",
        "hist_min_lift",
        "hist_probe_approach_m",
    ] {
        let svg = std::fs::read_to_string(format!("{plots}/{name}.svg")).expect("svg");
        assert!(
            svg.starts_with("<svg") && svg.contains("<polyline"),
            "{name}"
        );
        let png = std::fs::read(format!("{plots}/{name}.png")).expect("png");
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{name}");
        let w = u32::from_be_bytes([png[16], png[17], png[18], png[19]]);
        let h = u32::from_be_bytes([png[20], png[21], png[22], png[23]]);
        assert_eq!((w, h), (900, 520), "{name}");
    }
    fresh_episodes_hold_the_rates(Path::new(&from_log), &report);
}

#[derive(Default)]
struct Results(Vec<MonitorHeader>);

impl ResultSink for Results {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        self.0.push(*r);
    }
}

/// A monitor with the thresholds loaded as the sidecar loads them, over 400 fresh episodes:
/// the attention trigger's mean per-step rate on clean episodes within its level (½ of α =
/// 0.15) and the SAFE band's clean episode alarm rate within α_episode = 0.3, up to sampling
/// error and the spread of one calibration draw of ≈ 100 clean episodes.
fn fresh_episodes_hold_the_rates(path: &Path, report: &Value) {
    let models = Models::load(
        Path::new(MODELS),
        &Backend::Tract,
        Source::Base,
        SafeHead::Lstm,
    )
    .expect("models");
    let th = ThresholdsFile::load(path, &models).expect("the sidecar's loader takes the file");
    let policy =
        Policy::from_toml(crate::router_support::POLICY, "policy.example.toml").expect("policy");
    let gen = Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        9191,
        false,
        &policy,
    )
    .expect("generator");
    let mut run = InProcessRun::new(&gen, 9191);
    let mut monitor = Monitor::new(
        models,
        th.thresholds,
        Settings::default(),
        run.clock.clone(),
    );
    let (mut rates, mut clean, mut alarmed) = (Vec::new(), 0u64, 0u64);
    for e in 0..400 {
        let mut sink = Results::default();
        let r = run.episode(&mut monitor, e, &mut sink);
        if !(r.success && r.episode.failure.as_str() == "none") {
            continue;
        }
        clean += 1;
        alarmed += u64::from(sink.0.iter().any(|m| m.safe_alarm != 0));
        let eligible: Vec<&MonitorHeader> = sink
            .0
            .iter()
            .filter(|m| {
                m.valid & Validity::ATTENTION != 0
                    && vigil::sidecar::result::attention_defined(m.phase)
            })
            .collect();
        if !eligible.is_empty() {
            let hits = eligible
                .iter()
                .filter(|m| m.triggers & ipc_schemas::Trigger::ATTENTION != 0)
                .count();
            rates.push(hits as f64 / eligible.len() as f64);
        }
    }
    let n_cal = report["calibration"]["clean"].as_f64().expect("clean");
    let draw = (0.3 * 0.7 / (n_cal + 1.0)).sqrt();
    let n = rates.len() as f64;
    let mean = rates.iter().sum::<f64>() / n;
    let se = (rates.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / (n - 1.0) / n).sqrt();
    eprintln!("fresh: attention per-step {mean:.3} ± {se:.3} (level 0.15), SAFE band {alarmed}/{clean} (0.3)");
    assert!(
        mean <= 0.15 + 3.0 * (se + draw),
        "attention per-step rate {mean:.3}"
    );
    assert!(
        mean >= 0.15 - 2.0 / (n_cal + 1.0) - 3.0 * (se + draw),
        "attention {mean:.3}: too loose"
    );
    let rate = alarmed as f64 / clean as f64;
    let se = (0.3 * 0.7 / clean as f64).sqrt();
    assert!(
        rate <= 0.3 + 3.0 * (se + draw),
        "SAFE band {alarmed}/{clean}"
    );
    assert!(
        rate >= 0.3 - 3.0 * (se + draw) - 2.0 / (n_cal / 2.0 + 1.0),
        "SAFE band {alarmed}/{clean}: too loose"
    );
}

#[test]
fn bad_input_is_a_usage_error_that_says_what_is_needed() {
    let env = Env::new("calibrate_bad");
    std::fs::create_dir_all(&env.root).expect("root");
    let out = format!("{}/th.toml", env.root);
    let empty = format!("{}/empty.mcap", env.root);
    std::fs::write(&empty, b"").expect("write");
    let raw = format!("{}/raw.mcap", env.root);
    ok(
        &env,
        &[
            "sim",
            "--offline",
            "--profile",
            "tiny",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--out",
            &raw,
        ],
    );
    let few = replayed(&env, "tiny", "12", "6");
    let other = format!("{}/pi0.mcap", env.root);
    ok(
        &env,
        &[
            "sim",
            "--offline",
            "--profile",
            "pi0",
            "--episodes",
            "1",
            "--seed",
            "5",
            "--out",
            &other,
        ],
    );
    let m = ["--models", MODELS, "--out", out.as_str()];
    for (args, says) in [
        (vec![empty.as_str()], "MCAP"),
        (vec![raw.as_str()], "no `monitor` results"),
        (vec![few.as_str(), other.as_str()], "different models"),
        (
            vec![few.as_str(), "--alpha", "1.5"],
            "strictly between 0 and 1",
        ),
        (
            vec![few.as_str(), "--alpha", "0"],
            "strictly between 0 and 1",
        ),
        // 12 episodes (≈ 6 clean) for a per-step level of 0.05/4: 79 are needed.
        (vec![few.as_str(), "--alpha", "0.05"], "needs at least 79"),
        (
            vec![few.as_str(), "--models", "/nonexistent"],
            "nonexistent",
        ),
    ] {
        let mut all = vec!["calibrate"];
        all.extend(args);
        if !all.contains(&"--models") {
            all.extend(m);
        } else {
            all.extend(&m[2..]);
        }
        usage_error(&env, &all, says);
    }
    assert!(
        !Path::new(&out).exists(),
        "a failed calibration wrote a file"
    );
}
