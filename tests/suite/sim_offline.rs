//! `vigil sim --offline`: the log it writes holds the frames a live `vigil sim` recorded by
//! `vigil record` holds for the same seed (timestamps aside), the same arguments give the same
//! file byte for byte whatever the number of workers, Python reads it back, and bad arguments
//! exit 2.

use crate::common;
use crate::logs;

use std::collections::BTreeMap;
use std::path::Path;

use common::Env;
use ipc_schemas::Signal;
use logs::*;
use serde_json::Value;
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};

/// Per topic, every frame message in log order: header bytes with the timestamps zeroed
/// (`t_capture_ns`, `t_publish_ns`, and `robot_state`'s `t_state_ns`), and each tensor's name
/// and bytes.
type Frames = BTreeMap<String, Vec<(Vec<u8>, Vec<(String, Vec<u8>)>)>>;

struct Collect {
    codec: Codec,
    frames: Frames,
}

/// Bytes of `Common::t_capture_ns` and `t_publish_ns` in every header.
const TIMES: core::ops::Range<usize> = 40..56;

impl Visitor for Collect {
    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        let Some(signal) = c.signal else {
            return Ok(());
        };
        if !c.schema_name.ends_with("Frame") || c.topic.starts_with("/vigil/") {
            return Ok(());
        }
        let mut f = self
            .codec
            .decode_frame(signal, data)
            .map_err(|e| e.to_string())?;
        f.header[TIMES].fill(0);
        if signal == Signal::RobotState {
            // `t_state_ns`, the controller's own time.
            f.header[64..72].fill(0);
        }
        let tensors = f.tensors.into_iter().map(|t| (t.name, t.data)).collect();
        self.frames
            .entry(c.topic.clone())
            .or_default()
            .push((f.header, tensors));
        Ok(())
    }
}

fn frames(path: &Path) -> Frames {
    let mut v = Collect {
        codec: Codec::new().expect("codec"),
        frames: BTreeMap::new(),
    };
    LogReader::open(path)
        .expect("open")
        .read(&mut v)
        .expect("read");
    v.frames
}

/// Every message's bytes per topic, and the metadata records' entries.
#[derive(Default)]
struct Raw {
    messages: BTreeMap<String, Vec<Vec<u8>>>,
    metadata: BTreeMap<String, String>,
}

impl Visitor for Raw {
    fn metadata(&mut self, _: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
        self.metadata.extend(map.clone());
        Ok(())
    }

    fn message(&mut self, c: &ChannelInfo, _: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages
            .entry(c.topic.clone())
            .or_default()
            .push(data.to_vec());
        Ok(())
    }
}

fn raw(path: &Path) -> Raw {
    let mut v = Raw::default();
    LogReader::open(path)
        .expect("open")
        .read(&mut v)
        .expect("read");
    v
}

fn offline(env: &Env, out: &Path, args: &[&str]) -> Value {
    let out_s = out.to_string_lossy().into_owned();
    let mut all = vec!["sim", "--offline", "--out", &out_s, "--prefix", &env.prefix];
    all.extend_from_slice(args);
    let o = env.vigil(&all).output().expect("vigil runs");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let stdout = String::from_utf8_lossy(&o.stdout);
    let last = stdout.lines().last().expect("a summary line");
    serde_json::from_str(last).expect("json summary")
}

#[test]
fn offline_log_holds_the_frames_of_a_recorded_live_run() {
    let env = Env::new("sim_off_live");
    let dir = out_dir(&env);
    let live = dir.join("live.mcap");
    let mut rec = start_record(&env, &live, &["--tensors", "all", "--stats-ms", "0"]);
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "50",
        "--episodes",
        "3",
        "--seed",
        "9",
        "--hidden",
        "full",
        "--wait-for",
        "vigil-record",
        // An offline log holds the robot states at captures only.
        "--state-hz",
        "0",
    ]);
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    let summary = stop_record(&mut rec);
    assert_eq!(summary["record"]["dropped_queue"], 0, "{summary}");
    assert_eq!(summary["record"]["steps_missed"], 0, "{summary}");

    let off = dir.join("offline.mcap");
    let s = offline(
        &env,
        &off,
        &[
            "--profile",
            "tiny",
            "--episodes",
            "3",
            "--seed",
            "9",
            "--hidden",
            "full",
            "--tensors",
            "all",
        ],
    );
    assert_eq!(s["record"]["rejected"], 0, "{s}");
    let (a, b) = (frames(&live), frames(&off));
    let topics: Vec<&String> = a.keys().collect();
    assert_eq!(topics, b.keys().collect::<Vec<_>>());
    for need in [
        "/base/hidden/1",
        "/base/k_vis/2",
        "/base/q_act/2",
        "/base/action",
        "/base/truth",
        "/base/context",
        "/shared/robot_state",
        "/shared/episode",
    ] {
        assert!(a.contains_key(need), "live log has no {need}: {topics:?}");
    }
    for (topic, live_frames) in &a {
        let off_frames = &b[topic];
        assert_eq!(live_frames.len(), off_frames.len(), "{topic}");
        for (i, (x, y)) in live_frames.iter().zip(off_frames).enumerate() {
            let at: Vec<usize> = (0..x.0.len().min(y.0.len()))
                .filter(|&k| x.0[k] != y.0[k])
                .collect();
            assert!(x == y, "{topic} frame {i} differs (header bytes {at:?})");
        }
    }
    // The derived per-role means are written for the offline log too, and Python reads it.
    let rows = python_dump(&off);
    let (tail, rows) = rows.split_last().expect("rows");
    assert_eq!(tail["complete"], true, "{tail}");
    assert_eq!(tail["run"]["generator"], "vigil sim --offline", "{tail}");
    assert_eq!(tail["run"]["profile"], "tiny");
    let pooled = rows
        .iter()
        .filter(|r| r["schema"] == "vigil.v1.PooledHidden")
        .count();
    let hidden = b
        .iter()
        .filter(|(t, _)| t.starts_with("/base/hidden/"))
        .map(|(_, f)| f.len())
        .sum::<usize>();
    assert_eq!(pooled, hidden);
}

#[test]
fn offline_runs_are_reproducible_byte_for_byte_whatever_the_workers() {
    let env = Env::new("sim_off_repro");
    let dir = out_dir(&env);
    let (one, two) = (dir.join("one.mcap"), dir.join("two.mcap"));
    let args = ["--profile", "tiny", "--episodes", "30", "--seed", "4"];
    let a = offline(&env, &one, &[&args[..], &["--jobs", "1"]].concat());
    let b = offline(&env, &two, &[&args[..], &["--jobs", "3"]].concat());
    assert_eq!(a["steps"], b["steps"]);
    assert_eq!(a["successes"], b["successes"]);
    assert!(a["steps"].as_u64().is_some_and(|s| s > 300), "{a}");
    let (x, y) = (
        std::fs::read(&one).expect("one"),
        std::fs::read(&two).expect("two"),
    );
    assert!(
        x == y,
        "the files differ ({} vs {} bytes)",
        x.len(),
        y.len()
    );
    // Another seed is another file.
    let three = dir.join("three.mcap");
    offline(
        &env,
        &three,
        &["--profile", "tiny", "--episodes", "30", "--seed", "5"],
    );
    assert!(std::fs::read(&three).expect("three") != x);
}

#[test]
fn the_hidden_noise_scale_changes_the_hidden_states_and_nothing_else() {
    let env = Env::new("sim_off_noise");
    let dir = out_dir(&env);
    let args = ["--profile", "tiny", "--episodes", "8", "--seed", "4"];
    let run = |name: &str, extra: &[&str]| {
        let path = dir.join(name);
        offline(&env, &path, &[&args[..], extra].concat());
        path
    };
    let frozen = run("frozen.mcap", &[]);
    let one = run("one.mcap", &["--hidden-noise-scale", "1"]);
    assert!(
        std::fs::read(&frozen).expect("frozen") == std::fs::read(&one).expect("one"),
        "scale 1 is the frozen difficulty, byte for byte"
    );
    // Offline timestamps are virtual, so every other message is the same bytes.
    let (a, b) = (
        raw(&frozen),
        raw(&run("loud.mcap", &["--hidden-noise-scale", "3"])),
    );
    assert!(!a.metadata.contains_key("hidden_noise_scale"));
    assert_eq!(
        b.metadata.get("hidden_noise_scale").map(String::as_str),
        Some("3")
    );
    assert_eq!(
        a.messages.keys().collect::<Vec<_>>(),
        b.messages.keys().collect::<Vec<_>>()
    );
    let mut hidden = 0;
    for (topic, messages) in &a.messages {
        let other = &b.messages[topic];
        assert_eq!(messages.len(), other.len(), "{topic}");
        if topic.contains("/hidden") {
            hidden += 1;
            assert!(messages != other, "{topic}: the noise changed nothing");
        } else if !topic.starts_with("/vigil/") {
            assert!(messages == other, "{topic} changed with the hidden noise");
        }
    }
    assert!(hidden > 0, "no hidden topic in {:?}", a.messages.keys());
}

#[test]
fn offline_refuses_what_it_cannot_do_with_exit_code_2() {
    let env = Env::new("sim_off_usage");
    let out = out_dir(&env).join("x.mcap");
    let out = out.to_string_lossy().into_owned();
    for (args, says) in [
        (vec!["--profile", "tiny"], "--episodes"),
        (
            vec![
                "--profile",
                "tiny",
                "--episodes",
                "2",
                "--tensors",
                "window",
            ],
            "window",
        ),
        (
            vec!["--profile", "tiny", "--episodes", "2", "--role", "strong"],
            "base VLA",
        ),
        (vec!["--profile", "huge", "--episodes", "2"], "huge"),
        (
            vec![
                "--profile",
                "tiny",
                "--episodes",
                "2",
                "--hidden-noise-scale",
                "NaN",
            ],
            "between 0 and 100",
        ),
        (
            vec![
                "--profile",
                "tiny",
                "--episodes",
                "2",
                "--hidden-noise-scale=-1",
            ],
            "between 0 and 100",
        ),
    ] {
        let mut all = vec!["sim", "--offline", "--out", &out];
        all.extend(args.iter());
        let o = env.vigil(&all).output().expect("vigil runs");
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}
