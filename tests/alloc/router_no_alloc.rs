//! The router core allocates nothing per step once built: 400 steady-state steps through every
//! path — the check (approve and speed repair), the repeat stage, the control fallback, the
//! stronger model, an exhausted hierarchy's latched stop and the operator's re-arm, a step out
//! of time, shadow mode switched on and off — counted with a counting global allocator. Frames
//! are built before counting starts; the sink only counts.

use crate::router_support;

use std::sync::Arc;

use ipc_schemas::*;
use router_support::*;
use vigil::clock::ManualClock;
use vigil::router::{
    Alert, CommandSink, DecisionRecord, Expectations, Input, Router, RouterConfig,
};

use crate::counting;

#[derive(Default)]
struct Counts {
    commands: u64,
    reruns: u64,
    decisions: u64,
    approved: [u64; 7],
    alerts: u64,
    /// Commands by path (step mod 8).
    by_path: [u64; 8],
}

impl CommandSink for Counts {
    fn command(&mut self, h: &CommandHeader, _: &[f32]) {
        self.commands += 1;
        self.by_path[(h.common.step % 8) as usize] += 1;
    }
    fn rerun(&mut self, _: &RerunHeader) {
        self.reruns += 1;
    }
    fn decision(&mut self, d: &DecisionRecord) {
        self.decisions += 1;
        self.approved[u32::from(d.decision) as usize] += 1;
    }
    fn alert(&mut self, _: &Alert) {
        self.alerts += 1;
    }
}

enum Owned {
    Robot(RobotStateHeader),
    Action(Frame),
    Monitor(MonitorHeader),
    Operator(OperatorHeader),
    Tick,
}

fn robot_at(t: u64) -> Owned {
    Owned::Robot(RobotStateHeader {
        common: Common {
            t_capture_ns: t,
            ..Common::new(Source::None, 0, 0, 0)
        },
        ee_pose: Pose {
            position: HOME,
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        },
        ..Default::default()
    })
}

fn operator(command: OperatorCommand) -> Owned {
    Owned::Operator(OperatorHeader {
        common: Common::new(Source::None, 0, 0, 0),
        command: command.into(),
        operator_id: 1,
    })
}

/// The inputs of step `k` at `t`, cycling through eight paths.
fn schedule(b: &mut Bench, k: u64, t: u64, out: &mut Vec<(u64, Owned)>) {
    b.clock.set(t);
    out.push((t, robot_at(t)));
    let safe = rows([0.1, 0.0, 0.0], false, ROWS);
    let p_hat = [HOME[0] + 0.05, HOME[1], HOME[2]];
    let fast = rows([0.4, 0.0, 0.0], false, ROWS);
    let too_fast = rows([1.0, 0.0, 0.0], false, ROWS);
    let shadow = k % 8 == 7;
    if shadow {
        out.push((t, operator(OperatorCommand::ShadowOn)));
    }
    let plan: Vec<(&[[f32; DIM]], Option<Mon>)> = match k % 8 {
        0 => vec![(&safe, Some(Mon::Good))],
        1 => vec![(&fast, Some(Mon::Good))],
        2 => vec![(&safe, Some(Mon::Attention)), (&safe, Some(Mon::Good))],
        3 => vec![(&safe, Some(Mon::Distance(p_hat))); 3],
        // Holds escalate to the stronger model, which resolves (4) or is refused (5).
        4 | 5 => vec![(&safe, Some(Mon::Attention)); 3],
        // No result at all: the step runs out of time, the silent sidecar latches a stop.
        6 => vec![(&safe, None)],
        _ => vec![(&safe, Some(Mon::Attention))],
    };
    let mut at = t;
    for (attempt, (raw, kind)) in plan.iter().enumerate() {
        at = t + attempt as u64 * 10 * MS;
        b.clock.set(at);
        let f = b.frame(k, attempt as u32, Source::Base, raw);
        if let Some(kind) = kind {
            out.push((at, Owned::Action(f.clone())));
            out.push((at, Owned::Monitor(monitor(&f, *kind))));
        } else {
            out.push((at, Owned::Action(f)));
        }
    }
    at += 10 * MS;
    match k % 8 {
        4 | 5 => {
            b.clock.set(at);
            let raw = if k % 8 == 4 { &safe } else { &too_fast };
            out.push((at, Owned::Action(b.frame(k, 0, Source::Strong, raw))));
            if k % 8 == 5 {
                out.push((at + 10 * MS, operator(OperatorCommand::Rearm)));
            }
        }
        6 => {
            // The controller reports just before the deadline (every input checks deadlines
            // first), so the safe stop has a pose to hold.
            let end = t + RouterConfig::default().deadlines.step_ns;
            out.push((end - MS, robot_at(end - MS)));
            out.push((end, Owned::Tick));
            out.push((end + MS, operator(OperatorCommand::Rearm)));
        }
        7 => out.push((at, operator(OperatorCommand::ShadowOff))),
        _ => {}
    }
}

#[test]
fn steady_state_steps_do_not_allocate() {
    let _serial = counting::serial();
    assert!(
        counting::counts_allocations(),
        "the counting allocator counts"
    );
    let mut builder = Bench::new(RouterConfig::default());
    let (warm, counted) = (40u64, 400u64);
    let mut inputs = Vec::new();
    for k in 0..warm + counted {
        schedule(
            &mut builder,
            k,
            2_000_000_000 + k * PERIOD_NS * 10,
            &mut inputs,
        );
    }
    let split = inputs
        .iter()
        .position(|(t, _)| *t >= 2_000_000_000 + warm * PERIOD_NS * 10)
        .expect("counted inputs");

    let clock = Arc::new(ManualClock::new(1_000_000_000));
    let mut router = Router::new(
        RouterConfig::default(),
        &policy(),
        clock.clone(),
        Expectations::default(),
    )
    .expect("router");
    let mut sink = Counts::default();
    let episode = EpisodeHeader {
        common: Common::new(Source::None, 1, 0, 0),
        event: EpisodeEvent::Start.into(),
        instruction_id: 1,
        ..Default::default()
    };
    router.handle(Input::Episode(&episode), &mut sink);
    for source in [Source::Base, Source::Strong] {
        let ctx = context(1, source);
        router.handle(
            Input::Context {
                header: &ctx,
                payload: &[],
            },
            &mut sink,
        );
    }

    let feed = |inputs: &[(u64, Owned)], router: &mut Router, sink: &mut Counts| {
        for (t, input) in inputs {
            clock.set(*t);
            let input = match input {
                Owned::Robot(h) => Input::RobotState(h),
                Owned::Action(f) => Input::Action {
                    service: Source::try_from(f.header.common.source).expect("source"),
                    header: &f.header,
                    payload: &f.payload,
                },
                Owned::Monitor(m) => Input::Monitor(m),
                Owned::Operator(h) => Input::Operator(h),
                Owned::Tick => Input::Tick,
            };
            router.handle(input, sink);
        }
    };
    feed(&inputs[..split], &mut router, &mut sink);
    let before = sink.decisions;
    counting::count(true);
    feed(&inputs[split..], &mut router, &mut sink);
    counting::count(false);
    let allocs = counting::allocs();

    assert_eq!(sink.decisions - before, counted);
    let by = |d: Decision| sink.approved[u32::from(d) as usize];
    for d in [
        Decision::Approve,
        Decision::ApprovePurified,
        Decision::Repeat,
        Decision::Fallback,
        Decision::Strong,
        Decision::Refuse,
    ] {
        // Every path ran in the counted stretch too (shadow steps are decided by what the VLA
        // sent, so they count among the approvals).
        assert!(
            by(d) >= (warm + counted) / 8,
            "{d:?}: {} of {:?}",
            by(d),
            sink.approved
        );
    }
    assert!(sink.reruns > 0, "re-runs asked for");
    assert_eq!(sink.commands, warm + counted, "{:?}", sink.by_path);
    assert!(sink.alerts >= 2 * (warm + counted) / 8, "stops and re-arms");
    assert_eq!(allocs, 0, "heap allocations over {counted} steps");
}
