//! The sidecar's critical path (openvla unless `--profile`): this process publishes a simulated
//! episode's frames over real iceoryx2 at each rate (`robot_state`, then `hidden` of three
//! layers, `k_vis` and `q_act` of two, `action`), a `vigil sidecar` process judges them with
//! the profile's shipped heads, and for every step this process measures, with hdrhistogram:
//! - **critical path**: the action sent (the step's last input) → the sidecar's result
//!   published (its `t_publish_ns`, same CLOCK_MONOTONIC);
//! - **round trip**: the action sent → the result received here.
//!
//! Beside them, a floor measured in the same run: the **raw iceoryx2 event round trip** of a
//! header-only frame to a child process that answers every frame at once (same ports, same
//! wake-up by event). Also the sidecar's CPU time per step (utime + stime from /proc) and
//! every attempt's result accounted for.
//!
//! `cargo build --release && cargo run --release -p vigil-perf --bin sidecar_latency --
//! [--secs 10] [--rates 10,50] [--profile openvla] [--vigil target/release/vigil]
//! [--models monitor-models/<profile>] [--json]`

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ipc_schemas::*;
use vigil::clock::monotonic_ns;
use vigil::ipc::{create_node, SignalSubscriber};
use vigil::sim::signals::{Draw, StepFrames};
use vigil::sim::world;
use vigil_perf::floor::{self, await_result, env_of, name, Floor};
use vigil_perf::harness::{self, arg, cpu_ticks, fail, wait_line};
use vigil_perf::steps::{histogram as hist, quantiles};

/// The first `n` steps of an episode of `profile`: robot state and frames, and the context.
fn episode(profile: &str, n: usize) -> (ContextHeader, Vec<(RobotStateHeader, StepFrames)>) {
    let gen = harness::generator(profile);
    let ep = world::Episode::draw(1, 1, false, &gen.difficulty, &gen.violations);
    let ctx = gen.context(&ep, 0);
    let mut w = world::World::start(&ep);
    let mut out = Vec::new();
    while !w.done(&ep) && out.len() < n {
        let r = gen.robot_state(&w, 0);
        let f = gen.step(&ep, &w, Draw::FIRST, 0);
        world::advance(&ep, &mut w, &f.moves, &gen.difficulty);
        out.push((r, f));
    }
    (ctx, out)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let (Some(tag), Some(root)) = (arg(&args, "--pong"), arg(&args, "--root")) {
        return floor::serve(tag, std::path::Path::new(root));
    }
    let secs: f64 = arg(&args, "--secs")
        .and_then(|v| v.parse().ok())
        .unwrap_or(10.0);
    let rates: Vec<f64> = arg(&args, "--rates")
        .unwrap_or("10,50")
        .split(',')
        .filter_map(|r| r.parse().ok())
        .collect();
    let vigil = PathBuf::from(arg(&args, "--vigil").unwrap_or("target/release/vigil"));
    let profile = arg(&args, "--profile").unwrap_or("openvla");
    let default_models = format!("monitor-models/{profile}");
    let models = arg(&args, "--models").unwrap_or(&default_models);
    let json = args.iter().any(|a| a == "--json");
    if !vigil.exists() {
        fail(format!(
            "{} missing: cargo build --release first",
            vigil.display()
        ));
    }
    let tag = format!("sl{}", std::process::id());
    let root = std::env::temp_dir().join(format!("vigil-{tag}"));
    std::fs::create_dir_all(&root).unwrap_or_else(|e| fail(e.to_string()));
    let env = env_of(&tag, &root);
    let (ctx, steps) = episode(profile, 60);
    let handle = create_node("sidecar-bench", &env).unwrap_or_else(|e| fail(e.to_string()));
    let node = &handle.node;
    let open = |s: Signal, l: Option<u32>, max: usize| -> Box<dyn vigil::ipc::tap::AnyPublisher> {
        vigil::ipc::tap::open_publisher(node, s, &name(&tag, "robot0", s, l), max)
            .unwrap_or_else(|e| fail(e.to_string()))
    };
    let f0 = &steps[0].1;
    let hidden: Vec<_> = f0
        .hidden
        .iter()
        .map(|(h, p)| open(Signal::Hidden, Some(h.layer), p.len()))
        .collect();
    let kvis: Vec<_> = f0
        .k_vis
        .iter()
        .map(|(h, p)| open(Signal::KVis, Some(h.layer), p.len()))
        .collect();
    let qact: Vec<_> = f0
        .q_act
        .iter()
        .map(|(h, p)| open(Signal::QAct, Some(h.layer), p.len()))
        .collect();
    let action = open(Signal::Action, None, f0.action.1.len());
    let context = open(Signal::Context, None, 0);
    let robot = open(Signal::RobotState, None, 0);
    let results =
        SignalSubscriber::<MonitorHeader>::open(node, &name(&tag, "robot0", Signal::Monitor, None))
            .unwrap_or_else(|e| fail(e.to_string()));
    let mut ping = Floor::open(&handle, &tag);

    let spawn = |cmd: &mut Command| -> Child {
        cmd.env("VIGIL_IOX2_ROOT", &root)
            .env("VIGIL_IOX2_PREFIX", format!("{tag}_"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| fail(e.to_string()))
    };
    let mut pong_child = floor::spawn_pong(&tag, &root);
    let mut side = spawn(Command::new(&vigil).args([
        "sidecar",
        "--prefix",
        &tag,
        "--models",
        models,
        "--stats-ms",
        "0",
        "--json",
    ]));
    wait_line(&mut side, "sidecar");

    let mut rows = Vec::new();
    let mut step = 0u64;
    let mut got = Vec::new();
    for &hz in &rates {
        let (mut crit, mut rt, mut floor) = (hist(), hist(), hist());
        let period = Duration::from_secs_f64(1.0 / hz);
        let (mut sent, mut answered, mut warm) = (0u64, 0u64, true);
        let (mut cpu0, mut start) = (0u64, Instant::now());
        loop {
            // The first two seconds of the first rate warm up (connections, RoPE tables).
            if warm && start.elapsed() > Duration::from_secs(2) {
                (warm, cpu0, start, sent, answered) = (
                    false,
                    cpu_ticks(side.id()).unwrap_or(0),
                    Instant::now(),
                    0,
                    0,
                );
            }
            if !warm && start.elapsed().as_secs_f64() >= secs {
                break;
            }
            let t0 = Instant::now();
            let (r, f) = &steps[(step as usize) % steps.len()];
            let now = monotonic_ns();
            let stamp = |c: &mut Common| {
                (c.episode, c.step, c.t_capture_ns, c.t_publish_ns) =
                    (1, step, now, monotonic_ns());
            };
            if step.is_multiple_of(20) {
                let mut c = ctx;
                c.common.episode = 1;
                let _ = context.send_raw(bytemuck::bytes_of(&c), &[]);
            }
            let mut r = *r;
            stamp(&mut r.common);
            let _ = robot.send_raw(bytemuck::bytes_of(&r), &[]);
            macro_rules! each {
                ($frames:expr, $pubs:expr) => {
                    for ((h, p), port) in $frames.iter().zip(&$pubs) {
                        let mut h = *h;
                        stamp(&mut h.common);
                        let _ = port.send_raw(bytemuck::bytes_of(&h), p);
                    }
                };
            }
            each!(f.hidden, hidden);
            each!(f.k_vis, kvis);
            each!(f.q_act, qact);
            let mut a = f.action.0;
            stamp(&mut a.common);
            let _ = action.send_raw(bytemuck::bytes_of(&a), &f.action.1);
            let t_sent = monotonic_ns();
            sent += 1;
            if let Some(t_recv) = await_result(
                &results,
                step,
                period.max(Duration::from_millis(200)),
                &mut got,
            ) {
                answered += 1;
                if !warm {
                    rt.saturating_record(t_recv.saturating_sub(t_sent).max(1));
                    if let Some(m) = got.iter().rev().find(|m| m.common.step == step) {
                        crit.saturating_record(m.common.t_publish_ns.saturating_sub(t_sent).max(1));
                    }
                }
            }
            // The floor, on the same schedule: one header-only round trip.
            if let Some(rt) = ping.round_trip(step) {
                if !warm {
                    floor.saturating_record(rt);
                }
            }
            got.clear();
            step += 1;
            if let Some(d) = period.checked_sub(t0.elapsed()) {
                std::thread::sleep(d);
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        let cpu = cpu_ticks(side.id()).unwrap_or(cpu0).saturating_sub(cpu0) as f64 / 100.0;
        rows.push(serde_json::json!({
            "target_hz": hz, "achieved_hz": sent as f64 / elapsed, "steps": sent,
            "results": answered, "critical_path": quantiles(&crit), "round_trip": quantiles(&rt),
            "floor_event_round_trip": quantiles(&floor),
            "sidecar_cpu_us_per_step": cpu * 1e6 / sent.max(1) as f64,
        }));
    }
    // SAFETY: kill(2) with pids this process spawned and still owns; it cannot fault.
    unsafe {
        libc::kill(side.id() as i32, libc::SIGTERM);
        libc::kill(pong_child.id() as i32, libc::SIGTERM);
    }
    let summary = wait_line(&mut side, "summary").unwrap_or_default();
    let _ = side.wait();
    let _ = pong_child.wait();
    let _ = std::fs::remove_dir_all(&root);
    let out = serde_json::json!({"rows": rows, "sidecar": summary});
    if json {
        println!("{out}");
        return;
    }
    println!("{profile}, {secs} s per rate; µs; floor = raw iceoryx2 event round trip of a header-only frame to a process that answers at once");
    println!(
        "{:>6} {:>7} {:>8}  {:>24}  {:>24}  {:>24}  {:>10}",
        "hz",
        "steps",
        "results",
        "critical p50/p99/p99.9",
        "round trip p50/p99/p99.9",
        "floor p50/p99/p99.9",
        "cpu µs/step"
    );
    for r in &rows {
        let q = |k: &str| {
            format!(
                "{:.0}/{:.0}/{:.0}",
                r[k]["p50_us"].as_f64().unwrap_or(0.0),
                r[k]["p99_us"].as_f64().unwrap_or(0.0),
                r[k]["p999_us"].as_f64().unwrap_or(0.0)
            )
        };
        println!(
            "{:>6} {:>7} {:>8}  {:>24}  {:>24}  {:>24}  {:>10.0}",
            r["target_hz"],
            r["steps"],
            r["results"],
            q("critical_path"),
            q("round_trip"),
            q("floor_event_round_trip"),
            r["sidecar_cpu_us_per_step"].as_f64().unwrap_or(0.0)
        );
    }
}
