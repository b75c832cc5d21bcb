//! Test harness: isolated iceoryx2 environments and `vigil` child processes whose JSON-lines
//! output is read on a thread, so a test can wait for an event without blocking forever.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::mpsc::{channel, Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

use serde_json::Value;

/// Guard against hangs only; nothing is asserted about how long anything takes.
pub const HANG_GUARD: Duration = Duration::from_secs(60);

/// An iceoryx2 root and file prefix of its own, plus a service-name prefix of its own.
pub struct Env {
    pub root: String,
    pub iox_prefix: String,
    pub prefix: String,
}

impl Env {
    pub fn new(test: &str) -> Env {
        static N: AtomicU32 = AtomicU32::new(0);
        let id = format!(
            "{}_{}_{}",
            test,
            std::process::id(),
            N.fetch_add(1, Ordering::SeqCst)
        );
        let root = format!("/tmp/vigil-test-{id}");
        Env {
            root,
            iox_prefix: format!(
                "vt{}_",
                id.replace(|c: char| !c.is_ascii_alphanumeric(), "")
            ),
            prefix: format!("t{}", id.replace(|c: char| !c.is_ascii_alphanumeric(), "")),
        }
    }

    /// A `vigil` command in this environment.
    pub fn vigil(&self, args: &[&str]) -> Command {
        let mut c = Command::new(env!("CARGO_BIN_EXE_vigil"));
        c.args(args)
            .env("VIGIL_IOX2_ROOT", &self.root)
            .env("VIGIL_IOX2_PREFIX", &self.iox_prefix)
            .stdin(Stdio::null());
        c
    }

    /// Spawns `vigil` with `--prefix` set to this environment's service prefix appended.
    pub fn spawn(&self, args: &[&str]) -> Proc {
        let mut all: Vec<&str> = args.to_vec();
        all.extend(["--prefix", &self.prefix]);
        Proc::spawn(self.vigil(&all))
    }

    /// Shared-memory files this environment left in /dev/shm.
    pub fn shm_files(&self) -> Vec<String> {
        std::fs::read_dir("/dev/shm")
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(&self.iox_prefix))
                    .collect()
            })
            .unwrap_or_default()
    }
}

impl Drop for Env {
    fn drop(&mut self) {
        // A failed test's files (logs, summaries) stay for a look when asked.
        if std::thread::panicking() && std::env::var_os("VIGIL_TEST_KEEP").is_some() {
            eprintln!("VIGIL_TEST_KEEP: the test's files stay in {}", self.root);
        } else {
            let _ = std::fs::remove_dir_all(&self.root);
        }
        for f in self.shm_files() {
            let _ = std::fs::remove_file(format!("/dev/shm/{f}"));
        }
    }
}

/// A running `vigil` process.
pub struct Proc {
    pub child: Child,
    lines: Receiver<Value>,
    stderr: Receiver<String>,
    pub seen: Vec<Value>,
}

impl Proc {
    pub fn spawn(mut cmd: Command) -> Proc {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn vigil");
        let (tx, lines) = channel();
        let stdout = child.stdout.take().expect("stdout");
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    if tx.send(v).is_err() {
                        break;
                    }
                }
            }
        });
        let (etx, stderr) = channel();
        let err = child.stderr.take().expect("stderr");
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                let _ = etx.send(line);
            }
        });
        Proc {
            child,
            lines,
            stderr,
            seen: Vec::new(),
        }
    }

    /// Waits for the next line whose `event` is `event`, keeping every line seen.
    pub fn wait_event(&mut self, event: &str) -> Value {
        self.wait_event_within(event, HANG_GUARD)
    }

    /// [`Proc::wait_event`] with a hang guard of `guard` (for runs longer than the default's).
    pub fn wait_event_within(&mut self, event: &str, guard: Duration) -> Value {
        let deadline = Instant::now() + guard;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(v) => {
                    self.seen.push(v.clone());
                    if v["event"] == event {
                        return v;
                    }
                }
                Err(RecvTimeoutError::Timeout) => {
                    panic!("no {event:?} event; stderr: {}", self.stderr_text())
                }
                Err(RecvTimeoutError::Disconnected) => panic!(
                    "process ended before a {event:?} event; seen {:?}; stderr: {}",
                    self.seen,
                    self.stderr_text()
                ),
            }
        }
    }

    /// The frames seen so far.
    pub fn frames(&self) -> Vec<Value> {
        self.seen
            .iter()
            .filter(|v| v["event"] == "frame")
            .cloned()
            .collect()
    }

    pub fn stderr_text(&self) -> String {
        self.stderr.try_iter().collect::<Vec<_>>().join("\n")
    }

    /// Waits for exit (within the hang guard) and drains remaining output.
    pub fn wait(&mut self) -> ExitStatus {
        let deadline = Instant::now() + HANG_GUARD;
        loop {
            if let Some(status) = self.child.try_wait().expect("try_wait") {
                while let Ok(v) = self.lines.recv_timeout(Duration::from_millis(200)) {
                    self.seen.push(v);
                }
                return status;
            }
            if Instant::now() > deadline {
                let _ = self.child.kill();
                panic!("process did not exit; stderr: {}", self.stderr_text());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    pub fn signal(&self, sig: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{sig}"), &self.child.id().to_string()])
            .status()
            .expect("kill")
            .success();
        assert!(ok, "kill -{sig} failed");
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Whether this process runs as root.
pub fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .map(|s| {
            s.lines()
                .any(|l| l.starts_with("Uid:") && l.split_whitespace().nth(1) == Some("0"))
        })
        .unwrap_or(false)
}

/// A test that cannot run here: under `CI=true` (set by `.ci/run`) that is a failure, never a
/// silent pass; elsewhere it is reported as skipped, by name.
pub fn cannot_run(test: &str, why: &str) {
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{test} cannot run ({why}) and CI=true: CI must run it");
    }
    eprintln!("SKIPPED {test}: {why}");
}

/// `true` when running as root; else [`cannot_run`] and `false`.
pub fn needs_root(test: &str, what: &str) -> bool {
    if is_root() {
        return true;
    }
    cannot_run(test, &format!("{what} needs root"));
    false
}

/// Checks that the section of `path` between `<!-- BEGIN GENERATED {name} -->` and
/// `<!-- END GENERATED {name} -->` is `content`; with `VIGIL_UPDATE_MIRRORS` set, writes it.
pub fn generated_section(path: &str, name: &str, content: &str) {
    let (begin, end) = (
        format!("<!-- BEGIN GENERATED {name} -->\n"),
        format!("<!-- END GENERATED {name} -->"),
    );
    let text = std::fs::read_to_string(path).expect("document");
    let (Some(a), Some(b)) = (text.find(&begin), text.find(&end)) else {
        panic!("{path} has no {name} markers");
    };
    let want = format!("{}{begin}{content}{}", &text[..a], &text[b..]);
    if std::env::var_os("VIGIL_UPDATE_MIRRORS").is_some() {
        std::fs::write(path, &want).expect("write");
        return;
    }
    assert!(
        text == want,
        "{path}'s {name} section is stale: run the test with VIGIL_UPDATE_MIRRORS=1"
    );
}

/// Cases of a property test: `full` in the everyday suite, ten times as many under
/// `VIGIL_SLOW=1` (`scripts/slow.sh`, which CI runs), for a deeper search.
pub fn proptest_cases(full: u32) -> u32 {
    if slow() {
        full.saturating_mul(10)
    } else {
        full
    }
}

/// `VIGIL_SLOW=1`: the deeper run (`scripts/slow.sh`, which CI runs).
pub fn slow() -> bool {
    std::env::var_os("VIGIL_SLOW").is_some_and(|v| v == "1")
}
