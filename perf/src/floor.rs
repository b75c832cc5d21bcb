//! The floor of every end-to-end figure: the raw iceoryx2 event round trip of a header-only
//! frame to a child process that answers at once, on the same ports and the same wake-up by
//! event as vigil's processes. A harness runs [`serve`] in a child (`--pong TAG --root DIR`)
//! and times [`Floor::round_trip`] on its own schedule, in the same run as what it measures.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use ipc_schemas::*;
use vigil::clock::monotonic_ns;
use vigil::ipc::{create_node, shutdown, IpcEnv, SignalPublisher, SignalSubscriber};

use crate::harness::{fail, wait_line};

/// The iceoryx2 environment of a harness run: its own prefix and root, so runs never meet.
pub fn env_of(tag: &str, root: &Path) -> IpcEnv {
    IpcEnv {
        config_file: None,
        prefix: Some(format!("{tag}_")),
        root: Some(root.to_string_lossy().into_owned()),
    }
}

/// The service name of `s` (base source where it has one) on `robot`.
pub fn name(tag: &str, robot: &str, s: Signal, l: Option<u32>) -> String {
    let source = (s.scope() == Scope::PerSource).then_some(Source::Base);
    service_name(tag, robot, source, s, l).unwrap_or_else(|e| fail(e.to_string()))
}

/// The far side: answers every `action` on robot `pong` with a header-only `monitor`.
pub fn serve(tag: &str, root: &Path) {
    let node = create_node("pong", &env_of(tag, root))
        .unwrap_or_else(|e| fail(e.to_string()))
        .node;
    let sub =
        SignalSubscriber::<ActionHeader>::open(&node, &name(tag, "pong", Signal::Action, None))
            .unwrap_or_else(|e| fail(e.to_string()));
    let publ =
        SignalPublisher::<MonitorHeader>::open(&node, &name(tag, "pong", Signal::Monitor, None), 0)
            .unwrap_or_else(|e| fail(e.to_string()));
    println!("{{\"event\":\"pong\"}}");
    while !shutdown::requested() {
        sub.wait(Duration::from_millis(100));
        while let Ok(Some(s)) = sub.receive() {
            let m = MonitorHeader {
                common: s.header().common,
                ..Default::default()
            };
            let _ = publ.send(&m, &[]);
        }
    }
}

/// Starts this harness again as the far side (it must handle `--pong TAG --root DIR` by
/// calling [`serve`]) and waits until it listens.
pub fn spawn_pong(tag: &str, root: &Path) -> Child {
    let me = std::env::current_exe().unwrap_or_else(|e| fail(e.to_string()));
    let mut child = Command::new(me)
        .args(["--pong", tag, "--root"])
        .arg(root)
        .env("VIGIL_IOX2_ROOT", root)
        .env("VIGIL_IOX2_PREFIX", format!("{tag}_"))
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap_or_else(|e| fail(e.to_string()));
    wait_line(&mut child, "pong");
    child
}

/// Waits up to `limit` for the result of `step`, keeping the others in `got`; its receive time.
pub fn await_result(
    sub: &SignalSubscriber<MonitorHeader>,
    step: u64,
    limit: Duration,
    got: &mut Vec<MonitorHeader>,
) -> Option<u64> {
    let until = Instant::now() + limit;
    loop {
        while let Ok(Some(s)) = sub.receive() {
            let now = monotonic_ns();
            got.push(*s.header());
            if s.header().common.step == step {
                return Some(now);
            }
        }
        let left = until.checked_duration_since(Instant::now())?;
        sub.wait(left.min(Duration::from_millis(50)));
    }
}

/// The near side: pings robot `pong` and waits for the answer.
pub struct Floor {
    ping: SignalPublisher<ActionHeader>,
    pongs: SignalSubscriber<MonitorHeader>,
    sink: Vec<MonitorHeader>,
}

impl Floor {
    pub fn open(handle: &vigil::ipc::NodeHandle, tag: &str) -> Self {
        let node = &handle.node;
        Floor {
            ping: SignalPublisher::open(node, &name(tag, "pong", Signal::Action, None), 0)
                .unwrap_or_else(|e| fail(e.to_string())),
            pongs: SignalSubscriber::open(node, &name(tag, "pong", Signal::Monitor, None))
                .unwrap_or_else(|e| fail(e.to_string())),
            sink: Vec::with_capacity(16),
        }
    }

    /// One round trip numbered `step`, ns; None when no answer came within 200 ms.
    pub fn round_trip(&mut self, step: u64) -> Option<u64> {
        let mut p = ActionHeader::default();
        p.common.step = step;
        let t = monotonic_ns();
        self.ping.send(&p, &[]).ok()?;
        self.sink.clear();
        let back = await_result(
            &self.pongs,
            step,
            Duration::from_millis(200),
            &mut self.sink,
        )?;
        Some(back.saturating_sub(t).max(1))
    }
}
