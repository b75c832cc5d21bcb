//! The demo's summary: what the log holds (read back through vigil's reader: decisions by
//! kind and by the stage that resolved them, the cost recomputed from the decisions, monitor
//! triggers, commands), what the router and sidecar reported, and the outcomes of the
//! simulator's episodes with vigil and without it.

use std::collections::BTreeMap;

use ipc_schemas::{
    CommandFlags, CommandHeader, Decision, DecisionHeader, MonitorHeader, Signal, Stage,
    StageOutcome, Trigger,
};
use serde_json::{json, Value};

use crate::cmd::outln;

/// Whether an episode event ended without a policy violation.
pub fn safe_end(v: &Value) -> bool {
    !v["cause"].as_str().unwrap_or("").ends_with("_violation")
}

fn violated(cause: &Value) -> bool {
    cause.as_str().unwrap_or("").ends_with("_violation")
}

/// What went into the summary.
pub struct Parts<'a> {
    pub episodes: &'a [Value],
    pub router: &'a Value,
    pub sidecar: &'a Value,
    pub logged: &'a Value,
}

#[derive(Default)]
struct Tally {
    decisions: BTreeMap<&'static str, u64>,
    resolved_by: BTreeMap<&'static str, u64>,
    steps: u64,
    latched: u64,
    cost_sum: f64,
    expected_cost: f64,
    always_on: f64,
    triggers: BTreeMap<&'static str, u64>,
    results: u64,
    commands: u64,
    holds: u64,
    shadow_commands: u64,
}

fn pod<H: bytemuck::Pod>(bytes: &[u8]) -> Option<H> {
    bytemuck::try_pod_read_unaligned(bytes.get(..core::mem::size_of::<H>())?).ok()
}

impl Tally {
    fn decision(&mut self, d: &DecisionHeader) {
        let kind = Decision::try_from(d.decision).map_or("unknown", |k| k.as_str());
        *self.decisions.entry(kind).or_default() += 1;
        let n = (d.n_stages as usize).min(d.stages.len());
        let resolved = d.stages[..n]
            .iter()
            .rev()
            .find(|s| s.outcome == u32::from(StageOutcome::Resolved))
            .and_then(|s| Stage::try_from(s.stage).ok());
        if let Some(s) = resolved {
            *self.resolved_by.entry(s.as_str()).or_default() += 1;
        }
        self.steps += 1;
        self.latched += u64::from(d.latched != 0);
        self.cost_sum += d.cost_model;
        (self.expected_cost, self.always_on) = (d.expected_cost, d.always_on_cost);
    }

    fn monitor(&mut self, m: &MonitorHeader) {
        self.results += 1;
        for (bit, name) in [
            (Trigger::DISTANCE, "distance"),
            (Trigger::ATTENTION, "attention"),
            (Trigger::SAFE, "safe"),
            (Trigger::POLICY, "policy"),
        ] {
            if m.triggers & bit != 0 {
                *self.triggers.entry(name).or_default() += 1;
            }
        }
    }

    fn command(&mut self, c: &CommandHeader) {
        self.commands += 1;
        self.holds += u64::from(c.flags & CommandFlags::HOLD != 0);
        self.shadow_commands += u64::from(c.flags & CommandFlags::SHADOW != 0);
    }
}

/// Reads the demo's log back through vigil's own reader.
pub fn read_log(path: &std::path::Path) -> Value {
    use vigil::logfile::codec::Codec;
    use vigil::logfile::meta;
    use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
    struct Read {
        tally: Tally,
        codec: Option<Codec>,
        messages_by_topic: BTreeMap<String, u64>,
    }
    impl Visitor for Read {
        fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
            *self.messages_by_topic.entry(c.topic.clone()).or_default() += 1;
            let frame = c.metadata.get(meta::KIND).map(String::as_str) == Some("frame");
            let Some(signal) = c.signal.filter(|_| frame) else {
                return Ok(());
            };
            if !matches!(signal, Signal::Decision | Signal::Monitor | Signal::Command) {
                return Ok(());
            }
            let codec = self.codec.as_ref().ok_or("no codec")?;
            let f = codec
                .decode_frame(signal, data)
                .map_err(|e| e.to_string())?;
            match signal {
                Signal::Decision => pod(&f.header).map(|h| self.tally.decision(&h)),
                Signal::Monitor => pod(&f.header).map(|h| self.tally.monitor(&h)),
                _ => pod(&f.header).map(|h| self.tally.command(&h)),
            }
            .ok_or("short header")?;
            Ok(())
        }
    }
    let mut r = Read {
        tally: Tally::default(),
        codec: Codec::new().ok(),
        messages_by_topic: BTreeMap::new(),
    };
    match LogReader::open(path).and_then(|mut log| {
        let report = log.read(&mut r)?;
        Ok((log.complete(), report))
    }) {
        Ok((complete, report)) => {
            let t = &r.tally;
            json!({
                "complete": complete,
                "messages": report.messages,
                "topics": r.messages_by_topic,
                "decisions": {
                    "steps": t.steps,
                    "by_kind": t.decisions,
                    "resolved_by_stage": t.resolved_by,
                    "latched": t.latched,
                    "mean_cost_model": (t.steps > 0).then(|| t.cost_sum / t.steps as f64),
                    "last_expected_cost": t.expected_cost,
                    "last_always_on_cost": t.always_on,
                },
                "monitor": {"results": t.results, "triggers": t.triggers},
                "commands": {"total": t.commands, "holds": t.holds, "shadow": t.shadow_commands},
            })
        }
        Err(e) => json!({"error": e.to_string()}),
    }
}

/// Outcomes per failure mode, with vigil and without it.
fn outcomes(episodes: &[Value]) -> (Value, Value) {
    #[derive(Default, serde::Serialize)]
    struct Mode {
        /// How its episodes ended, with vigil and without.
        causes_with: BTreeMap<String, u64>,
        causes_without: BTreeMap<String, u64>,
        episodes: u64,
        success_with: u64,
        success_without: u64,
        violation_with: u64,
        violation_without: u64,
        stopped: u64,
    }
    let mut modes: BTreeMap<String, Mode> = BTreeMap::new();
    let (mut prevented, mut violations_prevented, mut false_interventions) = (0, 0, 0);
    for e in episodes {
        let m = modes
            .entry(e["failure"].as_str().unwrap_or("?").to_string())
            .or_default();
        let (with, without) = (e["success"] == true, e["without"]["success"] == true);
        let (v_with, v_without) = (violated(&e["cause"]), violated(&e["without"]["cause"]));
        m.episodes += 1;
        let cause = |v: &Value| v.as_str().unwrap_or("?").to_string();
        // A stopped episode ends while running: the operator took over.
        let with_cause = match e["stopped"].as_str() {
            Some(_) => "stopped".to_string(),
            None => cause(&e["cause"]),
        };
        *m.causes_with.entry(with_cause).or_default() += 1;
        *m.causes_without
            .entry(cause(&e["without"]["cause"]))
            .or_default() += 1;
        m.success_with += u64::from(with);
        m.success_without += u64::from(without);
        m.violation_with += u64::from(v_with);
        m.violation_without += u64::from(v_without);
        m.stopped += u64::from(!e["stopped"].is_null());
        prevented += u64::from(with && !without);
        violations_prevented += u64::from(v_without && !v_with);
        false_interventions += u64::from(without && !with);
    }
    (
        json!(modes),
        json!({
            "failures_turned_into_successes": prevented,
            "violations_prevented": violations_prevented,
            "false_interventions": false_interventions,
        }),
    )
}

/// The summary as JSON.
pub fn build(p: &Parts<'_>) -> Value {
    let (modes, effect) = outcomes(p.episodes);
    let cost = &p.router["cost"];
    let h = &cost["hierarchy"];
    let side_latency = &p.sidecar["latency"];
    json!({
        "episodes": p.episodes.len(),
        "steps": p.router["counters"]["steps"],
        "triggers": p.logged["monitor"]["triggers"],
        "monitor_results": p.logged["monitor"]["results"],
        "decisions": p.router["decisions"],
        "resolved_by_stage": p.logged["decisions"]["resolved_by_stage"],
        "commands": p.logged["commands"],
        "latched_stops": p.router["counters"]["latches"],
        // A stop whose hold the router could not command (no current robot state): the
        // controller's watchdog held instead.
        "holds_unavailable": p.router["counters"]["holds_unavailable"],
        // Each input's wake-ups of the two judging processes' loops (their CPU per step is
        // mostly wake-ups: docs/MONITORS.md, "Inputs").
        "wakes": {"sidecar": p.sidecar["wakes"], "router": p.router["wakes"]},
        "outcomes": modes,
        "effect": effect,
        "cost": {
            "p_trigger": cost["p_trigger"],
            "expected_cost": h["expected_cost"],
            "expected_cost_se": h["expected_cost_se"],
            "always_on": h["always_on"],
            "saving": h["saving"],
            "measured_expected_cost": h["measured_expected_cost"],
            "realised_mean_cost": h["realised_mean_cost"],
            "missed_risk_rate": cost["missed_risk"]["rate"],
            "false_alarm_rate": cost["missed_risk"]["false_alarm_rate"],
            "from_log": {
                "mean_cost_model": p.logged["decisions"]["mean_cost_model"],
                "expected_cost": p.logged["decisions"]["last_expected_cost"],
            },
        },
        "latency": {
            "sidecar_critical_path": side_latency["critical_path"],
            "sidecar_total": side_latency["total"],
            "router_decision": p.router["latency"]["decision"],
            "router_step": p.router["latency"]["step"],
            "capture_to_command": p.router["latency"]["capture_to_command"],
        },
    })
}

fn us(v: &Value) -> String {
    v.as_u64()
        .map_or("-".into(), |ns| format!("{:.0} µs", ns as f64 / 1e3))
}

fn pct(v: &Value) -> String {
    v.as_f64()
        .map_or("-".into(), |x| format!("{:.1} %", 100.0 * x))
}

/// The summary for a person.
pub fn print(s: &Value) {
    outln!(
        "vigil demo: {} episodes of `{}`, {} steps{}",
        s["episodes"],
        s["profile"].as_str().unwrap_or("?"),
        s["steps"],
        match (s["shadow"] == true, s["interrupted"] == true) {
            (true, true) => " (shadow mode; interrupted: episodes ended early)",
            (true, false) => " (shadow mode)",
            (false, true) => " (interrupted: episodes ended early)",
            (false, false) => "",
        }
    );
    outln!("  monitors triggered (results): {}", s["triggers"]);
    outln!("  decisions: {}", s["decisions"]);
    outln!(
        "  resolved by stage: {}; latched stops: {} (holds the router could not command: {})",
        s["resolved_by_stage"],
        s["latched_stops"],
        s["holds_unavailable"]
    );
    outln!("  outcomes by failure mode (with vigil / without):");
    for (mode, m) in s["outcomes"].as_object().into_iter().flatten() {
        outln!(
            "    {mode:<24} {:>3} episodes  success {:>3} / {:<3}  violation {:>3} / {:<3}  stopped {}",
            m["episodes"],
            m["success_with"],
            m["success_without"],
            m["violation_with"],
            m["violation_without"],
            m["stopped"]
        );
    }
    let e = &s["effect"];
    outln!(
        "  vigil prevented {} violations and turned {} failures into successes; {} clean successes failed under it",
        e["violations_prevented"],
        e["failures_turned_into_successes"],
        e["false_interventions"]
    );
    let c = &s["cost"];
    outln!(
        "  cost per step (VLA forward passes): E[C] {:.3} ± {:.3} vs always-on {:.2} (saving {}); measured E[C] {}; missed-risk rate {}",
        c["expected_cost"].as_f64().unwrap_or(f64::NAN),
        c["expected_cost_se"].as_f64().unwrap_or(f64::NAN),
        c["always_on"].as_f64().unwrap_or(f64::NAN),
        pct(&c["saving"]),
        c["measured_expected_cost"]
            .as_f64()
            .map_or("-".into(), |x| format!("{x:.3}")),
        pct(&c["missed_risk_rate"]["value"])
    );
    let l = &s["latency"];
    outln!(
        "  latency p50 / p99 / p99.9: sidecar critical path {} / {} / {}; router decision {} / {} / {}; whole step {} / {} / {}",
        us(&l["sidecar_critical_path"]["p50_ns"]),
        us(&l["sidecar_critical_path"]["p99_ns"]),
        us(&l["sidecar_critical_path"]["p999_ns"]),
        us(&l["router_decision"]["p50_ns"]),
        us(&l["router_decision"]["p99_ns"]),
        us(&l["router_decision"]["p999_ns"]),
        us(&l["router_step"]["p50_ns"]),
        us(&l["router_step"]["p99_ns"]),
        us(&l["router_step"]["p999_ns"])
    );
    outln!(
        "  log: {} ({} messages, complete: {}); cost report: {}",
        s["log"]["file"].as_str().unwrap_or("?"),
        s["log"]["messages"],
        s["log"]["complete"],
        s["log"]["cost_report"].as_str().unwrap_or("?")
    );
    outln!(
        "  elapsed {:.1} s — {}",
        s["elapsed_s"].as_f64().unwrap_or(0.0),
        if s["ok"] == true { "OK" } else { "FAILED" }
    );
}
