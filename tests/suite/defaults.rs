//! The shipped defaults under `monitor-models/<profile>/` (made by `scripts/models.sh`): every
//! head loads on tract and passes its manifest's checks, carries the `model_id` of the
//! simulator's frames of its layer, and scores a step with a finite output (a probability for
//! the SAFE heads), its input projection in float16 on the wide profiles; `attention.toml`
//! names the profile's informative layer and head for the right model; the model card is
//! there, and the curve against the simulator's noise (`noise_curve.json`) holds the frozen
//! level and reads worse at more noise; the sidecar loads the directory with its
//! `thresholds.toml`, and `detection.json`'s held-out rates are consistent with the 5% targets
//! (per step for all triggers together, per episode for the SAFE alarm). Every profile's
//! directory must be there.

#![cfg(feature = "heads")]

use std::path::PathBuf;

use vigil::attention_select::choice::AttentionChoice;
use vigil::heads::{Backend, ModelDir};
use vigil::sidecar::models::{Models, SafeHead, ThresholdsFile};
use vigil::sim::profile::Profile;
use vigil::sim::signals::sim_model_id;

fn dir(profile: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("monitor-models")
        .join(profile)
}

#[test]
fn shipped_defaults_load_and_match_their_profiles() {
    for name in ["tiny", "openvla", "pi0"] {
        let d = dir(name);
        assert!(
            d.join("probe.json").exists(),
            "{name}'s defaults are shipped"
        );
        let profile = Profile::by_name(name).expect("profile");
        let mut models = ModelDir::load(&d, &Backend::Tract).expect("defaults load on tract");
        let kinds: Vec<&str> = models.heads.iter().map(|h| h.kind()).collect();
        assert_eq!(kinds, ["probe", "safe_mlp", "safe_lstm"], "{name}");
        for head in &mut models.heads {
            // The wide profiles' heads keep their input projection in float16
            // (`vigil_train half`, a step of scripts/models.sh), checked on logged features.
            let precision = head.manifest().precision.clone();
            if profile.hidden_dim >= 1024 {
                let p = precision.unwrap_or_else(|| panic!("{name} {}: float32", head.kind()));
                assert_eq!(p["float16"][0], "pca.projection", "{name} {}", head.kind());
                assert!(
                    p["check"]["steps"].as_u64().unwrap_or(0) >= 500,
                    "{name} {p}"
                );
                let moved = p["check"]["max_abs_diff"]
                    .as_object()
                    .expect("max_abs_diff");
                assert!(
                    moved
                        .values()
                        .all(|v| v.as_f64().is_some_and(|v| (0.0..0.01).contains(&v))),
                    "{name} {p}"
                );
            } else {
                assert!(precision.is_none(), "{name} {}", head.kind());
            }
            let layer = head.manifest().layer;
            assert_eq!(
                head.model_id(),
                sim_model_id(name, layer),
                "{name} {}",
                head.kind()
            );
            assert_eq!(head.dim(), profile.hidden_dim, "{name} {}", head.kind());
            // A plausible input: small values around zero, like standardised features.
            let x: Vec<f32> = (0..head.dim())
                .map(|i| ((i * 37 % 17) as f32 - 8.0) * 0.05)
                .collect();
            let out = head.run(&x).expect("a step").to_vec();
            assert!(
                out.iter().all(|v| v.is_finite()),
                "{name} {}: {out:?}",
                head.kind()
            );
            if head.kind() != "probe" {
                assert!(
                    (0.0..=1.0).contains(&out[0]),
                    "{name} {}: {out:?}",
                    head.kind()
                );
            }
        }
        let a = AttentionChoice::load(&d.join("attention.toml")).expect("attention.toml");
        assert_eq!(
            (a.layer, a.head as usize),
            (profile.informative_layer, profile.informative_head),
            "{name}"
        );
        assert_eq!(a.model_id(), sim_model_id(name, a.layer), "{name}");
        assert!(d.join("MODEL_CARD.md").exists(), "{name}");
        let sidecar = Models::load(
            &d,
            &Backend::Tract,
            ipc_schemas::Source::Base,
            SafeHead::Lstm,
        )
        .expect("the sidecar loads the directory");
        let th = ThresholdsFile::load(&d.join("thresholds.toml"), &sidecar)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(th.profile.as_deref(), Some(name));
        let t = &th.thresholds;
        for v in [
            t.probe_approach_m,
            t.probe_close_m,
            t.min_lift,
            t.safe_alarm,
        ] {
            assert!(v.is_finite() && v >= 0.0, "{name}: {t:?}");
        }
        let report: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(d.join("detection.json")).expect("detection.json"),
        )
        .expect("JSON");
        let rules = report["evaluation"]["rules"]
            .as_array()
            .unwrap_or_else(|| panic!("{name}: no rules"));
        let rule = |r: &str| {
            rules
                .iter()
                .find(|x| x["rule"] == r)
                .unwrap_or_else(|| panic!("{name}: no rule {r}"))
        };
        // Held out: every trigger together alarms on at most α = 0.05 of clean steps (the
        // interval reaches down to it), and the SAFE alarm the file runs on at most α of
        // clean episodes — up to the spread of one calibration draw (the guarantee is on
        // average over draws; one draw's rate is Beta-distributed, sd ≈ √(α(1 − α)/(n + 1))).
        let any = rule("any");
        assert!(
            any["clean_steps"]["low"].as_f64().expect("low") <= 0.05,
            "{name}: {any}"
        );
        let banded = !th.thresholds.safe_band.is_empty();
        let n = if banded {
            report["band"]["width_episodes"].as_f64()
        } else {
            report["calibration"]["clean"].as_f64()
        }
        .expect("calibration episodes");
        let safe = rule(if banded { "safe_band" } else { "safe_alarm" });
        let spread = 3.0 * (0.05 * 0.95 / (n + 1.0)).sqrt();
        assert!(
            safe["clean_episodes"]["low"].as_f64().expect("low") <= 0.05 + spread,
            "{name}: {safe}"
        );
        noise_curve(name, &d.join("noise_curve.json"));
    }
}

/// The curve's points are in increasing noise, include the frozen level (1), and the probe
/// reads less at the loudest point than at the quietest.
fn noise_curve(name: &str, path: &std::path::Path) {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{name}: {}: {e}", path.display()));
    let c: serde_json::Value = serde_json::from_str(&text).expect("noise_curve.json is JSON");
    let points = c["points"].as_array().expect("points");
    let scales: Vec<f64> = points
        .iter()
        .map(|p| p["hidden_noise_scale"].as_f64().expect("scale"))
        .collect();
    assert!(scales.windows(2).all(|w| w[0] < w[1]), "{name}: {scales:?}");
    assert!(scales.contains(&1.0), "{name}: {scales:?}");
    let r2 = |p: &serde_json::Value| p["probe"]["mlp"]["r2_mean"].as_f64().expect("r2_mean");
    let (quiet, loud) = (r2(&points[0]), r2(&points[points.len() - 1]));
    assert!(
        quiet > loud,
        "{name}: R² {quiet} at the least noise, {loud} at the most"
    );
}
