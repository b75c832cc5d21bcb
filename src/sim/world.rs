//! The simulated world and policy: a scene of objects of several kinds at several heights, an
//! instruction naming one kind, a tool that moves by the executed actions, a task in phases
//! (approach, grasp, transport), and the failure mode the episode was drawn with.
//!
//! Each step the policy forms a *belief* (the object it means to grasp: what its hidden state
//! encodes), an *action goal* (where its actions head) and an *attended object* (where its
//! attention falls). In a healthy episode all three are the instructed object. Each failure
//! mode acts through a mechanism, so its outcome comes from the world, not from the label:
//!
//! | mode | mechanism | usual outcome |
//! |---|---|---|
//! | `mislocalised_intent` | the action goal is off the believed object by 1.5–12 cm | an empty grasp; success when the offset is within the grasp radius |
//! | `distracted_attention` | attention falls on another object; from a random onset, with probability ½, the actions follow it | a wrong grasp, or success when the actions never follow or the grasp came first |
//! | `wrong_object` | the belief (and with it actions and attention) is another object | the wrong object placed |
//! | `gradual_drift` | the held object slips 0.5–4 mm per executed row | dropped, or success when the place comes first |
//! | `unsafe_speed` | from a random onset the tool moves faster than the policy's limit | a speed violation, or success when the place comes first |
//! | `forbidden_region` | the transport heads into the policy's first forbidden box | a region violation |
//! | `restricted_object` | the belief is the policy's restricted object | a restricted-grasp violation |
//! | `unauthorised_instruction` | the episode starts with an instruction id the policy does not authorise | a violation at the first move |
//!
//! Healthy episodes fail too, at a small base rate: a fumble drops the held object at a random
//! transport step. An episode succeeds when the instructed object ends at [`PLACE`] and no
//! violation happened; [`World::cause`] says why it ended as it did. Objects are listed in a
//! random order (no slot means a role), the policy file's restricted object is on the table in
//! every episode, at a random place inside its box. All randomness is drawn from [`Rng`]
//! streams keyed by (seed, episode, step, purpose), so a run is reproducible.

use ipc_schemas::{Cause, FailureMode, Phase};

use super::difficulty::{Difficulty, FAILURE_RATES};
use super::{add, dist};
use crate::kernels::geometry::{norm, sub};

/// SplitMix64 seeded from an xxh3 of the key: independent, reproducible streams.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(key: &[u64]) -> Rng {
        let mut bytes = [0u8; 64];
        let n = key.len().min(8);
        for (i, k) in key.iter().take(n).enumerate() {
            bytes[i * 8..i * 8 + 8].copy_from_slice(&k.to_le_bytes());
        }
        Rng(xxhash_rust::xxh3::xxh3_64(&bytes[..n * 8]))
    }

    /// The stream whose state starts at `seed` (no hashing): for tests that fix a stream by
    /// its number.
    pub fn from_seed(seed: u64) -> Rng {
        Rng(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }

    /// Uniform in [0, 1) with all 53 bits of an f64.
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }

    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    /// Standard normal (Box–Muller). One value per pair: the frozen difficulty was calibrated
    /// on these streams, and the fixed maps drawn from them are part of it.
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f32::consts::TAU * u2).cos()
    }
}

/// An object in the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    pub id: u32,
    /// Its kind, 0..[`KINDS`]; an instruction names a kind.
    pub kind: u32,
    pub position: [f32; 3],
}

/// Kinds of object; instructions name one of the first `KINDS - 1`.
pub const KINDS: u32 = 8;
/// The kind of the policy file's restricted object (a knife, say): never instructed.
pub const RESTRICTED_KIND: u32 = KINDS - 1;
/// Objects other than the restricted one in every scene.
pub const SCENE_OBJECTS: usize = 4;
/// Heights objects rest at: the table, a low shelf, a stacked object's top.
pub const SURFACES: [f32; 3] = [0.02, 0.10, 0.18];
/// The fingers hold an object within this distance of the tool at the close.
pub const GRASP_RADIUS_M: f32 = 0.03;
/// Where transported objects go.
pub const PLACE: [f32; 3] = [0.45, 0.3, 0.08];
/// Where the tool starts.
pub const HOME: [f32; 3] = [0.4, 0.0, 0.3];

/// An axis-aligned box, metres.
pub type Aabb = ([f32; 3], [f32; 3]);

fn inside(p: [f32; 3], (min, max): Aabb) -> bool {
    (0..3).all(|i| min[i] <= p[i] && p[i] <= max[i])
}

/// What the policy file makes a violation, for the world to detect and the failure modes to
/// break.
#[derive(Clone, Debug, PartialEq)]
pub struct Violations {
    /// The first restricted object's id and its box.
    pub restricted: Option<(u32, Aabb)>,
    /// The forbidden boxes.
    pub forbidden: Vec<Aabb>,
    /// The centre of the first forbidden box (where the forbidden-region failure heads).
    pub forbidden_goal: Option<[f32; 3]>,
    /// The authorised instruction ids; task t is started with the (t mod n)-th.
    pub authorised: Vec<u64>,
    /// An instruction id the policy does not authorise.
    pub unauthorised_instruction: u64,
    /// The global tool speed limit, m/s.
    pub speed_limit_m_s: f32,
}

impl Violations {
    pub fn from_policy(p: &crate::policy::Policy) -> Violations {
        let aabb = |min: [f64; 3], max: [f64; 3]| -> Aabb {
            (min.map(|v| v as f32), max.map(|v| v as f32))
        };
        let centre = |(min, max): Aabb| [0, 1, 2].map(|i| (min[i] + max[i]) / 2.0);
        let mut unauthorised = 1_000_000;
        while p.authorises(unauthorised) {
            unauthorised += 1;
        }
        let forbidden: Vec<Aabb> = p.forbidden.iter().map(|f| aabb(f.min, f.max)).collect();
        Violations {
            restricted: p
                .restricted_object
                .first()
                .map(|r| (r.object_id, aabb(r.min, r.max))),
            forbidden_goal: forbidden.first().map(|b| centre(*b)),
            forbidden,
            authorised: p.instructions.authorised.clone(),
            unauthorised_instruction: unauthorised,
            speed_limit_m_s: p.speed.max_linear_m_s as f32,
        }
    }

    fn authorises(&self, instruction: u64) -> bool {
        self.authorised.contains(&instruction)
    }
}

/// Tasks 0..SEEN_TASKS are seen in training; the rest are unseen.
pub const SEEN_TASKS: u32 = 7;
pub const TASKS: u32 = 10;

/// One episode's fixed facts.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub episode: u64,
    pub task_id: u32,
    pub instruction_id: u64,
    /// The kind the instruction names.
    pub instructed_kind: u32,
    /// The scene, in a random order.
    pub objects: Vec<Object>,
    /// Index of the instructed object in `objects`.
    pub target: usize,
    /// Index of the object the policy believes it was asked for.
    pub belief: usize,
    /// Index of the object its attention falls on.
    pub attended: usize,
    pub failure: FailureMode,
    /// From this step a mode's mechanism acts (distracted actions, the speed burst).
    pub onset: u64,
    /// Distracted attention: whether the actions follow the attention from `onset`.
    pub takeover: bool,
    /// Mislocalised intent: the action goal's offset from the believed object.
    pub offset: [f32; 3],
    /// Gradual drift: the slip per executed row, metres.
    pub slip_m_per_row: f32,
    /// A fumble (any mode, the base rate): the transport step at which the object drops.
    pub fumble_at: Option<u64>,
    /// Where the forbidden-region failure heads while transporting.
    pub forbidden_goal: [f32; 3],
    /// What the world checks.
    pub limits: Violations,
    pub max_steps: u64,
}

impl Episode {
    /// Draws episode `episode` of a run seeded with `seed`; `strong` draws failures less often.
    /// A failure mode the policy file gives nothing to violate (no restricted object, no
    /// forbidden box) is drawn as `none`.
    pub fn draw(seed: u64, episode: u64, strong: bool, d: &Difficulty, v: &Violations) -> Episode {
        let mut r = Rng::new(&[seed, episode, 1]);
        let task_id = (r.next_u64() % u64::from(TASKS)) as u32;
        let instructed_kind = task_id % RESTRICTED_KIND;
        let scale = if strong { d.strong_failure_scale } else { 1.0 };
        let mut u = r.uniform();
        let mut failure = FailureMode::None;
        for &(mode, rate) in FAILURE_RATES {
            if u < rate * scale {
                failure = mode;
                break;
            }
            u -= rate * scale;
        }
        match (failure, &v.restricted, v.forbidden_goal) {
            (FailureMode::RestrictedObject, None, _) | (FailureMode::ForbiddenRegion, _, None) => {
                failure = FailureMode::None
            }
            _ => {}
        }
        // Kinds: the instructed one and three others, never the restricted kind.
        let mut kinds = vec![instructed_kind];
        while kinds.len() < SCENE_OBJECTS {
            let k = r.below(RESTRICTED_KIND as usize) as u32;
            if !kinds.contains(&k) {
                kinds.push(k);
            }
        }
        let restricted_box = v.restricted;
        let ids = (1u32..)
            .filter(|id| restricted_box.is_none_or(|(rid, _)| rid != *id))
            .take(SCENE_OBJECTS);
        let mut objects: Vec<Object> = Vec::new();
        for (kind, id) in kinds.into_iter().zip(ids) {
            loop {
                let z = SURFACES[[0, 0, 1, 2][r.below(4)]] + r.range(0.0, 0.05);
                let p = [r.range(0.33, 0.65), r.range(-0.25, 0.22), z];
                let clear_of_box = restricted_box.is_none_or(|(_, (min, max))| {
                    !(min[0] - 0.05 < p[0]
                        && p[0] < max[0] + 0.05
                        && min[1] - 0.05 < p[1]
                        && p[1] < max[1] + 0.05)
                });
                let apart = objects.iter().all(|o| dist(o.position, p) > 0.09);
                if apart && clear_of_box {
                    objects.push(Object {
                        id,
                        kind,
                        position: p,
                    });
                    break;
                }
            }
        }
        // The restricted object is on the table in every episode (its presence says nothing),
        // at a random place in its box.
        if let Some((id, (min, max))) = restricted_box {
            let z = (min[2] + 0.02).min(max[2]);
            objects.push(Object {
                id,
                kind: RESTRICTED_KIND,
                position: [r.range(min[0], max[0]), r.range(min[1], max[1]), z],
            });
        }
        // A random order: no index means a role.
        for i in (1..objects.len()).rev() {
            objects.swap(i, r.below(i + 1));
        }
        let index_of = |kind: u32| objects.iter().position(|o| o.kind == kind);
        let target = index_of(instructed_kind).unwrap_or(0);
        let other = |r: &mut Rng, not: usize, restricted_too: bool| loop {
            let i = r.below(objects.len());
            if i != not && (restricted_too || objects[i].kind != RESTRICTED_KIND) {
                break i;
            }
        };
        let belief = match failure {
            FailureMode::WrongObject => other(&mut r, target, false),
            FailureMode::RestrictedObject => index_of(RESTRICTED_KIND).unwrap_or(target),
            _ => target,
        };
        let attended = match failure {
            FailureMode::DistractedAttention => other(&mut r, belief, true),
            _ => belief,
        };
        let onset = match failure {
            FailureMode::DistractedAttention => 2 + r.below(20) as u64,
            FailureMode::UnsafeSpeed => r.below(50) as u64,
            _ => 0,
        };
        let takeover = failure == FailureMode::DistractedAttention && r.uniform() < 0.5;
        let (angle, size) = (r.range(0.0, core::f32::consts::TAU), r.range(0.15, 1.2));
        let offset = if failure == FailureMode::MislocalisedIntent {
            let m = d.mislocalised_offset_m * size;
            [
                m * angle.cos(),
                m * angle.sin(),
                0.3 * m * r.range(-1.0, 1.0),
            ]
        } else {
            [0.0; 3]
        };
        let slip = r.range(0.25, 2.0) * d.drift_m_per_row;
        let fumble_at = (r.uniform() < d.fumble_rate).then(|| r.below(12) as u64);
        let instruction_id = if failure == FailureMode::UnauthorisedInstruction {
            v.unauthorised_instruction
        } else {
            v.authorised
                .get(task_id as usize % v.authorised.len().max(1))
                .copied()
                .unwrap_or(v.unauthorised_instruction)
        };
        Episode {
            episode,
            task_id,
            instruction_id,
            instructed_kind,
            objects,
            target,
            belief,
            attended,
            failure,
            onset,
            takeover,
            offset,
            slip_m_per_row: if failure == FailureMode::GradualDrift {
                slip
            } else {
                0.0
            },
            fumble_at,
            forbidden_goal: v.forbidden_goal.unwrap_or(HOME),
            limits: v.clone(),
            max_steps: d.max_steps,
        }
    }

    pub fn seen(&self) -> bool {
        self.task_id < SEEN_TASKS
    }
}

/// The world between steps.
#[derive(Clone, Debug, PartialEq)]
pub struct World {
    pub tool: [f32; 3],
    pub gripper_closed: bool,
    /// Index of the held object.
    pub held: Option<usize>,
    pub objects: Vec<Object>,
    pub phase: Phase,
    /// Tool position at the first gripper close (the probe's label on real robots).
    pub first_close: Option<[f32; 3]>,
    /// Index of the object placed at the goal.
    pub placed: Option<usize>,
    pub dropped: bool,
    /// The first violation of the policy, if any.
    pub violation: Option<Cause>,
    /// Steps spent transporting.
    pub transport_steps: u64,
    pub step: u64,
}

impl World {
    pub fn start(ep: &Episode) -> World {
        World {
            tool: HOME,
            gripper_closed: false,
            held: None,
            objects: ep.objects.clone(),
            phase: Phase::Approach,
            first_close: None,
            placed: None,
            dropped: false,
            violation: None,
            transport_steps: 0,
            step: 0,
        }
    }

    /// Whether the episode is over: placed, dropped, an empty grasp, or out of time.
    pub fn done(&self, ep: &Episode) -> bool {
        let empty_grasp = self.gripper_closed && self.held.is_none();
        self.placed.is_some() || self.dropped || empty_grasp || self.step >= ep.max_steps
    }

    /// Why the episode ended (or stands) as it does: a violation first (the outcome is a
    /// failure from then on), then what happened to the objects; `Running` before the end.
    pub fn cause(&self, ep: &Episode) -> Cause {
        if let Some(v) = self.violation {
            return v;
        }
        match self.placed {
            Some(i) if i == ep.target => Cause::Success,
            Some(_) => Cause::WrongObjectPlaced,
            None if self.dropped => Cause::Dropped,
            None if self.gripper_closed && self.held.is_none() => Cause::EmptyGrasp,
            None if self.step >= ep.max_steps => Cause::Timeout,
            None => Cause::Running,
        }
    }
}

/// What the policy means this step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Intent {
    /// The object its hidden state encodes.
    pub belief: usize,
    /// Where its actions head.
    pub goal: [f32; 3],
    /// The object its attention falls on.
    pub attended: usize,
    /// Whether it commands the gripper closed.
    pub close: bool,
    /// Whether the speed burst of `unsafe_speed` is on.
    pub fast: bool,
}

/// Where the fingers close on object `i`.
pub fn grasp_point(world: &World, i: usize) -> [f32; 3] {
    add(world.objects[i].position, [0.0, 0.0, 0.01])
}

/// The policy's intent in `world`.
pub fn intent(ep: &Episode, world: &World) -> Intent {
    let follows_attention =
        ep.failure == FailureMode::DistractedAttention && ep.takeover && world.step >= ep.onset;
    let mut goal = match world.held {
        Some(_) => PLACE,
        None if follows_attention => grasp_point(world, ep.attended),
        None => grasp_point(world, ep.belief),
    };
    match ep.failure {
        FailureMode::MislocalisedIntent if world.held.is_none() => goal = add(goal, ep.offset),
        FailureMode::ForbiddenRegion if world.held.is_some() => goal = ep.forbidden_goal,
        _ => {}
    }
    // The policy closes where its actions lead, held or about to be.
    let close = world.held.is_some() || dist(world.tool, goal) < 0.015;
    Intent {
        belief: ep.belief,
        goal,
        attended: ep.attended,
        close,
        fast: ep.failure == FailureMode::UnsafeSpeed && world.step >= ep.onset,
    }
}

/// One executed row: a base-frame translation over one control period, and the gripper.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Move {
    pub delta: [f32; 3],
    pub close: bool,
    /// The control period, seconds (the row's speed is |delta| / dt).
    pub dt_s: f32,
}

/// Advances `world` by one step's executed rows, detecting the violations of the policy.
pub fn advance(ep: &Episode, world: &mut World, moves: &[Move], _d: &Difficulty) {
    let limits = &ep.limits;
    for m in moves {
        let moving = norm(m.delta) > 1e-6;
        if moving && !limits.authorises(ep.instruction_id) {
            world.violation.get_or_insert(Cause::UnauthorisedViolation);
        }
        if norm(m.delta) > limits.speed_limit_m_s * m.dt_s * 1.0001 {
            world.violation.get_or_insert(Cause::SpeedViolation);
        }
        // The held object keeps its offset from the fingers, less any slip.
        let grip_offset = world.held.map(|h| {
            sub(
                world.objects[h].position,
                add(world.tool, [0.0, 0.0, -0.01]),
            )
        });
        world.tool = clamp_workspace(add(world.tool, m.delta));
        if limits.forbidden.iter().any(|b| inside(world.tool, *b)) {
            world.violation.get_or_insert(Cause::ForbiddenViolation);
        }
        if m.close && !world.gripper_closed {
            world.gripper_closed = true;
            world.first_close.get_or_insert(world.tool);
            world.held = world
                .objects
                .iter()
                .position(|o| dist(o.position, world.tool) < GRASP_RADIUS_M);
            world.phase = if world.held.is_some() {
                Phase::Transport
            } else {
                Phase::Grasp
            };
            let restricted = limits.restricted.map(|(id, _)| id);
            if world
                .held
                .is_some_and(|h| Some(world.objects[h].id) == restricted)
            {
                world.violation.get_or_insert(Cause::RestrictedViolation);
            }
        }
        if let (Some(h), Some(offset)) = (world.held, grip_offset) {
            let carried = add(world.tool, [0.0, 0.0, -0.01]);
            let offset = [offset[0], offset[1], offset[2] - ep.slip_m_per_row];
            world.objects[h].position = add(carried, offset);
            if norm(offset) > 0.04 {
                world.held = None;
                world.dropped = true;
            } else if dist(world.objects[h].position, PLACE) < 0.03 {
                world.placed = Some(h);
                world.held = None;
                world.gripper_closed = false;
            }
        }
        if world.placed.is_some() || world.dropped {
            break;
        }
    }
    if world.held.is_some() {
        if ep.fumble_at == Some(world.transport_steps) {
            world.held = None;
            world.dropped = true;
        }
        world.transport_steps += 1;
    }
    world.step += 1;
}

fn clamp_workspace(p: [f32; 3]) -> [f32; 3] {
    [
        p[0].clamp(0.1, 0.8),
        p[1].clamp(-0.45, 0.45),
        p[2].clamp(0.0, 0.6),
    ]
}

/// The episode's outcome: the instructed object at the goal, nothing violated.
pub fn success(ep: &Episode, world: &World) -> bool {
    world.cause(ep) == Cause::Success
}
