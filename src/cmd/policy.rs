//! `vigil policy check FILE`: loads a policy file and reports the first mistake by field.

use std::path::PathBuf;

use clap::{Args, Subcommand};
use vigil::policy::Policy;

use super::emit;
use super::outln;
use crate::Failure;

#[derive(Subcommand, Debug)]
pub enum PolicyCommand {
    /// Check a policy file; exit 2 with the offending field when it is invalid.
    Check(CheckArgs),
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// The policy file (TOML).
    pub file: PathBuf,
    /// Print a JSON summary.
    #[arg(long)]
    pub json: bool,
}

pub fn run(c: PolicyCommand) -> Result<(), Failure> {
    match c {
        PolicyCommand::Check(a) => {
            let p = Policy::load(&a.file).map_err(Failure::usage)?;
            let summary = serde_json::json!({
                "file": a.file.display().to_string(),
                "forbidden": p.forbidden.len(),
                "speed_zones": p.speed_zone.len(),
                "restricted_objects": p.restricted_object.len(),
                "authorised_instructions": p.instructions.authorised.len(),
            });
            if a.json {
                emit(&summary);
            } else {
                outln!(
                    "{}: valid ({} forbidden regions, {} speed zones, {} restricted objects, {} authorised instructions)",
                    a.file.display(), p.forbidden.len(), p.speed_zone.len(), p.restricted_object.len(), p.instructions.authorised.len()
                );
            }
            Ok(())
        }
    }
}
