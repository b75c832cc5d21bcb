//! The live verdict is a function of the frames: `vigil sim` + `vigil sidecar` + `vigil record`
//! as processes, with all cores but one kept busy by other processes, give for every attempt the
//! result the in-process [`Monitor`] gives for the same frames on a manual clock — bit for bit,
//! every score, reason and trigger — and the log holds exactly one result per attempt, no
//! frame rejected, none dropped, no step missed. The soak runs the same for ≥ 20 000 steps
//! (≥ 10 000 unless `VIGIL_SLOW=1`).
//!
//! The frames are the simulator's for a seed (deterministic: the same episodes, chunks and
//! hidden states whatever the timing); only timestamps and compute times may differ, and are
//! masked.

use crate::common;
use crate::logs;
use crate::simkit;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::sync::Arc;

use common::Env;
use ipc_schemas::*;
use vigil::clock::ManualClock;
use vigil::heads::Backend;
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::offline::in_process::InProcessRun;
use vigil::sidecar::join::Closed;
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sidecar::monitor::{MapView, Monitor, ResultSink, Settings, Timing};

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");

type Key = (u64, u64, u32);

/// Processes that keep all cores but one busy until dropped: the load a VLA puts on a robot
/// computer.
struct Hog(Vec<Child>);

impl Hog {
    fn new() -> Hog {
        // One core short of all of them: with a busy loop on every core of a 2-core AVX2
        // machine the debug-build sidecar itself fell behind at 300 Hz (294 attempts evicted,
        // 360 missing input, 2026-12-21); the AVX-512 machines kept up with both.
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        Hog((0..cores.saturating_sub(1).max(1))
            .map(|_| {
                Command::new("sh")
                    .args(["-c", "while :; do :; done"])
                    .spawn()
                    .expect("a busy loop")
            })
            .collect())
    }
}

impl Drop for Hog {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// The `monitor` results a log holds, by attempt (every copy, to count duplicates).
#[derive(Default)]
pub(crate) struct Results(pub(crate) BTreeMap<Key, Vec<MonitorHeader>>);

impl Visitor for Results {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        if c.signal != Some(Signal::Monitor)
            || c.metadata.get("vigil.kind").map(String::as_str) != Some("frame")
        {
            return Ok(());
        }
        let f = Codec::new()
            .map_err(|e| e.to_string())?
            .decode_frame(Signal::Monitor, data)
            .map_err(|e| e.to_string())?;
        let m: MonitorHeader = bytemuck::pod_read_unaligned(&f.header);
        let c = m.common;
        self.0
            .entry((c.episode, c.step, c.attempt))
            .or_default()
            .push(m);
        Ok(())
    }
}

#[derive(Default)]
struct Collect(BTreeMap<Key, MonitorHeader>);

impl ResultSink for Collect {
    fn result(&mut self, r: &MonitorHeader, _: Option<MapView<'_>>, _: Closed, _: Timing) {
        let c = r.common;
        let old = self.0.insert((c.episode, c.step, c.attempt), *r);
        assert!(old.is_none(), "two in-process results for {c:?}");
    }
}

/// What may differ between two runs of the same frames: when they ran.
fn masked(m: &MonitorHeader) -> MonitorHeader {
    let mut m = *m;
    m.common.t_capture_ns = 0;
    m.common.t_publish_ns = 0;
    m.compute_ns = [0; 4];
    m
}

/// The in-process results for `episodes` of `seed` on `tiny` with the shipped heads.
fn in_process(seed: u64, episodes: u64) -> (BTreeMap<Key, MonitorHeader>, u64) {
    let dir = Path::new(MODELS);
    let models = Models::load(dir, &Backend::Tract, Source::Base, SafeHead::Lstm).expect("models");
    let th = ThresholdsFile::load(&dir.join("thresholds.toml"), &models).expect("thresholds");
    let gen = simkit::generator("tiny", vigil::sim::difficulty::FROZEN, seed);
    let mut run = InProcessRun::new(&gen, seed);
    let clock: Arc<ManualClock> = run.clock.clone();
    let mut monitor = Monitor::new(models, th.thresholds, Settings::default(), clock);
    let mut sink = Collect::default();
    let mut steps = 0;
    for e in 0..episodes {
        steps += run.episode(&mut monitor, e, &mut sink).steps;
    }
    (sink.0, steps)
}

/// Runs sim → sidecar → record live on a busy machine; (the log's results, the sim's steps,
/// the sidecar's and the recorder's summaries).
fn live(
    test: &str,
    (seed, episodes, hz): (u64, u64, u32),
) -> (Results, u64, serde_json::Value, serde_json::Value) {
    let env = Env::new(test);
    let out: PathBuf = logs::out_dir(&env).join("live.mcap");
    let _hog = Hog::new();
    // The recorder is a debug build starved by the busy loops: its default queue (256 frames,
    // ~0.1 s at this rate) overflowed on a 2-core AVX2 machine (1055 of 264 000 frames dropped,
    // 2026-12-21); 8192 frames (~3.5 s, small frames with `--tensors none`) absorbs the stalls,
    // and the test still asserts that nothing is dropped.
    let mut rec = logs::start_record(
        &env,
        &out,
        &["--tensors", "none", "--stats-ms", "0", "--queue", "8192"],
    );
    let mut side = env.spawn(&[
        "sidecar",
        "--models",
        MODELS,
        "--json",
        "--stats-ms",
        "0",
        // Deadlines are not what this test is about: a step is judged when its frames are in.
        "--deadline-ms",
        "2000",
    ]);
    side.wait_event("sidecar");
    let (seed_s, ep_s, hz_s) = (seed.to_string(), episodes.to_string(), hz.to_string());
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--seed",
        &seed_s,
        "--episodes",
        &ep_s,
        "--hz",
        &hz_s,
        "--wait-for",
        "vigil-record",
    ]);
    // The run's own length, twice over, guards against a hang.
    let guard = std::time::Duration::from_secs_f64(2.0 * 34.0 * episodes as f64 / f64::from(hz))
        .max(common::HANG_GUARD);
    let sim_summary = sim.wait_event_within("summary", guard);
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    side.signal("TERM");
    let side_summary = side.wait_event("summary");
    assert!(side.wait().success(), "{}", side.stderr_text());
    let rec_summary = logs::stop_record(&mut rec);
    let mut results = Results::default();
    LogReader::open(&out)
        .expect("log")
        .read(&mut results)
        .expect("read");
    let steps = sim_summary["steps"].as_u64().expect("steps");
    (results, steps, side_summary, rec_summary["record"].clone())
}

/// Runs the episodes live and in-process and compares; the steps run.
fn check(test: &str, seed: u64, episodes: u64, hz: u32) -> u64 {
    let (want, want_steps) = in_process(seed, episodes);
    let (got, steps, side, rec) = live(test, (seed, episodes, hz));
    assert_eq!(steps, want_steps, "the sim ran the simulated episodes");
    assert_eq!(want.len() as u64, steps, "one in-process result per step");
    // The recorder: nothing rejected (every frame vigil publishes passes the contract), nothing
    // dropped, no step missing.
    for field in [
        "rejected",
        "dropped_queue",
        "steps_missed",
        "receive_errors",
        "lost_to_errors",
    ] {
        assert_eq!(rec[field], 0, "recorder {field}: {rec}");
    }
    // The sidecar judged every attempt once, and each result reached the log once.
    assert_eq!(side["published"], steps, "{side}");
    assert_eq!(side["join"]["opened"], steps, "{side}");
    assert_eq!(got.0.len() as u64, steps, "one logged result per attempt");
    let dup: Vec<_> = got
        .0
        .iter()
        .filter(|(_, v)| v.len() != 1)
        .map(|(k, _)| k)
        .collect();
    assert!(dup.is_empty(), "attempts logged more than once: {dup:?}");
    let mut differ = Vec::new();
    for (k, w) in &want {
        let g = got.0.get(k).and_then(|v| v.first());
        match g {
            Some(g) if bytemuck::bytes_of(&masked(g)) == bytemuck::bytes_of(&masked(w)) => {}
            Some(g) => differ.push(format!("{k:?}: live {g:?}\n   in-process {w:?}")),
            None => differ.push(format!("{k:?}: no live result")),
        }
    }
    assert!(
        differ.is_empty(),
        "{} of {} live results differ from the in-process monitor's:\n{}",
        differ.len(),
        want.len(),
        differ[..differ.len().min(5)].join("\n")
    );
    steps
}

/// ≥ 20 000 steps at 300 Hz beside busy loops on all cores but one (under `VIGIL_SLOW=1`, which
/// CI runs; ≥ 10 000 in the everyday suite, where it was a third of `scripts/test.sh`'s warm
/// time): no hang (every process ends on SIGTERM), no rejected or dropped frame, one logged
/// result per attempt, each equal to the in-process monitor's. The suite may run other tests beside it, so the machine is at least
/// as busy as the test makes it. Not beside more busy loops (`scripts/loaded.sh` leaves it
/// out): with four on two cores the debug-build recorder, starved, falls behind a producer at
/// a fixed rate and misses steps (48 of 21 000 at 200 Hz), as any consumer would.
#[test]
fn soak_live_results_equal_the_in_process_monitor_on_a_busy_machine() {
    let (episodes, at_least) = if common::slow() {
        (640, 20_000)
    } else {
        (320, 10_000)
    };
    let steps = check("live_soak", 7302, episodes, 300);
    assert!(steps >= at_least, "the soak ran {steps} steps");
}
