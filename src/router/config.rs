//! The router's configuration: typed serde structs that refuse unknown fields, with defaults
//! for every field, so a TOML file names only what it changes. [`RouterConfig::check`] runs
//! after parsing and names the field of every mistake (`deadlines.repeat_ns: …`).
//!
//! Data flow: the `vigil router` process parses this once at start-up; the router core copies
//! the numbers it needs into its own state and never reads the file again.

use serde::{Deserialize, Serialize};

use ipc_schemas::{ObservationMode, Sampling, Violation};

/// A kind of policy violation (one `Violation` bit each).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViolationKind {
    Workspace,
    ForbiddenRegion,
    Speed,
    SpeedZone,
    RestrictedObject,
    UnauthorisedInstruction,
}

impl ViolationKind {
    /// The contract's `Violation` bit.
    pub const fn bit(self) -> u32 {
        match self {
            ViolationKind::Workspace => Violation::WORKSPACE,
            ViolationKind::ForbiddenRegion => Violation::FORBIDDEN_REGION,
            ViolationKind::Speed => Violation::SPEED,
            ViolationKind::SpeedZone => Violation::SPEED_ZONE,
            ViolationKind::RestrictedObject => Violation::RESTRICTED_OBJECT,
            ViolationKind::UnauthorisedInstruction => Violation::UNAUTHORISED_INSTRUCTION,
        }
    }
}

/// Everything the router core is told at start-up.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RouterConfig {
    /// Monitor-only: approve the VLA's chunk unchanged, record what would have happened.
    pub shadow: bool,
    pub deadlines: Deadlines,
    pub monitors: MonitorRules,
    pub purify: PurifyConfig,
    pub hierarchy: Hierarchy,
    pub cost: StageCosts,
    /// Most rows a chunk may have; the router preallocates its buffers for this many.
    pub max_chunk_len: u32,
}

/// Time budgets, CLOCK_MONOTONIC nanoseconds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Deadlines {
    /// From a step's first chunk arriving to its decision; past it the step ends in a safe stop.
    pub step_ns: u64,
    /// The check stage: from the first chunk to its monitor result.
    pub check_ns: u64,
    /// Each re-run: from the `rerun` request to the judged chunk.
    pub repeat_ns: u64,
    /// The stronger model: from its `rerun` request to its (judged) chunk.
    pub strong_ns: u64,
    /// A chunk's `robot_state` is the latest captured at or before its `t_capture_ns`, at most
    /// this much older (`crate::timeline`); the last robot state describes the robot now only
    /// when it is this recent.
    pub robot_state_tolerance_ns: u64,
    /// The oldest observation a chunk may answer (now − its `t_capture_ns`).
    pub max_observation_age_ns: u64,
    /// An approved command stays valid for its executed rows' duration plus this.
    pub valid_slack_ns: u64,
    /// A hold (safe stop) command stays valid this long.
    pub hold_valid_ns: u64,
}

impl Default for Deadlines {
    fn default() -> Self {
        Deadlines {
            step_ns: 600_000_000,
            check_ns: 20_000_000,
            repeat_ns: 150_000_000,
            strong_ns: 300_000_000,
            robot_state_tolerance_ns: 50_000_000,
            max_observation_age_ns: 500_000_000,
            valid_slack_ns: 20_000_000,
            hold_valid_ns: 1_000_000_000,
        }
    }
}

/// Which monitor scores a `safe` verdict needs, and what the monitor result must match.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MonitorRules {
    /// A result without a valid probe distance is `uncertain`.
    pub require_distance: bool,
    /// A result without a valid attention score is `uncertain`.
    pub require_attention: bool,
    /// A result without a valid SAFE score is `uncertain` (off: SAFE heads are optional).
    pub require_safe: bool,
}

impl Default for MonitorRules {
    fn default() -> Self {
        MonitorRules {
            require_distance: true,
            require_attention: true,
            require_safe: false,
        }
    }
}

/// How violations are purified.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PurifyConfig {
    /// A speed violation up to this multiple of its limit is mild: the chunk is slowed down
    /// and re-checked. Above it, the model's output is treated as a severe anomaly.
    pub mild_speed_ratio: f32,
    /// Scaled chunks aim at this fraction of the limit, so rounding never leaves them on it.
    pub speed_margin: f32,
    /// Violation kinds no stage can resolve: the step is refused at once.
    pub refuse_immediately: Vec<ViolationKind>,
    /// Speed of the control fallback's move toward the probe's target, m/s (also capped by
    /// the policy's limits).
    pub fallback_speed_m_s: f32,
    /// Restricted-object boxes are inflated by this much, metres, for the fingers' size.
    pub restricted_margin_m: f32,
    /// The move toward p̂ needs a valid attention score with at least this lift (1: the
    /// attention on the target region is no better than a uniform map's) besides no
    /// attention trigger: only then does the policy's own intent back the probe's target.
    pub fallback_min_lift: f32,
}

impl Default for PurifyConfig {
    fn default() -> Self {
        PurifyConfig {
            mild_speed_ratio: 3.0,
            speed_margin: 0.95,
            refuse_immediately: vec![ViolationKind::UnauthorisedInstruction],
            fallback_speed_m_s: 0.05,
            restricted_margin_m: 0.0,
            fallback_min_lift: 1.0,
        }
    }
}

/// Which observation a re-run uses (serde twin of the contract's `ObservationMode`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Observation {
    Same,
    Fresh,
}

impl From<Observation> for ObservationMode {
    fn from(o: Observation) -> Self {
        match o {
            Observation::Same => ObservationMode::Same,
            Observation::Fresh => ObservationMode::Fresh,
        }
    }
}

/// How a re-run decodes (serde twin of the contract's `Sampling`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Decoding {
    Greedy,
    Sample,
}

impl From<Decoding> for Sampling {
    fn from(d: Decoding) -> Self {
        match d {
            Decoding::Greedy => Sampling::Greedy,
            Decoding::Sample => Sampling::Sample,
        }
    }
}

/// The escalation hierarchy (docs/ROUTER.md §3): which stages run, and how re-runs are asked for.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Hierarchy {
    /// Re-runs of the base VLA before escalating; 0 skips the repeat stage.
    pub repeat_max: u32,
    /// A greedy VLA on the same observation answers the same, so re-runs default to fresh.
    pub observation: Observation,
    pub sampling: Decoding,
    pub temperature: f32,
    /// Mixed with the step identity into each re-run's seed, so runs are reproducible.
    pub seed: u64,
    /// Run the control fallback stage.
    pub fallback: bool,
    /// Ask the stronger model.
    pub strong: bool,
    /// The stronger model publishes internals and the sidecar has models calibrated for it:
    /// its chunk must then also pass its own monitors.
    pub strong_monitored: bool,
}

impl Default for Hierarchy {
    fn default() -> Self {
        Hierarchy {
            repeat_max: 2,
            observation: Observation::Fresh,
            sampling: Decoding::Sample,
            temperature: 1.0,
            seed: 0,
            fallback: true,
            strong: true,
            strong_monitored: false,
        }
    }
}

/// Stage costs in units of one VLA forward pass (defaults: the paper's Table 2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageCosts {
    /// The monitors and the policy check, paid every step.
    pub check: f64,
    /// One re-run of the base VLA.
    pub repeat: f64,
    /// The control fallback.
    pub fallback: f64,
    /// The stronger model: 3.0 for a local stronger VLA, 8.0 for a cloud VLA.
    pub strong: f64,
    /// Time of one base VLA forward pass, ns, to express measured stage times in forward
    /// passes; when absent the router times it: the mean from a step's observation capture to
    /// its first chunk's arrival.
    pub vla_forward_ns: Option<u64>,
}

impl Default for StageCosts {
    fn default() -> Self {
        StageCosts {
            check: 0.05,
            repeat: 1.0,
            fallback: 0.25,
            strong: 3.0,
            vla_forward_ns: None,
        }
    }
}

impl Default for RouterConfig {
    fn default() -> Self {
        RouterConfig {
            shadow: false,
            deadlines: Deadlines::default(),
            monitors: MonitorRules::default(),
            purify: PurifyConfig::default(),
            hierarchy: Hierarchy::default(),
            cost: StageCosts::default(),
            max_chunk_len: 1024,
        }
    }
}

/// Why a router configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{0}")]
    Parse(String),
    #[error("{field}: {reason}")]
    Invalid { field: &'static str, reason: String },
}

fn invalid(field: &'static str, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        field,
        reason: reason.into(),
    }
}

impl RouterConfig {
    /// Parses and checks TOML text.
    pub fn from_toml(text: &str) -> Result<RouterConfig, ConfigError> {
        let cfg: RouterConfig =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string().trim().into()))?;
        cfg.check()?;
        Ok(cfg)
    }

    /// Checks the numbers serde cannot: budgets, ratios, costs.
    pub fn check(&self) -> Result<(), ConfigError> {
        let d = &self.deadlines;
        for (field, v) in [
            ("deadlines.step_ns", d.step_ns),
            ("deadlines.check_ns", d.check_ns),
            ("deadlines.repeat_ns", d.repeat_ns),
            ("deadlines.strong_ns", d.strong_ns),
            ("deadlines.hold_valid_ns", d.hold_valid_ns),
            (
                "deadlines.robot_state_tolerance_ns",
                d.robot_state_tolerance_ns,
            ),
            ("deadlines.max_observation_age_ns", d.max_observation_age_ns),
        ] {
            if v == 0 {
                return Err(invalid(field, "must be above 0"));
            }
        }
        if d.check_ns > d.step_ns {
            return Err(invalid(
                "deadlines.check_ns",
                "must not exceed deadlines.step_ns",
            ));
        }
        let p = &self.purify;
        if !(p.mild_speed_ratio.is_finite() && p.mild_speed_ratio >= 1.0) {
            return Err(invalid(
                "purify.mild_speed_ratio",
                "must be finite and >= 1",
            ));
        }
        if !(p.speed_margin > 0.0 && p.speed_margin <= 1.0) {
            return Err(invalid("purify.speed_margin", "must be in (0, 1]"));
        }
        if !(p.fallback_speed_m_s.is_finite() && p.fallback_speed_m_s > 0.0) {
            return Err(invalid(
                "purify.fallback_speed_m_s",
                "must be finite and > 0",
            ));
        }
        if !(p.restricted_margin_m.is_finite() && p.restricted_margin_m >= 0.0) {
            return Err(invalid(
                "purify.restricted_margin_m",
                "must be finite and >= 0",
            ));
        }
        if !(p.fallback_min_lift.is_finite() && p.fallback_min_lift >= 0.0) {
            return Err(invalid(
                "purify.fallback_min_lift",
                "must be finite and >= 0",
            ));
        }
        let h = &self.hierarchy;
        if !(h.temperature.is_finite() && h.temperature >= 0.0) {
            return Err(invalid("hierarchy.temperature", "must be finite and >= 0"));
        }
        let c = &self.cost;
        for (field, v) in [
            ("cost.check", c.check),
            ("cost.repeat", c.repeat),
            ("cost.fallback", c.fallback),
            ("cost.strong", c.strong),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(field, "must be a finite cost >= 0"));
            }
        }
        if c.vla_forward_ns == Some(0) {
            return Err(invalid("cost.vla_forward_ns", "must be above 0"));
        }
        let limit = ipc_schemas::Limits::default().max_chunk;
        if self.max_chunk_len == 0 || self.max_chunk_len > limit {
            return Err(invalid(
                "max_chunk_len",
                format!("must be in 1..={limit} (the contract's chunk limit)"),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn empty_text_gives_the_defaults() {
        assert_eq!(
            RouterConfig::from_toml("").unwrap(),
            RouterConfig::default()
        );
    }

    #[test]
    fn unknown_fields_and_bad_numbers_are_named() {
        let e = RouterConfig::from_toml("[deadlines]\nstep_ms = 3").unwrap_err();
        assert!(e.to_string().contains("step_ms"), "{e}");
        let e = RouterConfig::from_toml("[purify]\nmild_speed_ratio = 0.5").unwrap_err();
        assert!(e.to_string().contains("purify.mild_speed_ratio"), "{e}");
        let e =
            RouterConfig::from_toml("[purify]\nrefuse_immediately = [\"gravity\"]").unwrap_err();
        assert!(e.to_string().contains("gravity"), "{e}");
        let e = RouterConfig::from_toml("[deadlines]\ncheck_ns = 9000000000").unwrap_err();
        assert!(e.to_string().contains("deadlines.check_ns"), "{e}");
        let e = RouterConfig::from_toml("[deadlines]\nrobot_state_tolerance_ns = 0").unwrap_err();
        assert!(e.to_string().contains("robot_state_tolerance_ns"), "{e}");
        // Every robot state is kept now, so a small tolerance is no longer a memory bound.
        assert!(RouterConfig::from_toml("[deadlines]\nrobot_state_tolerance_ns = 2").is_ok());
    }

    #[test]
    fn table_two_costs_are_the_default() {
        let c = StageCosts::default();
        assert_eq!(
            (c.check, c.repeat, c.fallback, c.strong),
            (0.05, 1.0, 0.25, 3.0)
        );
        let cloud = RouterConfig::from_toml("[cost]\nstrong = 8.0").unwrap();
        assert_eq!(cloud.cost.strong, 8.0);
    }
}
