//! `vigil demo`: vigil end to end as real processes on the shipped defaults, and what it
//! changed. It starts, in order, `vigil record` (the one log writer), `vigil sidecar` (the
//! profile's shipped models and thresholds, `monitor-models/<profile>`), `vigil router` (the
//! example policy), the stronger model (`vigil sim --role strong`), then the simulated VLA,
//! robot and operator in closed loop (`vigil sim --controller router`), which waits until the
//! recorder, sidecar and router have subscribed. It shows a progress bar over the episodes,
//! then stops the processes in order (SIGTERM; each writes its summary), reads the log back
//! and prints the summary (`summary`): what the monitors triggered, what the router decided
//! and resolved, the outcome of every failure mode with vigil and without it (the simulator's
//! counterfactual: the same episode executed as the VLA alone would have), the cost account
//! and latencies. Ctrl-C ends the simulator early; everything else shuts down the same way.

use std::io::{BufRead, BufReader, IsTerminal, Write};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use clap::Args as ClapArgs;
use serde_json::{json, Value};

use super::emit;
use crate::Failure;

mod summary;

#[derive(ClapArgs, Debug)]
pub struct Args {
    #[command(flatten)]
    pub at: super::Robot,
    /// Simulator profile: tiny, openvla or pi0.
    #[arg(long, default_value = "tiny")]
    pub profile: String,
    /// Simulated episodes.
    #[arg(long, default_value_t = 20)]
    pub episodes: u64,
    /// Seed of the simulated episodes.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Steps per second of the simulated VLA.
    #[arg(long, default_value_t = 50.0, value_parser = super::hz)]
    pub hz: f64,
    /// Model directory the sidecar judges with (default `monitor-models/<profile>`).
    #[arg(long)]
    pub models: Option<std::path::PathBuf>,
    /// Run the router in shadow mode: it commands the VLA's chunks unchanged.
    #[arg(long)]
    pub shadow: bool,
    /// What the simulated VLA publishes as hidden states: one pooled row per layer, or every
    /// token (the sidecar then pools them, as with a VLA that cannot pool on its side).
    #[arg(long, value_enum, default_value = "pooled")]
    pub hidden: super::sim::HiddenMode,
    /// Directory for the run's MCAP log (`demo.mcap`) and the router's cost report
    /// (`cost.json`).
    #[arg(long, default_value = "vigil-demo")]
    pub out: std::path::PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// A child process with its stdout's JSON lines. A thread reads them from the start to the
/// end, whether or not the demo is waiting for one: a pipe left unread fills at 64 KB, and the
/// child's events then queue until its own outlet drops them (a router that raises hundreds of
/// alerts in a long run would lose the rest of them).
struct Proc {
    name: &'static str,
    child: Child,
    events: std::sync::mpsc::Receiver<Value>,
    seen: Vec<Value>,
}

impl Proc {
    fn spawn(name: &'static str, args: &[String]) -> Result<Proc, Failure> {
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
            .ok_or_else(|| anyhow::anyhow!("{name} has no stdout"))?;
        let (tx, events) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name(format!(
                "demo-{}",
                args.first().map_or("child", |s| s.as_str())
            ))
            .spawn(move || {
                for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                    if let Ok(v) = serde_json::from_str::<Value>(&line) {
                        // The demo has stopped listening (it failed): keep draining the pipe.
                        let _ = tx.send(v);
                    }
                }
            })?;
        Ok(Proc {
            name,
            child,
            events,
            seen: Vec::new(),
        })
    }

    /// Reads events until one named `until` (or the end of the output); calls `f` on each.
    fn until(&mut self, until: &str, f: &mut dyn FnMut(&Value)) -> Result<Option<Value>, Failure> {
        while let Ok(v) = self.events.recv() {
            f(&v);
            self.seen.push(v.clone());
            if v["event"] == until {
                return Ok(Some(v));
            }
        }
        Ok(None)
    }

    /// Waits for the event the process prints once its ports are open.
    fn ready(&mut self, event: &str) -> Result<(), Failure> {
        match self.until(event, &mut |_| {})? {
            Some(_) => Ok(()),
            None => Err(anyhow::anyhow!("{} exited before it was ready", self.name).into()),
        }
    }

    /// SIGTERM, then its summary and exit status.
    fn stop(&mut self) -> Result<(Value, bool), Failure> {
        // SAFETY: kill(2) only sends SIGTERM to our own child, whose pid we hold; it reads no
        // memory.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let summary = self.until("summary", &mut |_| {})?.unwrap_or(Value::Null);
        Ok((summary, self.child.wait()?.success()))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // A process still running when the demo fails is not left behind.
        if let Ok(None) = self.child.try_wait() {
            // SAFETY: as in `stop`: a signal to our own child.
            unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
            let _ = self.child.wait();
        }
    }
}

/// One line on stderr, redrawn, when it is a terminal.
fn progress(done: u64, total: u64, failed_without: u64, prevented: u64) {
    let mut err = std::io::stderr();
    if !err.is_terminal() || total == 0 {
        return;
    }
    let width = 30;
    let filled = (done * width / total) as usize;
    let _ = write!(
        err,
        "\r  [{}{}] {done}/{total} episodes, {prevented} of {failed_without} failures prevented ",
        "#".repeat(filled),
        "-".repeat(width as usize - filled)
    );
    if done == total {
        let _ = writeln!(err);
    }
    let _ = err.flush();
}

/// On SIGINT/SIGTERM to the demo alone (not its process group), the simulator is told to end
/// its episodes early, so the rest shuts down in order as after a full run.
fn forward_interrupt(pid: u32) {
    std::thread::spawn(move || loop {
        if vigil::ipc::shutdown::requested() {
            // SAFETY: kill(2) sends SIGINT to our own child, whose pid we hold; it reads no
            // memory. If the child already exited, the call fails harmlessly.
            unsafe { libc::kill(pid as i32, libc::SIGINT) };
            return;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    });
}

pub fn run(a: &Args) -> Result<(), Failure> {
    let started = Instant::now();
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
    std::fs::create_dir_all(&a.out)
        .map_err(|e| Failure::usage(anyhow::anyhow!("cannot create {}: {e}", a.out.display())))?;
    let log = a.out.join("demo.mcap");
    let report = a.out.join("cost.json");
    let base: Vec<String> = vec![
        "--prefix".into(),
        a.at.prefix.clone(),
        "--robot".into(),
        a.at.robot.clone(),
    ];
    let with = |args: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        v.extend(base.iter().cloned());
        v
    };
    let path = |p: &std::path::Path| p.to_string_lossy().into_owned();

    let mut record = Proc::spawn(
        "vigil record",
        &with(&[
            "record",
            "--json",
            "--tensors",
            "pooled",
            "--meta",
            &format!("profile={}", a.profile),
            "--out",
            &path(&log),
        ]),
    )?;
    record.ready("recording")?;
    let mut sidecar = Proc::spawn(
        "vigil sidecar",
        &with(&[
            "sidecar",
            "--json",
            "--stats-ms",
            "500",
            "--models",
            &path(&models),
        ]),
    )?;
    sidecar.ready("sidecar")?;
    let mut router_args = with(&[
        "router",
        "--json",
        "--truth",
        "--stats-ms",
        "500",
        "--report",
        &path(&report),
        "--trust",
        "monitor=vigil-sidecar",
    ]);
    if a.shadow {
        router_args.push("--shadow".into());
    }
    let mut router = Proc::spawn("vigil router", &router_args)?;
    router.ready("router")?;
    let (seed, episodes, hz) = (a.seed.to_string(), a.episodes.to_string(), a.hz.to_string());
    let hidden = match a.hidden {
        super::sim::HiddenMode::Pooled => "pooled",
        super::sim::HiddenMode::Full => "full",
    };
    let sim_common = [
        "--profile",
        a.profile.as_str(),
        "--seed",
        seed.as_str(),
        "--hidden",
        hidden,
    ];
    let mut strong_args = with(&["sim", "--role", "strong"]);
    strong_args.extend(sim_common.iter().map(|s| s.to_string()));
    let mut strong = Proc::spawn("vigil sim --role strong", &strong_args)?;
    strong.ready("ready")?;
    let mut sim_args = with(&[
        "sim",
        "--controller",
        "router",
        "--episodes",
        &episodes,
        "--hz",
        &hz,
        "--wait-for",
        "vigil-record",
        "--wait-for",
        "vigil-sidecar",
        "--wait-for",
        "vigil-router",
    ]);
    sim_args.extend(sim_common.iter().map(|s| s.to_string()));
    let mut sim = Proc::spawn("vigil sim", &sim_args)?;
    forward_interrupt(sim.child.id());
    let (mut done, mut failed_without, mut prevented) = (0, 0, 0);
    let sim_summary = sim.until("summary", &mut |v| {
        if v["event"] == "episode" {
            done += 1;
            let without = v["without"]["success"] == true;
            failed_without += u64::from(!without);
            prevented += u64::from(!without && summary::safe_end(v));
            progress(done, a.episodes, failed_without, prevented);
        }
    })?;
    let sim_ok = sim.child.wait()?.success() && sim_summary.is_some();
    // Downstream first, the recorder last, so the log holds every summary's last stats.
    let (strong_summary, strong_ok) = strong.stop()?;
    let (router_summary, router_ok) = router.stop()?;
    let (sidecar_summary, sidecar_ok) = sidecar.stop()?;
    let (record_summary, record_ok) = record.stop()?;
    let episodes: Vec<Value> = sim
        .seen
        .iter()
        .filter(|v| v["event"] == "episode")
        .cloned()
        .collect();
    let logged = summary::read_log(&log);
    let mut out = summary::build(&summary::Parts {
        episodes: &episodes,
        router: &router_summary,
        sidecar: &sidecar_summary,
        logged: &logged,
    });
    let processes_ok = sim_ok && strong_ok && router_ok && sidecar_ok && record_ok;
    let rec = &record_summary["record"];
    out["log"] = json!({
        "file": log,
        "cost_report": report,
        "complete": logged["complete"],
        "messages": logged["messages"],
        "dropped": rec["dropped_queue"],
        "rejected": rec["rejected"],
    });
    out["processes_ok"] = json!(processes_ok);
    out["strong_model"] = json!({"answered": strong_summary["answered"]});
    out["elapsed_s"] = json!(started.elapsed().as_secs_f64());
    out["profile"] = json!(a.profile);
    out["shadow"] = json!(a.shadow);
    // Interrupted (Ctrl-C), the simulator ends its episodes early: fewer episodes than asked
    // for is then a clean end, not a failure, as long as everything else shut down whole.
    let interrupted = vigil::ipc::shutdown::requested();
    let ok = processes_ok
        && logged["complete"] == true
        && (episodes.len() as u64 == a.episodes || interrupted)
        && logged["decisions"]["steps"] == out["steps"];
    out["interrupted"] = json!(interrupted);
    out["ok"] = json!(ok);
    if a.json {
        emit(&out);
    } else {
        summary::print(&out);
    }
    if ok {
        Ok(())
    } else {
        Err(anyhow::anyhow!(
            "the demo did not run through: a process failed, or the log does not hold every decision (see the summary)"
        )
        .into())
    }
}
