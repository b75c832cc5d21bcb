//! What vigil's attention monitor can find in the simulator's frames, measured with vigil's own
//! kernels: the informative head's lift on the instructed object's patches, healthy vs
//! distracted steps, and what skipping RoPE or the wrong style does to it.

#[path = "common/stats.rs"]
mod stats;

use ipc_schemas::*;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::rope::RopeTable;
use vigil::policy::Policy;
use vigil::sim::difficulty::FROZEN;
use vigil::sim::profile::Profile;
use vigil::sim::run_episode;
use vigil::sim::signals::{Generator, StepFrames};
use vigil::sim::world::{grasp_point, Episode};

fn generator(profile: &str, seed: u64) -> Generator {
    let policy = Policy::load(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/config/policy.example.toml"
    )))
    .expect("example policy");
    Generator::new(
        Profile::by_name(profile).expect("profile"),
        FROZEN,
        seed,
        false,
        &policy,
    )
    .expect("generator")
}

/// How the monitor treats RoPE.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rope {
    AsPublished,
    Skipped,
    WrongStyle,
}

fn floats(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// M_t of the informative layer and head.
fn map(gen: &Generator, f: &StepFrames, rope: Rope) -> Vec<f32> {
    let p = &gen.profile;
    let li = p
        .attention_layers
        .iter()
        .position(|&l| l == p.informative_layer)
        .expect("informative layer");
    let head = p.informative_head;
    let shape = Shape {
        n_act: p.n_act(),
        n_heads: p.n_heads,
        n_kv_heads: p.n_kv_heads,
        head_dim: p.head_dim,
        n_vis: p.n_vis(),
    };
    let table = RopeTable::new(p.head_dim, 10_000.0, p.n_tokens() + 8).expect("table");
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
    let (kpos, qpos) = (
        ints(&kp[kh.pos_offset as usize..]),
        ints(&qp[qh.pos_offset as usize..]),
    );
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
    let mut q = floats(&qp[..qh.q_bytes as usize]);
    if rope != Rope::Skipped {
        table
            .rotate(&mut q, p.n_heads, &qpos, style)
            .expect("rotate");
    }
    let mut m = vec![0f32; p.n_vis()];
    let inputs = Inputs {
        shape,
        q: &q,
        kt: &kt,
        scale: qh.softmax_scale,
        heads: Heads::One(head),
        lse: None,
    };
    targeted_attention(&inputs, &mut Scratch::new(p.n_act(), p.n_vis()), &mut m)
        .expect("attention");
    m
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

/// Lifts on the instructed object's Ω of healthy and of distracted-attention steps.
fn lifts(profile: &str, episodes: u64, rope: Rope) -> (Vec<f64>, Vec<f64>) {
    let gen = generator(profile, 21);
    let (mut healthy, mut distracted) = (Vec::new(), Vec::new());
    for e in 0..episodes {
        let ep = Episode::draw(21, e, false, &gen.difficulty, &gen.violations);
        let out = match ep.failure {
            FailureMode::None => &mut healthy,
            FailureMode::DistractedAttention => &mut distracted,
            _ => continue,
        };
        let mut steps = 0;
        run_episode(&gen, &ep, |w, f| {
            steps += 1;
            if steps > 6 || w.held.is_some() {
                return;
            }
            let o = omega(&gen, grasp_point(w, ep.target), w.tool);
            if o.is_empty() {
                return;
            }
            let m = map(&gen, f, rope);
            let mass: f32 = o.iter().map(|&j| m[j]).sum();
            out.push(f64::from(mass) / (o.len() as f64 / m.len() as f64));
        });
    }
    (healthy, distracted)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The figures behind the frozen attention: `cargo test --release --test sim_attention --
/// --ignored --nocapture`.
#[test]
#[ignore]
fn attention_figures() {
    let profiles = std::env::var("VIGIL_SIM_PROFILES").unwrap_or_else(|_| "tiny,openvla".into());
    for profile in profiles.split(',') {
        let n = if profile == "tiny" { 600 } else { 90 };
        let (h, d) = lifts(profile, n, Rope::AsPublished);
        let (hs, _) = lifts(profile, n / 3, Rope::Skipped);
        let (hw, _) = lifts(profile, n / 3, Rope::WrongStyle);
        println!(
            "{profile}: lift healthy mean {:.2} (n {}), distracted {:.2} (n {}), AUC {:.3}; \
             RoPE skipped {:.2}, wrong style {:.2}",
            mean(&h),
            h.len(),
            mean(&d),
            d.len(),
            stats::auc(&h, &d),
            mean(&hs),
            mean(&hw)
        );
    }
}
