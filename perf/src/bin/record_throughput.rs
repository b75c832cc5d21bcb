//! Throughput of `vigil record --tensors all` on the openvla profile: at each step rate, frames
//! lost (queue drops, and frames published but never received), MB/s written, the recorder's CPU
//! use, and the publish→receive latency of every frame (p50/p99/p99.9 from the log, with
//! hdrhistogram) — beside a floor measured in the same run: writing the same bytes to a file in
//! the same directory once, from one buffer.
//!
//! The publisher is this process: it generates the first steps of an openvla episode with the
//! simulator's own generator once, then publishes them over real iceoryx2 at each rate with
//! fresh step numbers and timestamps, so the recorder is measured rather than the simulator.
//!
//! `cargo build --release && cargo run --release -p vigil-perf --bin record_throughput --
//! [--secs 8] [--rates 10,20,40,80] [--vigil target/release/vigil] [--json]`

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use hdrhistogram::Histogram;
use ipc_schemas::*;
use vigil::clock::monotonic_ns;
use vigil::ipc::{create_node, IpcEnv};
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::sim::signals::StepFrames;
use vigil::sim::world;
use vigil_perf::harness::{self, arg, cpu_ticks, fail, wait_line};

fn steps(n: usize) -> Vec<StepFrames> {
    let gen = harness::openvla();
    let ep = world::Episode::draw(1, 1, false, &gen.difficulty, &gen.violations);
    let mut out = Vec::new();
    vigil::sim::run_episode(&gen, &ep, |_, f| {
        if out.len() < n {
            out.push(f.clone());
        }
    });
    out
}

struct Lat {
    h: Histogram<u64>,
    actions: u64,
}

impl Visitor for Lat {
    fn message(&mut self, c: &ChannelInfo, m: MessageMeta, _: &[u8]) -> Result<(), String> {
        if c.signal.is_some() && m.publish_time > 0 {
            self.h
                .saturating_record(m.log_time.saturating_sub(m.publish_time).max(1));
        }
        self.actions += u64::from(c.topic == "/base/action");
        Ok(())
    }
}

fn floor_mb_s(dir: &Path, bytes: u64) -> f64 {
    let buf = vec![0x5Au8; 1 << 20];
    let p = dir.join("floor.bin");
    let t = Instant::now();
    let r = std::fs::File::create(&p).and_then(|mut f| {
        let mut left = bytes;
        while left > 0 {
            let n = left.min(buf.len() as u64) as usize;
            f.write_all(&buf[..n])?;
            left -= n as u64;
        }
        f.flush()
    });
    let secs = t.elapsed().as_secs_f64();
    let _ = std::fs::remove_file(&p);
    r.map_or(0.0, |()| bytes as f64 / 1e6 / secs)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let secs: f64 = arg(&args, "--secs")
        .and_then(|v| v.parse().ok())
        .unwrap_or(8.0);
    let rates: Vec<f64> = arg(&args, "--rates")
        .unwrap_or("10,20,40,80")
        .split(',')
        .filter_map(|r| r.parse().ok())
        .collect();
    let vigil = PathBuf::from(arg(&args, "--vigil").unwrap_or("target/release/vigil"));
    let json = args.iter().any(|a| a == "--json");
    if !vigil.exists() {
        fail(format!(
            "{} missing: cargo build --release first",
            vigil.display()
        ));
    }
    let tag = format!("rb{}", std::process::id());
    let root = std::env::temp_dir().join(format!("vigil-{tag}"));
    let dir = root.join("logs");
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| fail(e.to_string()));
    let env = IpcEnv {
        config_file: None,
        prefix: Some(format!("{tag}_")),
        root: Some(root.to_string_lossy().into_owned()),
    };
    let frames = steps(20);
    let node = create_node("record-bench", &env)
        .unwrap_or_else(|e| fail(e.to_string()))
        .node;
    let name = |s: Signal, l: Option<u32>| {
        service_name(&tag, "robot0", Some(Source::Base), s, l)
            .unwrap_or_else(|e| fail(e.to_string()))
    };
    let open = |s: Signal, l: Option<u32>, max: usize| -> Box<dyn vigil::ipc::tap::AnyPublisher> {
        vigil::ipc::tap::open_publisher(&node, s, &name(s, l), max)
            .unwrap_or_else(|e| fail(e.to_string()))
    };
    let f0 = &frames[0];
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
    let per_step = (hidden.len() + kvis.len() + qact.len() + 1) as u64;
    let step_bytes: usize = f0
        .hidden
        .iter()
        .map(|f| f.1.len())
        .chain(f0.k_vis.iter().map(|f| f.1.len()))
        .chain(f0.q_act.iter().map(|f| f.1.len()))
        .sum::<usize>()
        + f0.action.1.len();

    let mut rows = Vec::new();
    for &hz in &rates {
        let out = dir.join(format!("openvla_{hz}hz.mcap"));
        let mut rec = Command::new(&vigil)
            .args([
                "record",
                "--prefix",
                &tag,
                "--tensors",
                "all",
                // No live counters: the recorder would receive (and count) its own `stats`.
                "--stats-ms",
                "0",
                "--json",
                "--out",
            ])
            .arg(&out)
            .env("VIGIL_IOX2_ROOT", &root)
            .env("VIGIL_IOX2_PREFIX", format!("{tag}_"))
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| fail(e.to_string()));
        wait_line(&mut rec, "recording");
        // Episode 0 warms up until the recorder is subscribed to every service.
        let mut warm = 0u64;
        loop {
            let mut all = true;
            let f = &frames[0];
            let pubs = hidden
                .iter()
                .zip(f.hidden.iter().map(|(h, p)| (bytemuck::bytes_of(h), p)))
                .chain(
                    kvis.iter()
                        .zip(f.k_vis.iter().map(|(h, p)| (bytemuck::bytes_of(h), p))),
                )
                .chain(
                    qact.iter()
                        .zip(f.q_act.iter().map(|(h, p)| (bytemuck::bytes_of(h), p))),
                )
                .chain(std::iter::once((
                    &action,
                    (bytemuck::bytes_of(&f.action.0), &f.action.1),
                )));
            for (p, (h, pl)) in pubs {
                let n = p.send_raw(h, pl).unwrap_or(0);
                warm += n.min(1) as u64;
                all &= n > 0;
            }
            if all {
                break;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let cpu0 = cpu_ticks(rec.id()).unwrap_or(0);
        let (period, start) = (Duration::from_secs_f64(1.0 / hz), Instant::now());
        let (mut sent, mut reached, mut step) = (0u64, 0u64, 0u64);
        while start.elapsed().as_secs_f64() < secs {
            let f = &frames[(step as usize) % frames.len()];
            let stamp = |c: &mut Common| {
                c.episode = 1;
                c.step = step;
                c.t_publish_ns = monotonic_ns();
            };
            let mut send =
                |p: &dyn vigil::ipc::tap::AnyPublisher, header: &[u8], payload: &[u8]| {
                    sent += 1;
                    reached += p.send_raw(header, payload).map_or(0, |n| n.min(1) as u64);
                };
            for ((h, pl), p) in f.hidden.iter().zip(&hidden) {
                let mut h = *h;
                stamp(&mut h.common);
                send(p.as_ref(), bytemuck::bytes_of(&h), pl);
            }
            for ((h, pl), p) in f.k_vis.iter().zip(&kvis) {
                let mut h = *h;
                stamp(&mut h.common);
                send(p.as_ref(), bytemuck::bytes_of(&h), pl);
            }
            for ((h, pl), p) in f.q_act.iter().zip(&qact) {
                let mut h = *h;
                stamp(&mut h.common);
                send(p.as_ref(), bytemuck::bytes_of(&h), pl);
            }
            let mut a = f.action.0;
            stamp(&mut a.common);
            send(action.as_ref(), bytemuck::bytes_of(&a), &f.action.1);
            step += 1;
            let next = start + period.mul_f64(step as f64);
            if let Some(d) = next.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
        let elapsed = start.elapsed().as_secs_f64();
        std::thread::sleep(Duration::from_millis(300));
        let cpu1 = cpu_ticks(rec.id()).unwrap_or(cpu0);
        // SAFETY: kill(2) with a pid this process spawned and still owns; it cannot fault.
        unsafe { libc::kill(rec.id() as i32, libc::SIGTERM) };
        let summary = wait_line(&mut rec, "summary").unwrap_or_default();
        let _ = rec.wait();
        let r = &summary["record"];
        let received = r["received"].as_u64().unwrap_or(0).saturating_sub(warm);
        let dropped = r["dropped_queue"].as_u64().unwrap_or(0);
        let bytes = r["bytes_written"].as_u64().unwrap_or(0);
        let mut lat = Lat {
            h: Histogram::new_with_bounds(1, 60_000_000_000, 3)
                .unwrap_or_else(|e| fail(e.to_string())),
            actions: 0,
        };
        let _ = LogReader::open(&out).and_then(|mut l| l.read(&mut lat));
        let floor = floor_mb_s(&dir, bytes);
        let tck = 100.0; // USER_HZ on Linux
        let cpu = (cpu1.saturating_sub(cpu0)) as f64 / tck / elapsed * 100.0;
        let ms = |q: f64| lat.h.value_at_quantile(q) as f64 / 1e6;
        let row = serde_json::json!({
            "target_hz": hz, "achieved_hz": step as f64 / elapsed, "frames_sent": sent,
            "frames_reaching_recorder": reached, "received": received,
            "lost_in_shm": reached.saturating_sub(received),
            "dropped_queue": dropped, "steps_missed": r["steps_missed"].as_u64().unwrap_or(0), "steps_logged": lat.actions, "frames_per_step": per_step,
            "step_mb": step_bytes as f64 / 1e6, "mb_per_s": bytes as f64 / 1e6 / elapsed,
            "floor_write_mb_per_s": floor, "recorder_cpu_percent": cpu,
            "latency_p50_ms": ms(0.5), "latency_p99_ms": ms(0.99), "latency_p999_ms": ms(0.999), "latency_max_ms": lat.h.max() as f64 / 1e6,
        });
        let _ = std::fs::remove_file(&out);
        rows.push(row);
    }
    if json {
        println!("{}", serde_json::Value::Array(rows));
        return;
    }
    println!(
        "openvla, --tensors all, {secs} s per rate; floor = one buffered write of the same bytes"
    );
    println!(
        "{:>6} {:>8} {:>9} {:>9} {:>8} {:>8} {:>9} {:>6} {:>8} {:>8} {:>8}",
        "hz",
        "achieved",
        "sent",
        "received",
        "drops",
        "MB/s",
        "floor",
        "CPU%",
        "p50 ms",
        "p99 ms",
        "p99.9 ms"
    );
    for r in &rows {
        let f = |k: &str| r[k].as_f64().unwrap_or(f64::NAN);
        let u = |k: &str| r[k].as_u64().unwrap_or(0);
        println!(
            "{:>6} {:>8.1} {:>9} {:>9} {:>8} {:>8.0} {:>9.0} {:>6.0} {:>8.2} {:>8.2} {:>8.2}",
            f("target_hz"),
            f("achieved_hz"),
            u("frames_sent"),
            u("received"),
            u("dropped_queue"),
            f("mb_per_s"),
            f("floor_write_mb_per_s"),
            f("recorder_cpu_percent"),
            f("latency_p50_ms"),
            f("latency_p99_ms"),
            f("latency_p999_ms")
        );
    }
    let _ = std::fs::remove_dir_all(&root);
}
