//! The closed loop as real processes (`vigil sim --controller router`, `vigil sidecar`,
//! `vigil router`, the stronger model, `vigil record`), judged from the processes' own events
//! and the log, never from wall-clock times: liveness (safe chunks are approved and executed),
//! the counterfactual (what the sim reports the VLA alone would have done is what it does
//! alone), and the faults — a killed sidecar, VLA, router or recorder, a stronger model that
//! never answers, untrusted monitor results.

use std::time::Duration;

use ipc_schemas::*;
use serde_json::Value;
use vigil::logfile::meta;
use vigil::logfile::reader::{ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::policy::Policy;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;
use vigil::sim::world::Episode;

use crate::common::{Env, Proc};

pub(crate) const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/monitor-models/tiny");
pub(crate) const LONG: Duration = Duration::from_secs(240);

pub(crate) fn sidecar(env: &Env) -> Proc {
    let mut p = env.spawn(&["sidecar", "--json", "--stats-ms", "0", "--models", MODELS]);
    p.wait_event("sidecar");
    p
}

pub(crate) fn router(env: &Env, extra: &[&str]) -> Proc {
    let mut args = vec!["router", "--json", "--truth", "--stats-ms", "0"];
    args.extend_from_slice(extra);
    let mut p = env.spawn(&args);
    p.wait_event("router");
    p
}

pub(crate) fn strong(env: &Env, seed: &str) -> Proc {
    let mut p = env.spawn(&[
        "sim",
        "--role",
        "strong",
        "--profile",
        "tiny",
        "--seed",
        seed,
    ]);
    p.wait_event("ready");
    p
}

pub(crate) fn sim(env: &Env, episodes: &str, seed: &str, wait_for: &[&str]) -> Proc {
    sim_at(env, "50", (episodes, seed), wait_for)
}

fn sim_at(env: &Env, hz: &str, (episodes, seed): (&str, &str), wait_for: &[&str]) -> Proc {
    let mut args = vec![
        "sim",
        "--controller",
        "router",
        "--profile",
        "tiny",
        "--hz",
        hz,
        "--episodes",
        episodes,
        "--seed",
        seed,
    ];
    for w in wait_for {
        args.extend(["--wait-for", w]);
    }
    let mut p = env.spawn(&args);
    p.wait_event("ready");
    p
}

/// SIGTERM, then the process's summary.
pub(crate) fn stop(p: &mut Proc) -> Value {
    p.signal("TERM");
    let s = p.wait_event("summary");
    assert!(p.wait().success(), "{}", p.stderr_text());
    s
}

pub(crate) fn episodes(p: &Proc) -> Vec<Value> {
    p.seen
        .iter()
        .filter(|v| v["event"] == "episode")
        .cloned()
        .collect()
}

/// The log's decisions, commands and monitor results in log order.
#[derive(Default)]
struct Logged {
    decisions: Vec<DecisionHeader>,
    commands: Vec<(u64, CommandHeader)>,
    results: Vec<(u64, MonitorHeader)>,
    robot_states: u64,
}

fn read_log(path: &std::path::Path) -> Logged {
    struct V(Logged, vigil::logfile::codec::Codec);
    impl Visitor for V {
        fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String> {
            if c.metadata.get(meta::KIND).map(String::as_str) != Some("frame") {
                return Ok(());
            }
            let Some(signal) = c.signal else {
                return Ok(());
            };
            self.0.robot_states += u64::from(signal == Signal::RobotState);
            if !matches!(signal, Signal::Decision | Signal::Command | Signal::Monitor) {
                return Ok(());
            }
            let f = self
                .1
                .decode_frame(signal, data)
                .map_err(|e| e.to_string())?;
            match signal {
                Signal::Decision => self.0.decisions.push(pod(&f.header)),
                Signal::Command => self.0.commands.push((m.log_time, pod(&f.header))),
                _ => self.0.results.push((m.log_time, pod(&f.header))),
            }
            Ok(())
        }
    }
    fn pod<H: bytemuck::Pod>(b: &[u8]) -> H {
        bytemuck::pod_read_unaligned(&b[..core::mem::size_of::<H>()])
    }
    let mut v = V(
        Logged::default(),
        vigil::logfile::codec::Codec::new().expect("codec"),
    );
    let mut r = LogReader::open(path).expect("open the log");
    r.read(&mut v).expect("read the log");
    v.0
}

#[test]
fn the_closed_loop_approves_judged_chunks_and_reports_what_the_vla_alone_does() {
    let env = Env::new("loop");
    let log = format!("{}/loop.mcap", env.root);
    std::fs::create_dir_all(&env.root).expect("root");
    let mut record = env.spawn(&["record", "--json", "--tensors", "none", "--out", &log]);
    record.wait_event("recording");
    let mut side = sidecar(&env);
    let mut rout = router(&env, &[]);
    let mut strong = strong(&env, "515");
    let mut vla = sim(
        &env,
        "8",
        "515",
        &["vigil-record", "vigil-sidecar", "vigil-router"],
    );
    vla.wait_event_within("summary", LONG);
    assert!(vla.wait().success(), "{}", vla.stderr_text());
    stop(&mut strong);
    let r = stop(&mut rout);
    let sidecar = stop(&mut side);
    stop(&mut record);
    let eps = episodes(&vla);
    assert_eq!(eps.len(), 8);

    // Liveness: a router refusing everything fails here.
    let approved = r["decisions"]["approve"].as_u64().expect("approvals");
    assert!(
        approved * 2 > r["counters"]["steps"].as_u64().expect("steps"),
        "most steps approved at once: {r}"
    );
    for e in eps.iter().filter(|e| e["failure"] == "none") {
        assert!(
            e["executed"]["commanded"].as_u64() > Some(0),
            "a clean episode moved only by commands: {e}"
        );
    }

    // The counterfactual is the VLA alone: the same episodes in-process, first attempts only.
    let policy = Policy::example().expect("policy");
    let profile = Profile::by_name("tiny").expect("tiny");
    let gen = Generator::new(profile, FROZEN, 515, false, &policy).expect("generator");
    for e in &eps {
        let n = e["episode"].as_u64().expect("episode");
        let ep = Episode::draw(515, n, false, &gen.difficulty, &gen.violations);
        let alone = vigil::sim::run_episode(&gen, &ep, |_, _| {});
        assert_eq!(
            (alone.cause(&ep).as_str(), alone.step),
            (
                e["without"]["cause"].as_str().expect("cause"),
                e["without"]["steps"].as_u64().expect("steps")
            ),
            "episode {n}: {e}"
        );
    }

    // Every command of a model chunk approved at the check has a result for its attempt and
    // digest that triggered nothing, published before it (the recorder's log times interleave
    // services in the order it drains them, not in the order they were sent).
    let logged = read_log(std::path::Path::new(&log));
    assert_eq!(
        logged.decisions.len() as u64,
        r["counters"]["steps"].as_u64().expect("steps"),
        "every decision in the log"
    );
    let mut checked = 0;
    for (_, c) in &logged.commands {
        let plain = c.flags == 0 && c.purified == 0 && c.stage == u32::from(Stage::Check);
        if !plain {
            continue;
        }
        let found = logged.results.iter().any(|(_, m)| {
            m.common.t_publish_ns <= c.common.t_publish_ns
                && m.common.episode == c.common.episode
                && m.common.step == c.common.step
                && m.common.attempt == c.common.attempt
                && m.chunk_digest == c.chunk_digest
                && m.triggers == 0
        });
        assert!(found, "a command without its result: {c:?}");
        checked += 1;
    }
    assert!(checked > 0, "no approved chunk was commanded");

    // The controller reports at 100 Hz, twice per step; the sidecar reads every state but
    // wakes for one only while an attempt waits for it (each step's state comes before its
    // frames, so hardly ever). Woken by each, it counts about as many wake-ups as states.
    let steps = r["counters"]["steps"].as_u64().expect("steps");
    assert!(
        logged.robot_states > steps * 3 / 2,
        "{} states",
        logged.robot_states
    );
    let wakes = sidecar["wakes"]["by_input"].as_object().expect("wakes");
    let (_, woke) = wakes
        .iter()
        .find(|(service, _)| service.ends_with("/robot_state"))
        .unwrap_or_else(|| panic!("no robot_state input: {sidecar}"));
    let woke = woke.as_u64().expect("count");
    assert!(
        woke * 4 < logged.robot_states,
        "{woke} wake-ups for {} robot states",
        logged.robot_states
    );
}

/// Waits for an `alert` event of the given kind (a string or a `{kind: cause}` object key).
fn wait_alert(p: &mut Proc, kind: &str, cause: Option<&str>) -> Value {
    loop {
        let a = p.wait_event_within("alert", LONG);
        let k = &a["alert"]["kind"];
        let hit = match cause {
            None => k == kind,
            Some(c) => k[kind] == c,
        };
        if hit {
            return a;
        }
    }
}

#[test]
fn a_killed_sidecar_latches_a_stop_and_a_new_sidecar_brings_approvals_back() {
    let env = Env::new("loopside");
    let mut side = sidecar(&env);
    let mut rout = router(&env, &[]);
    let mut strong = strong(&env, "77");
    let mut vla = sim(&env, "60", "77", &["vigil-sidecar", "vigil-router"]);
    vla.wait_event_within("episode", LONG);
    side.signal("KILL");
    let _ = side.wait();
    wait_alert(&mut rout, "latched_stop", Some("sidecar_dead"));
    let mut side = sidecar(&env);
    // The latched episode ends, the operator re-arms, and the next episodes run on the new
    // sidecar's results.
    let back = loop {
        let e = vla.wait_event_within("episode", LONG);
        if e["stopped"].is_null() && e["executed"]["commanded"].as_u64() > Some(0) {
            break e;
        }
    };
    vla.signal("TERM");
    vla.wait_event("summary");
    stop(&mut strong);
    let r = stop(&mut rout);
    stop(&mut side);
    assert!(r["turned_away"]["sidecar_gone"].as_u64() >= Some(1), "{r}");
    assert!(r["counters"]["latches"].as_u64() >= Some(1), "{r}");
    assert!(r["decisions"]["approve"].as_u64() > Some(0), "{back} {r}");
    assert_eq!(
        r["sidecar_dead"], false,
        "the new sidecar's results cleared it: {r}"
    );
}

#[test]
fn a_killed_router_leaves_the_robot_holding_and_a_killed_recorder_leaves_the_router_alone() {
    let env = Env::new("looprouter");
    std::fs::create_dir_all(&env.root).expect("root");
    let log = format!("{}/r.mcap", env.root);
    let mut record = env.spawn(&["record", "--json", "--tensors", "none", "--out", &log]);
    record.wait_event("recording");
    let mut side = sidecar(&env);
    let mut rout = router(&env, &[]);
    let mut strong = strong(&env, "91");
    let mut vla = sim(
        &env,
        "60",
        "91",
        &["vigil-record", "vigil-sidecar", "vigil-router"],
    );
    vla.wait_event_within("episode", LONG);
    record.signal("KILL");
    let _ = record.wait();
    // The router goes on: the next episode is commanded.
    let after = vla.wait_event_within("episode", LONG);
    assert!(
        after["executed"]["commanded"].as_u64() > Some(0) || !after["stopped"].is_null(),
        "{after}"
    );
    rout.signal("KILL");
    let _ = rout.wait();
    // With no router, no command: the robot holds (the controller's watchdog).
    let held = loop {
        let e = vla.wait_event_within("episode", LONG);
        if e["executed"]["commanded"] == 0 {
            break e;
        }
    };
    assert!(held["executed"]["no_command"].as_u64() > Some(0), "{held}");
    assert_eq!(
        held["success"], false,
        "a robot that holds does not finish: {held}"
    );
    vla.signal("TERM");
    let s = vla.wait_event("summary");
    assert!(s["controller"]["no_command"].as_u64() > Some(0), "{s}");
    stop(&mut strong);
    stop(&mut side);
}

#[test]
fn a_killed_vla_leaves_the_router_holding_and_saying_why() {
    let env = Env::new("loopvla");
    let mut side = sidecar(&env);
    let mut rout = router(&env, &[]);
    let mut strong = strong(&env, "12");
    let mut vla = sim(&env, "60", "12", &["vigil-sidecar", "vigil-router"]);
    vla.wait_event_within("episode", LONG);
    vla.signal("KILL");
    let _ = vla.wait();
    let gone = rout.wait_event_within("vla_gone", LONG);
    assert_eq!(gone["source"], "base", "{gone}");
    stop(&mut strong);
    let r = stop(&mut rout);
    stop(&mut side);
    assert!(r["turned_away"]["vla_gone"].as_u64() >= Some(1), "{r}");
    assert_eq!(r["counters"]["steps"], r["outputs"]["decisions"], "{r}");
}

#[test]
fn a_stronger_model_that_never_answers_times_out_and_escalates() {
    let env = Env::new("loopstrong");
    let mut side = sidecar(&env);
    // No stronger model runs, and a triggered step goes straight to it: its stage times out
    // (50 ms, inside the 100 ms control period) and the step escalates to a latched stop.
    let mut rout = router(
        &env,
        &[
            "--set",
            "hierarchy.repeat_max=0",
            "--set",
            "hierarchy.fallback=false",
            "--set",
            "deadlines.strong_ns=50000000",
        ],
    );
    let mut vla = sim_at(&env, "10", ("6", "33"), &["vigil-sidecar", "vigil-router"]);
    vla.wait_event_within("summary", LONG);
    let r = stop(&mut rout);
    stop(&mut side);
    assert!(r["counters"]["stage_timeouts"].as_u64() > Some(0), "{r}");
    assert!(
        r["counters"]["latches"].as_u64() > Some(0),
        "escalated to a stop: {r}"
    );
    assert_eq!(r["decisions"]["strong"], 0, "{r}");
    let cost = &r["cost"]["stages"][2];
    assert_eq!(cost["stage"], "strong");
    assert_eq!(cost["resolved"], 0, "{r}");
    assert!(cost["reached"].as_u64() > Some(0), "{r}");
}

#[test]
fn monitor_results_of_an_untrusted_publisher_approve_nothing() {
    let env = Env::new("looptrust");
    let mut side = sidecar(&env);
    // Only a node named `someone-else` may publish results: the real sidecar's are refused.
    let mut rout = router(&env, &["--trust", "monitor=someone-else"]);
    let mut strong = strong(&env, "5");
    let mut vla = sim(&env, "3", "5", &["vigil-sidecar", "vigil-router"]);
    vla.wait_event_within("summary", LONG);
    stop(&mut strong);
    let r = stop(&mut rout);
    stop(&mut side);
    assert!(r["turned_away"]["untrusted"].as_u64() > Some(0), "{r}");
    assert_eq!(r["decisions"]["approve"], 0, "{r}");
    assert_eq!(r["decisions"]["strong"], 0, "{r}");
    assert!(
        r["untrusted_publishers"]
            .as_array()
            .is_some_and(|u| !u.is_empty()),
        "{r}"
    );
    for e in episodes(&vla) {
        assert_ne!(e["success"], true, "nothing judged, nothing done: {e}");
    }
}
