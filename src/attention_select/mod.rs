//! `vigil attn-select` as a library: rank every (layer, head) by how much of its action-to-
//! vision attention falls on the target region over recorded rollouts (docs/MONITORS.md §2,
//! docs/OFFLINE.md).
//!
//! Data flow, in log order: `context` gives the camera table; each step's `k_vis` + `q_act`
//! pair of a layer becomes every head's map ([`maps::MapBuilder`]) and is buffered with its
//! capture time; `robot_state` frames go into a [`Timeline`], the step's own (wrist-camera
//! poses) found by the one matching rule of docs/ARCHITECTURE.md (a controller does not know
//! episodes: its state belongs to the episode the operator's `start` opened). The first
//! `robot_state` with the gripper closed in an episode gives the label — the tool position then,
//! the rule the probe trains on, read from the robot, never from `truth` — and ends the approach:
//! each buffered step's label
//! is projected with the camera block into a region Ω per camera ([`project`],
//! [`region_by_radius`]) and every head's map is scored on it ([`consistency`]: mass c_t and
//! lift). The episode's `end` record commits its per-head means when the outcome is success
//! (a failed rollout may have grasped the wrong object). The ranking is the mean over episodes
//! of the per-episode mean mass; the choice goes to `attention.toml` ([`choice`]).

pub mod choice;
pub mod maps;

use std::collections::{BTreeMap, BTreeSet, HashMap};

use ipc_schemas::{
    CameraConvention, CameraMount, ContextHeader, EpisodeEvent, EpisodeHeader, Outcome, Pose,
    RobotStateHeader, MAX_CAMERAS,
};
use serde::Serialize;

use crate::kernels::camera::{consistency, project, region_by_radius, CameraMap};
use crate::timeline::{Match, Timeline, TOLERANCE_NS};
use maps::HeadMaps;

/// Selection settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Config {
    /// Ω: patches whose centres lie within this many patch widths of the projected target.
    pub radius_patches: f32,
    /// Approach steps buffered per episode; later ones are dropped (and counted).
    pub max_steps: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            radius_patches: 1.5,
            max_steps: 2048,
        }
    }
}

/// What the selection saw and skipped (also written to `attention.toml`).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counts {
    /// Layer-steps whose maps were built.
    pub layer_steps: u64,
    /// Episodes that ended.
    pub episodes_ended: u64,
    /// Ended with success.
    pub successful: u64,
    /// Successful and scored: the ranking's evidence.
    pub scored: u64,
    /// Successful without a gripper close before the end.
    pub no_close: u64,
    /// Scored steps (per layer) on which no camera saw the target.
    pub steps_not_visible: u64,
    /// Approach steps beyond `max_steps`.
    pub steps_dropped: u64,
    /// Episodes closed before any `context` frame gave the cameras.
    pub no_context: u64,
    /// Cameras skipped: unknown index, unsupported convention, or a grid unlike `context`'s.
    pub camera_mismatches: u64,
    /// Scored steps without a robot state at their capture (their wrist cameras unposed).
    #[serde(default)]
    pub steps_without_robot_state: u64,
    /// `robot_state` frames out of stream order (not used).
    #[serde(default)]
    pub robot_states_refused: u64,
}

/// One candidate's evidence.
#[derive(Clone, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Candidate {
    pub layer: u32,
    pub head: u32,
    /// Episodes and steps scored.
    pub episodes: u64,
    pub steps: u64,
    /// Mean over episodes of the per-episode mean c_t (attention mass on Ω).
    pub mass: f32,
    /// Its standard error over episodes.
    pub mass_se: f32,
    /// Mean over episodes of the per-episode mean lift c_t / (|Ω| / n_vis).
    pub lift: f32,
    /// Mean vision share over scored steps, when the log-sum-exp was published.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub share: Option<f32>,
}

/// The ranking, best first.
#[derive(Clone, Debug, PartialEq)]
pub struct Ranking {
    pub candidates: Vec<Candidate>,
    /// (best − runner-up) mass in units of their combined standard error.
    pub margin_se: f32,
    /// The chosen layer's `q_act` model_id.
    pub model_id: u64,
    /// The chosen layer's query heads (its `q_act` frames' `n_heads`).
    pub n_heads: u32,
    /// The `action` frames' model_id, when the logs had action frames.
    pub action_model_id: Option<u64>,
    pub counts: Counts,
}

/// Why no choice could be made.
#[derive(Debug, thiserror::Error)]
pub enum SelectError {
    #[error("no q_act/k_vis pair was read: record the rollouts with --tensors all")]
    NoTensors,
    #[error("no context frame: the camera table is unknown")]
    NoContext,
    #[error(
        "no successful episode with a gripper close and visible target was scored ({counts:?})"
    )]
    NoEvidence { counts: Counts },
    #[error("layer {layer}'s queries carry {n} model_ids ({ids}): logs of different models")]
    ModelIds { layer: u32, n: usize, ids: String },
    #[error("the action frames carry {n} model_ids ({ids}): logs of different models")]
    ActionModelIds { n: usize, ids: String },
}

#[derive(Clone, Copy, Debug, Default)]
struct Acc {
    sum_c: f64,
    sum_lift: f64,
    sum_share: f64,
    steps: u64,
}

#[derive(Clone, Copy, Debug, Default)]
struct Totals {
    episodes: u64,
    steps: u64,
    sum_mass: f64,
    sum_mass2: f64,
    sum_lift: f64,
    sum_share: f64,
    share_steps: u64,
}

struct Step {
    step: u64,
    t_capture_ns: u64,
    wrist: Vec<(u32, Pose)>,
    layers: Vec<HeadMaps>,
}

#[derive(Default)]
struct Episode {
    steps: Vec<Step>,
    /// The approach ended (first gripper close); set even when scoring was impossible.
    closed: bool,
    scores: Option<BTreeMap<(u32, u32), Acc>>,
}

/// Streaming selector: feed it a log's frames in log order, then [`Selector::finish`].
pub struct Selector {
    cfg: Config,
    context: Option<ContextHeader>,
    robot: Timeline<RobotStateHeader>,
    episodes: HashMap<u64, Episode>,
    /// The episode in progress: a robot controller does not know episodes, so its state
    /// belongs to the operator's latest `start` (or, before any, the latest step's episode).
    current: Option<u64>,
    totals: BTreeMap<(u32, u32), Totals>,
    model_ids: BTreeMap<u32, BTreeSet<u64>>,
    action_ids: BTreeSet<u64>,
    n_heads: BTreeMap<u32, u32>,
    counts: Counts,
}

impl Selector {
    pub fn new(cfg: Config) -> Self {
        Selector {
            cfg,
            context: None,
            robot: Timeline::new(4096, TOLERANCE_NS, RobotStateHeader::default()),
            episodes: HashMap::new(),
            current: None,
            totals: BTreeMap::new(),
            model_ids: BTreeMap::new(),
            action_ids: BTreeSet::new(),
            n_heads: BTreeMap::new(),
            counts: Counts::default(),
        }
    }

    pub fn context(&mut self, h: &ContextHeader) {
        self.context = Some(*h);
    }

    /// Notes the `model_id` an `action` frame of the selected source carries.
    pub fn action(&mut self, model_id: u64) {
        self.action_ids.insert(model_id);
    }

    /// Files a robot state; the first closed gripper of an episode scores its approach, each
    /// step with the wrist poses of its own robot state.
    pub fn robot_state(&mut self, h: &RobotStateHeader) {
        // A log has no "now": a state is never from the future of its own stamp.
        if self.robot.push(*h, h.common.t_capture_ns).is_err() {
            self.counts.robot_states_refused += 1;
            return;
        }
        let Some(current) = self.current else {
            return;
        };
        let ep = self.episodes.entry(current).or_default();
        if h.gripper_closed == 0 || ep.closed {
            return;
        }
        ep.closed = true;
        let mut steps = core::mem::take(&mut ep.steps);
        for step in &mut steps {
            match self.robot.at(step.t_capture_ns) {
                Match::Found(r) => {
                    let n = (r.n_wrist as usize).min(MAX_CAMERAS);
                    step.wrist.extend(
                        r.wrist_camera_index[..n]
                            .iter()
                            .copied()
                            .zip(r.wrist_poses[..n].iter().copied()),
                    );
                }
                _ => self.counts.steps_without_robot_state += 1,
            }
        }
        let Some(context) = self.context.as_ref() else {
            self.counts.no_context += 1;
            return;
        };
        let mut scores = BTreeMap::new();
        for step in &steps {
            score_step(
                &self.cfg,
                context,
                step,
                h.ee_pose.position,
                &mut scores,
                &mut self.counts,
            );
        }
        ep.scores = Some(scores);
    }

    /// Whether a step of `episode` would be used: not once its approach has ended, so the
    /// caller can skip building its maps.
    pub fn wants(&self, episode: u64) -> bool {
        self.episodes.get(&episode).is_none_or(|e| !e.closed)
    }

    /// Buffers one layer-step's maps (approach steps only: before the first close), with the
    /// step's capture time.
    pub fn maps(&mut self, episode: u64, step: u64, t_capture_ns: u64, maps: HeadMaps) {
        self.counts.layer_steps += 1;
        self.current.get_or_insert(episode);
        self.model_ids
            .entry(maps.layer)
            .or_default()
            .insert(maps.model_id);
        self.n_heads.insert(maps.layer, maps.n_heads as u32);
        let ep = self.episodes.entry(episode).or_default();
        if ep.closed {
            return;
        }
        if let Some(last) = ep.steps.last_mut().filter(|s| s.step == step) {
            last.layers.retain(|m| m.layer != maps.layer);
            last.layers.push(maps);
            return;
        }
        if ep.steps.len() >= self.cfg.max_steps {
            self.counts.steps_dropped += 1;
            return;
        }
        ep.steps.push(Step {
            step,
            t_capture_ns,
            wrist: Vec::new(),
            layers: vec![maps],
        });
    }

    /// A `start` makes its episode the one in progress; an `end` commits a successful
    /// episode's scores and forgets the episode.
    pub fn episode(&mut self, h: &EpisodeHeader) {
        if h.event == EpisodeEvent::Start as u32 {
            // A fresh start: logs of several runs reuse episode ids, and a log cut short
            // leaves its last episode open.
            self.episodes.insert(h.common.episode, Episode::default());
            self.current = Some(h.common.episode);
            return;
        }
        if h.event != EpisodeEvent::End as u32 {
            return;
        }
        if self.current == Some(h.common.episode) {
            self.current = None;
        }
        self.counts.episodes_ended += 1;
        let ep = self.episodes.remove(&h.common.episode).unwrap_or_default();
        if h.outcome != Outcome::Success as u32 {
            return;
        }
        self.counts.successful += 1;
        let Some(scores) = ep.scores else {
            if !ep.closed {
                self.counts.no_close += 1;
            }
            return;
        };
        let mut any = false;
        for (&key, acc) in scores.iter().filter(|(_, a)| a.steps > 0) {
            any = true;
            let n = acc.steps as f64;
            let mass = acc.sum_c / n;
            let t = self.totals.entry(key).or_default();
            t.episodes += 1;
            t.steps += acc.steps;
            t.sum_mass += mass;
            t.sum_mass2 += mass * mass;
            t.sum_lift += acc.sum_lift / n;
            t.sum_share += acc.sum_share;
            t.share_steps += if acc.sum_share > 0.0 { acc.steps } else { 0 };
        }
        self.counts.scored += u64::from(any);
    }

    /// Ranks the candidates.
    pub fn finish(self) -> Result<Ranking, SelectError> {
        if self.counts.layer_steps == 0 {
            return Err(SelectError::NoTensors);
        }
        if self.context.is_none() {
            return Err(SelectError::NoContext);
        }
        let mut candidates: Vec<Candidate> = self
            .totals
            .iter()
            .map(|(&(layer, head), t)| {
                let n = t.episodes as f64;
                let mass = t.sum_mass / n;
                let var = (t.sum_mass2 / n - mass * mass).max(0.0);
                let se = if t.episodes > 1 {
                    (var * n / (n - 1.0) / n).sqrt()
                } else {
                    f64::INFINITY
                };
                Candidate {
                    layer,
                    head,
                    episodes: t.episodes,
                    steps: t.steps,
                    mass: mass as f32,
                    mass_se: se as f32,
                    lift: (t.sum_lift / n) as f32,
                    share: (t.share_steps > 0).then(|| (t.sum_share / t.share_steps as f64) as f32),
                }
            })
            .collect();
        if candidates.is_empty() {
            return Err(SelectError::NoEvidence {
                counts: self.counts,
            });
        }
        candidates.sort_by(|a, b| {
            b.mass
                .total_cmp(&a.mass)
                .then(a.layer.cmp(&b.layer))
                .then(a.head.cmp(&b.head))
        });
        let margin_se = match &candidates[..] {
            [a, b, ..] => {
                let se = (a.mass_se.powi(2) + b.mass_se.powi(2)).sqrt();
                if se > 0.0 {
                    (a.mass - b.mass) / se
                } else {
                    f32::INFINITY
                }
            }
            _ => f32::INFINITY,
        };
        let layer = candidates[0].layer;
        let ids = self.model_ids.get(&layer).cloned().unwrap_or_default();
        let model_id = match ids.iter().collect::<Vec<_>>()[..] {
            [&id] => id,
            _ => {
                return Err(SelectError::ModelIds {
                    layer,
                    n: ids.len(),
                    ids: ipc_schemas::hash::ids_text(&ids),
                })
            }
        };
        let action_model_id = match self.action_ids.iter().collect::<Vec<_>>()[..] {
            [] => None,
            [&id] => Some(id),
            ref many => {
                return Err(SelectError::ActionModelIds {
                    n: many.len(),
                    ids: ipc_schemas::hash::ids_text(many.iter().copied()),
                })
            }
        };
        Ok(Ranking {
            candidates,
            margin_se,
            model_id,
            action_model_id,
            n_heads: self.n_heads.get(&layer).copied().unwrap_or(0),
            counts: self.counts,
        })
    }
}

/// Where `camera_index` is at this step: the context's pose for a static camera, the step's
/// `robot_state` pose for a wrist camera.
fn camera_pose(context: &ContextHeader, step: &Step, index: u32) -> Option<(usize, Pose)> {
    let n = (context.n_cameras as usize).min(MAX_CAMERAS);
    let at = context.cameras[..n]
        .iter()
        .position(|c| c.camera_index == index)?;
    let cam = &context.cameras[at];
    if cam.convention != CameraConvention::OpenCv as u32 {
        return None;
    }
    match CameraMount::try_from(cam.mount).ok()? {
        CameraMount::Static => Some((at, cam.pose)),
        CameraMount::Wrist => step
            .wrist
            .iter()
            .find(|(i, _)| *i == index)
            .map(|&(_, p)| (at, p)),
    }
}

/// One camera's block of a layer's maps and its region Ω (None: the target is not in view).
struct Region {
    camera_index: u32,
    first: usize,
    cols: usize,
    len: usize,
    mask: Option<Vec<u8>>,
}

/// Scores every head of every layer of one step on the regions around `target`.
fn score_step(
    cfg: &Config,
    context: &ContextHeader,
    step: &Step,
    target: [f32; 3],
    scores: &mut BTreeMap<(u32, u32), Acc>,
    counts: &mut Counts,
) {
    for maps in &step.layers {
        // One region per camera of this layer's K block; None where the target is not seen.
        let mut regions: Vec<Region> = Vec::new();
        for tokens in &maps.cameras[..maps.n_cameras] {
            let (rows, cols) = (tokens.grid_rows as usize, tokens.grid_cols as usize);
            let first = tokens.first_vis as usize;
            let fits = first
                .checked_add(rows * cols)
                .is_some_and(|end| end <= maps.n_vis);
            let Some((at, pose)) = camera_pose(context, step, tokens.camera_index) else {
                counts.camera_mismatches += 1;
                continue;
            };
            let cam = &context.cameras[at];
            if !fits || cam.grid_rows != tokens.grid_rows || cam.grid_cols != tokens.grid_cols {
                counts.camera_mismatches += 1;
                continue;
            }
            let region = project(target, cam, &pose).ok().map(|p| {
                let mut mask = vec![0u8; rows * cols];
                let radius = cfg.radius_patches * cam.patch_size.max(1) as f32;
                region_by_radius(&p, radius, cam, &mut mask);
                mask
            });
            regions.push(Region {
                camera_index: tokens.camera_index,
                first,
                cols,
                len: rows * cols,
                mask: region,
            });
        }
        if regions.iter().all(|r| r.mask.is_none()) {
            counts.steps_not_visible += 1;
            continue;
        }
        for h in 0..maps.n_heads {
            let map = maps.head(h);
            let cams: Vec<CameraMap<'_>> = regions
                .iter()
                .map(|r| CameraMap {
                    camera_index: r.camera_index,
                    cols: r.cols,
                    map: &map[r.first..r.first + r.len],
                    region: r.mask.as_deref(),
                })
                .collect();
            let Ok(c) = consistency(&cams) else { continue };
            if !(c.c_t.is_finite() && c.lift.is_finite()) {
                continue;
            }
            let acc = scores.entry((maps.layer, h as u32)).or_default();
            acc.sum_c += f64::from(c.c_t);
            acc.sum_lift += f64::from(c.lift);
            acc.sum_share += maps.shares.as_ref().map_or(0.0, |s| f64::from(s[h]));
            acc.steps += 1;
        }
    }
}

#[cfg(test)]
mod tests;
