//! What the simulator tests share: the example policy, a generator of a profile, f32 payloads.

#![allow(dead_code)]

use vigil::policy::Policy;
use vigil::sim::difficulty::Difficulty;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

pub fn policy() -> Policy {
    Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("example policy")
}

/// The base model of `profile` at difficulty `d`, seeded with `seed`, under the example policy.
pub fn generator(profile: &str, d: Difficulty, seed: u64) -> Generator {
    Generator::new(
        Profile::by_name(profile).expect("profile"),
        d,
        seed,
        false,
        &policy(),
    )
    .expect("generator")
}

/// A little-endian f32 payload.
pub fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}
