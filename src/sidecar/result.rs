//! One attempt's `monitor` result (ipc-schemas/README.md, docs/MONITORS.md §4) from what its frames
//! gave: the scores that could be computed, the reasons collected on the way, the parts that never
//! came. This is where "never `safe` by accident" is decided on the sidecar's side: a score is
//! marked valid only when it was computed and is a number (d_t may be +∞, "moving away"), a
//! computed score that is not one is `rejected_input`, every missing part is `missing_input`, and a
//! trigger is set from the thresholds in force — so a result the router would read as clean has
//! every required score valid and under its threshold.
//!
//! Data flow: the sidecar fills a [`Partial`] in the attempt's join slot as frames arrive, then
//! [`finish`] writes the header fields in place when the attempt completes or expires.

use ipc_schemas::{MonitorHeader, Phase, Reason, Trigger, Validity};

/// The thresholds a result is judged against, and the version the result carries.
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct Thresholds {
    /// Carried in every result (`thresholds_version`), so the router can refuse results
    /// judged against thresholds it does not know.
    pub version: u64,
    /// τ_p while approaching (distance from p̂ to the motion ray), metres.
    pub probe_approach_m: f32,
    /// τ_p when the executed chunk closes the gripper (distance to the closing point), metres.
    pub probe_close_m: f32,
    /// τ_a: a median lift below this triggers, on approach and grasp steps ([`attention_defined`]).
    pub min_lift: f32,
    /// The SAFE score above which the alarm latches (strict: a score saturated at τ does not).
    pub safe_alarm: f32,
    /// Attention-valid steps whose median lift τ_a applies to, this one included (1: the
    /// step's own lift; fewer valid steps so far: no attention trigger). See
    /// [`crate::sidecar::lift_median`].
    #[serde(default = "one_step")]
    pub lift_window: u32,
    /// SAFE's functional band, by step index: when present the alarm is a score above
    /// `safe_band[min(step, len − 1)]` rather than above `safe_alarm` (see
    /// `vigil::offline::calibrate::conformal::fit_band`). Loaded once; read, never grown.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub safe_band: Vec<f32>,
}

impl Thresholds {
    /// The SAFE score above which step `step`'s alarm latches.
    pub fn safe_limit(&self, step: u64) -> f32 {
        match self.safe_band.len() {
            0 => self.safe_alarm,
            n => self.safe_band[(step.min(n as u64 - 1)) as usize],
        }
    }
}

fn one_step() -> u32 {
    1
}

/// The attention monitor's scores for one attempt.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AttentionScores {
    pub c_t: f32,
    pub lift: f32,
    pub entropy: f32,
    /// Camera index, row, column of M_t's largest entry.
    pub peak: (u32, u32, u32),
    /// Vision share of the full-row mass, when the VLA published the log-sum-exp.
    pub vision_share: Option<f32>,
}

impl AttentionScores {
    /// c_t, the lift and the entropy are numbers (a valid attention score is all three).
    pub fn numbers(&self) -> bool {
        self.c_t.is_finite() && self.lift.is_finite() && self.entropy.is_finite()
    }
}

/// What one attempt's frames gave so far.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Partial {
    /// The judged chunk's digest, once `action` arrived.
    pub digest: Option<u64>,
    pub p_hat: Option<[f32; 3]>,
    /// d_t and the phase it was measured in.
    pub distance: Option<(Phase, f32)>,
    pub attention: Option<AttentionScores>,
    /// The median lift over the attention window ending at this attempt, once it is full.
    pub lift_median: Option<f32>,
    /// SAFE score s_t after this attempt, and whether the episode's alarm is latched.
    pub safe: Option<(f32, bool)>,
    /// The attempt whose features the SAFE state consumed.
    pub features_attempt: u32,
    /// Reasons met on the way (rejected frames, model mismatch, target not visible, features
    /// fallback…).
    pub reasons: u32,
    /// Compute time of probe, attention, SAFE and the whole attempt, ns.
    pub compute_ns: [u64; 4],
}

impl Partial {
    pub fn clear(&mut self) {
        *self = Partial::default();
    }
}

/// How the attempt ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ending {
    /// Parts (join bits) that never arrived.
    pub missing: u32,
    /// Closed by its deadline (or evicted) rather than complete.
    pub deadline: bool,
}

/// Whether the attention trigger applies at a step whose valid distance was measured in
/// `phase` (a `Phase` code; 0 when the probe gave none): on approach and grasp steps, where the
/// region Ω around the grasp target is what the policy should look at, and when the phase is
/// not known. While the object is carried the target has moved with the gripper; the lift is
/// reported and never triggers, and `vigil calibrate` leaves those steps out alike.
pub fn attention_defined(phase: u32) -> bool {
    phase != Phase::Transport as u32
}

/// Writes the result fields of `out` (everything but the common block) from `p`.
pub fn finish(p: &Partial, end: Ending, th: &Thresholds, out: &mut MonitorHeader) {
    let mut valid = 0;
    let mut triggers = 0;
    let mut reasons = p.reasons;
    if end.missing != 0 {
        reasons |= Reason::MISSING_INPUT;
    }
    if end.deadline {
        reasons |= Reason::DEADLINE_MISSED;
    }
    out.chunk_digest = p.digest.unwrap_or(0);
    out.thresholds_version = th.version;
    out.p_hat = p.p_hat.unwrap_or([f32::NAN; 3]);
    (out.phase, out.d_t) = (0, f32::NAN);
    // A score that was computed but is not a number (or a negative distance) is a fault, not
    // an absence: the attempt is never clean.
    let broken = p.distance.is_some_and(|(_, d)| d.is_nan() || d < 0.0)
        || p.attention.is_some_and(|a| !a.numbers())
        || p.safe.is_some_and(|(s, _)| !s.is_finite());
    if broken {
        reasons |= Reason::REJECTED_INPUT;
    }
    if let Some((phase, d)) = p.distance.filter(|(_, d)| !d.is_nan() && *d >= 0.0) {
        valid |= Validity::DISTANCE;
        out.phase = phase as u32;
        out.d_t = d;
        // While the object is held the probe's grasp target is behind: d_t is reported only.
        let tau = match phase {
            Phase::Grasp => th.probe_close_m,
            Phase::Transport => f32::INFINITY,
            Phase::Approach => th.probe_approach_m,
        };
        if d == f32::INFINITY {
            reasons |= Reason::MOVING_AWAY;
        }
        if d > tau {
            triggers |= Trigger::DISTANCE;
            reasons |= Reason::DISTANCE_HIGH;
        }
    }
    (out.c_t, out.lift, out.attn_entropy, out.vision_share) =
        (f32::NAN, f32::NAN, f32::NAN, f32::NAN);
    (out.peak_camera, out.peak_row, out.peak_col) = (0, 0, 0);
    if let Some(a) = p.attention.filter(AttentionScores::numbers) {
        valid |= Validity::ATTENTION;
        (out.c_t, out.lift, out.attn_entropy) = (a.c_t, a.lift, a.entropy);
        (out.peak_camera, out.peak_row, out.peak_col) = a.peak;
        if let Some(share) = a.vision_share.filter(|s| s.is_finite()) {
            valid |= Validity::VISION_SHARE;
            out.vision_share = share;
        }
        if attention_defined(out.phase) && p.lift_median.is_some_and(|m| m < th.min_lift) {
            triggers |= Trigger::ATTENTION;
            reasons |= Reason::ATTENTION_LOW;
        }
    }
    (out.safe_score, out.safe_alarm) = (f32::NAN, 0);
    if let Some((s, latched)) = p.safe.filter(|(s, _)| s.is_finite()) {
        valid |= Validity::SAFE;
        out.safe_score = s;
        if latched || s > th.safe_limit(out.common.step) {
            out.safe_alarm = 1;
            triggers |= Trigger::SAFE;
            reasons |= Reason::SAFE_ALARM;
        }
    }
    out.features_attempt = p.features_attempt;
    out.valid = valid;
    out.triggers = triggers;
    out.reasons = reasons;
    out.compute_ns = p.compute_ns;
}

#[cfg(test)]
mod tests;
