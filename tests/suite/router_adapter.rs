//! `vigil::router::live`, the router process's adapter, without processes: header bytes as the
//! station hands them over, the core's outputs as the contract's frames (the alert riding in
//! the next decision), the latency stages, and a gone publisher's meaning.

use crate::router_support;

use ipc_schemas::*;
use router_support::*;
use vigil::ipc::station::Handler;
use vigil::router::live::{Feed, Live, Outputs};
use vigil::router::{Alert, DecisionRecord, LatchCause, RouterConfig};

#[derive(Default)]
struct Out {
    commands: Vec<CommandHeader>,
    decisions: Vec<DecisionHeader>,
    alerts: Vec<Alert>,
    events: Vec<serde_json::Value>,
}

impl Outputs for Out {
    fn command(&mut self, h: &CommandHeader, _chunk: &[f32]) {
        self.commands.push(*h);
    }
    fn rerun(&mut self, _h: &RerunHeader) {}
    fn decision(&mut self, h: &DecisionHeader, _r: &DecisionRecord) {
        self.decisions.push(*h);
    }
    fn alert(&mut self, a: &Alert) {
        self.alerts.push(*a);
    }
    fn event(&mut self, event: serde_json::Value) {
        self.events.push(event);
    }
}

const FEEDS: [Feed; 7] = [
    Feed::Action(Source::Base),
    Feed::Monitor(Source::Base),
    Feed::Context,
    Feed::RobotState,
    Feed::Episode,
    Feed::Operator,
    Feed::Truth,
];

fn bytes<H: bytemuck::Pod>(h: &H) -> Vec<u8> {
    bytemuck::bytes_of(h).to_vec()
}

#[test]
fn frames_reach_the_core_as_bytes_and_a_judged_chunk_goes_out_as_a_command() {
    let mut b = Bench::new(RouterConfig::default());
    b.robot_state();
    let f = b.frame(0, 0, Source::Base, &rows([0.1, 0.0, 0.0], false, ROWS));
    let m = monitor(&f, Mon::Good);
    let mut live = Live::new(b.router, FEEDS.to_vec(), Out::default());
    // A header of the wrong size on any feed is counted and reaches nothing.
    for (k, feed) in FEEDS.iter().enumerate() {
        Handler::frame(&mut live, k, feed.signal(), &[7u8; 3], &[]);
    }
    assert_eq!(live.turned().header_size, FEEDS.len() as u64);
    assert!(live.outputs().commands.is_empty() && live.outputs().decisions.is_empty());
    // Garbage of the right size is the core's to refuse: counted, never approved.
    let garbage = vec![0xffu8; core::mem::size_of::<ActionHeader>()];
    Handler::frame(&mut live, 0, Signal::Action, &garbage, &f.payload);
    assert!(live.router().counters().rejected > 0);
    assert!(live.outputs().commands.is_empty());

    Handler::frame(&mut live, 0, Signal::Action, &bytes(&f.header), &f.payload);
    Handler::frame(&mut live, 1, Signal::Monitor, &bytes(&m), &[]);
    let o = live.outputs();
    assert_eq!(o.commands.len(), 1, "{:?}", o.decisions);
    let c = o.commands[0];
    assert_eq!((c.chunk_digest, c.flags), (f.digest(), 0));
    assert_eq!(o.decisions.len(), 1);
    let d = o.decisions[0];
    assert_eq!(d.decision, u32::from(Decision::Approve));
    assert_eq!((d.latched, d.alert), (0, 0));
    assert!(
        d.expected_cost >= 1.0 && d.always_on_cost > d.expected_cost,
        "{d:?}"
    );
    Handler::interval(&mut live, 0, 1, 0);
    let l = live.latency().summary();
    for stage in ["decision", "step", "capture_to_command"] {
        assert_eq!(l[stage]["count"], 1, "{stage}: {l}");
    }
}

#[test]
fn a_gone_monitor_publisher_is_the_sidecars_death_and_a_gone_vla_is_said() {
    let mut b = Bench::new(RouterConfig::default());
    b.robot_state();
    let f = b.frame(0, 0, Source::Base, &rows([0.1, 0.0, 0.0], false, ROWS));
    let mut live = Live::new(b.router, FEEDS.to_vec(), Out::default());
    Handler::publisher_gone(&mut live, 0, false);
    assert_eq!(live.turned().vla_gone, 1);
    assert!(
        live.outputs()
            .events
            .iter()
            .any(|e| e["event"] == "vla_gone"),
        "{:?}",
        live.outputs().events
    );
    assert!(
        !live.router().sidecar_dead(),
        "a gone VLA is no dead sidecar"
    );
    Handler::publisher_gone(&mut live, 1, false);
    assert!(live.router().sidecar_dead());
    assert_eq!(live.router().latched(), Some(LatchCause::SidecarDead));
    assert_eq!(live.outputs().alerts.len(), 1);
    // The alert rides in the next decision: the next step, refused at once.
    Handler::frame(&mut live, 0, Signal::Action, &bytes(&f.header), &f.payload);
    let d = *live.outputs().decisions.last().expect("a decision");
    assert_eq!(d.decision, u32::from(Decision::Refuse));
    assert_eq!(d.latched, u32::from(LatchCode::SidecarDead));
    assert_eq!(d.alert, u32::from(AlertCode::LatchedStop));
}
