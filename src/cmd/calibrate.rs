//! `vigil calibrate LOG... | --sim PROFILE`: thresholds for a model directory at a user's α,
//! from recorded logs (live results, or a replay's) or from the simulator's episodes run
//! in-process through the sidecar's own `Monitor` — the same fitting either way
//! ([`vigil::offline::calibrate`]). Writes the thresholds file the sidecar loads (its recipe
//! names α, the methods, the episode counts and the data's hash), and a report: the guarantee
//! each threshold carries, then its rates on held-out episodes, with plots.

use std::path::{Path, PathBuf};

use anyhow::anyhow;
use ipc_schemas::{MonitorHeader, Source};
use serde_json::json;
use vigil::heads::Backend;
use vigil::offline::calibrate::evaluate::{evaluate, RuleEval};
use vigil::offline::calibrate::fit::{fit, Calibration, Direction, Settings};
use vigil::offline::calibrate::logs::{collect, group};
use vigil::offline::calibrate::{report, Episode};
use vigil::offline::in_process::InProcessRun;
use vigil::policy::Policy;
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Accumulate, Models, SafeHead, ThresholdsFile, THRESHOLDS_SCHEMA};
use vigil::sidecar::monitor::{MapView, Monitor, ResultSink, Settings as MonitorSettings, Timing};
use vigil::sidecar::result::Thresholds;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

use super::{emit, outln};
use crate::Failure;

/// Calibrate the sidecar's thresholds at α (conformal: risk control of the per-step trigger
/// rate for the probe and attention, split conformal and SAFE's functional band for the
/// episode-level SAFE alarm) from recorded logs or simulated episodes, and evaluate them on
/// held-out episodes.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// vigil logs (live runs with a sidecar, or `vigil replay --out` files) holding `monitor`
    /// results and `episode` outcomes. Mutually exclusive with --sim.
    #[arg(conflicts_with = "sim", required_unless_present = "sim")]
    pub logs: Vec<PathBuf>,
    /// Instead of logs: run this simulator profile's episodes in-process (tiny, openvla, pi0).
    #[arg(long)]
    pub sim: Option<String>,
    /// Model directory the thresholds are for (its heads score the simulated episodes; for
    /// logs, its model_id must be one the logs' VLA published).
    #[arg(long)]
    pub models: PathBuf,
    /// Which SAFE head scores simulated episodes.
    #[arg(long, value_parser = super::named::<SafeHead>(), default_value = "lstm")]
    pub safe: SafeHead,
    /// Simulated calibration episodes (--sim).
    #[arg(long, default_value_t = 300)]
    pub episodes: u64,
    /// Simulated held-out episodes after the calibration ones (--sim).
    #[arg(long, default_value_t = 300)]
    pub eval_episodes: u64,
    /// Simulator seed (--sim).
    #[arg(long, default_value_t = 1000)]
    pub seed: u64,
    /// Share of the logs' episodes held out for evaluation (logs), split by a seeded hash of
    /// each episode's run and id (0: calibrate on all, evaluate on none).
    #[arg(long, default_value_t = 0.3, value_parser = share)]
    pub holdout: f64,
    /// Seed of the held-out split (logs).
    #[arg(long, default_value_t = 1)]
    pub split_seed: u64,
    /// Target false-alarm rate: per step for the step-level triggers together (probe, attention:
    /// the p_trigger the router prices), per episode for the SAFE alarm unless --alpha-episode.
    #[arg(long, default_value_t = 0.05, value_parser = fraction)]
    pub alpha: f64,
    /// Target false-alarm rate of a clean episode for the episode-level SAFE alarm.
    #[arg(long, value_parser = fraction)]
    pub alpha_episode: Option<f64>,
    /// Also calibrate the miss side: thresholds at which a failed episode goes unalarmed with
    /// probability at most this (each trigger alone, so all together too).
    #[arg(long, value_parser = fraction)]
    pub miss: Option<f64>,
    /// Which error the written thresholds bound: false alarms on clean episodes, or misses on
    /// failed ones (needs failed episodes; --miss sets β, else α).
    #[arg(long, value_enum, default_value = "false-alarm")]
    pub direction: Side,
    /// The SAFE alarm the sidecar runs: the functional band over time (SAFE's), one constant
    /// threshold on the score, or `auto`: the band for a head whose score accumulates over the
    /// episode (the MLP's running sum, whose scale grows with time), the constant for one that
    /// streams a probability (the LSTM). The other is reported beside it.
    #[arg(long, value_enum, default_value = "auto")]
    pub safe_rule: SafeRule,
    /// The attention trigger's window: τ_a applies to the median lift of the last this many
    /// attention-valid steps (1: each step's own lift, docs/MONITORS.md §2's rule).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=vigil::sidecar::lift_median::MAX_LIFT_STEPS as i64))]
    pub lift_window: u32,
    /// Version the thresholds carry (every result names it).
    #[arg(long, default_value_t = 1)]
    pub version: u64,
    /// The thresholds file to write (TOML).
    #[arg(long)]
    pub out: PathBuf,
    /// Also write the report (guarantees, held-out rates) as JSON here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Also draw the plots (ROC, SAFE score against time with the band, per-phase histograms)
    /// into this directory, as SVG and PNG.
    #[arg(long)]
    pub plots: Option<PathBuf>,
    /// Also write every episode's per-step scores, as calibration read them, to this CSV
    /// (`split,run,episode,group,success,step,phase,d_t,lift,safe`): the data behind the
    /// thresholds, for an audit or an outside recomputation.
    #[arg(long)]
    pub scores: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Which error the thresholds bound.
#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Side {
    FalseAlarm,
    Miss,
}

/// The SAFE alarm's form.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SafeRule {
    Auto,
    Band,
    Constant,
}

fn share(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(0.0..1.0).contains(&v) {
        return Err(format!("{s} must be at least 0 and below 1"));
    }
    Ok(v)
}

fn fraction(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("{s:?} is not a number"))?;
    if !(v > 0.0 && v < 1.0) {
        return Err(format!("{s} must be strictly between 0 and 1"));
    }
    Ok(v)
}

/// Keeps the results of the episode being run.
#[derive(Default)]
struct Steps(Vec<MonitorHeader>);

impl ResultSink for Steps {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        self.0.push(*r);
    }
}

/// Thresholds that never trigger: the in-process run only needs the scores.
const NEVER: Thresholds = Thresholds {
    version: 0,
    probe_approach_m: f32::INFINITY,
    probe_close_m: f32::INFINITY,
    min_lift: 0.0,
    safe_alarm: f32::INFINITY,
    lift_window: 1,
    safe_band: Vec::new(),
};

/// Calibration and held-out episodes, and what the data was.
struct Data {
    calibration: Vec<Episode>,
    held_out: Vec<Episode>,
    source: serde_json::Value,
}

fn simulated(a: &Args, profile: &str, models: Models) -> Result<Data, Failure> {
    let profile_v = Profile::by_name(profile).map_err(Failure::usage)?;
    let policy = Policy::example().map_err(Failure::usage)?;
    let gen =
        Generator::new(profile_v, FROZEN, a.seed, false, &policy).map_err(|e| anyhow!("{e}"))?;
    let mut run = InProcessRun::new(&gen, a.seed);
    let mut monitor = Monitor::new(models, NEVER, MonitorSettings::default(), run.clock.clone());
    let name = format!("sim-{profile}-{}", a.seed);
    let mut episodes = |range: std::ops::Range<u64>| -> Vec<Episode> {
        range
            .map(|e| {
                let mut steps = Steps::default();
                let r = run.episode(&mut monitor, e, &mut steps);
                let g = group(r.success, Some(r.episode.failure));
                Episode::from_results(&name, e, r.success, &g, &steps.0, a.lift_window)
            })
            .collect()
    };
    let calibration = episodes(0..a.episodes);
    let held_out = episodes(a.episodes..a.episodes + a.eval_episodes);
    Ok(Data {
        calibration,
        held_out,
        source: json!({"sim": profile, "seed": a.seed, "episodes": a.episodes, "eval_episodes": a.eval_episodes}),
    })
}

fn recorded(a: &Args, models: &Models) -> Result<Data, Failure> {
    let c = collect(&a.logs, a.lift_window).map_err(Failure::usage)?;
    let want = models.calibrated_for();
    let hex = |s: &std::collections::BTreeSet<u64>| {
        s.iter()
            .map(|m| format!("{m:016x}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let said: Vec<(&String, &std::collections::BTreeSet<u64>)> =
        c.models.iter().filter(|(_, m)| !m.is_empty()).collect();
    if let Some((run, theirs)) = said.iter().find(|(_, m)| !m.contains(&want)) {
        let others = said.iter().filter(|(_, m)| m.contains(&want)).count();
        let what = if others > 0 {
            "the logs come from different models: "
        } else {
            ""
        };
        return Err(Failure::usage(anyhow!(
            "{what}run {run} published model_ids [{}], not {want:016x} that {} is for: calibrate one model's logs at a time, with its models",
            hex(theirs),
            a.models.display()
        )));
    }
    let (mut calibration, mut held_out) = (Vec::new(), Vec::new());
    for e in c.episodes {
        let h = xxhash_rust::xxh3::xxh3_64_with_seed(
            format!("{}/{}", e.run, e.episode).as_bytes(),
            a.split_seed,
        );
        let u = (h >> 11) as f64 / (1u64 << 53) as f64;
        if u < a.holdout {
            held_out.push(e);
        } else {
            calibration.push(e);
        }
    }
    Ok(Data {
        calibration,
        held_out,
        source: json!({
            "logs": a.logs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "holdout": a.holdout, "split_seed": a.split_seed,
            "without_outcome": c.without_outcome, "unreadable_frames": c.unreadable,
        }),
    })
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let models =
        Models::load(&a.models, &Backend::Tract, Source::Base, a.safe).map_err(Failure::usage)?;
    let model_id = models.calibrated_for();
    let accumulates = matches!(models.safe, Some((_, Accumulate::Sum)));
    let band_rule = match a.safe_rule {
        SafeRule::Band => true,
        SafeRule::Constant => false,
        SafeRule::Auto => accumulates,
    };
    let data = match &a.sim {
        Some(p) => simulated(a, p, models)?,
        None => recorded(a, &models)?,
    };
    let settings = Settings {
        alpha_step: a.alpha,
        alpha_episode: a.alpha_episode.unwrap_or(a.alpha),
        miss: a.miss,
        direction: match a.direction {
            Side::FalseAlarm => Direction::FalseAlarm,
            Side::Miss => Direction::Miss,
        },
        lift_window: a.lift_window,
        version: a.version,
    };
    let mut cal = fit(&data.calibration, &settings).map_err(Failure::usage)?;
    if band_rule && settings.direction == Direction::FalseAlarm {
        if let Some(b) = &cal.band {
            cal.thresholds.safe_band = b.band.upper.clone();
        }
    }
    let rules = evaluate(
        &data.held_out,
        &cal.thresholds,
        cal.band.as_ref().map(|b| &b.band),
    );
    write_thresholds(a, &cal, model_id)?;
    let report = json!({
        "model_id": format!("{model_id:016x}"),
        "data": data.source,
        "calibration": {
            "episodes": data.calibration.len(), "clean": cal.clean, "failed": cal.failed,
            "data_hash": cal.data_hash,
        },
        "settings": cal.settings,
        "thresholds": cal.thresholds,
        "safe_rule": if cal.thresholds.safe_band.is_empty() { "constant" } else { "band" },
        "triggers": cal.triggers,
        "band": cal.band,
        "evaluation": {"episodes": data.held_out.len(), "rules": rules},
    });
    if let Some(p) = &a.report {
        let body = serde_json::to_string_pretty(&report).map_err(|e| anyhow!("{e}"))?;
        std::fs::write(p, body + "\n").map_err(|e| anyhow!("{}: {e}", p.display()))?;
    }
    if let Some(dir) = &a.plots {
        write_plots(dir, &cal, &data)?;
    }
    if let Some(p) = &a.scores {
        write_scores(p, &data).map_err(|e| anyhow!("{}: {e}", p.display()))?;
    }
    if a.json {
        emit(&report);
    } else {
        print_summary(&cal, &rules, data.held_out.len());
    }
    Ok(())
}

fn write_thresholds(a: &Args, cal: &Calibration, model_id: u64) -> Result<(), Failure> {
    let methods: toml::Table = cal
        .triggers
        .iter()
        .map(|t| (t.key.to_string(), toml::Value::String(t.method.to_string())))
        .collect();
    let mut recipe = toml::Table::new();
    let mut put = |k: &str, v: toml::Value| {
        recipe.insert(k.into(), v);
    };
    put("command", toml::Value::String(command_line()));
    put("alpha_step", toml::Value::Float(cal.settings.alpha_step));
    put(
        "alpha_episode",
        toml::Value::Float(cal.settings.alpha_episode),
    );
    put(
        "direction",
        toml::Value::String(format!("{:?}", cal.settings.direction)),
    );
    put("clean_episodes", toml::Value::Integer(cal.clean as i64));
    put("failed_episodes", toml::Value::Integer(cal.failed as i64));
    put("data_hash", toml::Value::String(cal.data_hash.clone()));
    put("methods", toml::Value::Table(methods));
    put(
        "safe_rule",
        toml::Value::String(
            if cal.thresholds.safe_band.is_empty() {
                "constant"
            } else {
                "band"
            }
            .into(),
        ),
    );
    put(
        "vigil",
        toml::Value::String(env!("CARGO_PKG_VERSION").into()),
    );
    let file = ThresholdsFile {
        schema: THRESHOLDS_SCHEMA,
        profile: a.sim.clone(),
        model_id: format!("{model_id:016x}"),
        thresholds: cal.thresholds.clone(),
        recipe: Some(recipe),
    };
    let text = toml::to_string(&file).map_err(|e| anyhow!("cannot encode the thresholds: {e}"))?;
    let text = format!(
        "# Written by `vigil calibrate`; the sidecar reads schema, model_id and [thresholds].\n{text}"
    );
    std::fs::write(&a.out, text).map_err(|e| anyhow!("{}: {e}", a.out.display()))?;
    Ok(())
}

/// The command as it was run, for the recipe (paths as given).
fn command_line() -> String {
    let args: Vec<String> = std::env::args().skip(1).collect();
    format!("vigil {}", args.join(" "))
}

fn write_plots(dir: &Path, cal: &Calibration, data: &Data) -> Result<(), Failure> {
    std::fs::create_dir_all(dir).map_err(|e| anyhow!("{}: {e}", dir.display()))?;
    for (name, chart) in report::plots(cal, &data.calibration, &data.held_out) {
        for (ext, body) in [("svg", chart.svg().into_bytes()), ("png", chart.png())] {
            let p = dir.join(format!("{name}.{ext}"));
            std::fs::write(&p, body).map_err(|e| anyhow!("{}: {e}", p.display()))?;
        }
    }
    Ok(())
}

fn write_scores(path: &Path, data: &Data) -> std::io::Result<()> {
    use std::io::Write;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(
        w,
        "split,run,episode,group,success,step,phase,d_t,lift,safe"
    )?;
    let num = |v: f32| {
        if v.is_nan() {
            String::new()
        } else {
            v.to_string()
        }
    };
    for (split, eps) in [
        ("calibration", &data.calibration),
        ("held_out", &data.held_out),
    ] {
        for e in eps {
            for s in &e.steps {
                writeln!(
                    w,
                    "{split},{},{},{},{},{},{},{},{},{}",
                    e.run.replace(',', ";"),
                    e.episode,
                    e.group,
                    u8::from(e.success),
                    s.step,
                    s.phase,
                    num(s.d_t),
                    num(s.lift),
                    num(s.safe)
                )?;
            }
        }
    }
    w.flush()
}

fn pct(i: &vigil::offline::calibrate::conformal::Interval) -> String {
    if i.n == 0 {
        return "–".into();
    }
    format!(
        "{:.1}% [{:.1}–{:.1}]",
        100.0 * i.rate,
        100.0 * i.low,
        100.0 * i.high
    )
}

fn print_summary(cal: &Calibration, rules: &[RuleEval], held_out: usize) {
    outln!(
        "calibrated on {} clean and {} failed episodes (data {}); α per step {}, per episode {}",
        cal.clean,
        cal.failed,
        cal.data_hash,
        cal.settings.alpha_step,
        cal.settings.alpha_episode
    );
    for t in &cal.triggers {
        outln!(
            "  {:<17} {:<33} τ = {:<12} {}",
            t.key,
            t.method,
            t.threshold,
            t.guarantee
        );
        if let Some(m) = &t.miss {
            outln!(
                "  {:<17} miss side at β {}: τ = {} ({} failed episodes; both hold: {})",
                "",
                m.beta,
                m.threshold,
                m.episodes,
                m.both_hold
            );
        }
    }
    if let Some(b) = &cal.band {
        outln!(
            "  safe band: width h = {:.3} over {} steps (shape {} episodes, width {}), α {}",
            b.band.width,
            b.band.upper.len(),
            b.shape_episodes,
            b.width_episodes,
            b.alpha
        );
    }
    outln!("held out: {held_out} episodes");
    outln!(
        "{:<17} {:>9}  {:<22} {:<22} {:>6}  detection by group",
        "rule",
        "E[step]",
        "clean steps (pooled)",
        "clean episodes",
        "AUC"
    );
    for r in rules {
        let groups: Vec<String> = r
            .groups
            .iter()
            .filter(|(g, _)| g.as_str() != "clean")
            .map(|(g, e)| format!("{g} {}", pct(&e.detected)))
            .collect();
        outln!(
            "{:<17} {:>9}  {:<22} {:<22} {:>6}  {}",
            r.rule,
            r.clean_step_rate
                .map_or("–".into(), |v| format!("{:.2}%", 100.0 * v)),
            pct(&r.clean_steps),
            pct(&r.clean_episodes),
            r.roc_auc.map_or("–".into(), |v| format!("{v:.3}")),
            groups.join(", ")
        );
    }
}
