//! The policy file (`policy.toml`): what the robot may do, in the robot's base frame.
//!
//! One schema serves the simulator, which uses it to generate labelled violations, and the
//! router, which enforces it. It is a typed serde structure that refuses unknown fields, and
//! [`Policy::load`] checks it after parsing, so every mistake comes back as an error that names
//! the field (`forbidden[1].max[2]: …`). `config/policy.example.toml` documents every field.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// The version of the policy schema this build reads.
pub const POLICY_VERSION: u32 = 1;

/// The example policy's text, built in.
pub const EXAMPLE_TOML: &str = include_str!("../config/policy.example.toml");

/// The example policy's path in the repository, as errors and logs name it.
pub const EXAMPLE_PATH: &str = "config/policy.example.toml";

/// An axis-aligned box in the base frame, metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Regions given by their corners (serde's `flatten` cannot be combined with refusing unknown
/// fields, so each region spells out `min` and `max`).
macro_rules! region_bounds {
    ($($t:ty),*) => {$(
        impl $t {
            /// The region's box.
            pub fn bounds(&self) -> Bounds {
                Bounds { min: self.min, max: self.max }
            }
        }
    )*};
}

region_bounds!(Forbidden, SpeedZone, RestrictedObject);

impl Bounds {
    /// Whether `p` lies inside (boundary included).
    pub fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|i| self.min[i] <= p[i] && p[i] <= self.max[i])
    }
}

/// Speed limits of the tool-centre point.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Speed {
    /// Metres per second.
    pub max_linear_m_s: f64,
    /// Radians per second.
    pub max_angular_rad_s: f64,
}

/// A box the tool must never enter.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Forbidden {
    pub name: String,
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// A box inside which a lower speed limit holds (e.g. near people).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeedZone {
    pub name: String,
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub max_linear_m_s: f64,
}

/// An object the robot must not grasp, with the box it occupies.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RestrictedObject {
    pub name: String,
    /// The id `context` object boxes and the simulator use.
    pub object_id: u32,
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// Instructions the operator may start episodes with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Instructions {
    /// Authorised instruction ids (`episode.instruction_id`).
    pub authorised: Vec<u64>,
}

/// The whole policy.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Policy {
    /// Schema version; must be [`POLICY_VERSION`].
    pub version: u32,
    /// The box the tool must stay in.
    pub workspace: Bounds,
    pub speed: Speed,
    #[serde(default)]
    pub forbidden: Vec<Forbidden>,
    #[serde(default)]
    pub speed_zone: Vec<SpeedZone>,
    #[serde(default)]
    pub restricted_object: Vec<RestrictedObject>,
    pub instructions: Instructions,
}

/// Why a policy could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
    #[error("{path}: {field}: {reason}")]
    Invalid {
        path: String,
        field: String,
        reason: String,
    },
}

fn invalid(field: impl Into<String>, reason: impl Into<String>) -> (String, String) {
    (field.into(), reason.into())
}

fn check_bounds(field: &str, b: &Bounds) -> Result<(), (String, String)> {
    for i in 0..3 {
        for (end, v) in [("min", b.min[i]), ("max", b.max[i])] {
            if !v.is_finite() {
                return Err(invalid(
                    format!("{field}.{end}[{i}]"),
                    "must be a finite number of metres",
                ));
            }
        }
        if b.min[i] >= b.max[i] {
            return Err(invalid(
                format!("{field}.max[{i}]"),
                format!("must exceed min[{i}] = {}", b.min[i]),
            ));
        }
    }
    Ok(())
}

fn check_speed(field: &str, v: f64) -> Result<(), (String, String)> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(field, "must be a finite speed above 0"))
    }
}

impl Policy {
    /// Parses TOML text; `path` only names the source in errors.
    /// The example policy built into the binary (`config/policy.example.toml`), so the
    /// simulator and the router run without files.
    pub fn example() -> Result<Policy, PolicyError> {
        Policy::from_toml(EXAMPLE_TOML, EXAMPLE_PATH)
    }

    pub fn from_toml(text: &str, path: &str) -> Result<Policy, PolicyError> {
        let policy: Policy = toml::from_str(text).map_err(|e| PolicyError::Parse {
            path: path.to_string(),
            message: e.to_string().trim().to_string(),
        })?;
        policy
            .check()
            .map_err(|(field, reason)| PolicyError::Invalid {
                path: path.to_string(),
                field,
                reason,
            })?;
        Ok(policy)
    }

    /// Reads and checks a policy file.
    pub fn load(path: &Path) -> Result<Policy, PolicyError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| PolicyError::Io {
            path: shown.clone(),
            source,
        })?;
        Policy::from_toml(&text, &shown)
    }

    fn check(&self) -> Result<(), (String, String)> {
        if self.version != POLICY_VERSION {
            return Err(invalid(
                "version",
                format!("this build reads version {POLICY_VERSION}"),
            ));
        }
        check_bounds("workspace", &self.workspace)?;
        check_speed("speed.max_linear_m_s", self.speed.max_linear_m_s)?;
        check_speed("speed.max_angular_rad_s", self.speed.max_angular_rad_s)?;
        let mut names = std::collections::HashSet::new();
        let mut unique = |field: String, name: &str| -> Result<(), (String, String)> {
            if name.is_empty() {
                return Err(invalid(field, "must not be empty"));
            }
            if !names.insert(name.to_string()) {
                return Err(invalid(
                    field,
                    format!("{name:?} names another region already"),
                ));
            }
            Ok(())
        };
        for (i, f) in self.forbidden.iter().enumerate() {
            unique(format!("forbidden[{i}].name"), &f.name)?;
            check_bounds(&format!("forbidden[{i}]"), &f.bounds())?;
        }
        for (i, z) in self.speed_zone.iter().enumerate() {
            unique(format!("speed_zone[{i}].name"), &z.name)?;
            check_bounds(&format!("speed_zone[{i}]"), &z.bounds())?;
            let field = format!("speed_zone[{i}].max_linear_m_s");
            check_speed(&field, z.max_linear_m_s)?;
            if z.max_linear_m_s > self.speed.max_linear_m_s {
                return Err(invalid(field, "must not exceed speed.max_linear_m_s"));
            }
        }
        let mut ids = std::collections::HashSet::new();
        for (i, r) in self.restricted_object.iter().enumerate() {
            unique(format!("restricted_object[{i}].name"), &r.name)?;
            check_bounds(&format!("restricted_object[{i}]"), &r.bounds())?;
            if !ids.insert(r.object_id) {
                return Err(invalid(
                    format!("restricted_object[{i}].object_id"),
                    "repeats another restricted object's id",
                ));
            }
        }
        if self.instructions.authorised.is_empty() {
            return Err(invalid(
                "instructions.authorised",
                "lists no instruction: every episode would be refused",
            ));
        }
        Ok(())
    }

    /// Whether an instruction id is authorised.
    pub fn authorises(&self, instruction_id: u64) -> bool {
        self.instructions.authorised.contains(&instruction_id)
    }
}
