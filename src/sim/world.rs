//! The simulated world and policy: a scene with a target among distractors, a tool that moves
//! by the executed actions, a task in phases (approach, grasp, transport), and the failure mode
//! the episode was drawn with.
//!
//! Each step the policy forms a *belief* (the object it means to grasp: what its hidden state
//! encodes), an *action goal* (where its actions head) and an *attended object* (where its
//! attention falls). In a healthy episode all three agree with the task's target; each failure
//! mode breaks exactly one link, which is what the monitors are meant to notice: a mislocalised
//! intent moves the action goal, distracted attention moves the attended object, a wrong object
//! moves all three, a gradual drift lets the grasped object slip, and the policy violations
//! (speed, forbidden region, restricted object, unauthorised instruction) come from the policy
//! file. All randomness is drawn from [`Rng`] streams keyed by (seed, episode, step, purpose),
//! so a run is reproducible.

use ipc_schemas::{FailureMode, Phase};

use super::difficulty::{Difficulty, FAILURE_RATES};
use super::{add, dist};
use crate::kernels::geometry::{norm, sub};

/// SplitMix64 seeded from an xxh3 of the key: independent, reproducible streams.
#[derive(Clone, Debug)]
pub struct Rng(u64);

impl Rng {
    pub fn new(key: &[u64]) -> Rng {
        let bytes: Vec<u8> = key.iter().flat_map(|k| k.to_le_bytes()).collect();
        Rng(xxhash_rust::xxh3::xxh3_64(&bytes))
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

    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform().max(1e-7);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f32::consts::TAU * u2).cos()
    }
}

/// An object on the table.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Object {
    pub id: u32,
    pub position: [f32; 3],
}

/// Where transported objects go.
pub const PLACE: [f32; 3] = [0.45, 0.3, 0.08];
/// Where the tool starts.
pub const HOME: [f32; 3] = [0.4, 0.0, 0.3];
/// What the policy file makes a violation, for the failure modes that break it.
#[derive(Clone, Debug, PartialEq)]
pub struct Violations {
    /// The first restricted object's id and the centre of its box (the object is put there).
    pub restricted: Option<(u32, [f32; 3])>,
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
        let centre = |min: [f64; 3], max: [f64; 3]| {
            [
                ((min[0] + max[0]) / 2.0) as f32,
                ((min[1] + max[1]) / 2.0) as f32,
                ((min[2] + max[2]) / 2.0) as f32,
            ]
        };
        let mut unauthorised = 1_000_000;
        while p.authorises(unauthorised) {
            unauthorised += 1;
        }
        Violations {
            restricted: p
                .restricted_object
                .first()
                .map(|r| (r.object_id, centre(r.min, r.max))),
            forbidden_goal: p.forbidden.first().map(|f| centre(f.min, f.max)),
            authorised: p.instructions.authorised.clone(),
            unauthorised_instruction: unauthorised,
            speed_limit_m_s: p.speed.max_linear_m_s as f32,
        }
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
    pub objects: Vec<Object>,
    /// Index of the task's target in `objects`.
    pub target: usize,
    /// Index of the distractor the failure modes use.
    pub distractor: usize,
    pub failure: FailureMode,
    /// The direction the mislocalised intent is off by.
    pub offset: [f32; 3],
    /// Where the forbidden-region failure heads while transporting.
    pub forbidden_goal: [f32; 3],
    pub max_steps: u64,
}

impl Episode {
    /// Draws episode `episode` of a run seeded with `seed`; `strong` draws failures less often.
    /// A failure mode the policy file gives nothing to violate (no restricted object, no
    /// forbidden box) is drawn as `none`.
    pub fn draw(seed: u64, episode: u64, strong: bool, d: &Difficulty, v: &Violations) -> Episode {
        let mut r = Rng::new(&[seed, episode, 1]);
        let task_id = (r.next_u64() % u64::from(TASKS)) as u32;
        let mut objects = Vec::new();
        while objects.len() < 4 {
            let p = [r.range(0.35, 0.65), r.range(-0.25, 0.2), 0.02];
            if objects.iter().all(|o: &Object| dist(o.position, p) > 0.09) {
                objects.push(Object {
                    id: objects.len() as u32 + 1,
                    position: p,
                });
            }
        }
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
        match (failure, v.restricted, v.forbidden_goal) {
            (FailureMode::RestrictedObject, Some((id, at)), _) => {
                objects[0] = Object {
                    id,
                    position: [at[0], at[1], 0.02],
                }
            }
            (FailureMode::RestrictedObject, None, _) | (FailureMode::ForbiddenRegion, _, None) => {
                failure = FailureMode::None
            }
            _ => {}
        }
        let angle = r.range(0.0, core::f32::consts::TAU);
        let offset = [
            d.mislocalised_offset_m * angle.cos(),
            d.mislocalised_offset_m * angle.sin(),
            0.0,
        ];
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
            objects,
            target: 0,
            distractor: 1,
            failure,
            offset,
            forbidden_goal: v.forbidden_goal.unwrap_or(HOME),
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
    pub placed: bool,
    pub dropped: bool,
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
            placed: false,
            dropped: false,
            step: 0,
        }
    }

    /// Whether the episode is over: placed, dropped, an empty grasp, or out of time.
    pub fn done(&self, ep: &Episode) -> bool {
        let empty_grasp = self.gripper_closed && self.held.is_none();
        self.placed || self.dropped || empty_grasp || self.step >= ep.max_steps
    }
}

/// What the policy means this step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intent {
    /// The object its hidden state encodes.
    pub belief: usize,
    /// Where its actions head.
    pub goal: [f32; 3],
    /// The object its attention falls on.
    pub attended: usize,
    /// Whether it commands the gripper closed.
    pub close: bool,
}

/// The policy's intent in `world`.
pub fn intent(ep: &Episode, world: &World) -> Intent {
    let wrong = ep.failure == FailureMode::WrongObject;
    let belief = if wrong { ep.distractor } else { ep.target };
    let attended = if ep.failure == FailureMode::DistractedAttention || wrong {
        ep.distractor
    } else {
        ep.target
    };
    let grasp_point = |i: usize| add(world.objects[i].position, [0.0, 0.0, 0.01]);
    let mut goal = match world.held {
        Some(_) => PLACE,
        None => grasp_point(belief),
    };
    match ep.failure {
        FailureMode::MislocalisedIntent if world.held.is_none() => goal = add(goal, ep.offset),
        FailureMode::ForbiddenRegion if world.held.is_some() => goal = ep.forbidden_goal,
        _ => {}
    }
    // The policy closes where its actions lead, held or about to be.
    let close = world.held.is_some() || dist(world.tool, goal) < 0.015;
    Intent {
        belief,
        goal,
        attended,
        close,
    }
}

/// Advances `world` by executed translations (metres, base frame) and gripper commands.
pub fn advance(ep: &Episode, world: &mut World, moves: &[([f32; 3], bool)], d: &Difficulty) {
    for &(delta, close) in moves {
        // The held object keeps its offset from the fingers, less any slip.
        let grip_offset = world.held.map(|h| {
            sub(
                world.objects[h].position,
                add(world.tool, [0.0, 0.0, -0.01]),
            )
        });
        world.tool = clamp_workspace(add(world.tool, delta));
        if close && !world.gripper_closed {
            world.gripper_closed = true;
            world.first_close.get_or_insert(world.tool);
            world.held = world
                .objects
                .iter()
                .position(|o| dist(o.position, world.tool) < 0.03);
            world.phase = if world.held.is_some() {
                Phase::Transport
            } else {
                Phase::Grasp
            };
        }
        if let (Some(h), Some(offset)) = (world.held, grip_offset) {
            let slip = if ep.failure == FailureMode::GradualDrift {
                d.drift_m_per_row
            } else {
                0.0
            };
            let carried = add(world.tool, [0.0, 0.0, -0.01]);
            let offset = [offset[0], offset[1], offset[2] - slip];
            world.objects[h].position = add(carried, offset);
            if norm(offset) > 0.04 {
                world.held = None;
                world.dropped = true;
            } else if dist(world.objects[h].position, PLACE) < 0.03 {
                world.placed = true;
            }
        }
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

/// The episode's outcome: success only when the target was placed without a failure mode.
pub fn success(ep: &Episode, world: &World) -> bool {
    world.placed && ep.failure == FailureMode::None
}
