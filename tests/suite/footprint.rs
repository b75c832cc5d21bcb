//! Shared-memory footprint: every data segment a `vigil sim` publisher creates stays within 2×
//! of what the contract's QoS and the profile's largest frame need (samples per publisher ×
//! (headers + payload blocks)), and `ipc-schemas/README.md` documents that need per profile
//! (regenerate with `VIGIL_UPDATE_MIRRORS=1 cargo test --test suite footprint`).
//!
//! Before contract v2 a `[u8]` payload aligned to 64 bytes made iceoryx2 reserve 64 bytes for
//! every byte: two openvla `k_vis` segments had an apparent size of 17.7 GB each.

use crate::common;

use common::Env;
use ipc_schemas::service::{blocks_for, PAYLOAD_ALIGNMENT};
use ipc_schemas::Signal;
use vigil::ipc::discover::discover;
use vigil::ipc::tap::segments;
use vigil::ipc::{create_node, IpcEnv};
use vigil::policy::Policy;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::signals::Generator;

const PROFILES: [&str; 3] = ["tiny", "openvla", "pi0"];

fn generator(profile: &str) -> Generator {
    let text = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    ))
    .expect("policy");
    let policy = Policy::from_toml(&text, "policy.example.toml").expect("policy");
    Generator::new(
        Profile::by_name(profile).expect("profile"),
        FROZEN,
        1,
        false,
        &policy,
    )
    .expect("generator")
}

/// The largest payload of `signal` on a robot running `profile`: what the simulator reserves
/// for the VLA's signals, and for the results vigil's own processes publish, their frames.
fn max_payload(gen: &Generator, signal: Signal) -> usize {
    let p = &gen.profile;
    match signal {
        Signal::AttentionMap => p.n_vis() * 4,
        Signal::Command => p.chunk_len * p.action_dim * 4,
        s => gen.max_payload(s),
    }
}

/// Who publishes each signal (the services of one source).
fn publisher(signal: Signal) -> &'static str {
    match signal {
        Signal::Hidden | Signal::KVis | Signal::QAct | Signal::Action | Signal::Context => "VLA",
        Signal::Truth => "simulator",
        Signal::RobotState => "robot controller",
        Signal::Episode | Signal::Operator => "operator",
        Signal::Monitor | Signal::AttentionMap => "sidecar",
        Signal::Command | Signal::Decision | Signal::Rerun => "router",
        Signal::Stats => "every process",
        Signal::Trace => "VLA (later)",
    }
}

fn mb(bytes: usize) -> String {
    format!("{:.2}", bytes as f64 / 1e6)
}

/// The per-profile footprint tables of `ipc-schemas/README.md`.
fn render() -> String {
    let mut o = String::from(
        "Shared memory per publisher of one source, by profile: samples × (iceoryx2's 48-byte \
         sample header and the user header, padded to 64 bytes, + the largest payload's \
         64-byte blocks). Layered services count once per layer. Rendered by \
         `tests/suite/footprint.rs`, which also checks every segment `vigil sim` creates against it \
         (within 2×).\n",
    );
    for name in PROFILES {
        let gen = generator(name);
        let p = &gen.profile;
        o.push_str(&format!(
            "\n#### `{name}`\n\n| service | published by | largest payload (bytes) | samples | segment (MB) | count | total (MB) |\n|---|---|---:|---:|---:|---:|---:|\n"
        ));
        let mut total = 0;
        for &signal in Signal::ALL {
            let count = match signal {
                Signal::Hidden => p.hidden_layers.len(),
                Signal::KVis | Signal::QAct => p.attention_layers.len(),
                Signal::Trace => 0,
                _ => 1,
            };
            if count == 0 {
                continue;
            }
            let payload = max_payload(&gen, signal);
            let q = signal.qos();
            let seg = q.segment_bytes(signal.header_size(), payload);
            total += seg * count;
            o.push_str(&format!(
                "| `{}` | {} | {payload} | {} | {} | {count} | {} |\n",
                signal.as_str(),
                publisher(signal),
                q.samples_per_publisher(),
                mb(seg),
                mb(seg * count)
            ));
        }
        o.push_str(&format!("| **all** | | | | | | **{}** |\n", mb(total)));
    }
    o
}

#[test]
fn the_readme_documents_the_footprint_of_every_profile() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/ipc-schemas/README.md");
    common::generated_section(path, "FOOTPRINT", &render());
}

#[test]
fn every_sim_segment_stays_within_twice_its_computed_need() {
    for profile in PROFILES {
        let env = Env::new(&format!("footprint_{profile}"));
        let mut sim = env.spawn(&["sim", "--profile", profile, "--hz", "1"]);
        sim.wait_event("ready");
        let ipc = IpcEnv {
            config_file: None,
            prefix: Some(env.iox_prefix.clone()),
            root: Some(env.root.clone()),
        };
        let config = ipc.config().expect("config");
        let node = create_node("footprint", &ipc).expect("node").node;
        let gen = generator(profile);
        let mut checked = 0;
        for info in discover(&config, &env.prefix, None).expect("discover") {
            for seg in segments(&node, &config, info.signal, &info.name).expect("segments") {
                let payload = max_payload(&gen, info.signal);
                assert_eq!(
                    seg.max_payload,
                    blocks_for(payload.max(1)) * PAYLOAD_ALIGNMENT,
                    "{profile} {}: the publisher reserves the profile's largest frame",
                    info.name
                );
                let q = info.signal.qos();
                assert_eq!(seg.samples, q.samples_per_publisher(), "{}", info.name);
                let need = q.segment_bytes(info.signal.header_size(), payload) as u64;
                let bytes = seg.file_bytes.unwrap_or_else(|| {
                    panic!("{profile} {}: no segment file in /dev/shm", info.name)
                });
                assert!(
                    (need..=2 * need).contains(&bytes),
                    "{profile} {}: segment of {bytes} bytes, need {need}",
                    info.name
                );
                checked += 1;
            }
        }
        // Every signal the simulator publishes for the base source and the robot.
        let expected = Signal::ALL
            .iter()
            .filter(|s| {
                matches!(
                    s,
                    Signal::Hidden
                        | Signal::KVis
                        | Signal::QAct
                        | Signal::Action
                        | Signal::Context
                        | Signal::Truth
                        | Signal::RobotState
                        | Signal::Episode
                )
            })
            .map(|&s| match s {
                Signal::Hidden => gen.profile.hidden_layers.len(),
                Signal::KVis | Signal::QAct => gen.profile.attention_layers.len(),
                _ => 1,
            })
            .sum::<usize>();
        assert_eq!(checked, expected, "{profile}: segments checked");
        sim.signal("TERM");
        assert!(sim.wait().success(), "{}", sim.stderr_text());
    }
}
