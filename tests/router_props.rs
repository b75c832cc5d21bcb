//! Properties of the router core over arbitrary input sequences (proptest): chunks of any
//! speed, direction, rotation and grasp from poses near every region, attempts and sources out
//! of order, duplicates and stale frames, monitor results good, triggered, alarmed, NaN or for
//! another chunk, early or late, operator commands, new episodes with authorised or
//! unauthorised instructions, a dying sidecar and time jumping. After every input:
//! - no command approves a monitored chunk without a valid, good, in-time monitor result of the
//!   same identity and digest, nor a chunk of that digest fed in time;
//! - no approved command (from any stage or source) violates the policy, checked by an
//!   independent f64 re-implementation that samples each row's segment;
//! - every safe-stop command is a hold;
//! - nothing is commanded between a latched stop and the operator's re-arm;
//! - every step that began ends in exactly one decision.

mod router_support;

use std::collections::{HashMap, HashSet};

use ipc_schemas::*;
use proptest::prelude::*;
use router_support::*;
use vigil::router::{AlertKind, RouterConfig};

#[derive(Clone, Debug)]
struct Spec {
    /// m/s per axis in steps of 0.05.
    v: [i8; 3],
    /// rad/s about z in steps of 0.5.
    z_rate: i8,
    close_at: Option<u8>,
    rows: u8,
}

#[derive(Clone, Copy, Debug)]
enum MonKind {
    Good,
    Distance,
    Attention,
    Alarm,
    Nan,
    WrongDigest,
}

#[derive(Clone, Debug)]
enum Op {
    /// The next step's first chunk, and perhaps its monitor result.
    NextStep(Spec, Option<MonKind>),
    /// An answer to the latest `rerun` request: its chunk, and perhaps its monitor result.
    Answer {
        spec: Spec,
        kind: Option<MonKind>,
        corrupt: bool,
    },
    Chunk {
        attempt: u32,
        strong: bool,
        spec: Spec,
        corrupt: bool,
    },
    Stale(Spec),
    Monitor {
        attempt: u32,
        strong: bool,
        kind: MonKind,
    },
    Advance(u64),
    Operator(OperatorCommand),
    NewEpisode {
        authorised: bool,
    },
    SidecarDead,
}

fn spec() -> impl Strategy<Value = Spec> {
    (
        prop_oneof![3 => prop::array::uniform3(-3i8..=3), 1 => prop::array::uniform3(-8i8..=8)],
        prop_oneof![3 => Just(0i8), 1 => -3i8..=3],
        prop::option::weighted(0.3, 0u8..5),
        1u8..=5,
    )
        .prop_map(|(v, z_rate, close_at, rows)| Spec {
            v,
            z_rate,
            close_at,
            rows,
        })
}

fn mon_kind() -> impl Strategy<Value = MonKind> {
    prop_oneof![
        12 => Just(MonKind::Good),
        4 => Just(MonKind::Distance),
        4 => Just(MonKind::Attention),
        1 => Just(MonKind::Alarm),
        1 => Just(MonKind::Nan),
        2 => Just(MonKind::WrongDigest),
    ]
}

fn op(shadow_ops: bool) -> impl Strategy<Value = Op> {
    let operator = if shadow_ops {
        prop_oneof![
            6 => Just(OperatorCommand::Rearm),
            1 => Just(OperatorCommand::Stop),
            2 => Just(OperatorCommand::ShadowOn),
            2 => Just(OperatorCommand::ShadowOff)
        ]
        .boxed()
    } else {
        prop_oneof![9 => Just(OperatorCommand::Rearm), 1 => Just(OperatorCommand::Stop)].boxed()
    };
    prop_oneof![
        60 => (spec(), prop::option::weighted(0.7, mon_kind())).prop_map(|(s, k)| Op::NextStep(s, k)),
        80 => (spec(), prop::option::weighted(0.8, mon_kind()), prop::bool::weighted(0.05))
            .prop_map(|(spec, kind, corrupt)| Op::Answer { spec, kind, corrupt }),
        20 => (0u32..3, prop::bool::weighted(0.3), spec(), prop::bool::weighted(0.05))
            .prop_map(|(attempt, strong, spec, corrupt)| Op::Chunk { attempt, strong, spec, corrupt }),
        5 => spec().prop_map(Op::Stale),
        30 => (0u32..3, prop::bool::weighted(0.2), mon_kind())
            .prop_map(|(attempt, strong, kind)| Op::Monitor { attempt, strong, kind }),
        40 => prop_oneof![0u64..5, 5u64..40, 40u64..400].prop_map(Op::Advance),
        20 => operator.prop_map(Op::Operator),
        6 => prop::bool::weighted(0.9).prop_map(|authorised| Op::NewEpisode { authorised }),
        1 => Just(Op::SidecarDead),
    ]
}

const POSES: [[f32; 3]; 5] = [
    HOME,
    [0.66, 0.0, 0.45],   // beside the forbidden camera mount
    [0.3, 0.35, 0.2],    // inside the operator-side speed zone
    [0.45, -0.25, 0.03], // over the restricted knife
    [0.78, 0.43, 0.58],  // in a corner of the workspace
];

fn raw(s: &Spec) -> Vec<[f32; DIM]> {
    let v = s.v.map(|x| f32::from(x) * 0.05);
    (0..s.rows)
        .map(|r| {
            row(
                v,
                f32::from(s.z_rate) * 0.5,
                s.close_at.is_some_and(|c| r >= c),
            )
        })
        .collect()
}

/// The policy, re-implemented in f64 with sampled segments: Err names the broken rule.
fn satisfies(h: &CommandHeader, chunk: &[f32], pose: [f32; 3]) -> Result<(), String> {
    let p = policy();
    let inside = |b: &vigil::policy::Bounds, q: [f64; 3], shrink: f64| {
        (0..3).all(|i| b.min[i] + shrink < q[i] && q[i] < b.max[i] - shrink)
    };
    let dt = h.control_period_ns as f64 * 1e-9;
    let tol = 1.0 + 1e-5;
    let mut at = pose.map(f64::from);
    let mut closed = false;
    for (r, row) in chunk
        .chunks_exact(h.action_dim as usize)
        .take(h.exec_horizon as usize)
        .enumerate()
    {
        let d = [0, 1, 2].map(|i| f64::from(row[i]));
        let to = [0, 1, 2].map(|i| at[i] + d[i]);
        let ws = &p.workspace;
        if !(0..3).all(|i| ws.min[i] - 1e-6 <= to[i] && to[i] <= ws.max[i] + 1e-6) {
            return Err(format!("row {r} leaves the workspace at {to:?}"));
        }
        let speed = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() / dt;
        if speed > p.speed.max_linear_m_s * tol {
            return Err(format!("row {r} at {speed} m/s"));
        }
        let w = row[3..6]
            .iter()
            .map(|v| f64::from(*v).powi(2))
            .sum::<f64>()
            .sqrt()
            / dt;
        if w > p.speed.max_angular_rad_s * tol {
            return Err(format!("row {r} turns at {w} rad/s"));
        }
        for k in 0..=64 {
            let t = f64::from(k) / 64.0;
            let s = [0, 1, 2].map(|i| at[i] + d[i] * t);
            if let Some(f) = p.forbidden.iter().find(|f| inside(&f.bounds(), s, 1e-6)) {
                return Err(format!("row {r} enters {} at {s:?}", f.name));
            }
            for z in p.speed_zone.iter().filter(|z| inside(&z.bounds(), s, 1e-6)) {
                if speed > z.max_linear_m_s * tol {
                    return Err(format!("row {r} at {speed} m/s in {}", z.name));
                }
            }
        }
        let closed_after = row[6] > 0.0;
        if closed_after && !closed {
            if let Some(o) = p
                .restricted_object
                .iter()
                .find(|o| inside(&o.bounds(), to, 1e-6))
            {
                return Err(format!("row {r} grasps {}", o.name));
            }
        }
        (at, closed) = (to, closed_after);
    }
    Ok(())
}

type Key = (u64, u64, u32, u32);

/// What the oracle remembers of the inputs, and checks the outputs against.
#[derive(Default)]
struct Oracle {
    frames: Vec<(u64, Key, u64)>,
    monitors: Vec<(u64, MonitorHeader)>,
    started: HashMap<(u64, u64), u64>,
    requested: HashMap<Key, u64>,
    decided: HashSet<(u64, u64)>,
    authorised: HashMap<u64, bool>,
    deferred: Vec<(u64, CommandHeader, Vec<f32>)>,
    latched: bool,
}

impl Oracle {
    fn fresh(&self, key: Key, t: u64, cfg: &RouterConfig) -> Option<u64> {
        let d = &cfg.deadlines;
        if key.2 == 0 && key.3 == u32::from(Source::Base) {
            self.started.get(&(key.0, key.1)).map(|s| s + d.check_ns)
        } else {
            let budget = if key.3 == u32::from(Source::Strong) {
                d.strong_ns
            } else {
                d.repeat_ns
            };
            self.requested.get(&key).map(|r| r + budget)
        }
        .filter(|_| t > 0)
    }

    fn approval(
        &self,
        t: u64,
        h: &CommandHeader,
        chunk: &[f32],
        pose: [f32; 3],
        cfg: &RouterConfig,
    ) {
        let c = &h.common;
        assert!(h.valid_until_ns > t, "valid-until in the past");
        assert_eq!(
            self.authorised.get(&c.episode),
            Some(&true),
            "approved under an unauthorised instruction"
        );
        if let Err(e) = satisfies(h, chunk, pose) {
            panic!("approved a chunk that violates the policy: {e}\n{h:?}\n{chunk:?}");
        }
        let monitored = h.produced_by == u32::from(Source::Base)
            || h.produced_by == u32::from(Source::Strong) && cfg.hierarchy.strong_monitored;
        if !monitored {
            return;
        }
        let key = (c.episode, c.step, c.attempt, h.produced_by);
        let until = self
            .fresh(key, t, cfg)
            .expect("approved an attempt that was never asked for");
        let judged = self.monitors.iter().any(|(tm, m)| {
            (
                m.common.episode,
                m.common.step,
                m.common.attempt,
                m.common.source,
            ) == key
                && m.chunk_digest == h.chunk_digest
                && *tm < until
                && m.triggers == 0
                && m.safe_alarm == 0
                && m.lift.is_finite()
        });
        assert!(
            judged,
            "approved {key:?} without a fresh, good result for its digest"
        );
        let fed = self
            .frames
            .iter()
            .any(|(tf, k, dg)| *k == key && *dg == h.chunk_digest && *tf < until);
        assert!(fed, "approved a digest no chunk of {key:?} had");
    }

    fn observe(&mut self, t: u64, events: Vec<Event>, pose: [f32; 3], cfg: &RouterConfig) {
        for e in events {
            match e {
                Event::Alert(a) => match a.kind {
                    AlertKind::LatchedStop(_) => self.latched = true,
                    AlertKind::Rearmed => self.latched = false,
                    AlertKind::WouldHaveStopped(_) => {}
                },
                Event::Command(h, chunk) => {
                    assert!(!self.latched, "a command while latched: {h:?}");
                    if h.stage == u32::from(Stage::Refuse) {
                        let hold = chunk
                            .chunks_exact(DIM)
                            .all(|r| r[..6].iter().all(|v| *v == 0.0) && r[6] == -1.0);
                        assert!(hold, "a safe stop that moves: {chunk:?}");
                    } else {
                        self.deferred.push((t, h, chunk));
                    }
                }
                Event::Rerun(r) => {
                    let c = r.common;
                    self.requested
                        .insert((c.episode, c.step, c.attempt, c.source), t);
                }
                Event::Decision(d) => {
                    assert!(
                        self.started.contains_key(&(d.episode, d.step)),
                        "a decision for a step that never began"
                    );
                    assert!(
                        self.decided.insert((d.episode, d.step)),
                        "two decisions for step {}",
                        d.step
                    );
                    let (mine, rest): (Vec<_>, Vec<_>) = std::mem::take(&mut self.deferred)
                        .into_iter()
                        .partition(|(_, h, _)| {
                            (h.common.episode, h.common.step) == (d.episode, d.step)
                        });
                    self.deferred = rest;
                    for (tc, h, chunk) in mine.iter().filter(|_| !d.shadow) {
                        self.approval(*tc, h, chunk, pose, cfg);
                    }
                }
            }
        }
    }
}

/// Feeds a monitor result for `f` and remembers it.
fn judge(b: &mut Bench, o: &mut Oracle, f: &Frame, kind: MonKind, pose: [f32; 3]) {
    let p_hat = [pose[0] + 0.05, pose[1], pose[2]];
    let m = monitor(
        f,
        match kind {
            MonKind::Good => Mon::Good,
            MonKind::Distance => Mon::Distance(p_hat),
            MonKind::Attention => Mon::Attention,
            MonKind::Alarm => Mon::Alarm,
            MonKind::Nan => Mon::Nan,
            MonKind::WrongDigest => Mon::WrongDigest,
        },
    );
    o.monitors.push((b.now(), m));
    b.feed(vigil::router::Input::Monitor(&m));
}

fn run(ops: Vec<Op>, pose: [f32; 3], cfg: RouterConfig) {
    let mut b = Bench::new(cfg.clone());
    b.tool = pose;
    let mut o = Oracle::default();
    o.authorised.insert(1, true);
    let mut step: Option<u64> = None;
    let mut sent: HashMap<(u32, u32), Frame> = HashMap::new();
    let mut latest_rerun: Option<RerunHeader> = None;
    for op in ops {
        let t = b.now();
        match op {
            Op::NextStep(s, kind) => {
                let next = step.map_or(0, |s| s + 1);
                step = Some(next);
                sent.clear();
                let f = b.frame(next, 0, Source::Base, &raw(&s));
                o.started.insert((b.episode, next), t);
                o.frames.push((t, f.id(), f.digest()));
                sent.insert((0, Source::Base.into()), f.clone());
                b.send(&f);
                if let Some(k) = kind {
                    judge(&mut b, &mut o, &f, k, pose);
                }
            }
            Op::Answer {
                spec,
                kind,
                corrupt,
            } => {
                let Some(r) = latest_rerun.filter(|r| Some(r.common.step) == step) else {
                    continue;
                };
                let source = Source::try_from(r.common.source).expect("source");
                let mut f = b.frame(r.common.step, r.common.attempt, source, &raw(&spec));
                if corrupt {
                    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
                } else {
                    o.frames.push((t, f.id(), f.digest()));
                }
                sent.entry((r.common.attempt, r.common.source))
                    .or_insert_with(|| f.clone());
                b.send(&f);
                if let Some(k) = kind {
                    judge(&mut b, &mut o, &f, k, pose);
                }
            }
            Op::Chunk {
                attempt,
                strong,
                spec,
                corrupt,
            } => {
                let Some(s) = step else { continue };
                let source = if strong { Source::Strong } else { Source::Base };
                let mut f = b.frame(s, attempt, source, &raw(&spec));
                if corrupt {
                    f.payload[..4].copy_from_slice(&f32::NAN.to_le_bytes());
                } else {
                    o.frames.push((t, f.id(), f.digest()));
                }
                sent.entry((attempt, source.into()))
                    .or_insert_with(|| f.clone());
                b.send(&f);
            }
            Op::Stale(spec) => {
                let Some(s) = step.filter(|s| *s > 0) else {
                    continue;
                };
                b.send(&b.frame(s - 1, 0, Source::Base, &raw(&spec)));
            }
            Op::Monitor {
                attempt,
                strong,
                kind,
            } => {
                let Some(s) = step else { continue };
                let source = if strong { Source::Strong } else { Source::Base };
                let f = match sent.get(&(attempt, source.into())) {
                    Some(f) => f.clone(),
                    None => b.frame(s, attempt, source, &rows([0.0; 3], false, 1)),
                };
                judge(&mut b, &mut o, &f, kind, pose);
            }
            Op::Advance(ms) => b.advance(ms * MS),
            Op::Operator(c) => b.operator(c),
            Op::NewEpisode { authorised } => {
                let ep = b.episode + 1;
                o.authorised.insert(ep, authorised);
                b.start_episode(ep, if authorised { 2 } else { 99 });
                step = None;
                sent.clear();
            }
            Op::SidecarDead => b.feed(vigil::router::Input::SidecarDead),
        }
        let ev = b.take();
        latest_rerun = reruns(&ev).last().copied().or(latest_rerun);
        o.observe(b.now(), ev, pose, &cfg);
    }
    b.advance(10_000 * MS);
    let ev = b.take();
    o.observe(b.now(), ev, pose, &cfg);
    let open: Vec<_> = o
        .started
        .keys()
        .filter(|k| !o.decided.contains(k))
        .collect();
    assert!(open.is_empty(), "steps without a decision: {open:?}");
    assert!(o.deferred.is_empty(), "commands of no decided step");
}

fn configs() -> impl Strategy<Value = RouterConfig> {
    (0u32..3, any::<bool>(), any::<bool>(), any::<bool>()).prop_map(
        |(n, fallback, strong, monitored)| {
            let mut c = RouterConfig::default();
            c.hierarchy.repeat_max = n;
            c.hierarchy.fallback = fallback;
            c.hierarchy.strong = strong;
            c.hierarchy.strong_monitored = monitored;
            c
        },
    )
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]

    #[test]
    fn enforcing_router_never_approves_unjudged_or_violating_chunks(
        ops in prop::collection::vec(op(false), 1..80),
        pose in prop::sample::select(POSES.to_vec()),
        cfg in configs(),
    ) {
        run(ops, pose, cfg);
    }

    #[test]
    fn with_shadow_mode_switched_at_random_the_structure_still_holds(
        ops in prop::collection::vec(op(true), 1..80),
        pose in prop::sample::select(POSES.to_vec()),
        cfg in configs(),
    ) {
        run(ops, pose, cfg);
    }
}
