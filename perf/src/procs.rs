//! Watching and confining the processes a harness starts, from `/proc` and the kernel's
//! interfaces: a process tree's members by name, each one's CPU time and resident memory (peak
//! and a series, to see whether it stays flat), pinning to CPUs (`sched_setaffinity`) and a
//! memory limit through a cgroup (v2 `memory.max`, or v1 `memory.limit_in_bytes`).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Clock ticks per second of `/proc/<pid>/stat` (`sysconf(_SC_CLK_TCK)`).
pub fn ticks_per_second() -> f64 {
    // SAFETY: sysconf reads a constant of the C library and touches no memory of ours.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// The parent of `pid` (field 4 of `/proc/<pid>/stat`).
fn parent(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    stat[stat.rfind(')')? + 2..].split(' ').nth(1)?.parse().ok()
}

/// Every live descendant of `root`.
pub fn descendants(root: u32) -> Vec<u32> {
    let all: Vec<(u32, u32)> = std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter_map(|pid| Some((pid, parent(pid)?)))
        .collect();
    let mut out = vec![root];
    let mut i = 0;
    while i < out.len() {
        let p = out[i];
        out.extend(all.iter().filter(|(_, pp)| *pp == p).map(|(c, _)| *c));
        i += 1;
    }
    out.remove(0);
    out
}

/// A process's name as a harness reports it: the program and its subcommand (`vigil sidecar`),
/// with `--role strong` for the simulator's stronger model.
pub fn label(pid: u32) -> Option<String> {
    let raw = std::fs::read(format!("/proc/{pid}/cmdline")).ok()?;
    let args: Vec<String> = raw
        .split(|&b| b == 0)
        .map(|a| String::from_utf8_lossy(a).into_owned())
        .collect();
    let prog = Path::new(args.first()?)
        .file_name()?
        .to_string_lossy()
        .into_owned();
    let mut l = format!("{prog} {}", args.get(1).map_or("", String::as_str));
    if args
        .windows(2)
        .any(|w| w[0] == "--role" && w[1] == "strong")
    {
        l.push_str(" --role strong");
    }
    Some(l.trim().to_string())
}

/// One reading of a process.
#[derive(Clone, Copy, Debug, Default)]
pub struct Reading {
    /// User + system CPU, clock ticks.
    pub cpu_ticks: u64,
    /// Resident set now and its peak (VmRSS, VmHWM), KiB.
    pub rss_kib: u64,
    pub peak_kib: u64,
}

/// The CPUs `pid` may run on (`Cpus_allowed_list`), as the kernel prints them.
pub fn allowed_cpus(pid: u32) -> Option<String> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .map(|v| v.trim().to_string())
}

/// `pid`'s CPU time in ns, all threads (`/proc/PID/task/*/schedstat`): the clock ticks of
/// `stat` are 10 ms, too coarse for a process that runs 40 µs per wake-up.
pub fn cpu_ns(pid: u32) -> Option<u64> {
    let mut total = 0;
    for task in std::fs::read_dir(format!("/proc/{pid}/task")).ok()? {
        let path = task.ok()?.path().join("schedstat");
        let s = std::fs::read_to_string(path).ok()?;
        total += s.split_whitespace().next()?.parse::<u64>().ok()?;
    }
    Some(total)
}

/// Reads `pid`'s CPU time and memory; None once it is gone.
pub fn read(pid: u32) -> Option<Reading> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let f: Vec<&str> = stat[stat.rfind(')')? + 2..].split(' ').collect();
    let cpu_ticks = f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kib = |key: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(key))
            .and_then(|v| v.split_whitespace().next()?.parse().ok())
            .unwrap_or(0)
    };
    Some(Reading {
        cpu_ticks,
        rss_kib: kib("VmRSS:"),
        peak_kib: kib("VmHWM:"),
    })
}

/// What a sampler saw of one process over a run.
#[derive(Clone, Debug, Default)]
pub struct Seen {
    pub label: String,
    /// The CPUs it was allowed last time it was seen.
    pub cpus: String,
    pub last: Reading,
    /// (seconds since the sampler started, VmRSS KiB).
    pub rss: Vec<(f64, u64)>,
}

impl Seen {
    /// Resident memory after the first `skip` fraction of the series and at its end, KiB.
    pub fn rss_growth(&self, skip: f64) -> Option<(u64, u64)> {
        let end = self.rss.last()?;
        let from = self.rss.iter().find(|(t, _)| *t >= end.0 * skip)?;
        Some((from.1, end.1))
    }
}

/// Samples a process tree every `every`, keeping each member's last reading and RSS series.
pub struct Sampler {
    pub root: u32,
    pub seen: BTreeMap<u32, Seen>,
    started: Instant,
}

impl Sampler {
    pub fn new(root: u32) -> Self {
        Sampler {
            root,
            seen: BTreeMap::new(),
            started: Instant::now(),
        }
    }

    /// One round; returns the members seen for the first time.
    pub fn sample(&mut self) -> Vec<u32> {
        let t = self.started.elapsed().as_secs_f64();
        let mut new = Vec::new();
        for pid in descendants(self.root) {
            // A process that has exited but not been reaped reads as no memory: not a reading.
            let Some(r) = read(pid).filter(|r| r.peak_kib > 0) else {
                continue;
            };
            let s = self.seen.entry(pid).or_insert_with(|| {
                new.push(pid);
                Seen {
                    label: label(pid).unwrap_or_default(),
                    ..Default::default()
                }
            });
            s.last = r;
            s.cpus = allowed_cpus(pid).unwrap_or_default();
            s.rss.push((t, r.rss_kib));
        }
        new
    }

    /// The members whose label is `label`.
    pub fn named<'a>(&'a self, label: &'a str) -> impl Iterator<Item = &'a Seen> + 'a {
        self.seen.values().filter(move |s| s.label == label)
    }
}

/// Pins the calling thread's process (pid 0) or `pid` to `cpus`.
pub fn pin(pid: u32, cpus: &[usize]) -> std::io::Result<()> {
    // SAFETY: cpu_set_t is plain bytes, zero is a valid (empty) set; CPU_SET writes inside it
    // for indexes below CPU_SETSIZE, which is checked; sched_setaffinity reads the set we own.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus.iter().filter(|&&c| c < libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(pid as libc::pid_t, size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

/// A memory cgroup made for one run, removed on drop.
pub struct MemoryCgroup {
    pub dir: PathBuf,
    /// The file that takes a pid to move a process back out (the parent's `cgroup.procs`).
    parent_procs: PathBuf,
    pub version: u8,
}

impl MemoryCgroup {
    /// Creates `name` under the memory hierarchy with a limit of `bytes` (swap included where
    /// the kernel offers it), or says why not.
    pub fn create(name: &str, bytes: u64) -> Result<Self, String> {
        let v2 = Path::new("/sys/fs/cgroup/cgroup.controllers");
        let (root, version) = if v2.exists() {
            (PathBuf::from("/sys/fs/cgroup"), 2)
        } else {
            (PathBuf::from("/sys/fs/cgroup/memory"), 1)
        };
        let dir = root.join(name);
        std::fs::create_dir(&dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        let cg = MemoryCgroup {
            dir,
            parent_procs: root.join("cgroup.procs"),
            version,
        };
        let limits: &[(&str, String)] = if version == 2 {
            &[
                ("memory.max", bytes.to_string()),
                ("memory.swap.max", "0".into()),
            ]
        } else {
            &[
                ("memory.limit_in_bytes", bytes.to_string()),
                ("memory.move_charge_at_immigrate", "3".into()),
            ]
        };
        for (i, (file, value)) in limits.iter().enumerate() {
            let r = std::fs::write(cg.dir.join(file), value);
            // The first file is the limit itself; the others are best effort.
            if let (0, Err(e)) = (i, r) {
                return Err(format!("{}/{file}: {e}", cg.dir.display()));
            }
        }
        Ok(cg)
    }

    /// Moves `pid` into the cgroup.
    pub fn add(&self, pid: u32) -> std::io::Result<()> {
        std::fs::write(self.dir.join("cgroup.procs"), pid.to_string())
    }

    /// Moves `pid` back to the parent cgroup.
    pub fn release(&self, pid: u32) -> std::io::Result<()> {
        std::fs::write(&self.parent_procs, pid.to_string())
    }

    /// Times the limit was hit (v1 `memory.failcnt`, v2 `memory.events` max).
    pub fn limit_hits(&self) -> Option<u64> {
        if self.version == 1 {
            return std::fs::read_to_string(self.dir.join("memory.failcnt"))
                .ok()?
                .trim()
                .parse()
                .ok();
        }
        let events = std::fs::read_to_string(self.dir.join("memory.events")).ok()?;
        events
            .lines()
            .find_map(|l| l.strip_prefix("max "))
            .and_then(|v| v.trim().parse().ok())
    }
}

impl Drop for MemoryCgroup {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir(&self.dir);
    }
}
