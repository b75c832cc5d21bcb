//! A live process whose stdout and stderr nobody reads keeps running. Found by the 62-minute
//! soak: `vigil demo` read its children's stdout only at start and stop, so after ≈ 375 alerts
//! the router's 64 KB pipe was full and its loop sat in write(2), deciding nothing, until
//! SIGTERM. Here a router is flooded with 4 000 operator stop / re-arm pairs (8 000 alerts, each
//! a JSON line on stdout and a warning on stderr: more than a pipe and the ring behind it hold)
//! while both pipes stay unread; it must go on publishing its stats on schedule, and once read, every alert it
//! counted is either on stdout or counted as a dropped line.

use crate::common;

use std::io::Read;
use std::process::Stdio;
use std::time::{Duration, Instant};

use common::{Env, HANG_GUARD};
use ipc_schemas::*;
use serde_json::Value;
use vigil::ipc::{create_node, IpcEnv, SignalPublisher, SignalSubscriber};

const PAIRS: u64 = 4000;

#[test]
fn a_router_whose_output_nobody_reads_keeps_deciding_and_counts_what_it_dropped() {
    let env = Env::new("outlet");
    let mut router = env
        .vigil(&[
            "router",
            "--json",
            "--stats-ms",
            "50",
            "--prefix",
            &env.prefix,
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn router");
    let ipc = IpcEnv {
        config_file: None,
        prefix: Some(env.iox_prefix.clone()),
        root: Some(env.root.clone()),
    };
    let node = create_node("operator", &ipc).expect("node");
    let name = |signal| service_name(&env.prefix, "robot0", None, signal, None).expect("name");
    let operator = SignalPublisher::<OperatorHeader>::open(&node.node, &name(Signal::Operator), 0)
        .expect("operator publisher");
    let stats =
        SignalSubscriber::<StatsHeader>::open(&node.node, &name(Signal::Stats)).expect("stats");
    let stats_frames = |guard: Instant| -> u64 {
        let mut n = 0;
        while let Some(_s) = stats.receive().expect("receive stats") {
            n += 1;
        }
        assert!(
            guard.elapsed() < HANG_GUARD,
            "the router stopped publishing stats"
        );
        n
    };
    // The router is up and connected once its stats arrive.
    let start = Instant::now();
    while stats_frames(start) == 0 {
        std::thread::sleep(Duration::from_millis(10));
    }

    for i in 0..PAIRS {
        for command in [OperatorCommand::Stop, OperatorCommand::Rearm] {
            let h = OperatorHeader {
                common: Common::new(Source::None, 0, i, 0),
                command: command.into(),
                operator_id: 1,
            };
            operator.send(&h, &[]).expect("send operator frame");
        }
        // Paced so that the router's subscriber buffer does not overflow.
        std::thread::sleep(Duration::from_micros(300));
        stats_frames(start);
    }
    // Its loop still runs with both pipes full: stats keep coming on schedule.
    let after = Instant::now();
    let mut seen = 0;
    while seen < 5 {
        seen += stats_frames(after);
        std::thread::sleep(Duration::from_millis(10));
    }

    // Now read both: the summary arrives, and nothing it counted went missing unsaid.
    let mut stderr = router.stderr.take().expect("stderr");
    let drain = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });
    let mut stdout = router.stdout.take().expect("stdout");
    // SAFETY: kill(2) sends SIGTERM to our own child; it reads no memory.
    unsafe { libc::kill(router.id() as i32, libc::SIGTERM) };
    let mut out = String::new();
    stdout.read_to_string(&mut out).expect("read stdout");
    assert!(router.wait().expect("wait").success());
    let warnings = drain.join().expect("stderr thread");
    let events: Vec<Value> = out
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let summary = events
        .iter()
        .find(|v| v["event"] == "summary")
        .unwrap_or_else(|| panic!("no summary in {} lines", events.len()));
    let alerts = summary["outputs"]["alerts"].as_u64().expect("alerts");
    let dropped = &summary["lines_dropped"];
    let (dropped_out, dropped_err) = (
        dropped["stdout"].as_u64().expect("stdout drops"),
        dropped["stderr"].as_u64().expect("stderr drops"),
    );
    // Enough alerts to overflow both the pipe and the ring behind it.
    assert!(
        alerts > PAIRS,
        "only {alerts} alerts from {PAIRS} stop/re-arm pairs"
    );
    assert!(
        dropped_out > 0 && dropped_err > 0,
        "{dropped} of {alerts} alerts"
    );
    let printed = events.iter().filter(|v| v["event"] == "alert").count() as u64;
    assert_eq!(
        printed + dropped_out,
        alerts,
        "every alert printed or counted"
    );
    let warned = warnings
        .lines()
        .filter(|l| l.starts_with("WARN vigil-router"))
        .count() as u64;
    assert!(
        warned + dropped_err >= alerts,
        "{warned} warnings + {dropped_err} dropped < {alerts} alerts"
    );
}
