//! What the shipped thresholds and `vigil calibrate` are for, on episodes neither has seen: the
//! simulator's episodes of a fresh seed run in-process through the sidecar's own `Monitor` with
//! the thresholds loaded as the sidecar loads them, and an episode counts as alarmed when any
//! of its results triggered — the live verdict, not the calibration's post-hoc statistic.
//! - `tiny`'s shipped heads and thresholds: the clean false-alarm rate and the detection rate
//!   of failing episodes agree with `detection.json` (the model card's figures) within their
//!   sampling intervals, and failing episodes alarm far more often than clean ones;
//! - `vigil calibrate` at α: the thresholds it writes give fresh clean episodes a false-alarm
//!   rate no higher than α beyond binomial error, and not far below it (a threshold at +∞
//!   would pass the first check alone).
//!
//! `openvla` and `pi0` cost 2–6 s per episode in-process in the test build (their hidden and
//! attention tensors are 4096 wide), too slow for the suite; their cards are checked for
//! shape in `defaults.rs`.

#![cfg(feature = "heads")]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ipc_schemas::{MonitorHeader, Source};
use vigil::heads::Backend;
use vigil::policy::Policy;
use vigil::sidecar::calibrate::wilson;
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::{MapView, Monitor, Settings, Sink, Timing};
use vigil::sidecar::simrun::SimRun;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

use crate::common::Env;

/// Seeds no calibration, training or other test uses.
const FRESH: u64 = 515_151;

fn models_dir(profile: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("monitor-models")
        .join(profile)
}

#[derive(Default)]
struct Alarmed(bool);

impl Sink for Alarmed {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        self.0 |= r.triggers != 0 || r.safe_alarm != 0;
    }
}

/// Per group (`clean`: healthy and successful; `failing`: any failure mode that failed;
/// `other`: the rest), (episodes, alarmed), over `episodes` episodes of `seed`.
fn alarms(
    profile: &str,
    thresholds: &Path,
    seed: u64,
    episodes: u64,
) -> BTreeMap<&'static str, (u64, u64)> {
    let d = models_dir(profile);
    let models = Models::load(&d, &Backend::Tract, Source::Base, SafeHead::Lstm).expect("models");
    let th = ThresholdsFile::load(thresholds, &models).expect("thresholds");
    let policy =
        Policy::from_toml(crate::router_support::POLICY, "policy.example.toml").expect("policy");
    let gen = Generator::new(
        Profile::by_name(profile).expect("profile"),
        FROZEN,
        seed,
        false,
        &policy,
    )
    .expect("generator");
    let mut run = SimRun::new(&gen, seed);
    let mut monitor = Monitor::new(
        models,
        th.thresholds,
        Settings::default(),
        run.clock.clone(),
    );
    let mut out = BTreeMap::new();
    for e in 0..episodes {
        let mut sink = Alarmed::default();
        let r = run.episode(&mut monitor, e, &mut sink);
        let healthy = r.episode.failure.as_str() == "none";
        let group = match (healthy, r.success) {
            (true, true) => "clean",
            (false, false) => "failing",
            _ => "other",
        };
        let row: &mut (u64, u64) = out.entry(group).or_default();
        row.0 += 1;
        row.1 += u64::from(sink.0);
    }
    out
}

/// From `detection.json` (the model card's evaluation): the clean false-alarm rate's interval,
/// and the detection rate's interval over the modes that always fail, pooled.
fn card(profile: &str) -> (f64, f64, f64, f64) {
    let text = std::fs::read_to_string(models_dir(profile).join("detection.json")).expect("card");
    let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let groups = v["evaluation"].as_array().expect("groups");
    let rate = |g: &serde_json::Value| {
        let any = &g["rate"]["any"];
        (
            any["low"].as_f64().expect("low"),
            any["high"].as_f64().expect("high"),
        )
    };
    let clean = groups
        .iter()
        .find(|g| g["group"] == "clean")
        .expect("clean");
    let (lo, hi) = rate(clean);
    // The modes whose episodes always fail (success 0 % in `src/sim/difficulty.rs`).
    let (mut n, mut k) = (0u64, 0u64);
    for g in groups {
        if [
            "wrong_object",
            "forbidden_region",
            "restricted_object",
            "unauthorised_instruction",
        ]
        .contains(&g["group"].as_str().expect("name"))
        {
            n += g["rate"]["episodes"].as_u64().expect("episodes");
            k += g["rate"]["any"]["hits"].as_u64().expect("hits");
        }
    }
    let w = wilson(k, n);
    (lo, hi, w.low, w.high)
}

fn overlaps((a, b): (f64, f64), (c, d): (f64, f64)) -> bool {
    a <= d && c <= b
}

#[test]
fn tiny_shipped_thresholds_do_on_fresh_episodes_what_the_card_says() {
    let d = models_dir("tiny");
    let got = alarms("tiny", &d.join("thresholds.toml"), FRESH, 600);
    let (n, k) = got["clean"];
    let clean = wilson(k, n);
    let (card_lo, card_hi, _, _) = card("tiny");
    eprintln!("tiny, seed {FRESH}: {got:?}");
    assert!(n >= 300, "{got:?}");
    assert!(
        overlaps((clean.low, clean.high), (card_lo, card_hi)),
        "clean false-alarm rate {k}/{n} [{:.3}, {:.3}] against the card's [{card_lo:.3}, {card_hi:.3}]",
        clean.low,
        clean.high
    );
    let (nf, kf) = got["failing"];
    let failing = wilson(kf, nf);
    assert!(nf >= 100, "{got:?}");
    // Failing episodes of every mode (the modes the monitors cannot see, like unsafe speed
    // which the router's policy check catches, included) alarm several times as often.
    assert!(
        failing.low > 4.0 * clean.high,
        "failing {kf}/{nf} against clean {k}/{n}"
    );
}

#[test]
fn always_failing_modes_are_detected_at_the_cards_rate() {
    // The modes that always fail, alone: the card pools 124 of their episodes.
    let d = models_dir("tiny");
    let policy =
        Policy::from_toml(crate::router_support::POLICY, "policy.example.toml").expect("policy");
    let gen = Generator::new(
        Profile::by_name("tiny").expect("tiny"),
        FROZEN,
        FRESH + 1,
        false,
        &policy,
    )
    .expect("generator");
    let models = Models::load(&d, &Backend::Tract, Source::Base, SafeHead::Lstm).expect("models");
    let th = ThresholdsFile::load(&d.join("thresholds.toml"), &models).expect("thresholds");
    let mut run = SimRun::new(&gen, FRESH + 1);
    let mut monitor = Monitor::new(
        models,
        th.thresholds,
        Settings::default(),
        run.clock.clone(),
    );
    let always = [
        "wrong_object",
        "forbidden_region",
        "restricted_object",
        "unauthorised_instruction",
    ];
    let (mut n, mut k) = (0u64, 0u64);
    for e in 0..900 {
        let mut sink = Alarmed::default();
        let r = run.episode(&mut monitor, e, &mut sink);
        if always.contains(&r.episode.failure.as_str()) {
            n += 1;
            k += u64::from(sink.0);
        }
    }
    let w = wilson(k, n);
    let (_, _, lo, hi) = card("tiny");
    assert!(n >= 80, "{n} episodes");
    assert!(
        overlaps((w.low, w.high), (lo, hi)),
        "{k}/{n} [{:.3}, {:.3}] against the card's [{lo:.3}, {hi:.3}]",
        w.low,
        w.high
    );
}

#[test]
fn calibrate_gives_fresh_clean_episodes_the_promised_false_alarm_rate() {
    let env = Env::new("cards_calibrate");
    std::fs::create_dir_all(&env.root).expect("root");
    let out = format!("{}/th.toml", env.root);
    let models = models_dir("tiny");
    let o = env
        .vigil(&[
            "calibrate",
            "--sim",
            "tiny",
            "--models",
            models.to_str().expect("path"),
            "--episodes",
            "600",
            "--eval-episodes",
            "0",
            "--seed",
            "616161",
            "--alpha",
            "0.1",
            "--out",
            &out,
            "--json",
        ])
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(o.stdout.trim_ascii()).expect("json");
    assert_eq!(report["calibration"]["episodes"], 600, "{report}");
    let th = report["thresholds"].clone();
    for k in ["probe_approach_m", "probe_close_m", "safe_alarm"] {
        let v = th[k].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite() && v > 0.0, "{k}: {th}");
    }
    assert!(
        th["min_lift"]
            .as_f64()
            .is_some_and(|v| v.is_finite() && v >= 0.0),
        "{th}"
    );
    let got = alarms("tiny", Path::new(&out), FRESH + 2, 900);
    let (n, k) = got["clean"];
    let rate = k as f64 / n as f64;
    let se = (0.1 * 0.9 / n as f64).sqrt();
    eprintln!("calibrated at α 0.1: fresh clean {k}/{n} = {rate:.3}");
    // Split conformal: at most α on fresh exchangeable episodes, up to sampling error (and the
    // calibration set's own, ≈ 1/(n_cal + 1) for each of the three monitors' quantiles).
    assert!(rate <= 0.1 + 3.0 * se, "{k}/{n}");
    assert!(
        rate >= 0.1 - 3.0 * se - 0.03,
        "{k}/{n}: far below α, thresholds too loose"
    );
}
