//! Every command-line value is checked before it is used: out-of-range, non-finite and
//! overflowing values exit with code 2 and a message naming the flag, never a panic; and a
//! command whose reader goes away (a closed pipe) exits quietly.

use crate::common;

use std::io::Read;
use std::process::Stdio;

use common::Env;

/// Runs `vigil ARGS` and returns (exit code, stderr).
fn run(env: &Env, args: &[&str]) -> (Option<i32>, String) {
    let out = env.vigil(args).output().expect("vigil runs");
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn bad_values_exit_2_with_a_message_never_a_panic() {
    let env = Env::new("cli");
    let cases: &[(&[&str], &str)] = &[
        (&["inspect", "--duration", "inf"], "--duration"),
        (&["inspect", "--duration", "nan"], "--duration"),
        (&["inspect", "--duration=-1"], "--duration"),
        (&["inspect", "--duration", "1e300"], "--duration"),
        (&["record", "--duration", "inf"], "--duration"),
        (&["sim", "--hz", "1e-300"], "--hz"),
        (&["sim", "--hz", "0"], "--hz"),
        (&["sim", "--hz=-5"], "--hz"),
        (&["sim", "--hz", "inf"], "--hz"),
        (&["sim", "--hz", "1e9"], "--hz"),
        (&["sim", "--wait-timeout", "inf"], "--wait-timeout"),
        (
            &["sim", "--linger-ms", "99999999999999999999"],
            "--linger-ms",
        ),
        (
            &["record", "--rotate-secs", "18446744073709551615"],
            "--rotate-secs",
        ),
        (
            &["record", "--rotate-mb", "18446744073709551615"],
            "--rotate-mb",
        ),
        (
            &["record", "--queue-mb", "18446744073709551615"],
            "--queue-mb",
        ),
        (&["record", "--queue-mb", "0"], "--queue-mb"),
        (&["record", "--queue", "0"], "--queue"),
        (&["record", "--window", "18446744073709551615"], "--window"),
        (&["record", "--window-mb", "0"], "--window-mb"),
        (&["record", "--window-frames", "0"], "--window-frames"),
        (
            &["record", "--chunk-kib", "18446744073709551615"],
            "--chunk-kib",
        ),
        (&["record", "--flush-ms", "0"], "--flush-ms"),
        (
            &["record", "--stats-ms", "18446744073709551615"],
            "--stats-ms",
        ),
        (&["record", "--expect", "nonsense"], "--expect"),
        (&["record", "--tensors", "some"], "--tensors"),
        (
            &["ipc", "send", "--signal", "action", "--interval-ms", "1e3"],
            "--interval-ms",
        ),
        (
            &["ipc", "send", "--signal", "action", "--count", "0"],
            "--count",
        ),
        (
            &["ipc", "send", "--signal", "action", "--max-payload", "0"],
            "--max-payload",
        ),
        (
            &["ipc", "send", "--signal", "action", "--corrupt", "mangled"],
            "--corrupt",
        ),
        (
            &["ipc", "echo", "--signal", "action", "--timeout-s", "inf"],
            "--timeout-s",
        ),
        (&["sim", "--log-level", "loud"], "--log-level"),
    ];
    for (args, flag) in cases {
        let (code, stderr) = run(&env, args);
        assert_eq!(code, Some(2), "vigil {args:?}: {stderr}");
        assert!(
            !stderr.contains("panicked"),
            "vigil {args:?} panicked: {stderr}"
        );
        assert!(
            stderr.contains(flag),
            "vigil {args:?} does not name {flag}: {stderr}"
        );
    }
}

#[test]
fn a_closed_pipe_ends_a_command_quietly() {
    let env = Env::new("cli_pipe");
    for format in ["json", "markdown", "python"] {
        let (mut reader, writer) = std::io::pipe().expect("pipe");
        // A one-page pipe, so the contract (25-50 KB) cannot fit and the writer meets the
        // closed end, as `vigil schema | head` does.
        // SAFETY: F_SETPIPE_SZ on a pipe descriptor this test owns; no memory is passed.
        let set = unsafe {
            libc::fcntl(
                std::os::fd::AsRawFd::as_raw_fd(&writer),
                libc::F_SETPIPE_SZ,
                4096,
            )
        };
        assert!(set >= 4096, "cannot shrink the pipe");
        let mut child = env
            .vigil(&["schema", "--format", format])
            .stdout(writer)
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn");
        let mut first = [0u8; 10];
        reader.read_exact(&mut first).expect("some output");
        drop(reader);
        let status = child.wait().expect("wait");
        let mut stderr = String::new();
        child
            .stderr
            .take()
            .expect("stderr")
            .read_to_string(&mut stderr)
            .expect("stderr");
        assert!(!stderr.contains("panicked"), "{format}: {stderr}");
        assert_eq!(status.code(), Some(0), "{format}: {stderr}");
    }
}

/// `--config FILE` sets any flag of any command; a flag after it on the command line wins;
/// an unknown key, a table, a missing or broken file exit 2.
#[test]
fn a_config_file_sets_flags_and_the_command_line_overrides_it() {
    let env = Env::new("cli_config");
    std::fs::create_dir_all(&env.root).expect("root");
    let file = format!("{}/flags.toml", env.root);
    let out = format!("{}/th.toml", env.root);
    let models = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");
    std::fs::write(
        &file,
        format!("sim = \"pi0\"\nmodels = \"{models}\"\nepisodes = 40\neval_episodes = 4\nalpha = 0.5\nout = \"{out}\"\njson = true\n"),
    )
    .expect("write");
    // The file says pi0 (whose frames the tiny heads would refuse); the line says tiny.
    let o = env
        .vigil(&["calibrate", "--config", &file, "--sim", "tiny"])
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value =
        serde_json::from_slice(o.stdout.trim_ascii()).expect("--json from the file");
    assert_eq!(report["calibration"]["episodes"], 40, "{report}");
    assert!(std::fs::read_to_string(&out)
        .expect("--out from the file")
        .contains("profile = \"tiny\""));

    std::fs::write(&file, "no_such_flag = 1\n").expect("write");
    let (code, err) = run(&env, &["calibrate", "--config", &file]);
    assert_eq!(code, Some(2));
    assert!(err.contains("--no-such-flag"), "{err}");
    // A table is a nested setting (`--set`), which the sidecar has none of.
    std::fs::write(&file, "[sidecar]\nspin = true\n").expect("write");
    let (code, err) = run(&env, &["sidecar", "--config", &file]);
    assert_eq!(code, Some(2));
    assert!(err.contains("--set"), "{err}");
    std::fs::write(&file, "[[sidecar]]\nspin = true\n").expect("write");
    let (code, err) = run(&env, &["sidecar", "--config", &file]);
    assert_eq!(code, Some(2));
    assert!(err.contains("array of tables"), "{err}");
    let (code, err) = run(&env, &["sidecar", "--config", "/nonexistent/flags.toml"]);
    assert_eq!(code, Some(2));
    assert!(err.contains("/nonexistent/flags.toml"), "{err}");
}

/// The router's nested configuration comes from `--config` tables (or `--set`); an unknown
/// field is refused with exit code 2, naming it.
#[test]
fn a_config_file_sets_the_routers_nested_configuration() {
    let env = Env::new("cli_router_config");
    std::fs::create_dir_all(&env.root).expect("root");
    let file = format!("{}/router.toml", env.root);
    std::fs::write(
        &file,
        "shadow = true\njson = true\nduration = 0.2\n[deadlines]\nstep_ns = 400000000\n[hierarchy]\nrepeat_max = 1\n",
    )
    .expect("write");
    let o = env
        .vigil(&[
            "router",
            "--prefix",
            &env.prefix,
            "--config",
            &file,
            "--set",
            "cost.strong=8.0",
        ])
        .output()
        .expect("run");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let first: serde_json::Value =
        serde_json::from_slice(o.stdout.split(|b| *b == b'\n').next().expect("a line"))
            .expect("json");
    let cfg = &first["config"];
    assert_eq!(first["event"], "router");
    assert_eq!(cfg["deadlines"]["step_ns"], 400_000_000u64, "{first}");
    assert_eq!(cfg["hierarchy"]["repeat_max"], 1, "{first}");
    assert_eq!(cfg["cost"]["strong"], 8.0, "{first}");
    assert_eq!(cfg["shadow"], true, "{first}");
    std::fs::write(&file, "[deadlines]\nnope_ns = 1\n").expect("write");
    let (code, err) = run(&env, &["router", "--config", &file]);
    assert_eq!(code, Some(2));
    assert!(err.contains("nope_ns"), "{err}");
    let (code, err) = run(&env, &["router", "--set", "deadlines.step_ns=0"]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("step_ns"), "{err}");
}
