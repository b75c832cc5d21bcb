//! `vigil calibrate --sim PROFILE`: thresholds for a model directory from clean simulated
//! episodes, and each failure mode's detection rate at them. The simulator's episodes run
//! in-process through the same [`Monitor`] the sidecar runs (the live frame order, a manual
//! clock); calibration reads only the episodes' outcomes, the evaluation groups held-out
//! episodes by the simulator's failure mode (diagnostics). Writes a thresholds file the
//! sidecar loads, with its recipe, and a JSON report.

use std::path::PathBuf;

use anyhow::anyhow;
use ipc_schemas::{MonitorHeader, Source};
use serde_json::json;
use vigil::heads::Backend;
use vigil::policy::Policy;
use vigil::sidecar::calibrate::{calibrate, detection, thresholds_at, EpisodeScores, Rate};
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile, THRESHOLDS_SCHEMA};
use vigil::sidecar::monitor::{MapView, Monitor, Settings, Sink, Timing};
use vigil::sidecar::result::Thresholds;
use vigil::sidecar::simrun::SimRun;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

use super::{emit, outln};
use crate::Failure;

/// Calibrate the sidecar's thresholds on simulated clean episodes (split conformal), and
/// measure each failure mode's detection rate at them on held-out episodes.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Simulator profile whose episodes are run in-process: tiny, openvla or pi0.
    #[arg(long)]
    pub sim: String,
    /// Model directory (the heads and attention.toml the thresholds are for).
    #[arg(long)]
    pub models: PathBuf,
    /// Which SAFE head scores.
    #[arg(long, value_enum, default_value = "lstm")]
    pub safe: SafeHead,
    /// Calibration episodes (their successful ones set the thresholds).
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Held-out evaluation episodes (after the calibration ones).
    #[arg(long, default_value_t = 300)]
    pub eval_episodes: u64,
    /// Simulator seed.
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Target false-alarm rate of a clean episode, all monitors combined.
    #[arg(long, default_value_t = 0.05, value_parser = alpha)]
    pub alpha: f64,
    /// The attention trigger's window: τ_a applies to the median lift of the last this many
    /// attention-valid steps (1: each step's own lift, DESIGN §3.2's rule).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=vigil::sidecar::window::MAX_WINDOW as i64))]
    pub lift_window: u32,
    /// Version the thresholds carry (every result names it).
    #[arg(long, default_value_t = 1)]
    pub version: u64,
    /// The thresholds file to write (TOML).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the evaluation (detection rates per mode) as JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn alpha(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(v > 0.0 && v < 1.0) {
        return Err(format!("{s} must be strictly between 0 and 1"));
    }
    Ok(v)
}

/// Keeps the results of the episode being run.
#[derive(Default)]
struct Steps(Vec<MonitorHeader>);

impl Sink for Steps {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        self.0.push(*r);
    }
}

const NEVER: Thresholds = Thresholds {
    version: 0,
    probe_approach_m: f32::INFINITY,
    probe_close_m: f32::INFINITY,
    min_lift: 0.0,
    safe_alarm: f32::INFINITY,
    lift_window: 1,
};

fn group(mode: &str, success: bool) -> String {
    match (mode, success) {
        ("none", true) => "clean".into(),
        ("none", false) => "none_failed".into(),
        (m, _) => m.into(),
    }
}

fn run_episodes(
    monitor: &mut Monitor<std::sync::Arc<vigil::clock::ManualClock>>,
    run: &mut SimRun<'_>,
    episodes: std::ops::Range<u64>,
    lift_window: u32,
) -> Vec<EpisodeScores> {
    let mut out = Vec::new();
    for e in episodes {
        let mut steps = Steps::default();
        let r = run.episode(monitor, e, &mut steps);
        let group = group(r.episode.failure.as_str(), r.success);
        let mut s = EpisodeScores::new(e, r.success, &group, lift_window);
        for m in &steps.0 {
            s.add(m);
        }
        out.push(s);
    }
    out
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let profile = Profile::by_name(&a.sim).map_err(Failure::usage)?;
    let policy = Policy::example().map_err(Failure::usage)?;
    let gen =
        Generator::new(profile, FROZEN, a.seed, false, &policy).map_err(|e| anyhow!("{e}"))?;
    let models =
        Models::load(&a.models, &Backend::Tract, Source::Base, a.safe).map_err(Failure::usage)?;
    let model_id = models.calibrated_for();
    let mut run = SimRun::new(&gen, a.seed);
    let mut monitor = Monitor::new(models, NEVER, Settings::default(), run.clock.clone());
    let cal = run_episodes(&mut monitor, &mut run, 0..a.episodes, a.lift_window);
    let successful = cal.iter().filter(|e| e.success).count();
    if successful < 20 {
        return Err(Failure::usage(anyhow!(
            "{successful} successful calibration episodes: too few for thresholds (raise --episodes)"
        )));
    }
    let (th, each) = calibrate(&cal, a.alpha, a.version);
    let eval = run_episodes(
        &mut monitor,
        &mut run,
        a.episodes..a.episodes + a.eval_episodes,
        a.lift_window,
    );
    let rates = detection(&eval, &th);
    // Each monitor alone at the whole α: its own detection rate at that false-alarm rate.
    let alone = thresholds_at(&cal, a.alpha, a.version);
    let alone_rates = detection(&eval, &alone);
    let file = ThresholdsFile {
        schema: THRESHOLDS_SCHEMA,
        profile: Some(a.sim.clone()),
        model_id: format!("{model_id:016x}"),
        thresholds: th,
        recipe: Some(recipe(a, successful, each)?),
    };
    let text = toml::to_string(&file).map_err(|e| anyhow!("cannot encode the thresholds: {e}"))?;
    let text = format!(
        "# Written by `vigil calibrate`; the sidecar reads schema, model_id and [thresholds].\n{text}"
    );
    std::fs::write(&a.out, text).map_err(|e| anyhow!("{}: {e}", a.out.display()))?;
    let report = json!({
        "thresholds": th,
        "alpha": a.alpha,
        "alpha_per_monitor": each,
        "calibration": {"episodes": a.episodes, "successful": successful},
        "evaluation": rates.iter().map(|(m, r)| json!({"group": m, "rate": r})).collect::<Vec<_>>(),
        "each_monitor_alone": {
            "thresholds": alone,
            "evaluation": alone_rates.iter().map(|(m, r)| json!({"group": m, "rate": r})).collect::<Vec<_>>(),
        },
    });
    if let Some(p) = &a.report {
        let body = serde_json::to_string_pretty(&report).map_err(|e| anyhow!("{e}"))?;
        std::fs::write(p, body + "\n").map_err(|e| anyhow!("{}: {e}", p.display()))?;
    }
    if a.json {
        emit(&report);
    } else {
        outln!("combined, each monitor at α/k:");
        print_table(&th, &rates);
        outln!("each monitor alone at α:");
        print_table(&alone, &alone_rates);
    }
    Ok(())
}

fn recipe(a: &Args, successful: usize, each: f64) -> Result<toml::Table, Failure> {
    let (window, lift) = match a.lift_window {
        1 => (String::new(), "lift".to_string()),
        k => (
            format!(" --lift-window {k}"),
            format!("median lift over {k} attention-valid steps"),
        ),
    };
    let r = json!({
        "command": format!(
            "vigil calibrate --sim {} --models {} --safe {} --episodes {} --eval-episodes {} --seed {} --alpha {}{window}",
            a.sim, a.models.display(), match a.safe { SafeHead::Lstm => "lstm", SafeHead::Mlp => "mlp", SafeHead::None => "none" },
            a.episodes, a.eval_episodes, a.seed, a.alpha
        ),
        "statistic": format!("per episode: max approach d_t, max grasp d_t, min {lift}, max SAFE score over valid steps; split-conformal quantile over successful calibration episodes"),
        "alpha": a.alpha,
        "alpha_per_monitor": each,
        "calibration_episodes": a.episodes,
        "successful": successful as u64,
        "seed": a.seed,
        "vigil": env!("CARGO_PKG_VERSION"),
    });
    toml::Table::try_from(r).map_err(|e| Failure::from(anyhow!("recipe: {e}")))
}

fn pct(i: &vigil::sidecar::calibrate::Interval) -> String {
    format!(
        "{:.0}% [{:.0}–{:.0}]",
        100.0 * i.rate,
        100.0 * i.low,
        100.0 * i.high
    )
}

fn print_table(th: &Thresholds, rates: &[(String, Rate)]) {
    outln!(
        "thresholds: approach {:.3} m, grasp {:.3} m, lift ≥ {:.3} (median of {}), SAFE < {:.3}",
        th.probe_approach_m,
        th.probe_close_m,
        th.min_lift,
        th.lift_window,
        th.safe_alarm
    );
    outln!(
        "{:<26} {:>5}  {:<16} {:<16} {:<16} {:<16}",
        "group",
        "eps",
        "probe",
        "attention",
        "SAFE",
        "any"
    );
    for (m, r) in rates {
        outln!(
            "{:<26} {:>5}  {:<16} {:<16} {:<16} {:<16}",
            m,
            r.episodes,
            pct(&r.probe),
            pct(&r.attention),
            pct(&r.safe),
            pct(&r.any)
        );
    }
}
