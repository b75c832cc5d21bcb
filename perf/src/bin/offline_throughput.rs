//! Throughput of `vigil sim --offline`: steps per second written into a log per profile, with
//! and without the attention tensors and with one worker or one per core, and the generated
//! log read back through vigil's reader — beside a floor measured in the same run: reading the
//! same file's bytes once.
//!
//! `cargo build --release && cargo run --release -p vigil-perf --bin offline_throughput --
//! [--episodes 40] [--profiles tiny,openvla,pi0] [--vigil target/release/vigil] [--dir DIR]`

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil_perf::harness::{arg, fail, read_once};

/// Counts messages and their bytes, touching every byte (so the read is not optimised out).
#[derive(Default)]
struct Count {
    messages: u64,
    bytes: u64,
    fold: u8,
}

impl Visitor for Count {
    fn message(&mut self, _: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages += 1;
        self.bytes += data.len() as u64;
        self.fold ^= data.iter().fold(0u8, |a, &b| a ^ b);
        Ok(())
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let episodes = arg(&args, "--episodes").unwrap_or("40");
    let profiles = arg(&args, "--profiles").unwrap_or("tiny,openvla,pi0");
    let vigil = PathBuf::from(arg(&args, "--vigil").unwrap_or("target/release/vigil"));
    let dir = PathBuf::from(arg(&args, "--dir").unwrap_or("/tmp/vigil-offline-perf"));
    std::fs::create_dir_all(&dir).unwrap_or_else(|e| fail(format!("{dir:?}: {e}")));
    println!("| profile | attention | jobs | episodes | steps | steps/s | MB | write MB/s | read-back MB/s | floor MB/s |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for profile in profiles.split(',') {
        for attention in [true, false] {
            for jobs in ["1", "0"] {
                let out = dir.join(format!("{profile}.mcap"));
                let mut cmd = Command::new(&vigil);
                cmd.args(["sim", "--offline", "--profile", profile])
                    .args(["--episodes", episodes, "--jobs", jobs, "--out"])
                    .arg(&out);
                if !attention {
                    cmd.arg("--without-attention");
                }
                let o = cmd
                    .output()
                    .unwrap_or_else(|e| fail(format!("{vigil:?}: {e}")));
                if !o.status.success() {
                    fail(String::from_utf8_lossy(&o.stderr).into_owned());
                }
                let text = String::from_utf8_lossy(&o.stdout);
                let s: serde_json::Value = text
                    .lines()
                    .last()
                    .and_then(|l| serde_json::from_str(l).ok())
                    .unwrap_or_else(|| fail(format!("no summary in {text:?}")));
                let mb = std::fs::metadata(&out).map_or(0, |m| m.len()) as f64 / 1e6;
                let secs = s["seconds"].as_f64().unwrap_or(f64::NAN);
                let t = Instant::now();
                let mut count = Count::default();
                LogReader::open(&out)
                    .and_then(|mut r| r.read(&mut count))
                    .unwrap_or_else(|e| fail(format!("read back {out:?}: {e}")));
                let read = t.elapsed().as_secs_f64();
                let (floor_s, fold) = read_once(&out);
                println!(
                    "| {profile} | {attention} | {} | {episodes} | {} | {:.0} | {mb:.0} | {:.0} | {:.0} | {:.0} |",
                    s["jobs"],
                    s["steps"],
                    s["steps_per_s"].as_f64().unwrap_or(f64::NAN),
                    mb / secs,
                    mb / read,
                    mb / floor_s,
                );
                eprintln!(
                    "{profile}: {} messages read back ({} bytes, fold {} / {fold})",
                    count.messages, count.bytes, count.fold
                );
            }
        }
    }
}
