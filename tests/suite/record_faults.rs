//! `vigil record` under faults: a SIGKILLed recorder's file is read up to its last flush by
//! vigil's reader and Python's non-seeking reader and recovered into a complete file; bad files
//! get clear errors and exit code 2; a full disk is counted and recording resumes.

use crate::common;
use crate::logs;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::Env;
use ipc_schemas::*;
use logs::*;
use serde_json::Value;
use vigil::examples::example;
use vigil::logfile::codec::Codec;
use vigil::logfile::reader::LogReader;

#[test]
fn sigkilled_recorder_keeps_everything_flushed_and_recovers() {
    let env = Env::new("rec_kill");
    let dir = out_dir(&env);
    let (out, fixed) = (dir.join("killed.mcap"), dir.join("fixed.mcap"));
    let out_s = out.to_string_lossy().into_owned();
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &[
            "--tensors",
            "pooled",
            "--flush-ms",
            "200",
            "--stats-ms",
            "20",
        ],
    );
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "50"]);
    sim.wait_event("ready");
    // Killed once it reports more than 50 messages flushed: all of them must survive.
    let flushed = counters.wait_until(Counter::FramesOut, 51)[Counter::FramesOut as usize];
    rec.signal("KILL");
    rec.wait();
    sim.signal("TERM");
    assert!(sim.wait().success(), "{}", sim.stderr_text());

    let mut reader = LogReader::open(&out).expect("a killed file opens");
    assert!(!reader.complete(), "a killed writer leaves no summary");
    let mut v = Steps::default();
    let report = reader.read(&mut v).expect("linear read");
    let last = v.stats.last().expect("at least one flushed stats record");
    // Stats are written just before each flush: everything up to them reached the file.
    assert!(
        v.messages > last.written,
        "{} messages read, {} written before the last flush",
        v.messages,
        last.written
    );
    // At the flush the counter reported, the stats record and at most one loss line followed
    // the count the record carries.
    assert!(last.written + 2 >= flushed, "{last:?}, {flushed} flushed");
    assert!(
        v.messages >= flushed,
        "{} messages read, {flushed} reported flushed before the kill",
        v.messages
    );

    let rows = python_dump(&out);
    let (tail, rows) = rows.split_last().expect("rows");
    assert_eq!(tail["complete"], false);
    assert_eq!(
        rows.len() as u64,
        v.messages,
        "the Python non-seeking reader gets what vigil's reader gets ({report:?})"
    );

    let st = env
        .vigil(&["log", "recover", &out_s, &fixed.to_string_lossy(), "--json"])
        .output()
        .expect("recover");
    assert!(
        st.status.success(),
        "{}",
        String::from_utf8_lossy(&st.stderr)
    );
    let check = Command::new(python())
        .args(["-c", "import sys; from mcap.reader import make_reader\nr = make_reader(open(sys.argv[1], 'rb'))\nassert r.get_summary() is not None\nprint(sum(1 for _ in r.iter_messages()))"])
        .arg(&fixed)
        .output()
        .expect("python");
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
    let n: u64 = String::from_utf8_lossy(&check.stdout)
        .trim()
        .parse()
        .expect("count");
    assert_eq!(n, v.messages, "make_reader reads the recovered file fully");
    let info = env
        .vigil(&["log", "info", &fixed.to_string_lossy(), "--json"])
        .output()
        .expect("info");
    let info: Value = serde_json::from_slice(&info.stdout).expect("json");
    assert_eq!(info["complete"], true);
    assert_eq!(info["messages"], v.messages);
}

#[test]
fn bad_files_get_clear_errors() {
    let env = Env::new("rec_bad");
    let dir = out_dir(&env);
    let garbage = dir.join("garbage.mcap");
    std::fs::write(&garbage, b"definitely not mcap").expect("write");
    let o = env
        .vigil(&["log", "info", &garbage.to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("not an MCAP file"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = env
        .vigil(&["log", "info", &dir.join("missing.mcap").to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    let o = env
        .vigil(&[
            "log",
            "recover",
            &garbage.to_string_lossy(),
            &dir.join("x.mcap").to_string_lossy(),
        ])
        .output()
        .expect("recover");
    assert_eq!(o.status.code(), Some(2));

    // A channel from another contract version: vigil and Python both refuse it by name.
    use vigil::logfile::writer::{LogWriter, WriterOptions};
    use vigil::logfile::{meta, ChannelKind, ChannelSpec};
    let foreign = dir.join("foreign.mcap");
    let opts = WriterOptions {
        out: foreign.clone(),
        compression: None,
        chunk_size: 1 << 16,
        rotate_bytes: None,
        rotate_ns: None,
        sync: false,
    };
    let mut w = LogWriter::create(opts, meta::RUN, BTreeMap::new(), vec![], 1).expect("create");
    let mut spec = ChannelSpec::new(
        "/base/episode".into(),
        ChannelKind::Frame(Signal::Episode),
        Some(Signal::Episode),
        "",
    );
    spec.metadata
        .insert(meta::SCHEMA_VERSION.into(), "7".into());
    let h = w.channel(spec, false);
    let f = example(Signal::Episode, Source::Base, 1);
    let mut buf = Vec::new();
    Codec::new()
        .expect("codec")
        .encode_frame(Signal::Episode, &f.header, &Default::default(), &mut buf)
        .expect("encoded");
    w.write(h, 1, 1, &buf).expect("write");
    w.finish().expect("finish");
    let o = env
        .vigil(&["log", "info", &foreign.to_string_lossy()])
        .output()
        .expect("info");
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("vigil.schema_version") && err.contains("\"7\""),
        "{err}"
    );
    let py = Command::new(python())
        .args(["-c", "import sys\nfrom vigil_tools.log import load, ContractMismatch\ntry:\n    load(sys.argv[1])\nexcept ContractMismatch as e:\n    print(e); sys.exit(3)\n"])
        .arg(&foreign)
        .output()
        .expect("python");
    assert_eq!(
        py.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&py.stderr)
    );
    assert!(String::from_utf8_lossy(&py.stdout).contains("schema version 7"));

    // Garbage arguments to record are usage errors.
    let o = env
        .vigil(&["record", "--queue", "0"])
        .output()
        .expect("record");
    assert_eq!(o.status.code(), Some(2));
    let o = env
        .vigil(&["record", "--policy", &garbage.to_string_lossy()])
        .output()
        .expect("record");
    assert_eq!(o.status.code(), Some(2));
}

/// Unmounts a test's tmpfs even when the test fails.
struct Mount(PathBuf);

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg(&self.0).status();
    }
}

fn free_bytes(dir: &Path) -> u64 {
    let out = Command::new("df")
        .args(["--output=avail", "-B1"])
        .arg(dir)
        .output()
        .expect("df");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .nth(1)
        .and_then(|l| l.trim().parse().ok())
        .unwrap_or(0)
}

#[test]
fn a_full_disk_is_counted_and_recording_resumes_in_a_new_file() {
    let env = Env::new("rec_full");
    let mnt = PathBuf::from(&env.root).join("small");
    std::fs::create_dir_all(&mnt).expect("dir");
    let mounted = Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=4m", "tmpfs"])
        .arg(&mnt)
        .output()
        .is_ok_and(|o| o.status.success());
    if !mounted {
        common::cannot_run(
            "a_full_disk_is_counted_and_recording_resumes_in_a_new_file",
            "mounting a small tmpfs needs root",
        );
        return;
    }
    let _guard = Mount(mnt.clone());
    let ballast = mnt.join("ballast");
    std::fs::write(&ballast, vec![0u8; 2 << 20]).expect("ballast");
    let out = mnt.join("run.mcap");
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &[
            "--tensors",
            "all",
            "--flush-ms",
            "100",
            "--chunk-kib",
            "256",
            "--stats-ms",
            "20",
        ],
    );
    let mut sim = env.spawn(&["sim", "--profile", "tiny", "--hz", "50"]);
    sim.wait_event("ready");
    // The disk fills up: the recorder reports a write error and keeps running.
    let at_error = counters.wait_until(Counter::WriteErrors, 1);
    assert!(
        free_bytes(&mnt) < 1 << 20,
        "the error came from a full disk"
    );
    assert!(
        rec.child.try_wait().expect("status").is_none(),
        "the recorder died on a full disk"
    );
    // Room again: it writes (and flushes) more messages, into a new file.
    std::fs::remove_file(&ballast).expect("free space");
    let flushed = at_error[Counter::FramesOut as usize];
    counters.wait_until(Counter::FramesOut, flushed + 20);
    sim.signal("TERM");
    assert!(sim.wait().success());
    let summary = stop_record(&mut rec);
    let r = &summary["record"];
    assert!(r["write_errors"].as_u64() >= Some(1), "{summary}");
    assert!(r["lost_to_errors"].as_u64() >= Some(1), "{summary}");
    let files: Vec<PathBuf> = serde_json::from_value(r["files"].clone()).expect("files");
    assert!(files.len() >= 2, "{summary}");
    let mut v = Steps::default();
    let mut last = LogReader::open(files.last().expect("file")).expect("open");
    assert!(
        last.complete(),
        "the file opened after the disk freed up is finished"
    );
    last.read(&mut v).expect("read");
    assert!(v.messages > 0);
    // The file the disk filled up is readable up to its last flush.
    let mut first = LogReader::open(&files[0]).expect("open");
    first.read(&mut Steps::default()).expect("readable prefix");
}

#[test]
fn the_queue_bound_in_bytes_drops_and_counts_what_does_not_fit() {
    let env = Env::new("rec_qmb");
    let out = out_dir(&env).join("small-queue.mcap");
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &["--tensors", "all", "--queue-mb", "1", "--stats-ms", "20"],
    );
    // openvla keys are 4 MB a frame: none fits a 1 MB queue; everything else does.
    let mut sim = env.spawn(&["sim", "--profile", "openvla", "--hz", "10"]);
    sim.wait_event("ready");
    counters.wait_until(Counter::Dropped, 4);
    sim.signal("TERM");
    assert!(sim.wait().success());
    let summary = stop_record(&mut rec);
    assert!(
        summary["record"]["dropped_queue"].as_u64() >= Some(4),
        "{summary}"
    );
    let mut v = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut v)
        .expect("read");
    assert!(
        v.by_topic.keys().all(|t| !t.starts_with("/base/k_vis")),
        "{:?}",
        v.by_topic.keys()
    );
    assert!(v.by_topic.contains_key("/base/action"));
    let warned = v.stats.last().expect("stats").dropped_queue;
    assert!(warned >= 4, "the drops are in the log's own counters");
}

#[test]
fn frames_waiting_when_sigterm_arrives_are_recorded() {
    let env = Env::new("rec_term");
    let out = out_dir(&env).join("term.mcap");
    let mut rec = start_record(
        &env,
        &out,
        &[
            "--tensors",
            "pooled",
            "--expect",
            "base/action",
            "--stats-ms",
            "0",
        ],
    );
    let node = vigil::ipc::create_node("rec-term", &ipc_env(&env))
        .expect("node")
        .node;
    let name = service_name(
        &env.prefix,
        "robot0",
        Some(Source::Base),
        Signal::Action,
        None,
    )
    .expect("name");
    let action = vigil::ipc::SignalPublisher::<ActionHeader>::open(&node, &name, 1 << 12)
        .expect("publisher");
    let f = example(Signal::Action, Source::Base, 1);
    // Stopped, the recorder cannot take the frames: they wait in its subscriber buffer (8 deep)
    // until the termination request is already pending when it runs again.
    rec.signal("STOP");
    for step in 0..8 {
        assert_eq!(
            send_step(&action, &f, 1, step),
            1,
            "the recorder is subscribed"
        );
    }
    rec.signal("TERM");
    rec.signal("CONT");
    let summary = rec.wait_event("summary");
    assert!(rec.wait().success(), "{}", rec.stderr_text());
    assert_eq!(summary["record"]["received"], 8, "{summary}");
    let mut v = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut v)
        .expect("read");
    let steps: Vec<u64> = steps_of(&v, "/base/action", 1)
        .into_iter()
        .map(|(s, _)| s)
        .collect();
    assert_eq!(steps, (0..8).collect::<Vec<_>>());
}

#[test]
fn rejections_are_all_kept_and_the_lines_say_when_they_thin_out() {
    let env = Env::new("rec_rejects");
    let out = out_dir(&env).join("rejects.mcap");
    let mut counters = RecorderCounters::open(&env);
    let mut rec = start_record(
        &env,
        &out,
        &["--expect", "base/hidden/8", "--stats-ms", "20"],
    );
    let mut send = env.spawn(&[
        "ipc",
        "send",
        "--signal",
        "hidden",
        "--corrupt",
        "zero-dim",
        "--count",
        "40",
        "--interval-ms",
        "5",
        "--hold",
    ]);
    counters.wait_until(Counter::Rejected, 40);
    send.signal("TERM");
    assert!(send.wait().success());
    stop_record_expecting_rejects(&mut rec, 40);
    let stderr = rec.stderr_text();
    let lines = stderr.matches("rejected a frame of").count();
    assert_eq!(lines, 21, "20 one by one, then the 32nd: {stderr}");
    assert!(
        stderr.contains("further rejections are reported only at counts 32, 64"),
        "{stderr}"
    );
    let mut v = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut v)
        .expect("read");
    assert_eq!(v.stats.last().map(|s| s.rejected), Some(40));
}
