//! The router core allocates nothing per step once built: 400 steady-state steps through the
//! check (approve and speed repair), the repeat stage and the control fallback, counted with a
//! counting global allocator. Frames are built before counting starts; the sink only counts.

mod router_support;

use std::sync::Arc;

use ipc_schemas::*;
use router_support::*;
use vigil::clock::ManualClock;
use vigil::router::{Alert, DecisionRecord, Expectations, Input, Router, RouterConfig, Sink};

#[path = "common/counting.rs"]
mod counting;

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

#[derive(Default)]
struct Counts {
    commands: u64,
    reruns: u64,
    decisions: u64,
    approved: [u64; 7],
}

impl Sink for Counts {
    fn command(&mut self, _: &CommandHeader, _: &[f32]) {
        self.commands += 1;
    }
    fn rerun(&mut self, _: &RerunHeader) {
        self.reruns += 1;
    }
    fn decision(&mut self, d: &DecisionRecord) {
        self.decisions += 1;
        self.approved[u32::from(d.decision) as usize] += 1;
    }
    fn alert(&mut self, _: &Alert) {}
}

enum Owned {
    Robot(RobotStateHeader),
    Action(Frame),
    Monitor(MonitorHeader),
}

/// The inputs of step `k` at `t`, cycling through four paths.
fn schedule(b: &mut Bench, k: u64, t: u64, out: &mut Vec<(u64, Owned)>) {
    b.clock.set(t);
    let robot = RobotStateHeader {
        common: Common {
            t_capture_ns: t,
            ..Common::new(Source::None, 0, 0, 0)
        },
        ee_pose: Pose {
            position: HOME,
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
        },
        ..Default::default()
    };
    out.push((t, Owned::Robot(robot)));
    let safe = rows([0.1, 0.0, 0.0], false, ROWS);
    let p_hat = [HOME[0] + 0.05, HOME[1], HOME[2]];
    let fast = rows([0.4, 0.0, 0.0], false, ROWS);
    let plan: Vec<(&[[f32; DIM]], Mon)> = match k % 4 {
        0 => vec![(&safe, Mon::Good)],
        1 => vec![(&fast, Mon::Good)],
        2 => vec![(&safe, Mon::Attention), (&safe, Mon::Good)],
        _ => vec![(&safe, Mon::Distance(p_hat)); 3],
    };
    for (attempt, (raw, kind)) in plan.iter().enumerate() {
        let at = t + attempt as u64 * 10 * MS;
        b.clock.set(at);
        let f = b.frame(k, attempt as u32, Source::Base, raw);
        let m = monitor(&f, *kind);
        out.push((at, Owned::Action(f)));
        out.push((at, Owned::Monitor(m)));
    }
}

#[test]
fn steady_state_steps_do_not_allocate() {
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
    let ctx = context(1, Source::Base);
    router.handle(
        Input::Context {
            header: &ctx,
            payload: &[],
        },
        &mut sink,
    );

    let feed = |inputs: &[(u64, Owned)], router: &mut Router, sink: &mut Counts| {
        for (t, input) in inputs {
            clock.set(*t);
            let input = match input {
                Owned::Robot(h) => Input::RobotState(h),
                Owned::Action(f) => Input::Action {
                    service: Source::Base,
                    header: &f.header,
                    payload: &f.payload,
                },
                Owned::Monitor(m) => Input::Monitor(m),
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
    assert_eq!(
        by(Decision::Approve)
            + by(Decision::ApprovePurified)
            + by(Decision::Repeat)
            + by(Decision::Fallback),
        warm + counted
    );
    assert!(
        by(Decision::ApprovePurified) > 0 && by(Decision::Repeat) > 0 && by(Decision::Fallback) > 0
    );
    assert!(sink.reruns > 0 && sink.commands == warm + counted);
    assert_eq!(allocs, 0, "heap allocations over {counted} steps");
}
