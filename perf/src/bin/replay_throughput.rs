//! Throughput of `vigil replay`: a log of every tensor (`vigil sim --offline --tensors all`,
//! attention included) per profile, replayed through the profile's shipped monitors with one
//! run per job — results per second and MB/s of log — beside a floor measured in the same run:
//! reading the same file's bytes once. Peak RSS of the replay from `/proc` (VmHWM) says what
//! "bounded memory" means in bytes. Then the pooled-feature monitors alone (probe and SAFE)
//! from a `--tensors pooled` log, on one core. Each log is deleted once measured unless
//! `--keep`.
//!
//! `cargo build --release && cargo run --release -p vigil-perf --bin replay_throughput --
//! [--episodes 20] [--profiles tiny,openvla,pi0] [--vigil target/release/vigil] [--dir DIR]
//! [--keep]`

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use vigil_perf::harness::{arg, fail, read_once};

fn run(cmd: &mut Command) -> serde_json::Value {
    let o = cmd
        .output()
        .unwrap_or_else(|e| fail(format!("{cmd:?}: {e}")));
    if !o.status.success() {
        fail(String::from_utf8_lossy(&o.stderr).into_owned());
    }
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["event"] == "summary")
        .unwrap_or_else(|| fail(format!("{cmd:?}: no summary")))
}

/// Runs `cmd`, sampling its peak resident set (kB) from /proc until it exits.
fn peak_rss_kb(cmd: &mut Command) -> (serde_json::Value, u64, f64) {
    let t = Instant::now();
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| fail(format!("{cmd:?}: {e}")));
    let pid = child.id();
    let mut peak = 0;
    let out = loop {
        if let Ok(status) = std::fs::read_to_string(format!("/proc/{pid}/status")) {
            if let Some(v) = status
                .lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<u64>().ok())
            {
                peak = peak.max(v);
            }
        }
        if child.try_wait().ok().flatten().is_some() {
            break child
                .wait_with_output()
                .unwrap_or_else(|e| fail(format!("{e}")));
        }
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    let secs = t.elapsed().as_secs_f64();
    if !out.status.success() {
        fail(String::from_utf8_lossy(&out.stderr).into_owned());
    }
    let summary = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|v| v["event"] == "summary")
        .unwrap_or_else(|| fail("replay: no summary".into()));
    (summary, peak, secs)
}

/// One replay measured: a `--tensors` log of `episodes` simulated, replayed through `models`
/// (`--jobs 1`: a run is one thread anyway), read once for the floor, deleted unless `keep`
/// (an openvla log of 20 episodes is 14 GB: kept, a few runs fill a disk — one did, and the
/// next CI build on it died).
struct Measured {
    results: u64,
    mb: f64,
    secs: f64,
    floor_mb_s: f64,
    peak_mb: f64,
}

fn measure(vigil: &Path, log: &Path, sim: [&str; 3], models: &Path, keep: bool) -> Measured {
    let [profile, tensors, episodes] = sim;
    run(Command::new(vigil)
        .args([
            "sim",
            "--offline",
            "--profile",
            profile,
            "--tensors",
            tensors,
        ])
        .args(["--episodes", episodes, "--out"])
        .arg(log));
    let (s, peak_kb, secs) = peak_rss_kb(
        Command::new(vigil)
            .arg("replay")
            .arg(log)
            .arg("--models")
            .arg(models)
            .args(["--json", "--jobs", "1"]),
    );
    let unusable = s["unusable_frames"].as_u64().unwrap_or(0);
    if unusable > 0 {
        fail(format!("{profile}: {unusable} unusable frames: {s}"));
    }
    let mb = std::fs::metadata(log).map_or(0, |m| m.len()) as f64 / 1e6;
    let (floor_s, _) = read_once(log);
    if !keep {
        std::fs::remove_file(log).unwrap_or_else(|e| fail(format!("{log:?}: {e}")));
    }
    Measured {
        results: s["replayed_results"].as_u64().unwrap_or(0),
        mb,
        secs,
        floor_mb_s: mb / floor_s,
        peak_mb: peak_kb as f64 / 1e3,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let episodes = arg(&args, "--episodes").unwrap_or("20");
    let profiles = arg(&args, "--profiles").unwrap_or("tiny,openvla,pi0");
    let vigil = PathBuf::from(arg(&args, "--vigil").unwrap_or("target/release/vigil"));
    let dir = PathBuf::from(arg(&args, "--dir").unwrap_or("/tmp/vigil-replay-perf"));
    let keep = args.iter().any(|a| a == "--keep");
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| fail(format!("{dir:?}: {e}")));
    println!("| profile | episodes | results | MB | replay s | results/s | replay MB/s | floor MB/s | peak RSS MB |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for profile in profiles.split(',') {
        let log = dir.join(format!("{profile}-all.mcap"));
        let models = PathBuf::from(format!("monitor-models/{profile}"));
        let m = measure(&vigil, &log, [profile, "all", episodes], &models, keep);
        println!(
            "| {profile} | {episodes} | {} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} | {:.0} |",
            m.results,
            m.mb,
            m.secs,
            m.results as f64 / m.secs,
            m.mb / m.secs,
            m.floor_mb_s,
            m.peak_mb,
        );
    }
    pooled(&vigil, &dir, profiles, keep);
}

/// The pooled-feature monitors (probe and SAFE, the profile's shipped heads without
/// `attention.toml`) replayed from a `--tensors pooled` log of 200 episodes: one run is one
/// thread, so results/s is per core. Model loading is inside the wall time.
fn pooled(vigil: &Path, dir: &Path, profiles: &str, keep: bool) {
    println!();
    println!("Pooled-feature replay (probe + SAFE from `--tensors pooled`, one core):");
    println!();
    println!(
        "| profile | episodes | results | MB | replay s | results/s | floor MB/s | peak RSS MB |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for profile in profiles.split(',') {
        let episodes = "200";
        let models = dir.join(format!("{profile}-heads"));
        std::fs::create_dir_all(&models).unwrap_or_else(|e| fail(format!("{models:?}: {e}")));
        let shipped = PathBuf::from(format!("monitor-models/{profile}"));
        for e in std::fs::read_dir(&shipped).unwrap_or_else(|e| fail(format!("{shipped:?}: {e}"))) {
            let p = e.unwrap_or_else(|e| fail(format!("{e}"))).path();
            if p.is_file() && p.file_name().is_some_and(|n| n != "attention.toml") {
                let to = models.join(p.file_name().unwrap_or_default());
                std::fs::copy(&p, &to).unwrap_or_else(|e| fail(format!("{to:?}: {e}")));
            }
        }
        let log = dir.join(format!("{profile}-pooled.mcap"));
        let m = measure(vigil, &log, [profile, "pooled", episodes], &models, keep);
        println!(
            "| {profile} | {episodes} | {} | {:.0} | {:.2} | {:.0} | {:.0} | {:.0} |",
            m.results,
            m.mb,
            m.secs,
            m.results as f64 / m.secs,
            m.floor_mb_s,
            m.peak_mb,
        );
    }
}
