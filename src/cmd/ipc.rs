//! `vigil ipc send|echo|nodes`: publish example frames, print received frames with their
//! validation verdict, list iceoryx2 nodes. Output is JSON lines: `{"event": "ready"}` once
//! the ports exist, one `{"event": "frame", ...}` per frame, and a closing
//! `{"event": "summary", ...}`.

use core::time::Duration;
use std::collections::BTreeMap;

use clap::{Args, Subcommand};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use ipc_schemas::validate::validate_raw;
use ipc_schemas::{Expect, Limits, Scope};
use serde_json::json;
use vigil::diag::Level;
use vigil::examples::{self, Corruption};
use vigil::ipc::tap::{self, AnySubscriber, FrameRecord};
use vigil::ipc::{create_node, shutdown, IpcEnv, Wakeups};

use super::outln;
use super::{emit, targets, LiveArgs};
use crate::Failure;

/// Most samples taken from one service per wake-up; the rest wait for the next one.
const DRAIN_MAX: usize = 16;

/// Longest wait of `ipc echo` between drains of the latched signals' subscribers.
const HISTORY_POLL: Duration = Duration::from_millis(100);

#[derive(Subcommand, Debug)]
pub enum IpcCommand {
    /// Publish example frames of the given signals (valid, or broken on purpose).
    Send(SendArgs),
    /// Subscribe to the given signals and print every frame with its validation verdict.
    Echo(EchoArgs),
    /// List the iceoryx2 nodes and whether each is alive or dead.
    Nodes(NodesArgs),
}

#[derive(Args, Debug)]
pub struct SignalArgs {
    /// A signal, `name` or `name:layer` (repeatable).
    #[arg(long = "signal")]
    pub signals: Vec<String>,
    /// Every signal of the contract.
    #[arg(long, conflicts_with = "signals")]
    pub all: bool,
    /// Layer of layered signals named without one.
    #[arg(long, default_value_t = examples::EXAMPLE_LAYER)]
    pub layer: u32,
}

#[derive(Args, Debug)]
pub struct SendArgs {
    #[command(flatten)]
    pub live: LiveArgs,
    #[command(flatten)]
    pub which: SignalArgs,
    /// Rounds of frames (one frame per signal per round).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=1_000_000_000))]
    pub count: u64,
    /// Pause between rounds (and between the batches of --corrupt), milliseconds.
    #[arg(long, default_value_t = 0, value_parser = super::millis())]
    pub interval_ms: u64,
    /// Seed of the example frames (round i uses seed + i).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Break frames this way (VLA signals only; repeatable: each round sends every signal once
    /// per corruption, in order).
    #[arg(long, value_parser = super::named::<Corruption>())]
    pub corrupt: Vec<Corruption>,
    /// With --corrupt: end each round with one valid frame per signal.
    #[arg(long)]
    pub then_valid: bool,
    /// Keep the publishers alive this long after the last send, milliseconds. A subscriber
    /// that had not yet connected when a publisher left never sees its samples (iceoryx2
    /// connects lazily), so short-lived senders linger.
    #[arg(long, default_value_t = 200, value_parser = super::millis())]
    pub linger_ms: u64,
    /// Pause before the first round, milliseconds (lets subscribers connect).
    #[arg(long, default_value_t = 0, value_parser = super::millis())]
    pub delay_ms: u64,
    /// Keep the publishers alive after sending, until SIGINT/SIGTERM.
    #[arg(long)]
    pub hold: bool,
    /// Static payload capacity of each publisher, bytes.
    #[arg(long, default_value_t = 1 << 16, value_parser = super::payload_bytes)]
    pub max_payload: usize,
}

#[derive(Args, Debug)]
pub struct EchoArgs {
    #[command(flatten)]
    pub live: LiveArgs,
    #[command(flatten)]
    pub which: SignalArgs,
    /// Exit after this many frames.
    #[arg(long)]
    pub count: Option<u64>,
    /// Exit after this many seconds without reaching --count (0: wait forever).
    #[arg(long, default_value_t = 0.0, value_parser = super::seconds)]
    pub timeout_s: f64,
    /// Expected model_id of VLA frames, hex; any when omitted.
    #[arg(long, value_parser = parse_hex_u64)]
    pub model_id: Option<u64>,
    /// Omit payload bytes from the output (print only their length).
    #[arg(long)]
    pub no_payload: bool,
}

#[derive(Args, Debug)]
pub struct NodesArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn parse_hex_u64(s: &str) -> Result<u64, String> {
    u64::from_str_radix(s.trim_start_matches("0x"), 16).map_err(|e| format!("bad hex {s:?}: {e}"))
}

pub fn run(command: IpcCommand) -> Result<(), Failure> {
    match command {
        IpcCommand::Send(a) => send(&a),
        IpcCommand::Echo(a) => echo(&a),
        IpcCommand::Nodes(a) => nodes(&a),
    }
}

fn node(name: &str) -> Result<Node<ipc::Service>, Failure> {
    Ok(create_node(name, &IpcEnv::from_env())?.node)
}

fn send(a: &SendArgs) -> Result<(), Failure> {
    let targets = targets(&a.which.signals, a.which.all, a.which.layer)?;
    if let Some(&c) = a.corrupt.first() {
        let vla_only = targets.iter().all(|t| {
            examples::corrupt(&examples::example(t.signal, a.live.source, 0), c).is_some()
        });
        if !vla_only {
            return Err(Failure::usage(anyhow::anyhow!(
                "--corrupt applies to hidden, k_vis, q_act and action only"
            )));
        }
    }
    let node = node("vigil-send")?;
    let mut publishers = Vec::with_capacity(targets.len());
    for t in &targets {
        let service = t.service(&a.live)?;
        publishers.push(tap::open_publisher(
            &node,
            t.signal,
            &service,
            a.max_payload,
        )?);
    }
    emit(&json!({"event": "ready", "publishers": publishers.len()}));
    if a.delay_ms > 0 && shutdown::sleep(Duration::from_millis(a.delay_ms)).is_err() {
        return Ok(());
    }
    let mut sent = 0u64;
    // Set when a termination request ended the rounds, so --hold does not wait for another.
    let mut stopped = false;
    'rounds: for round in 0..a.count {
        let mut variants: Vec<Option<Corruption>> = a.corrupt.iter().copied().map(Some).collect();
        if variants.is_empty() || a.then_valid {
            variants.push(None);
        }
        for (i, variant) in variants.iter().enumerate() {
            // Pace batches too: a subscriber buffers only a few samples per service.
            if i > 0
                && a.interval_ms > 0
                && shutdown::sleep(Duration::from_millis(a.interval_ms)).is_err()
            {
                stopped = true;
                break 'rounds;
            }
            for (t, p) in targets.iter().zip(&publishers) {
                let mut frame = examples::example(t.signal, a.live.source, a.seed + round);
                if let Some(c) = variant {
                    frame = examples::corrupt(&frame, *c).unwrap_or(frame);
                }
                let reached = p.send_raw(&frame.header, &frame.payload)?;
                sent += 1;
                let mut record = serde_json::to_value(FrameRecord::new(
                    t.signal,
                    p.service(),
                    &frame.header,
                    &frame.payload,
                ))?;
                record["event"] = json!("frame");
                record["subscribers"] = json!(reached);
                emit(&record);
            }
        }
        if round + 1 < a.count
            && a.interval_ms > 0
            && shutdown::sleep(Duration::from_millis(a.interval_ms)).is_err()
        {
            stopped = true;
            break 'rounds;
        }
    }
    if a.hold && !stopped {
        // iceoryx2 hands kept history (`context`, `episode`) to a late subscriber only when the
        // publisher updates its connections, which sending does; an idle publisher must do it.
        while shutdown::sleep(Duration::from_millis(50)).is_ok() {
            for p in &publishers {
                p.update_connections()?;
            }
        }
    } else if a.linger_ms > 0 {
        let _ = shutdown::sleep(Duration::from_millis(a.linger_ms));
    }
    emit(&json!({"event": "summary", "sent": sent}));
    Ok(())
}

fn echo(a: &EchoArgs) -> Result<(), Failure> {
    let targets = targets(&a.which.signals, a.which.all, a.which.layer)?;
    let node = node("vigil-echo")?;
    let mut subscribers = Vec::with_capacity(targets.len());
    for t in &targets {
        subscribers.push(tap::open_subscriber(
            &node,
            t.signal,
            &t.service(&a.live)?,
            "vigil-ipc-echo",
        )?);
    }
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create a WaitSet: {e:?}"))?;
    let mut guards = Vec::with_capacity(subscribers.len());
    for s in &subscribers {
        guards.push(
            waitset
                .attach_notification(s.listener())
                .map_err(|e| anyhow::anyhow!("cannot attach {}: {e:?}", s.service()))?,
        );
    }
    let _wake = shutdown::attach(&waitset)
        .map_err(|e| anyhow::anyhow!("cannot attach the shutdown pipe: {e:?}"))?;
    emit(&json!({"event": "ready", "subscribers": subscribers.len()}));

    let limits = Limits::default();
    let started = std::time::Instant::now();
    let timeout = (a.timeout_s > 0.0).then(|| Duration::from_secs_f64(a.timeout_s));
    let mut received = 0u64;
    let mut wakes = 0u64;
    let mut data_wakes = 0u64;
    let mut events = Wakeups::default();
    let mut failure: Option<Failure> = None;
    let done = |received: u64| a.count.is_some_and(|c| received >= c);
    let rejected = core::cell::RefCell::new(BTreeMap::<String, u64>::new());
    // Prints the pending frames of `s` with their verdict; `wake` is the data wake-up they came
    // in, `None` for a drain outside any notification (history samples).
    let take = |s: &dyn AnySubscriber, wake: Option<u64>, received: &mut u64| {
        let expect = Expect {
            source: (s.signal().scope() == Scope::PerSource).then_some(a.live.source),
            model_id: a.model_id,
        };
        s.drain(DRAIN_MAX, &mut |header, payload| {
            let verdict = validate_raw(s.signal(), header, payload, &limits, &expect);
            if let Err(e) = &verdict {
                *rejected
                    .borrow_mut()
                    .entry(e.kind().to_string())
                    .or_default() += 1;
                vigil::diag!(
                    Level::Warn,
                    "vigil-echo",
                    "rejected a frame on {}: {e}",
                    s.service()
                );
            }
            let shown: &[u8] = if a.no_payload { &[] } else { payload };
            let mut rec =
                FrameRecord::new(s.signal(), s.service(), header, shown).with_verdict(verdict);
            rec.payload_len = payload.len();
            rec.wake = wake;
            if let Ok(mut v) = serde_json::to_value(rec) {
                v["event"] = json!("frame");
                emit(&v);
            }
            *received += 1;
        })
        .map(drop)
    };

    while !done(received) {
        let remaining = match timeout {
            Some(t) => match t.checked_sub(started.elapsed()) {
                Some(r) => r,
                None => break,
            },
            None => Duration::MAX,
        };
        let mut woke = false;
        let received_before = received;
        // History samples (`context`, `episode`) arrive without a notification: every round
        // ends with a drain of the latched signals' subscribers, and lasts at most HISTORY_POLL.
        let result = waitset.wait_and_process_once_with_timeout(
            |id| {
                for (s, g) in subscribers.iter().zip(&guards) {
                    if !id.has_event_from(g) {
                        continue;
                    }
                    woke = true;
                    let w = s.drain_events();
                    if w.dead > 0 {
                        emit(&json!({"event": "publisher_dead", "service": s.service(), "count": w.dead}));
                    }
                    events.add(w);
                    let taken = s
                        .update_connections()
                        .and_then(|()| take(s.as_ref(), Some(data_wakes), &mut received));
                    if let Err(e) = taken {
                        failure = Some(Failure::from(e));
                        return CallbackProgression::Stop;
                    }
                }
                CallbackProgression::Continue
            },
            remaining.min(HISTORY_POLL),
        );
        if woke {
            wakes += 1;
        }
        if received > received_before {
            data_wakes += 1;
        }
        if let Some(f) = failure.take() {
            return Err(f);
        }
        if !done(received) {
            for s in subscribers
                .iter()
                .filter(|s| s.signal().qos().history_size > 0)
            {
                take(s.as_ref(), None, &mut received)?;
            }
        }
        match result {
            Ok(WaitSetRunResult::TerminationRequest) => break,
            Ok(_) if shutdown::requested() => break,
            Ok(_) => {}
            Err(e) => return Err(anyhow::anyhow!("WaitSet failed: {e:?}").into()),
        }
    }
    emit(&json!({
        "event": "summary",
        "received": received,
        "wakeups": wakes,
        "data_wakeups": data_wakes,
        "sent_events": events.sent,
        "dead_publishers": events.dead,
        "rejected": rejected.into_inner(),
    }));
    if a.count.is_some_and(|c| received < c) {
        return Err(
            anyhow::anyhow!("received {received} of {} frames", a.count.unwrap_or(0)).into(),
        );
    }
    Ok(())
}

fn nodes(a: &NodesArgs) -> Result<(), Failure> {
    let rows = vigil::ipc::discover::nodes(&IpcEnv::from_env().config()?)?;
    if a.json {
        emit(&serde_json::to_value(&rows)?);
    } else {
        for r in &rows {
            outln!("{:<13} {}", r.state, r.name.as_deref().unwrap_or("-"));
        }
    }
    Ok(())
}
