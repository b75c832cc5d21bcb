//! Every vigil process ends promptly and cleanly on SIGTERM and on SIGINT, whatever it is
//! waiting on and with nothing else to wake it — also when it was stopped (SIGSTOP), sent the
//! signal, then continued (SIGCONT): iceoryx2 keeps only a process's last signal, and the
//! SIGCONT used to erase the termination request, leaving a recorder that never finished its
//! file. "Promptly" is only guarded against hangs here (no wall-clock threshold): a process
//! that does not end fails the test.

use crate::common;

use common::Env;

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");

/// `(arguments, the event it prints once it is waiting)`.
fn processes() -> Vec<(Vec<&'static str>, &'static str)> {
    vec![
        // Between two steps a thousand seconds apart, asleep on its re-run listener.
        (
            vec![
                "sim",
                "--profile",
                "tiny",
                "--hz",
                "0.001",
                "--episodes",
                "1",
            ],
            "ready",
        ),
        // The stronger model waits for re-run requests that never come.
        (
            vec!["sim", "--profile", "tiny", "--role", "strong"],
            "ready",
        ),
        (
            vec!["sidecar", "--models", MODELS, "--json", "--stats-ms", "0"],
            "sidecar",
        ),
        (
            vec![
                "record",
                "--out",
                "{root}/run.mcap",
                "--json",
                "--stats-ms",
                "0",
            ],
            "recording",
        ),
        (vec!["inspect", "--json"], "inspecting"),
        (vec!["ipc", "echo", "--signal", "action"], "ready"),
        (vec!["ipc", "send", "--signal", "action", "--hold"], "ready"),
    ]
}

fn run(signal: &str, stop_first: bool) {
    for (args, ready) in processes() {
        let env = Env::new(&format!("shutdown_{}", args[0]));
        std::fs::create_dir_all(&env.root).expect("root");
        let args: Vec<String> = args
            .iter()
            .map(|a| a.replace("{root}", &env.root))
            .collect();
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let mut p = env.spawn(&refs);
        p.wait_event(ready);
        if stop_first {
            p.signal("STOP");
            p.signal(signal);
            p.signal("CONT");
        } else {
            p.signal(signal);
        }
        let status = p.wait();
        assert!(
            status.success(),
            "{args:?} after SIG{signal}: {status:?}; stderr: {}",
            p.stderr_text()
        );
        if args[0] == "record" {
            // It finished its file: a summary with what it wrote.
            assert!(
                p.seen.iter().any(|v| v["event"] == "summary"),
                "{:?}",
                p.seen
            );
            assert!(
                vigil::logfile::reader::LogReader::open(std::path::Path::new(&format!(
                    "{}/run.mcap",
                    env.root
                )))
                .expect("a log")
                .complete()
            );
        }
    }
}

#[test]
fn every_process_ends_on_sigterm() {
    run("TERM", false);
}

#[test]
fn every_process_ends_on_sigint() {
    run("INT", false);
}

#[test]
fn every_process_ends_on_sigterm_sent_while_it_was_stopped() {
    run("TERM", true);
}

/// The mechanism: a SIGCONT (or any other signal iceoryx2 handles) after the SIGTERM leaves the
/// request standing. iceoryx2's own handler keeps only the last signal, so there
/// `termination_requested()` would now say false. The signals are raised in a child process
/// (this test binary again), since the request, once made, stands for the whole process.
#[test]
fn a_sigcont_after_a_sigterm_does_not_erase_the_request() {
    const CHILD: &str = "VIGIL_TEST_RAISE_CHILD";
    if std::env::var_os(CHILD).is_some() {
        return raise_sigterm_then_sigcont();
    }
    let exe = std::env::current_exe().expect("this test binary");
    let out = std::process::Command::new(exe)
        .args([
            "--exact",
            "shutdown::a_sigcont_after_a_sigterm_does_not_erase_the_request",
            "--nocapture",
        ])
        .env(CHILD, "1")
        .output()
        .expect("the child runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.contains("1 passed"),
        "{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn raise_sigterm_then_sigcont() {
    use vigil::ipc::shutdown;
    shutdown::install().expect("handlers");
    assert!(!shutdown::requested());
    // SAFETY: raise(3) delivers the signal to this thread; both handlers are installed (ours
    // for SIGTERM, iceoryx2's for SIGCONT), so neither ends the process.
    unsafe {
        libc::raise(libc::SIGTERM);
        libc::raise(libc::SIGCONT);
    }
    assert!(shutdown::requested(), "the SIGCONT erased the SIGTERM");
    assert!(shutdown::sleep(std::time::Duration::from_secs(3600)).is_err());
    // The pipe a WaitSet watches is readable now.
    let wake = shutdown::wake().expect("installed");
    use iceoryx2::prelude::FileDescriptorBased;
    // SAFETY: poll(2) on one valid descriptor for 0 ms.
    let ready = unsafe {
        let mut p = libc::pollfd {
            fd: wake.file_descriptor().native_handle(),
            events: libc::POLLIN,
            revents: 0,
        };
        libc::poll(&mut p, 1, 0)
    };
    assert_eq!(ready, 1, "a WaitSet would wake on it");
}
