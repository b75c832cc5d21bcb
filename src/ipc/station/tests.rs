use super::*;
use crate::ipc::{create_node, IpcEnv, SignalPublisher};
use ipc_schemas::{service_name, ActionHeader, EpisodeHeader, Source};

/// A node in its own iceoryx2 root and prefix (removed on drop), and its services' names.
struct Scratch {
    node: Node<ipc::Service>,
    root: std::path::PathBuf,
    tag: String,
}

impl Scratch {
    fn new(tag: &str) -> Scratch {
        let tag = format!("{tag}{}", std::process::id());
        let root = std::env::temp_dir().join(format!("vigil-station-{tag}"));
        let env = IpcEnv {
            config_file: None,
            prefix: Some(format!("st{tag}_")),
            root: Some(root.to_string_lossy().into_owned()),
        };
        let node = create_node("station-test", &env).expect("node").node;
        Scratch { node, root, tag }
    }

    fn name(&self, robot: &str, s: Signal) -> String {
        let source = (s == Signal::Action).then_some(Source::Base);
        service_name(&self.tag, robot, source, s, None).expect("name")
    }

    fn spec(&self, robot: &str, signal: Signal, order: Order) -> InputSpec {
        InputSpec {
            signal,
            service: self.name(robot, signal),
            order,
        }
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.root);
    }
}

/// Records what it is told, in order: frames as (input, episode), goings. With
/// `on_first`, the first frame makes it publish an episode frame and then a chunk on the
/// other stream input, as a publisher would while the loop is between inputs.
#[derive(Default)]
struct Told {
    seen: Vec<(&'static str, usize, u64)>,
    on_first: Option<(
        SignalPublisher<EpisodeHeader>,
        SignalPublisher<ActionHeader>,
    )>,
}

impl Handler for Told {
    fn frame(&mut self, k: usize, _: Signal, header: &[u8], _: &[u8]) {
        let c: ipc_schemas::Common =
            bytemuck::pod_read_unaligned(&header[..size_of::<ipc_schemas::Common>()]);
        self.seen.push(("frame", k, c.episode));
        if let (1, Some((episode, second))) = (self.seen.len(), &self.on_first) {
            let mut e = EpisodeHeader::default();
            e.common.episode = 2;
            episode.send(&e, &[]).expect("episode sent");
            let mut a = ActionHeader::default();
            a.common.episode = 3;
            second.send(&a, &[]).expect("chunk sent");
        }
    }
    fn refused(&mut self, _: usize) {}
    fn publisher_gone(&mut self, k: usize, _: bool) {
        self.seen.push(("gone", k, 0));
    }
    fn next_deadline_ns(&self) -> Option<u64> {
        None
    }
    fn after_round(&mut self) {}
    fn interval(&mut self, _: u64, _: u64, _: u64) {}
    fn finish(&mut self) {}
    fn event(&mut self, _: serde_json::Value) {}
}

#[test]
fn a_side_frame_published_before_a_stream_frame_is_handled_before_it() {
    side_before_stream(Order::Side, "side");
}

/// A quiet input does not wake the loop, but it is read as a side input.
#[test]
fn a_quiet_frame_published_before_a_stream_frame_is_handled_before_it() {
    side_before_stream(Order::Quiet, "quiet");
}

fn side_before_stream(order: Order, tag: &str) {
    let at = Scratch::new(tag);
    let specs = [
        at.spec("r0", Signal::Episode, order),
        at.spec("r0", Signal::Action, Order::Stream),
        at.spec("r1", Signal::Action, Order::Stream),
    ];
    let mut station =
        Station::open(&at.node, &specs, "station-order", ("test", Vec::new())).expect("station");
    let first = SignalPublisher::<ActionHeader>::open(&at.node, &at.name("r0", Signal::Action), 0)
        .expect("publisher");
    let mut h = Told {
        seen: Vec::new(),
        on_first: Some((
            SignalPublisher::open(&at.node, &at.name("r0", Signal::Episode), 0).expect("pub"),
            SignalPublisher::open(&at.node, &at.name("r1", Signal::Action), 0).expect("pub"),
        )),
    };
    let mut a = ActionHeader::default();
    a.common.episode = 1;
    first.send(&a, &[]).expect("sent");
    let Station { inputs, reader } = &mut station;
    reader.read_round(inputs, &mut h);
    // The chunk of input 1, then the episode frame published before the chunk of input 2.
    assert_eq!(h.seen, [("frame", 1, 1), ("frame", 0, 2), ("frame", 2, 3)]);
}

/// A publisher that went is told after the state that waited while the loop slept: the
/// router's hold on a dead sidecar starts from the robot state read in the same round
/// (told first, it was planned from the state before the sleep). A dropped publisher's
/// own samples go with it.
#[test]
fn a_publisher_that_went_is_told_after_the_rounds_frames() {
    let at = Scratch::new("gone");
    let specs = [
        at.spec("r0", Signal::Episode, Order::Quiet),
        at.spec("r0", Signal::Action, Order::Stream),
    ];
    let mut station =
        Station::open(&at.node, &specs, "station-gone", ("test", Vec::new())).expect("station");
    let side = SignalPublisher::<EpisodeHeader>::open(&at.node, &at.name("r0", Signal::Episode), 0)
        .expect("publisher");
    let chunks = SignalPublisher::<ActionHeader>::open(&at.node, &at.name("r0", Signal::Action), 0)
        .expect("publisher");
    let mut a = ActionHeader::default();
    a.common.episode = 1;
    chunks.send(&a, &[]).expect("sent");
    let mut e = EpisodeHeader::default();
    e.common.episode = 2;
    side.send(&e, &[]).expect("sent");
    drop(chunks);
    let mut h = Told::default();
    // Both are waiting before the loop starts, so its first round tells them; the margin
    // is for a loaded machine that deschedules the test before that round.
    station
        .run(&mut h, &for_a(Duration::from_secs(1)))
        .expect("run");
    assert_eq!(h.seen, [("frame", 0, 2), ("gone", 1, 0)]);
}

fn for_a(duration: Duration) -> LoopOptions {
    LoopOptions {
        spin: false,
        stats_every: None,
        duration: Some(duration),
    }
}

/// Publishes a frame on an awaited input after every round until it has sent `max`, and
/// says it awaits them when `awaiting`.
struct Sender {
    publisher: SignalPublisher<EpisodeHeader>,
    awaiting: bool,
    sent: u64,
    max: u64,
    got: Vec<u64>,
}

impl Handler for Sender {
    fn frame(&mut self, _: usize, _: Signal, header: &[u8], _: &[u8]) {
        let c: ipc_schemas::Common =
            bytemuck::pod_read_unaligned(&header[..size_of::<ipc_schemas::Common>()]);
        self.got.push(c.episode);
    }
    fn refused(&mut self, _: usize) {}
    fn next_deadline_ns(&self) -> Option<u64> {
        None
    }
    fn awaiting(&self) -> bool {
        self.awaiting
    }
    fn after_round(&mut self) {
        if self.sent < self.max {
            self.sent += 1;
            let mut e = EpisodeHeader::default();
            e.common.episode = self.sent;
            self.publisher.send(&e, &[]).expect("sent");
        }
    }
    fn interval(&mut self, _: u64, _: u64, _: u64) {}
    fn finish(&mut self) {}
    fn event(&mut self, _: serde_json::Value) {}
}

/// An awaited input (the sidecar's robot state) is read every round but wakes the loop only
/// while the handler awaits it: frames sent while nothing waits never woke it, a frame sent
/// while something waits does. Counted from the station's own wake-ups, not from timing.
#[test]
fn an_awaited_input_wakes_the_loop_only_while_it_is_awaited() {
    let at = Scratch::new("awaited");
    let specs = [
        at.spec("r0", Signal::Episode, Order::Awaited),
        at.spec("r0", Signal::Action, Order::Stream),
    ];
    let mut station =
        Station::open(&at.node, &specs, "station-awaited", ("test", Vec::new())).expect("station");
    let mut h = Sender {
        publisher: SignalPublisher::open(&at.node, &at.name("r0", Signal::Episode), 0)
            .expect("publisher"),
        awaiting: false,
        sent: 0,
        max: 3,
        got: Vec::new(),
    };
    // Each round ends at `ROUND` when nothing wakes it: three frames take four rounds (the
    // last may be read by the drain at the end); the margin is for a loaded machine.
    station
        .run(&mut h, &for_a(Duration::from_secs(1)))
        .expect("run");
    assert_eq!(
        h.got,
        [1, 2, 3],
        "every frame is read while nothing awaits it"
    );
    let wakes = |s: &Station| s.input_wakes().iter().map(|(_, n)| *n).collect::<Vec<_>>();
    assert_eq!(wakes(&station), [0, 0], "nothing woke the loop");
    assert_eq!(station.wakes(), 0);
    h.awaiting = true;
    h.max = 6;
    station
        .run(&mut h, &for_a(Duration::from_millis(400)))
        .expect("run");
    assert_eq!(
        h.got,
        [1, 2, 3, 4, 5, 6],
        "every frame is read while awaited"
    );
    let w = wakes(&station);
    assert!(
        w[0] >= 1 && w[1] == 0,
        "the awaited input woke the loop: {w:?}"
    );
    assert_eq!(
        station.wakes(),
        w[0],
        "each wake-up was the awaited input's"
    );
}
