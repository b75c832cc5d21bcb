//! vigil end to end as processes: `vigil demo` (recorder, sidecar with the profile's shipped
//! heads, router, the simulated VLA, robot and operator in closed loop) at each rate, measured
//! from outside:
//! - per step, from the publish times the log holds ([`vigil_perf::steps`]): the critical path
//!   (last VLA input → the sidecar's result published), the decision path (result → command,
//!   steps approved at once) and the whole step (first input → command), raw and corrected
//!   for coordinated omission against the control period;
//! - the floor, in the same run and on the same schedule: the raw iceoryx2 event round trip of
//!   a header-only frame to a child that answers at once ([`vigil_perf::floor`]);
//! - each process's CPU time per step, peak and final resident memory, and its RSS over the
//!   run (`--soak` runs for `--secs` of wall time, interrupting the demo when it is up, and
//!   fails when vigil's processes grow after the first fifth, or anything was dropped,
//!   rejected or left unjudged; [`soak_failures`]);
//! - with `--envelope`: vigil's processes (and the floor's far side) pinned to `--vigil-cpus`
//!   under a memory cgroup of `--memory-mb`, while a CPU-bound stand-in for the VLA's own work
//!   runs on `--vla-cpus` beside the simulated VLA; the stand-in's rate alone and during the
//!   run gives the slowdown vigil causes it (the simulator's own CPU on that core reported
//!   beside it, since it is the VLA's share, not vigil's).
//!
//! `cargo build --release && cargo run --release -p vigil-perf --bin system_latency --
//! [--profile openvla] [--hidden pooled|full] [--rates 10,50] [--secs 30] [--envelope]
//! [--vigil target/release/vigil] [--out DIR] [--json] [--soak [--strict-deadlines]]`

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};
use vigil::clock::monotonic_ns;
use vigil::ipc::{create_node, shutdown};
use vigil_perf::floor::{self, Floor};
use vigil_perf::harness::{arg, fail};
use vigil_perf::procs::{self, MemoryCgroup, Sampler};
use vigil_perf::steps;

/// Mean steps per episode at the frozen difficulty (`offline_throughput`'s 40-episode runs),
/// to turn seconds into episodes.
fn steps_per_episode(profile: &str) -> f64 {
    match profile {
        "openvla" => 77.0,
        "pi0" => 40.0,
        _ => 41.0,
    }
}

fn cpus(s: &str) -> Vec<usize> {
    s.split(',').filter_map(|c| c.trim().parse().ok()).collect()
}

/// `--launch CPUS CGROUP PROGRAM ARGS…`: pins itself, joins the cgroup (or none: `-`), then
/// becomes PROGRAM, so every process PROGRAM starts inherits both.
fn launch(args: &[String]) -> ! {
    use std::os::unix::process::CommandExt;
    let [cpu_list, cgroup, program, rest @ ..] = args else {
        fail("--launch CPUS CGROUP PROGRAM ARGS…".into())
    };
    procs::pin(0, &cpus(cpu_list)).unwrap_or_else(|e| fail(format!("pin: {e}")));
    if cgroup != "-" {
        std::fs::write(Path::new(cgroup).join("cgroup.procs"), "0")
            .unwrap_or_else(|e| fail(format!("{cgroup}: {e}")));
    }
    let e = Command::new(program).args(rest).exec();
    fail(format!("{program}: {e}"))
}

/// `--standin`: the VLA's own CPU work, register-bound FMAs; prints the iterations done every
/// 100 ms as `{"event":"standin","t_ns":…,"iters":…}` until killed.
fn standin() -> ! {
    let mut acc = [1.0f64, 1.1, 1.2, 1.3, 1.4, 1.5, 1.6, 1.7];
    let (mut iters, mut next) = (0u64, Instant::now());
    loop {
        for _ in 0..10_000 {
            for a in acc.iter_mut() {
                *a = a.mul_add(0.999_999, 1e-6);
            }
        }
        iters += 1;
        std::hint::black_box(&acc);
        if Instant::now() >= next {
            next += Duration::from_millis(100);
            println!(
                "{{\"event\":\"standin\",\"t_ns\":{},\"iters\":{iters}}}",
                monotonic_ns()
            );
        }
    }
}

/// The stand-in's iterations per second between two CLOCK_MONOTONIC instants.
fn rate(samples: &[(u64, u64)], from: u64, to: u64) -> Option<f64> {
    let a = samples.iter().find(|(t, _)| *t >= from)?;
    let b = samples.iter().rev().find(|(t, _)| *t <= to)?;
    (b.0 > a.0).then(|| (b.1 - a.1) as f64 / ((b.0 - a.0) as f64 / 1e9))
}

struct StandIn {
    child: Child,
    samples: Arc<Mutex<Vec<(u64, u64)>>>,
}

impl StandIn {
    fn start(cpu_list: &[usize]) -> StandIn {
        let me = std::env::current_exe().unwrap_or_else(|e| fail(e.to_string()));
        let mut child = Command::new(me)
            .arg("--standin")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| fail(e.to_string()));
        procs::pin(child.id(), cpu_list).unwrap_or_else(|e| fail(format!("pin stand-in: {e}")));
        let samples = Arc::new(Mutex::new(Vec::new()));
        let out = child.stdout.take();
        let keep = samples.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out.into_iter().next()?).lines() {
                let v: Value = serde_json::from_str(&line.ok()?).ok()?;
                let s = (v["t_ns"].as_u64()?, v["iters"].as_u64()?);
                keep.lock().ok()?.push(s);
            }
            Some(())
        });
        StandIn { child, samples }
    }

    fn rate(&self, from: u64, to: u64) -> Option<f64> {
        rate(&self.samples.lock().ok()?, from, to)
    }
}

impl Drop for StandIn {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

struct Settings {
    vigil: PathBuf,
    profile: String,
    hidden: String,
    secs: f64,
    /// Run for `secs` of wall time (the soak): episodes enough for several times that, and
    /// the demo interrupted once the time is up (it then ends its episodes and shuts down in
    /// order). Otherwise the run is `secs` worth of episodes at the usual episode length.
    timed: bool,
    envelope: Option<Envelope>,
    out: PathBuf,
}

struct Envelope {
    vigil_cpus: Vec<usize>,
    vla_cpus: Vec<usize>,
    memory_mb: u64,
}

/// Processes that stand for the VLA, not vigil: the simulated VLA and the stronger model.
fn is_vla(label: &str) -> bool {
    label.starts_with("vigil sim")
}

/// One rate: the demo run, sampled, pinged beside, and its log read back.
fn run_rate(s: &Settings, hz: f64, tag: &str) -> Value {
    let period = Duration::from_secs_f64(1.0 / hz);
    let estimate = s.secs * hz / steps_per_episode(&s.profile);
    let episodes = ((estimate * if s.timed { 4.0 } else { 1.0 }).round() as u64).max(1);
    let dir = s.out.join(format!("{}-{}-{hz}hz", s.profile, s.hidden));
    let _ = std::fs::remove_dir_all(&dir);
    let root = std::env::temp_dir().join(format!("vigil-{tag}"));
    std::fs::create_dir_all(&root).unwrap_or_else(|e| fail(e.to_string()));

    let cgroup = s.envelope.as_ref().map(|e| {
        MemoryCgroup::create(&format!("vigil-perf-{tag}"), e.memory_mb << 20).unwrap_or_else(
            |why| {
                fail(format!(
                    "memory cgroup: {why} (run as root, or drop --envelope)"
                ))
            },
        )
    });
    let standin = s.envelope.as_ref().map(|e| StandIn::start(&e.vla_cpus));
    let alone_from = monotonic_ns();
    if standin.is_some() {
        std::thread::sleep(Duration::from_secs(4));
    }
    let alone_to = monotonic_ns();

    let mut pong = floor::spawn_pong(tag, &root);
    if let (Some(e), Some(cg)) = (&s.envelope, &cgroup) {
        procs::pin(pong.id(), &e.vigil_cpus).unwrap_or_else(|err| fail(format!("pin: {err}")));
        let _ = cg.add(pong.id());
    }
    let me = std::env::current_exe().unwrap_or_else(|e| fail(e.to_string()));
    let demo_args: Vec<String> = [
        "demo",
        "--profile",
        &s.profile,
        "--hidden",
        &s.hidden,
        "--hz",
        &hz.to_string(),
        "--episodes",
        &episodes.to_string(),
        "--out",
        &dir.to_string_lossy(),
        "--prefix",
        tag,
        "--json",
    ]
    .iter()
    .map(|a| a.to_string())
    .collect();
    let mut cmd = match (&s.envelope, &cgroup) {
        (Some(e), Some(cg)) => {
            let list: Vec<String> = e.vigil_cpus.iter().map(|c| c.to_string()).collect();
            let mut c = Command::new(&me);
            c.arg("--launch")
                .arg(list.join(","))
                .arg(&cg.dir)
                .arg(&s.vigil)
                .args(&demo_args);
            c
        }
        _ => {
            let mut c = Command::new(&s.vigil);
            c.args(&demo_args);
            c
        }
    };
    let mut demo = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| fail(format!("{}: {e}", s.vigil.display())));
    let demo_out = demo.stdout.take();
    let summary = std::thread::spawn(move || {
        let last = BufReader::new(demo_out?)
            .lines()
            .map_while(Result::ok)
            .last()?;
        serde_json::from_str::<Value>(&last).ok()
    });

    // The floor and the sampler share this thread, on the step schedule.
    let node = create_node("system-latency", &floor::env_of(tag, &root))
        .unwrap_or_else(|e| fail(e.to_string()));
    let mut ping = Floor::open(&node, tag);
    let mut floor_hist = steps::histogram();
    let mut sampler = Sampler::new(demo.id());
    let (mut n, mut next_sample) = (0u64, Instant::now());
    let (started, mut interrupted) = (Instant::now(), false);
    while matches!(demo.try_wait(), Ok(None)) {
        let t0 = Instant::now();
        if s.timed && !interrupted && started.elapsed().as_secs_f64() >= s.secs {
            // SAFETY: kill(2) with the pid of the demo this process spawned; it reads no
            // memory. The demo tells its simulator to end early, as on Ctrl-C.
            unsafe { libc::kill(demo.id() as i32, libc::SIGINT) };
            interrupted = true;
        }
        if t0 >= next_sample {
            next_sample = t0 + Duration::from_millis(100);
            for pid in sampler.sample() {
                let label = sampler
                    .seen
                    .get(&pid)
                    .map(|x| x.label.clone())
                    .unwrap_or_default();
                if let (Some(e), Some(cg), true) = (&s.envelope, &cgroup, is_vla(&label)) {
                    let _ = procs::pin(pid, &e.vla_cpus);
                    let _ = cg.release(pid);
                }
            }
        }
        if let Some(rt) = ping.round_trip(n) {
            floor_hist.saturating_record(rt);
        }
        n += 1;
        if let Some(d) = period.checked_sub(t0.elapsed()) {
            std::thread::sleep(d);
        }
        if shutdown::requested() {
            let _ = demo.kill();
        }
    }
    let exited_ok = demo.wait().map(|st| st.success()).unwrap_or(false);
    let summary = summary.join().ok().flatten().unwrap_or(Value::Null);
    // Interrupted on time, the demo has fewer episodes than it was asked for and says so; it
    // ran through when every process ended cleanly and the log is whole and holds every step's
    // decision.
    let demo_ok = exited_ok
        || (interrupted
            && summary["processes_ok"] == true
            && summary["log"]["complete"] == true
            && summary["steps"].as_u64().is_some_and(|n| n > 0));
    // The floor's own CPU per round trip: one wake-up, one receive, one publish and notify —
    // what the cheapest event-driven step costs on this machine.
    let floor_cpu_us = procs::cpu_ns(pong.id())
        .filter(|_| !floor_hist.is_empty())
        .map(|ns| ns as f64 / 1e3 / floor_hist.len() as f64);
    // SAFETY: kill(2) with a pid this process spawned and still owns; it reads no memory.
    unsafe { libc::kill(pong.id() as i32, libc::SIGTERM) };
    let _ = pong.wait();
    let _ = std::fs::remove_dir_all(&root);

    let log = dir.join("demo.mcap");
    let lat = steps::read(&log, period.as_nanos() as u64).unwrap_or_else(|e| fail(e));
    // Steps published (from the log), not the demo's count: a run whose router stalled
    // reports fewer steps than the processes worked on.
    let steps_n = lat.steps.max(1);
    let (run_from, run_to) = lat.span.unwrap_or((alone_to, monotonic_ns()));
    let run_secs = (run_to.saturating_sub(run_from)) as f64 / 1e9;
    let tick = procs::ticks_per_second();
    let mut processes = serde_json::Map::new();
    for seen in sampler.seen.values() {
        let cpu_s = seen.last.cpu_ticks as f64 / tick;
        let growth = seen.rss_growth(0.2);
        processes.insert(
            seen.label.clone(),
            json!({
                "cpu_us_per_step": cpu_s * 1e6 / steps_n as f64,
                "cpu_share": cpu_s / run_secs.max(1e-9),
                "peak_rss_mb": seen.last.peak_kib as f64 / 1024.0,
                "cpus": seen.cpus,
                "rss_mb_after_first_fifth": growth.map(|g| g.0 as f64 / 1024.0),
                "rss_mb_at_end": growth.map(|g| g.1 as f64 / 1024.0),
            }),
        );
    }
    let mut row = json!({
        "profile": s.profile, "hidden": s.hidden, "target_hz": hz, "episodes": episodes,
        "achieved_hz": lat.steps as f64 / run_secs.max(1e-9), "demo_ok": demo_ok,
        "interrupted_on_time": interrupted,
        "log": log, "steps": lat.json(), "floor_event_round_trip": steps::quantiles(&floor_hist),
        "floor_cpu_us_per_round_trip": floor_cpu_us,
        "processes": processes,
        "demo": {
            "ok": summary["ok"], "steps": summary["steps"], "monitor_results": summary["monitor_results"],
            "decisions": summary["decisions"], "dropped": summary["log"]["dropped"],
            "rejected": summary["log"]["rejected"], "latency": summary["latency"],
            "wakes": summary["wakes"],
        },
    });
    if let (Some(st), Some(e)) = (&standin, &s.envelope) {
        let alone = st.rate(alone_from, alone_to);
        let during = st.rate(run_from, run_to);
        let sim_share: f64 = sampler
            .seen
            .values()
            .filter(|x| is_vla(&x.label))
            .map(|x| x.last.cpu_ticks as f64 / tick / run_secs.max(1e-9))
            .sum();
        row["envelope"] = json!({
            "vigil_cpus": e.vigil_cpus, "vla_cpus": e.vla_cpus, "memory_mb": e.memory_mb,
            "cgroup": cgroup.as_ref().map(|c| format!("v{}", c.version)),
            "memory_limit_hits": cgroup.as_ref().and_then(|c| c.limit_hits()),
            "standin_iters_per_s_alone": alone, "standin_iters_per_s_during": during,
            "standin_slowdown": alone.zip(during).map(|(a, d)| 1.0 - d / a),
            "simulator_cpu_share_on_vla_cpus": sim_share,
        });
    }
    row
}

/// `--soak`: what must hold over a long run, the reasons it did not: the demo ran through,
/// nothing dropped or rejected, every step judged and commanded, vigil's resident memory flat
/// after the first fifth; with `strict` (`--strict-deadlines`) also no step late. A deadline
/// is wall-clock time, so on a shared machine or a debug build the count is reported, not
/// failed, unless asked.
fn soak_failures(row: &Value, strict: bool) -> Vec<String> {
    let mut why = Vec::new();
    if row["demo_ok"] != true {
        why.push("the demo did not run through".into());
    }
    let d = &row["demo"];
    for (what, v) in [("dropped", &d["dropped"]), ("rejected", &d["rejected"])] {
        if v.as_u64() != Some(0) {
            why.push(format!("{what}: {v}"));
        }
    }
    let s = &row["steps"];
    if s["judged"] != s["steps"] || s["uncommanded_before_end"].as_u64() != Some(0) {
        why.push(format!(
            "of {} steps {} judged, {} without a command before the last",
            s["steps"], s["judged"], s["uncommanded_before_end"]
        ));
    }
    if strict && s["late"].as_u64() != Some(0) {
        why.push(format!(
            "{} of {} steps late (a missed deadline or a dead sidecar)",
            s["late"], s["steps"]
        ));
    }
    for (name, p) in row["processes"].as_object().into_iter().flatten() {
        if is_vla(name) {
            continue;
        }
        if let (Some(a), Some(b)) = (
            p["rss_mb_after_first_fifth"].as_f64(),
            p["rss_mb_at_end"].as_f64(),
        ) {
            // Flat: within 8 MiB or 10 % of the level after the warm-up, whichever is larger.
            if b > a + (a * 0.1).max(8.0) {
                why.push(format!("{name}: RSS grew from {a:.1} to {b:.1} MB"));
            }
        }
    }
    why
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let (Some(tag), Some(root)) = (arg(&args, "--pong"), arg(&args, "--root")) {
        return floor::serve(tag, Path::new(root));
    }
    if args.iter().any(|a| a == "--standin") {
        standin();
    }
    if let Some(i) = args.iter().position(|a| a == "--launch") {
        launch(&args[i + 1..]);
    }
    let envelope = args.iter().any(|a| a == "--envelope").then(|| Envelope {
        vigil_cpus: cpus(arg(&args, "--vigil-cpus").unwrap_or("1")),
        vla_cpus: cpus(arg(&args, "--vla-cpus").unwrap_or("0")),
        memory_mb: arg(&args, "--memory-mb")
            .and_then(|v| v.parse().ok())
            .unwrap_or(512),
    });
    let tag = format!("sys{}", std::process::id());
    let keep = arg(&args, "--out").map(PathBuf::from);
    let s = Settings {
        vigil: PathBuf::from(arg(&args, "--vigil").unwrap_or("target/release/vigil")),
        profile: arg(&args, "--profile").unwrap_or("openvla").into(),
        hidden: arg(&args, "--hidden").unwrap_or("pooled").into(),
        secs: arg(&args, "--secs")
            .and_then(|v| v.parse().ok())
            .unwrap_or(30.0),
        timed: args.iter().any(|a| a == "--soak"),
        envelope,
        out: keep
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join(format!("vigil-{tag}-logs"))),
    };
    if !s.vigil.exists() {
        fail(format!(
            "{} missing: cargo build --release first",
            s.vigil.display()
        ));
    }
    let rates: Vec<f64> = arg(&args, "--rates")
        .unwrap_or("10,50")
        .split(',')
        .filter_map(|r| r.parse().ok())
        .collect();
    let rows: Vec<Value> = rates
        .iter()
        .map(|&hz| run_rate(&s, hz, &format!("{tag}r{hz}")))
        .collect();
    if keep.is_none() {
        let _ = std::fs::remove_dir_all(&s.out);
    }
    let failures: Vec<String> = if args.iter().any(|a| a == "--soak") {
        let strict = args.iter().any(|a| a == "--strict-deadlines");
        rows.iter().flat_map(|r| soak_failures(r, strict)).collect()
    } else {
        Vec::new()
    };
    let out = json!({"rows": rows, "soak_failures": failures});
    if args.iter().any(|a| a == "--json") {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
    }
    if !failures.is_empty() {
        fail(format!("soak: {}", failures.join("; ")));
    }
}
