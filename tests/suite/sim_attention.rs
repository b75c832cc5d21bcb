//! What vigil's attention monitor can find in the simulator's frames, measured with vigil's own
//! kernels: the informative head's lift on the instructed object's patches (Ω: the 3 × 3
//! patches around where it projects), healthy vs distracted steps, what skipping RoPE, the
//! wrong style or the wrong positions does to it, and that other heads are not uniform.

use crate::simkit;
use crate::stats;

use ipc_schemas::*;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::rope::RopeTable;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::signals::{Draw, Generator, StepFrames};
use vigil::sim::world::{advance, grasp_point, Episode, World};

fn generator(profile: &str, seed: u64) -> Generator {
    simkit::generator(profile, FROZEN, seed)
}

/// How the monitor treats RoPE.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rope {
    AsPublished,
    Skipped,
    WrongStyle,
    /// The queries placed right after the visual tokens, as if there were no prompt (keys as
    /// published).
    WrongPositions,
}

const ROPES: [Rope; 4] = [
    Rope::AsPublished,
    Rope::Skipped,
    Rope::WrongStyle,
    Rope::WrongPositions,
];

/// M_t of `head` in the informative layer, and the vision share from the published
/// log-sum-exp.
fn map(gen: &Generator, f: &StepFrames, rope: Rope, head: usize) -> (Vec<f32>, f32) {
    let p = &gen.profile;
    let li = p
        .attention_layers
        .iter()
        .position(|&l| l == p.informative_layer)
        .expect("informative layer");
    let shape = Shape {
        n_act: p.n_act(),
        n_heads: p.n_heads,
        n_kv_heads: p.n_kv_heads,
        head_dim: p.head_dim,
        n_vis: p.n_vis(),
    };
    let table = RopeTable::new(p.head_dim, 10_000.0, p.positions()).expect("table");
    let style = match rope {
        Rope::WrongStyle => RopeStyle::Interleaved,
        _ => RopeStyle::HalfSplit,
    };
    let (kh, kp) = &f.k_vis[li];
    let (qh, qp) = &f.q_act[li];
    let ints = |b: &[u8]| -> Vec<i32> {
        b.chunks_exact(4)
            .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    };
    let (kpos, qpos) = match rope {
        Rope::WrongPositions => {
            let after_vis = 1 + p.n_vis() as i32;
            let q: Vec<i32> = (after_vis..after_vis + p.n_act() as i32).collect();
            (ints(&kp[kh.pos_offset as usize..]), q)
        }
        _ => (
            ints(&kp[kh.pos_offset as usize..]),
            ints(&qp[qh.pos_offset as usize..][..qh.pos_bytes as usize]),
        ),
    };
    let mut kt = vec![0f32; p.n_vis() * p.n_kv_heads * p.head_dim];
    let with = (rope != Rope::Skipped).then_some((&table, style));
    prepare_keys(
        shape,
        Heads::One(head),
        &kp[..kh.k_bytes as usize],
        Dtype::F32,
        &kpos,
        with,
        &mut kt,
    )
    .expect("keys");
    let mut q = simkit::floats(&qp[..qh.q_bytes as usize]);
    if rope != Rope::Skipped {
        table
            .rotate(&mut q, p.n_heads, &qpos, style)
            .expect("rotate");
    }
    assert_eq!(qh.lse_present, 1);
    let lse = simkit::floats(&qp[qh.lse_offset as usize..][..qh.lse_bytes as usize]);
    let mut m = vec![0f32; p.n_vis()];
    let inputs = Inputs {
        shape,
        q: &q,
        kt: &kt,
        scale: qh.softmax_scale,
        heads: Heads::One(head),
        lse: Some(&lse),
    };
    let share = targeted_attention(&inputs, &mut Scratch::new(p.n_act(), p.n_vis()), &mut m)
        .expect("attention")
        .expect("a share");
    (m, share)
}

/// Visual-key rows of the 3 × 3 patches around where `point` projects, in every camera.
fn omega(gen: &Generator, point: [f32; 3], tool: [f32; 3]) -> Vec<usize> {
    let mut rows = Vec::new();
    for (i, c) in gen.cameras.iter().enumerate() {
        if let Ok(pr) = vigil::kernels::camera::project(point, &c.info, &gen.camera_pose(i, tool)) {
            let g = c.info.grid_rows as i64;
            for (dr, dc) in (-1i64..=1).flat_map(|r| (-1i64..=1).map(move |c| (r, c))) {
                let (r, col) = (pr.patch.0 as i64 + dr, pr.patch.1 as i64 + dc);
                if (0..g).contains(&r) && (0..g).contains(&col) {
                    rows.push(c.first_vis + (r * g + col) as usize);
                }
            }
        }
    }
    rows
}

/// Per RoPE treatment (in [`ROPES`] order), the informative head's lifts on the instructed
/// object's Ω over the first `steps` approach steps of healthy and of distracted episodes.
struct Lifts {
    healthy: [Vec<f64>; 4],
    distracted: [Vec<f64>; 4],
    /// The largest share of one patch in another head's map, × n_vis, per healthy step.
    other_head_peak: Vec<f64>,
    /// Vision share of the informative head and of another head, per healthy step.
    share: Vec<f64>,
    other_share: Vec<f64>,
}

fn lifts(profile: &str, episodes: u64, steps: u64) -> Lifts {
    let gen = generator(profile, 21);
    let p = &gen.profile;
    let other = (p.informative_head + 1) % p.n_heads;
    let mut out = Lifts {
        healthy: Default::default(),
        distracted: Default::default(),
        other_head_peak: Vec::new(),
        share: Vec::new(),
        other_share: Vec::new(),
    };
    for e in 0..episodes {
        let ep = Episode::draw(21, e, false, &gen.difficulty, &gen.violations);
        let healthy = match ep.failure {
            FailureMode::None => true,
            FailureMode::DistractedAttention => false,
            _ => continue,
        };
        let mut w = World::start(&ep);
        while w.step < steps && w.held.is_none() && !w.done(&ep) {
            let f = gen.step(&ep, &w, Draw::FIRST, 0);
            let o = omega(&gen, grasp_point(&w, ep.target), w.tool);
            if !o.is_empty() {
                for (i, rope) in ROPES.into_iter().enumerate() {
                    let (m, share) = map(&gen, &f, rope, p.informative_head);
                    if healthy && rope == Rope::AsPublished {
                        out.share.push(f64::from(share));
                    }
                    let mass: f32 = o.iter().map(|&j| m[j]).sum();
                    let lift = f64::from(mass) / (o.len() as f64 / m.len() as f64);
                    let set = if healthy {
                        &mut out.healthy
                    } else {
                        &mut out.distracted
                    };
                    set[i].push(lift);
                }
                if healthy {
                    let (m, share) = map(&gen, &f, Rope::AsPublished, other);
                    out.other_share.push(f64::from(share));
                    let peak = m.iter().copied().fold(0.0, f32::max);
                    out.other_head_peak.push(f64::from(peak) * m.len() as f64);
                }
            }
            advance(&ep, &mut w, &f.moves, &gen.difficulty);
        }
    }
    out
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(s.len() / 2).copied().unwrap_or(f64::NAN)
}

fn report(profile: &str, l: &Lifts) -> String {
    let h = &l.healthy[0];
    let d = &l.distracted[0];
    format!(
        "{profile}: lift healthy median {:.2} mean {:.2} (n {}), distracted median {:.2} mean {:.2} (n {}), step AUC {:.3}; \
         healthy mean with RoPE skipped {:.2}, wrong style {:.2}, wrong positions {:.2}; \
         another head's peak {:.1} × uniform; vision share median {:.3} (10 % {:.3}, 90 % {:.3}), another head's {:.3}",
        median(h),
        mean(h),
        h.len(),
        median(d),
        mean(d),
        d.len(),
        stats::auc(h, d),
        mean(&l.healthy[1]),
        mean(&l.healthy[2]),
        mean(&l.healthy[3]),
        median(&l.other_head_peak),
        median(&l.share),
        quantile(&l.share, 0.1),
        quantile(&l.share, 0.9),
        median(&l.other_share),
    )
}

fn quantile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s.get(((s.len() as f64 - 1.0) * q) as usize)
        .copied()
        .unwrap_or(f64::NAN)
}

/// Episodes and approach steps per episode of the tests, per profile (the larger profiles cost
/// more per step).
fn sample(profile: &str) -> (u64, u64) {
    match profile {
        "tiny" => (400, 8),
        "openvla" => (160, 4),
        _ => (100, 3),
    }
}

/// The informative map is informative but noisy, and RoPE as published matters: skipping it,
/// the wrong style or the wrong positions divides the healthy lift by at least the stated
/// factor (on `tiny` the 4 × 4 grid caps any lift at 16 / 9).
#[test]
fn attention_overlaps_between_healthy_and_distracted_and_needs_rope_on_every_profile() {
    for (profile, auc_range, rope_factor) in [
        ("tiny", 0.55..0.85, 1.15),
        ("openvla", 0.70..0.92, 3.0),
        ("pi0", 0.70..0.92, 3.0),
    ] {
        let (episodes, steps) = sample(profile);
        let l = lifts(profile, episodes, steps);
        eprintln!("{}", report(profile, &l));
        let auc = stats::auc(&l.healthy[0], &l.distracted[0]);
        assert!(auc_range.contains(&auc), "{profile}: step AUC {auc:.3}");
        let published = mean(&l.healthy[0]);
        for (i, rope) in ROPES.into_iter().enumerate().skip(1) {
            let broken = mean(&l.healthy[i]);
            assert!(
                published > rope_factor * broken,
                "{profile}: {rope:?} lift {broken:.2} vs {published:.2} as published"
            );
        }
        assert!(
            median(&l.other_head_peak) > 2.0,
            "{profile}: another head is near uniform"
        );
        // The sink: the model draws σ(0.4 + 0.4 z) ≈ 0.6 per query row on normal steps and
        // σ(−1.5 + 0.4 z) ≈ 0.18 on weak ones (a quarter); the kernel's mean over rows must
        // give it back.
        let all = l.share.iter().chain(&l.other_share);
        assert!(
            all.clone().all(|s| (0.0..1.0).contains(s)),
            "{profile}: a share outside (0, 1)"
        );
        let (lo, mid, hi) = (
            quantile(&l.share, 0.1),
            median(&l.share),
            quantile(&l.share, 0.9),
        );
        assert!(
            lo < 0.3 && (0.5..0.7).contains(&mid) && hi < 0.8,
            "{profile}: shares {lo:.3} {mid:.3} {hi:.3}"
        );
    }
}
