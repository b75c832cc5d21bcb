//! A head's output is a function of its features and the state it is given, whatever it ran
//! before: tract's plan state, which a head keeps from call to call (`src/heads/tract.rs`),
//! must carry nothing else from one call to the next. Checked on every shipped head of tiny and
//! openvla (the wide float16-projection heads the sidecar runs), bit for bit, with refused
//! calls, another episode and a restored state in between.

#![cfg(feature = "heads")]

use std::path::PathBuf;

use vigil::heads::{Backend, Head, KINDS};

/// `steps` rows of `dim` features, deterministic in `seed`, in [-0.3, 0.3) (wider saturates
/// the SAFE MLP of tiny at p = 1).
fn episode(seed: u64, dim: usize, steps: usize) -> Vec<Vec<f32>> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..steps)
        .map(|_| {
            (0..dim)
                .map(|_| {
                    s ^= s << 13;
                    s ^= s >> 7;
                    s ^= s << 17;
                    (s >> 40) as f32 / (1u64 << 24) as f32 * 0.6 - 0.3
                })
                .collect()
        })
        .collect()
}

fn bits(head: &mut Head, rows: &[Vec<f32>]) -> Vec<Vec<u32>> {
    rows.iter()
        .map(|x| {
            let out = head.run(x).expect("run");
            out.iter().map(|v| v.to_bits()).collect()
        })
        .collect()
}

#[test]
fn a_heads_outputs_depend_on_its_inputs_and_state_alone() {
    for profile in ["tiny", "openvla"] {
        let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("monitor-models")
            .join(profile);
        for kind in KINDS {
            let path = dir.join(format!("{kind}.json"));
            let what = format!("{profile} {kind}");
            let mut fresh = Head::load(&path, &Backend::Tract).expect("load");
            let mut used = Head::load(&path, &Backend::Tract).expect("load");
            let dim = fresh.dim();
            let (xs, ys) = (episode(1, dim, 24), episode(2, dim, 17));
            let want = bits(&mut fresh, &xs);
            // A head that ignored its input would pass the rest: its outputs move over the episode
            // (tiny's SAFE MLP, near p = 0 on these features, to four values).
            let distinct: std::collections::BTreeSet<_> = want.iter().collect();
            assert!(distinct.len() >= 3, "{what}: {distinct:?}");

            bits(&mut used, &ys);
            let mut bad = xs[0].clone();
            bad[dim / 2] = f32::NAN;
            assert!(used.run(&bad).is_err(), "{what}: NaN refused");
            assert!(used.run(&bad[1..]).is_err(), "{what}: wrong width refused");
            used.reset();
            assert_eq!(bits(&mut used, &xs), want, "{what}: after another episode");

            if !used.streaming() {
                continue;
            }
            // Through a restored state: stop half-way, run elsewhere, come back.
            let k = xs.len() / 2;
            used.reset();
            bits(&mut used, &xs[..k]);
            let mut saved = vec![0f32; used.state_len()];
            used.state_into(&mut saved);
            used.reset();
            bits(&mut used, &ys);
            used.set_state(&saved).expect("state");
            assert_eq!(
                bits(&mut used, &xs[k..]),
                want[k..],
                "{what}: from a restored state"
            );
        }
    }
}
