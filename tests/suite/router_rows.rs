//! Every row of a commanded chunk is checked, not only the executed ones (a controller that
//! runs on past the horizon, or blends the next rows, executes them), and nothing non-finite
//! is ever commanded.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::router::{Input, RouterConfig};

/// Speeds (m/s) of every row of a decoded delta command.
fn all_row_speeds(h: &CommandHeader, chunk: &[f32]) -> Vec<f32> {
    let dt = h.control_period_ns as f32 * 1e-9;
    chunk
        .chunks_exact(h.action_dim as usize)
        .map(|r| (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt() / dt)
        .collect()
}

/// One executed row at 0.1 m/s, then four rows at `fast` m/s past the horizon.
fn fast_tail(fast: f32) -> Vec<Event> {
    let mut b = Bench::new(RouterConfig::default());
    let mut raw = rows([0.1, 0.0, 0.0], false, 1);
    raw.extend(rows([fast, 0.0, 0.0], false, 4));
    let mut f = b.frame(0, 0, Source::Base, &raw);
    f.header.exec_horizon = 1;
    b.send(&f);
    b.judge(&f, Mon::Good);
    b.take()
}

#[test]
fn rows_after_the_executed_horizon_are_checked_too() {
    // Twice the limit past the horizon: a mild violation, slowed down on every row.
    let ev = fast_tail(0.5);
    let cmds = commands(&ev);
    assert_eq!(cmds.len(), 1, "{ev:#?}");
    let (h, chunk) = &cmds[0];
    assert_eq!(h.purified, Purified::SPEED_SCALED);
    let speeds = all_row_speeds(h, chunk);
    assert_eq!(speeds.len(), 5);
    for (r, v) in speeds.into_iter().enumerate() {
        assert!(v <= 0.25 * (1.0 + 1e-5), "row {r} commanded at {v} m/s");
    }
    assert_ne!(only_decision(&ev).violations & Violation::SPEED, 0);
    // 240 times the limit past the horizon: a severe anomaly, never commanded; re-run.
    let ev = fast_tail(60.0);
    assert!(commands(&ev).is_empty(), "{ev:#?}");
    assert_eq!(reruns(&ev).len(), 1, "{ev:#?}");
}

#[test]
fn a_chunk_that_decodes_to_infinity_is_never_commanded() {
    let mut b = Bench::new(RouterConfig::default());
    // The gripper dim is un-normalised over a range so wide that decoding overflows.
    let mut c = context(1, Source::Base);
    c.decoding.unnormalize_mask[6] = 1;
    c.decoding.low[6] = -3.0e38;
    c.decoding.high[6] = 3.0e38;
    b.feed(Input::Context {
        header: &c,
        payload: &[],
    });
    b.first(&rows([0.1, 0.0, 0.0], true, ROWS), Mon::Good);
    let ev = b.take();
    for (h, chunk) in commands(&ev) {
        assert!(
            chunk.iter().all(|v| v.is_finite()),
            "stage {} commanded {chunk:?}",
            h.stage
        );
    }
    assert!(
        decisions(&ev).is_empty() && !reruns(&ev).is_empty(),
        "a chunk that does not decode is rejected input: {ev:#?}"
    );
}
