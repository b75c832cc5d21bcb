//! `vigil demo`: runs vigil's processes end to end and prints a summary. Today that is two
//! stages: an IPC round trip (an `ipc echo` process subscribes to every signal, an `ipc send`
//! process publishes one example frame on each, and every frame must arrive bit for bit and
//! valid), then the simulator (`vigil sim` runs a few episodes while `vigil inspect` watches
//! every service, rates, sizes and rejects, and `vigil record` logs them all to
//! `--out DIR/demo.mcap`, which is then read back), while `vigil sidecar` judges every step with
//! the profile's shipped models (`monitor-models/<profile>`) and each result must reach the log.
//! The router joins when it is built.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use clap::Args as ClapArgs;
use ipc_schemas::Signal;
use serde_json::{json, Value};

use super::outln;
use super::{emit, LiveArgs};
use crate::Failure;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub live: LiveArgs,
    /// Simulator profile of the second stage: tiny, openvla or pi0.
    #[arg(long, default_value = "tiny")]
    pub profile: String,
    /// Simulated episodes.
    #[arg(long, default_value_t = 3)]
    pub episodes: u64,
    /// Model directory the sidecar judges with (default `monitor-models/<profile>`).
    #[arg(long)]
    pub models: Option<std::path::PathBuf>,
    /// Directory for the run's MCAP log (`demo.mcap`).
    #[arg(long, default_value = "vigil-demo")]
    pub out: std::path::PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

fn spawn(
    args: &[String],
) -> Result<(Child, std::io::Lines<BufReader<std::process::ChildStdout>>), Failure> {
    let exe = std::env::current_exe()?;
    let mut child = Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()?;
    let stdout = child
        .stdout
        .take()
        .ok_or_else(|| anyhow::anyhow!("child has no stdout"))?;
    Ok((child, BufReader::new(stdout).lines()))
}

fn events(
    lines: &mut impl Iterator<Item = std::io::Result<String>>,
    until: &str,
) -> Result<Vec<Value>, Failure> {
    let mut out = Vec::new();
    for line in lines {
        let v: Value = serde_json::from_str(&line?)?;
        let done = v["event"] == until;
        out.push(v);
        if done {
            break;
        }
    }
    Ok(out)
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let started = Instant::now();
    let live = [
        "--prefix".to_string(),
        a.live.prefix.clone(),
        "--robot".into(),
        a.live.robot.clone(),
        "--source".into(),
        a.live.source.as_str().into(),
    ];
    let n = Signal::ALL.len();
    let model = format!("{:x}", vigil::examples::example_model_id());
    let mut echo_args: Vec<String> = [
        "ipc",
        "echo",
        "--all",
        "--timeout-s",
        "20",
        "--model-id",
        &model,
    ]
    .map(String::from)
    .to_vec();
    echo_args.extend(live.iter().cloned());
    echo_args.extend(["--count".into(), n.to_string()]);
    let (mut echo, mut echo_out) = spawn(&echo_args)?;
    events(&mut echo_out, "ready")?;

    let mut send_args: Vec<String> = ["ipc", "send", "--all"].map(String::from).to_vec();
    send_args.extend(live.iter().cloned());
    let (mut send, mut send_out) = spawn(&send_args)?;
    let sent = events(&mut send_out, "summary")?;
    let received = events(&mut echo_out, "summary")?;
    let send_ok = send.wait()?.success();
    let echo_ok = echo.wait()?.success();

    let key = |v: &Value| {
        (
            v["service"].as_str().unwrap_or("").to_string(),
            v["header_hex"].clone(),
            v["payload_hex"].clone(),
        )
    };
    let sent_frames: BTreeMap<_, _> = sent
        .iter()
        .filter(|v| v["event"] == "frame")
        .map(|v| (key(v).0.clone(), key(v)))
        .collect();
    let mut matched = 0usize;
    let mut valid = 0usize;
    for v in received.iter().filter(|v| v["event"] == "frame") {
        let k = key(v);
        if sent_frames.get(&k.0) == Some(&k) {
            matched += 1;
        }
        if v["valid"] == true {
            valid += 1;
        }
    }
    let ipc_ok = send_ok && echo_ok && matched == n && valid == n;
    let sim = simulate(a)?;
    let sim_ok = sim["ok"] == true;
    let ok = ipc_ok && sim_ok;
    let summary = json!({
        "ipc_round_trip": {"signals": n, "sent": sent_frames.len(), "received_bit_exact": matched, "received_valid": valid, "ok": ipc_ok},
        "simulation": sim,
        "elapsed_s": started.elapsed().as_secs_f64(),
        "ok": ok,
    });
    if a.json {
        emit(&summary);
    } else {
        outln!("vigil demo");
        outln!("  1. IPC round trip: {n} signals, {} sent, {matched} received bit-exact, {valid} valid", sent_frames.len());
        outln!("  2. simulator ({}, {} episodes):", a.profile, a.episodes);
        for e in sim["episodes"].as_array().into_iter().flatten() {
            outln!(
                "       episode {}: {} after {} steps (failure mode: {})",
                e["episode"],
                if e["success"] == true {
                    "success"
                } else {
                    "failure"
                },
                e["steps"],
                e["failure"].as_str().unwrap_or("?")
            );
        }
        for s in sim["services"].as_array().into_iter().flatten() {
            let rate = s["rate_hz"]
                .as_f64()
                .map_or("-".into(), |r| format!("{r:.0} Hz"));
            let (frames, bytes) = (s["frames"].to_string(), s["payload_bytes_last"].to_string());
            outln!(
                "       {:<40} {frames:>6} frames {rate:>8} {bytes:>9} B  rejected {}",
                s["name"].as_str().unwrap_or(""),
                s["rejected"]
            );
        }
        let log = &sim["log"];
        outln!(
            "  3. log {}: {} messages on {} topics, {} dropped, {} steps missing, {} rejected, every step of every episode: {}, complete: {}",
            log["file"].as_str().unwrap_or("?"),
            log["read_back"]["messages"],
            log["read_back"]["topics"]
                .as_object()
                .map_or(0, |t| t.len()),
            log["recorder"]["dropped_queue"],
            log["recorder"]["steps_missed"],
            log["recorder"]["rejected"],
            log["every_step"],
            log["read_back"]["complete"]
        );
        let m = &sim["monitor"];
        let c = &m["sidecar"]["counters"];
        let crit = &m["sidecar"]["latency"]["critical_path"];
        outln!(
            "  4. sidecar ({}): {} results for {} steps ({} with every score and no reason, {} triggered, {} missing input), {} in the log; critical path p50 {} µs, p99 {} µs",
            m["models"].as_str().unwrap_or("?"),
            c["results"],
            m["steps"],
            c["clean"],
            c["triggered"],
            c["missing_input"],
            m["results_logged"],
            crit["p50_ns"].as_u64().unwrap_or(0) / 1000,
            crit["p99_ns"].as_u64().unwrap_or(0) / 1000
        );
        outln!(
            "  elapsed {:.2} s — {}",
            started.elapsed().as_secs_f64(),
            if ok { "OK" } else { "FAILED" }
        );
    }
    if ok {
        Ok(())
    } else {
        Err(anyhow::anyhow!("the demo found lost, changed or rejected frames").into())
    }
}

/// Stage 2: the simulator runs `--episodes` while `vigil inspect` watches every service.
fn simulate(a: &Args) -> Result<Value, Failure> {
    let base = [
        "--prefix".to_string(),
        a.live.prefix.clone(),
        "--robot".into(),
        a.live.robot.clone(),
    ];
    let mut inspect_args: Vec<String> = ["inspect", "--json"].map(String::from).to_vec();
    inspect_args.extend(base.iter().cloned());
    let (mut inspect, mut inspect_out) = spawn(&inspect_args)?;
    std::fs::create_dir_all(&a.out)
        .map_err(|e| Failure::usage(anyhow::anyhow!("cannot create {}: {e}", a.out.display())))?;
    let log = a.out.join("demo.mcap");
    let models = a
        .models
        .clone()
        .unwrap_or_else(|| std::path::Path::new("monitor-models").join(&a.profile));
    if !models.join("thresholds.toml").exists() {
        return Err(Failure::usage(anyhow::anyhow!(
            "{}: no model directory with thresholds.toml (run the demo from vigil's repository, or pass --models)",
            models.display()
        )));
    }
    let mut sidecar_args: Vec<String> = ["sidecar", "--json", "--stats-ms", "500", "--models"]
        .map(String::from)
        .to_vec();
    sidecar_args.push(models.to_string_lossy().into_owned());
    sidecar_args.extend(base.iter().cloned());
    let (mut sidecar, mut sidecar_out) = spawn(&sidecar_args)?;
    events(&mut sidecar_out, "sidecar")?;
    let mut record_args: Vec<String> = ["record", "--json", "--tensors", "pooled", "--meta"]
        .map(String::from)
        .to_vec();
    record_args.extend([format!("profile={}", a.profile), "--out".into()]);
    record_args.push(log.to_string_lossy().into_owned());
    record_args.extend(base.iter().cloned());
    let (mut record, mut record_out) = spawn(&record_args)?;
    events(&mut record_out, "recording")?;
    // The recorder subscribes within a discovery round of the sim's services appearing; the
    // sim waits for it, so the log holds every step from the first.
    let mut sim_args: Vec<String> = ["sim", "--hz", "50", "--wait-for", "vigil-record"]
        .map(String::from)
        .to_vec();
    sim_args.extend(base.iter().cloned());
    sim_args.extend([
        "--profile".into(),
        a.profile.clone(),
        "--episodes".into(),
        a.episodes.to_string(),
    ]);
    let (mut sim, mut sim_out) = spawn(&sim_args)?;
    let sim_lines = events(&mut sim_out, "summary")?;
    let sim_ok = sim.wait()?.success();
    // SAFETY: kill(2) only sends SIGTERM to our own child, whose pid we hold; it reads no memory.
    unsafe { libc::kill(sidecar.id() as i32, libc::SIGTERM) };
    let judged = events(&mut sidecar_out, "summary")?;
    let sidecar_ok = sidecar.wait()?.success();
    // SAFETY: kill(2) only sends SIGTERM to our own child, whose pid we hold; it reads no memory.
    unsafe { libc::kill(inspect.id() as i32, libc::SIGTERM) };
    let seen = events(&mut inspect_out, "summary")?;
    let inspect_ok = inspect.wait()?.success();
    // SAFETY: as above, our own child.
    unsafe { libc::kill(record.id() as i32, libc::SIGTERM) };
    let recorded = events(&mut record_out, "summary")?;
    let record_ok = record.wait()?.success();
    let logged = read_log(&log);
    let rec = recorded
        .last()
        .map(|v| v["record"].clone())
        .unwrap_or(Value::Null);
    let episodes: Vec<Value> = sim_lines
        .iter()
        .filter(|v| v["event"] == "episode")
        .cloned()
        .collect();
    // The log holds every step of every episode, from step 0.
    let every_step = episodes.iter().all(|e| {
        let got = &logged["action_steps"][e["episode"].to_string()];
        got["steps"] == e["steps"] && got["from_step_0_without_gaps"] == true
    });
    let log_ok = record_ok
        && rec["dropped_queue"] == 0
        && rec["rejected"] == 0
        && rec["steps_missed"] == 0
        && every_step
        && logged["complete"] == true
        && logged["messages"].as_u64().is_some_and(|m| m > 0);
    // Every step of every episode judged once, and every result in the log.
    let judged = judged.last().cloned().unwrap_or(Value::Null);
    let steps: u64 = episodes.iter().filter_map(|e| e["steps"].as_u64()).sum();
    let logged_results = logged["topics"]["/base/monitor"].as_u64().unwrap_or(0);
    let monitor_ok = sidecar_ok
        && judged["published"].as_u64() == Some(steps)
        && judged["counters"]["results"].as_u64() == Some(steps)
        && judged["join"]["holes"] == 0
        && logged_results == steps;
    let services = seen
        .last()
        .map(|v| v["services"].clone())
        .unwrap_or(Value::Null);
    let rejected: u64 = services
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|s| {
            s["rejected"]
                .as_object()
                .into_iter()
                .flatten()
                .map(|(_, v)| v.as_u64().unwrap_or(0))
        })
        .sum();
    Ok(json!({
        "episodes": episodes,
        "services": services,
        "rejected": rejected,
        "log": {"file": log, "recorder": rec, "read_back": logged, "every_step": every_step, "ok": log_ok},
        "monitor": {"models": models, "steps": steps, "sidecar": judged, "results_logged": logged_results, "ok": monitor_ok},
        "ok": sim_ok && inspect_ok && log_ok && monitor_ok && rejected == 0 && episodes.len() as u64 == a.episodes,
    }))
}

/// Reads the demo's log back through vigil's own reader: message counts per topic, and the
/// steps each episode has on the `action` channel.
fn read_log(path: &std::path::Path) -> Value {
    use std::collections::BTreeSet;
    use vigil::logfile::codec::Codec;
    use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
    struct Counts {
        topics: BTreeMap<String, u64>,
        steps: BTreeMap<u64, BTreeSet<u64>>,
        codec: Option<Codec>,
    }
    impl Visitor for Counts {
        fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
            *self.topics.entry(c.topic.clone()).or_default() += 1;
            if c.signal == Some(Signal::Action) {
                let codec = self.codec.as_ref().ok_or("no codec")?;
                let f = codec
                    .decode_frame(Signal::Action, data)
                    .map_err(|e| e.to_string())?;
                let n = core::mem::size_of::<ipc_schemas::Common>();
                let common: ipc_schemas::Common = f
                    .header
                    .get(..n)
                    .and_then(|b| bytemuck::try_pod_read_unaligned(b).ok())
                    .ok_or("short action header")?;
                self.steps
                    .entry(common.episode)
                    .or_default()
                    .insert(common.step);
            }
            Ok(())
        }
    }
    let mut counts = Counts {
        topics: BTreeMap::new(),
        steps: BTreeMap::new(),
        codec: Codec::new().ok(),
    };
    match LogReader::open(path).and_then(|mut r| {
        let report = r.read(&mut counts)?;
        Ok((r.complete(), report))
    }) {
        Ok((complete, report)) => {
            // Each episode's recorded steps as (count, whether they are 0..count without gaps).
            let steps: BTreeMap<String, Value> = counts
                .steps
                .iter()
                .map(|(e, s)| {
                    let whole = s.iter().copied().eq(0..s.len() as u64);
                    (
                        e.to_string(),
                        json!({"steps": s.len(), "from_step_0_without_gaps": whole}),
                    )
                })
                .collect();
            json!({
                "complete": complete, "messages": report.messages, "topics": counts.topics,
                "action_steps": steps,
            })
        }
        Err(e) => json!({"error": e.to_string()}),
    }
}
