//! What the end-to-end harnesses (`src/bin/*`) share: flag lookup, failing with a message and
//! exit code 1, a child process's CPU time from `/proc`, waiting for a JSON event on a child's
//! stdout, the openvla simulator they publish from, and the read-once floor of a file.

use std::io::{BufRead, BufReader};
use std::process::Child;

use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

const POLICY: &str = include_str!("../../config/policy.example.toml");

/// The value after `name` in `args`.
pub fn arg<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(String::as_str)
}

/// Prints `msg` after the program's name and exits with code 1.
pub fn fail(msg: String) -> ! {
    let me = std::env::args()
        .next()
        .and_then(|p| {
            std::path::Path::new(&p)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
        })
        .unwrap_or_default();
    eprintln!("{me}: {msg}");
    std::process::exit(1)
}

/// User + system CPU time of process `pid`, in clock ticks.
pub fn cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let rest = &stat[stat.rfind(')')? + 2..];
    let f: Vec<&str> = rest.split(' ').collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

/// Reads `child`'s stdout up to the JSON line whose `event` is `event`.
pub fn wait_line(child: &mut Child, event: &str) -> Option<serde_json::Value> {
    let out = child.stdout.as_mut()?;
    for line in BufReader::new(out).lines() {
        let v: serde_json::Value = serde_json::from_str(&line.ok()?).ok()?;
        if v["event"] == event {
            return Some(v);
        }
    }
    None
}

/// The simulator's openvla generator at the frozen difficulty, seed 1, with the example policy.
pub fn openvla() -> Generator {
    generator("openvla")
}

/// The simulator's generator of `profile` at the frozen difficulty, seed 1, with the example
/// policy.
pub fn generator(profile: &str) -> Generator {
    let profile = Profile::by_name(profile).unwrap_or_else(|e| fail(e.to_string()));
    let policy =
        vigil::policy::Policy::from_toml(POLICY, "policy").unwrap_or_else(|e| fail(e.to_string()));
    Generator::new(profile, vigil::sim::difficulty::FROZEN, 1, false, &policy)
        .unwrap_or_else(|e| fail(e.to_string()))
}

/// Seconds to read `path` once, 1 MiB at a time into one buffer, folding its bytes.
pub fn read_once(path: &std::path::Path) -> (f64, u8) {
    use std::io::Read;
    let t = std::time::Instant::now();
    let mut f = std::fs::File::open(path).unwrap_or_else(|e| fail(format!("{path:?}: {e}")));
    let mut buf = vec![0u8; 1 << 20];
    let mut fold = 0u8;
    loop {
        let n = f
            .read(&mut buf)
            .unwrap_or_else(|e| fail(format!("read {path:?}: {e}")));
        if n == 0 {
            break;
        }
        fold ^= buf[..n].iter().fold(0u8, |a, &b| a ^ b);
    }
    (t.elapsed().as_secs_f64(), fold)
}
