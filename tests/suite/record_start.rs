//! The start of a run reaches the log: `vigil sim --wait-for vigil-record` holds its first frame
//! until the recorder has subscribed to every service it publishes, and `vigil record --expect`
//! subscribes to services before any publisher exists. Either way every step of every episode
//! is in the file, on every VLA channel, and the recorder counts no missing step.

use crate::common;
use crate::logs;

use std::collections::BTreeSet;

use common::Env;
use logs::{out_dir, start_record, steps_of, stop_record, Steps};
use serde_json::Value;
use vigil::logfile::reader::LogReader;

/// Runs `vigil sim --profile tiny` for three episodes with `sim_args`, recorded with
/// `record_args`; returns the sim's episode events, the recorder's summary and the log's steps.
fn record_run(env: &Env, record_args: &[&str], sim_args: &[&str]) -> (Vec<Value>, Value, Steps) {
    let out = out_dir(env).join("run.mcap");
    let mut rec = start_record(env, &out, record_args);
    let mut args = vec![
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "100",
        "--episodes",
        "3",
        "--seed",
        "11",
    ];
    args.extend_from_slice(sim_args);
    let mut sim = env.spawn(&args);
    sim.wait_event("summary");
    assert!(sim.wait().success(), "{}", sim.stderr_text());
    let episodes: Vec<Value> = sim
        .seen
        .iter()
        .filter(|v| v["event"] == "episode")
        .cloned()
        .collect();
    let summary = stop_record(&mut rec);
    let mut steps = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut steps)
        .expect("read");
    (episodes, summary, steps)
}

fn assert_every_step(episodes: &[Value], summary: &Value, steps: &Steps) {
    assert_eq!(episodes.len(), 3, "{episodes:?}");
    let topics = ["/base/hidden_pooled/", "/base/k_vis/", "/base/q_act/"];
    let mut vla: Vec<String> = steps
        .by_topic
        .keys()
        .filter(|t| topics.iter().any(|p| t.starts_with(p)))
        .cloned()
        .collect();
    vla.push("/base/action".into());
    assert!(vla.len() >= 4, "{:?}", steps.by_topic.keys());
    for e in episodes {
        let (episode, n) = (
            e["episode"].as_u64().expect("episode"),
            e["steps"].as_u64().expect("steps"),
        );
        for topic in &vla {
            let got: BTreeSet<u64> = steps_of(steps, topic, episode)
                .into_iter()
                .map(|(s, _)| s)
                .collect();
            let want: BTreeSet<u64> = (0..n).collect();
            assert_eq!(got, want, "{topic}, episode {episode}");
        }
    }
    let r = &summary["record"];
    assert_eq!(r["steps_missed"], 0, "{summary}");
    assert_eq!(r["steps_missed_start"], 0, "{summary}");
    assert_eq!(r["dropped_queue"], 0, "{summary}");
}

#[test]
fn a_sim_that_waits_for_the_recorder_loses_no_step() {
    let env = Env::new("record_start_wait");
    let (episodes, summary, steps) = record_run(
        &env,
        &["--tensors", "pooled"],
        &["--wait-for", "vigil-record"],
    );
    assert_every_step(&episodes, &summary, &steps);
}

#[test]
fn a_recorder_that_expects_the_services_loses_no_step() {
    let env = Env::new("record_start_expect");
    // What a user knows of their VLA: its layers (here the tiny profile's).
    let p = vigil::sim::profile::Profile::by_name("tiny").expect("profile");
    let mut specs: Vec<String> = ["base/action", "base/truth", "base/context"]
        .into_iter()
        .chain(["shared/episode", "shared/robot_state"])
        .map(String::from)
        .collect();
    specs.extend(p.hidden_layers.iter().map(|l| format!("base/hidden/{l}")));
    for l in &p.attention_layers {
        specs.push(format!("base/k_vis/{l}"));
        specs.push(format!("base/q_act/{l}"));
    }
    let mut args = vec!["--tensors", "pooled"];
    for s in &specs {
        args.extend(["--expect", s.as_str()]);
    }
    let (episodes, summary, steps) = record_run(&env, &args, &[]);
    assert_every_step(&episodes, &summary, &steps);
}

#[test]
fn a_late_recorder_counts_the_steps_it_missed_at_the_start() {
    let env = Env::new("record_start_late");
    let out = out_dir(&env).join("late.mcap");
    let mut sim = env.spawn(&[
        "sim",
        "--profile",
        "tiny",
        "--hz",
        "100",
        "--episodes",
        "0",
        "--seed",
        "3",
    ]);
    // The recorder starts once the sim has finished an episode, so it joins mid-run and must
    // say how many steps of its first episode it never saw.
    sim.wait_event("episode");
    let mut rec = start_record(&env, &out, &["--tensors", "none"]);
    rec.wait_event("subscribed");
    sim.wait_event("episode");
    sim.wait_event("episode");
    let summary = stop_record(&mut rec);
    sim.signal("TERM");
    assert!(sim.wait().success());
    let mut steps = Steps::default();
    LogReader::open(&out)
        .expect("open")
        .read(&mut steps)
        .expect("read");
    // From the log alone: for every VLA channel and episode, the steps before its first frame.
    let vla = [
        "/base/hidden/",
        "/base/k_vis/",
        "/base/q_act/",
        "/base/action",
    ];
    let mut expected = 0;
    for (topic, frames) in &steps.by_topic {
        if !vla.iter().any(|p| topic.starts_with(p)) {
            continue;
        }
        let mut first = std::collections::BTreeMap::new();
        for &(e, s, _) in frames {
            first.entry(e).or_insert(s);
        }
        expected += first.values().sum::<u64>();
    }
    let r = &summary["record"];
    assert_eq!(r["dropped_queue"], 0, "{summary}");
    assert_eq!(
        r["steps_missed_start"].as_u64(),
        Some(expected),
        "{summary}"
    );
    assert!(r["steps_missed"].as_u64().expect("counter") >= expected);
}
