//! `vigil replay` against a live closed-loop run: the sidecar, router, stronger model and
//! simulated VLA as processes, recorded with `--tensors all`, then replayed through the
//! monitors. Every live result the log holds comes back bit for bit — re-run attempts too,
//! whose SAFE history depends on the router's decisions — twice the same way; other
//! thresholds change the verdicts and `--require-equal` says so; logs that cannot be replayed
//! are usage errors that say why.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use ipc_schemas::*;
use serde_json::Value;
use vigil::logfile::reader::LogReader;

use crate::closed_loop::{router, sidecar, sim, stop, strong, LONG, MODELS};
use crate::common::Env;

/// A closed-loop run of `episodes` recorded with `--tensors all`; the log's path.
fn record_loop(env: &Env, episodes: &str, seed: &str) -> PathBuf {
    std::fs::create_dir_all(&env.root).expect("root");
    let log = PathBuf::from(format!("{}/loop.mcap", env.root));
    let log_s = log.to_string_lossy().into_owned();
    let mut record = env.spawn(&["record", "--json", "--tensors", "all", "--out", &log_s]);
    record.wait_event("recording");
    let mut side = sidecar(env);
    let mut rout = router(env, &[]);
    let mut strong = strong(env, seed);
    let mut vla = sim(
        env,
        episodes,
        seed,
        &["vigil-record", "vigil-sidecar", "vigil-router"],
    );
    vla.wait_event_within("summary", LONG);
    assert!(vla.wait().success(), "{}", vla.stderr_text());
    stop(&mut strong);
    stop(&mut rout);
    stop(&mut side);
    let rec = stop(&mut record);
    assert_eq!(rec["record"]["rejected"], 0, "{rec}");
    log
}

fn replay(env: &Env, args: &[&str]) -> (Output, Value) {
    let out = env
        .vigil(&[&["replay", "--json"], args].concat())
        .output()
        .expect("vigil replay");
    let summary = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .find(|v| v["event"] == "summary")
        .unwrap_or(Value::Null);
    (out, summary)
}

/// The `monitor` results a log holds, by attempt.
fn live_results(log: &Path) -> BTreeMap<(u64, u64, u32), Vec<MonitorHeader>> {
    let mut v = crate::live::Results::default();
    LogReader::open(log)
        .expect("open")
        .read(&mut v)
        .expect("read");
    v.0
}

fn count(s: &Value, k: &str) -> u64 {
    s["comparisons"][k].as_u64().unwrap_or(0)
}

#[test]
fn a_recorded_closed_loop_replays_bit_for_bit_and_other_thresholds_do_not() {
    let env = Env::new("replay");
    let log = record_loop(&env, "6", "4242");
    let live = live_results(&log);
    assert!(live.len() > 50, "{} live results", live.len());
    let reruns = live.keys().filter(|k| k.2 > 0).count();

    // The SAFE history the live sidecar kept, recomputed from the frames and the real router's
    // decisions without the sidecar's code; a history that ignores the decisions disagrees.
    let models = Path::new(MODELS);
    let (compared, elsewhere) = crate::safe_oracle::check(&log, models);
    assert!(compared > 50, "{compared} SAFE scores recomputed");
    assert!(reruns > 0, "no re-runs: the run does not test the history");
    let every = crate::safe_oracle::Rule::Every;
    let (wrong, _) = crate::safe_oracle::check_with(&log, models, every);
    assert!(
        wrong > 0,
        "stepping the head on every attempt would give the same scores"
    );

    let csv = format!("{}/replay.csv", env.root);
    let out = format!("{}/replay.mcap", env.root);
    let log_s = log.to_string_lossy().into_owned();
    let (o, s) = replay(
        &env,
        &[
            &log_s,
            "--models",
            MODELS,
            "--require-equal",
            "--csv",
            &csv,
            "--out",
            &out,
        ],
    );
    assert!(
        o.status.success(),
        "{s}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // Every live result is replayed, each equal to it, unless one side judged it at a
    // deadline (without some input, or scoring SAFE without the decision it waited for: a
    // timing the log cannot hold), or it differs later in that episode only in the SAFE score
    // and lift window carried from there.
    let (equal, timing) = (count(&s, "equal"), count(&s, "timing"));
    let after = count(&s, "after_timing");
    assert_eq!(count(&s, "differ"), 0, "{s}");
    assert_eq!(count(&s, "live_only"), 0, "{s}");
    assert_eq!(count(&s, "replay_only"), 0, "{s}");
    assert_eq!(equal + timing + after, live.len() as u64, "{s}");
    assert!(equal > 0, "{s}");
    assert_eq!(s["unusable_frames"], 0, "{s}");
    let run = &s["runs"][0]["counters"];
    assert_eq!(run["duplicates"], 0, "{s}");
    assert!(run["fed"].as_u64() > Some(0), "{s}");
    eprintln!(
        "{reruns} re-run attempts in the log ({elsewhere} steps advanced on one); {equal} equal, {timing} timing, {after} after timing"
    );

    // The CSV: a header and one row per attempt, with the episode's outcome.
    let text = std::fs::read_to_string(&csv).expect("csv");
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
    assert_eq!(
        rows.len() as u64,
        equal + timing + after,
        "one row per attempt"
    );
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (cmp, outcome, safe) = (col("comparison"), col("outcome"), col("safe_score"));
    for r in &rows {
        assert_eq!(r.len(), header.len(), "{r:?}");
        assert!(
            ["equal", "timing", "after_timing"].contains(&r[cmp]),
            "{r:?}"
        );
        if r[cmp] == "timing" {
            // Only a result judged without its inputs or before the decision it needed.
            let bits = r[col("reasons")].parse::<u32>().unwrap_or(0)
                | r[col("live_reasons")].parse::<u32>().unwrap_or(0);
            let timing =
                Reason::DEADLINE_MISSED | Reason::MISSING_INPUT | Reason::FEATURES_FALLBACK;
            assert_ne!(bits & timing, 0, "{r:?}");
        }
        assert!(!r[outcome].is_empty(), "every episode ended: {r:?}");
        assert!(r[safe].parse::<f32>().is_ok(), "{r:?}");
    }

    // The replay's log holds the replayed results.
    let replayed = live_results(Path::new(&out));
    assert_eq!(replayed.len() as u64, equal + timing + after);

    // The same log again: the same rows, byte for byte.
    let csv2 = format!("{}/again.csv", env.root);
    let (o, _) = replay(&env, &[&log_s, "--models", MODELS, "--csv", &csv2]);
    assert!(o.status.success());
    assert_eq!(std::fs::read_to_string(&csv2).expect("csv"), text);

    // Other thresholds: a tighter SAFE alarm changes verdicts, and --require-equal fails.
    let th = std::fs::read_to_string(format!("{MODELS}/thresholds.toml")).expect("thresholds");
    let tight = th
        .lines()
        .map(|l| {
            if l.starts_with("safe_alarm") {
                "safe_alarm = 0.0001".to_string()
            } else if l.starts_with("version") {
                "version = 99".to_string()
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let th_path = format!("{}/tight.toml", env.root);
    std::fs::write(&th_path, tight).expect("write");
    let (o, s) = replay(
        &env,
        &[
            &log_s,
            "--models",
            MODELS,
            "--thresholds",
            &th_path,
            "--require-equal",
        ],
    );
    assert_eq!(o.status.code(), Some(1), "{s}");
    assert!(count(&s, "differ") > 0, "{s}");
    assert!(
        s["runs"][0]["counters"]["other_thresholds"].as_u64() > Some(0),
        "{s}"
    );
}

#[test]
fn logs_that_cannot_be_replayed_are_usage_errors_that_say_why() {
    let env = Env::new("replaybad");
    std::fs::create_dir_all(&env.root).expect("root");
    let empty = format!("{}/empty.mcap", env.root);
    std::fs::write(&empty, b"").expect("write");
    let (none, all) = (
        offline(&env, "none", &["--episodes", "1"]),
        offline(&env, "all", &["--episodes", "1"]),
    );
    for (args, says) in [
        (vec![empty.as_str(), "--models", MODELS], "not an MCAP"),
        (vec![none.as_str(), "--models", MODELS], "--tensors all"),
        (vec!["/nonexistent.mcap", "--models", MODELS], "nonexistent"),
        (
            vec![all.as_str(), "--models", "/nonexistent"],
            "nonexistent",
        ),
        (
            vec![all.as_str(), "--models", MODELS, "--reorder-ms=x"],
            "reorder",
        ),
    ] {
        let (o, _) = replay(&env, &args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}

/// A `vigil sim --offline` log of the tiny profile (seed 3) with `--tensors tensors` and
/// `args`; its path.
fn offline(env: &Env, tensors: &str, args: &[&str]) -> String {
    let out = format!("{}/{tensors}{}.mcap", env.root, args.concat());
    let sim = ["sim", "--offline", "--profile", "tiny", "--seed", "3"];
    let o = env
        .vigil(&[&sim[..], args, &["--tensors", tensors, "--out", &out]].concat())
        .output()
        .expect("sim");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// A copy of the shipped tiny models without the attention monitor: what a pooled log can
/// replay.
fn heads_only(env: &Env) -> String {
    let dir = format!("{}/heads-only", env.root);
    std::fs::create_dir_all(&dir).expect("dir");
    for e in std::fs::read_dir(MODELS).expect("models") {
        let p = e.expect("entry").path();
        if p.file_name().is_some_and(|n| n != "attention.toml") && p.is_file() {
            let to = Path::new(&dir).join(p.file_name().expect("name"));
            std::fs::copy(&p, to).expect("copy");
        }
    }
    dir
}

/// A log of pooled rows (`--tensors pooled`: kilobytes a step instead of the full hidden
/// states) replays the probe and SAFE exactly as the log of every tensor does, result for
/// result and bit for bit — for a VLA that pools on its side (one row) and for one that sends
/// every token (the recorder's mean over every token is the sidecar's own pooling; the
/// roles recombined would differ in the last bits). With the attention monitor configured, a
/// pooled log is refused, saying why.
#[test]
fn a_pooled_log_replays_the_probe_and_safe_as_the_full_log_does() {
    let env = Env::new("replaypooled");
    std::fs::create_dir_all(&env.root).expect("root");
    let models = heads_only(&env);
    for hidden in ["full", "pooled"] {
        let mut replayed = Vec::new();
        for tensors in ["all", "pooled"] {
            let log = offline(&env, tensors, &["--episodes", "4", "--hidden", hidden]);
            let out = format!("{}/{hidden}-{tensors}-replay.mcap", env.root);
            let (o, s) = replay(&env, &[&log, "--models", &models, "--out", &out]);
            assert!(
                o.status.success(),
                "{s}\n{}",
                String::from_utf8_lossy(&o.stderr)
            );
            assert_eq!(s["unusable_frames"], 0, "{hidden} {tensors}: {s}");
            replayed.push(live_results(Path::new(&out)));
            if tensors == "pooled" {
                let (o, _) = replay(&env, &[&log, "--models", MODELS]);
                let err = String::from_utf8_lossy(&o.stderr);
                assert_eq!(o.status.code(), Some(2), "{err}");
                assert!(err.contains("without attention.toml"), "{err}");
            }
        }
        let (all, pooled) = (&replayed[0], &replayed[1]);
        assert!(all.len() > 50, "{hidden}: {} results", all.len());
        let scored = all
            .values()
            .flatten()
            .filter(|m| m.safe_score.is_finite() && m.d_t.is_finite())
            .count();
        assert!(
            scored > 50,
            "{hidden}: {scored} results with a probe distance and a SAFE score"
        );
        // Bytes, not floats: the attention fields are NaN without the attention monitor.
        let bits = |r: &BTreeMap<(u64, u64, u32), Vec<MonitorHeader>>| -> Vec<Vec<u8>> {
            r.values()
                .flatten()
                .map(|m| bytemuck::bytes_of(&vigil::offline::replay::masked(m)).to_vec())
                .collect()
        };
        assert_eq!(
            (all.keys().collect::<Vec<_>>(), bits(all)),
            (pooled.keys().collect::<Vec<_>>(), bits(pooled)),
            "{hidden}: the pooled log's results differ from the full log's"
        );
    }
}
