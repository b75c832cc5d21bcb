//! The simulated hidden states: the world features a policy's state is made of, and the fixed
//! random map from them to each layer's hidden state.
//!
//! h_ℓ = E_ℓ W2_ℓ tanh(W1_ℓ s + b_ℓ) + m_ℓ + σ_ℓ √(D/64) n, with s the world features, W1, W2,
//! b a fixed random map into a 64-dimensional latent per layer position (first, middle, last:
//! the same for every run and every profile), m_ℓ fixed offsets, and E_ℓ a fixed embedding of
//! the latent in the D dimensions, orthonormal columns scaled by √(D/64) (the identity when
//! D = 64). The latent, not D, bounds what the state holds: in the latent's directions every
//! profile has the same signal and the same noise, so a probe reads the target about as well
//! from openvla's 4096 dimensions as from tiny's 64 (a map straight into D let a ridge probe
//! read more on the wide profiles, since tiny's 64 dimensions lost part of it).
//!
//! The believed object's position enters s only through a code g(p): a weak linear part and
//! sines of random projections at several spatial frequencies, so a linear probe recovers the
//! target only in part and a non-linear one can do better. The rest of s: the tool, gripper and
//! phase, the instruction's object kind, the belief's kind, and every scene object by slot
//! (position and kind) in the scene's random order. Early layers are noisier (σ_ℓ), the middle
//! layer the least.

use super::difficulty::Difficulty;
use super::world::{grasp_point, Episode, Intent, Rng, World, KINDS};

/// Scene slots the features encode (objects beyond are left out).
const SLOTS: usize = 5;
/// Dimensions of a kind's embedding.
const KIND_DIM: usize = 3;
/// Sines of the belief's position, at random directions and several frequencies.
const CODES: usize = 12;
/// Spatial frequencies of the code, radians per normalised unit (one standard deviation of
/// the targets' spread, ≈ 9–13 cm).
const FREQUENCIES: [f32; 3] = [1.5, 2.5, 4.0];
pub(super) const FEATURES: usize = 64;
const MAP_HIDDEN: usize = 96;
/// Width of the latent every layer's state is an embedding of.
const LATENT: usize = 64;
/// How far into tanh's curve the map's first layer reaches (small: the non-linearity that
/// matters is the position code's).
const MAP_GAIN: f32 = 0.3;

/// The fixed code of the believed position: g(p) = [a·p̃, sin(ω_k · p̃ + φ_k)], p̃ the position
/// centred on the table and scaled to about unit spread.
#[derive(Clone, Debug)]
pub(super) struct PositionCode {
    omega: [[f32; 3]; CODES],
    phase: [f32; CODES],
    kinds: [[f32; KIND_DIM]; KINDS as usize],
}

impl PositionCode {
    pub(super) fn new() -> PositionCode {
        let mut r = Rng::new(&[0x000C_0DE5, 1]);
        let mut omega = [[0f32; 3]; CODES];
        let mut phase = [0f32; CODES];
        for k in 0..CODES {
            let v = [r.normal(), r.normal(), r.normal()];
            let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-6);
            let f = FREQUENCIES[k % FREQUENCIES.len()];
            omega[k] = v.map(|x| f * x / n);
            phase[k] = r.range(0.0, core::f32::consts::TAU);
        }
        let mut kinds = [[0f32; KIND_DIM]; KINDS as usize];
        for e in kinds.iter_mut() {
            *e = [r.normal(), r.normal(), r.normal()];
        }
        PositionCode {
            omega,
            phase,
            kinds,
        }
    }
}

/// A position centred on the scene and scaled by the spread of the objects' positions, per
/// coordinate.
fn centred(p: [f32; 3]) -> [f32; 3] {
    [
        (p[0] - 0.49) / 0.092,
        (p[1] + 0.015) / 0.135,
        (p[2] - 0.08) / 0.065,
    ]
}

/// The fixed random map from world features to one layer's hidden state.
#[derive(Clone, Debug)]
pub(super) struct HiddenMap {
    w1: Vec<f32>,
    b1: Vec<f32>,
    /// LATENT × MAP_HIDDEN.
    w2: Vec<f32>,
    /// D × LATENT, orthonormal columns scaled by √(D/64); `None` when D = LATENT (the identity).
    embed: Option<Vec<f32>>,
    /// Mean of the fixed per-token offsets (what pooling over all tokens adds).
    offset_mean: Vec<f32>,
    /// This layer's noise, relative to the difficulty's.
    pub(super) noise_scale: f32,
}

impl HiddenMap {
    /// The map of the `index`-th published layer of `profile` (its `layer`), `dim` wide. The
    /// part into the latent (W1, b1, W2) depends only on `index`: every profile shares it, so
    /// their latents hold the same information and only the embedding, the offsets and the
    /// noise's draws differ. Those shared parts were first drawn for `tiny`'s layers 1 and 2
    /// (index 0 and 1) and are keyed so that `tiny`'s states stay what they were.
    pub(super) fn new(
        profile: &str,
        index: usize,
        layer: u32,
        dim: usize,
        noise_scale: f32,
    ) -> HiddenMap {
        let key = |name: &str, layer: u64| {
            Rng::new(&[
                0x005E_ED0F_u64,
                xxhash_rust::xxh3::xxh3_64(name.as_bytes()),
                layer,
                2,
            ])
        };
        let mut r = key("tiny", index as u64 + 1);
        let w1 = (0..MAP_HIDDEN * FEATURES)
            .map(|_| MAP_GAIN * r.normal() / (FEATURES as f32).sqrt())
            .collect();
        let b1 = (0..MAP_HIDDEN).map(|_| 0.1 * r.normal()).collect();
        let w2 = (0..LATENT * MAP_HIDDEN)
            .map(|_| r.normal() / (MAP_HIDDEN as f32).sqrt())
            .collect();
        if dim != LATENT || profile != "tiny" {
            r = key(profile, u64::from(layer));
        }
        let offset_mean = (0..dim).map(|_| 0.1 * r.normal()).collect();
        let embed = (dim != LATENT).then(|| orthonormal_columns(&mut r, dim, LATENT));
        HiddenMap {
            w1,
            b1,
            w2,
            embed,
            offset_mean,
            noise_scale,
        }
    }

    pub(super) fn apply(&self, s: &[f32; FEATURES], out: &mut [f32]) {
        let mut z = [0f32; MAP_HIDDEN];
        for (j, zj) in z.iter_mut().enumerate() {
            let w = &self.w1[j * FEATURES..(j + 1) * FEATURES];
            // Divided by the gain, so the map keeps the features' scale in its linear regime.
            *zj = (w.iter().zip(s).map(|(a, b)| a * b).sum::<f32>() + self.b1[j]).tanh() / MAP_GAIN;
        }
        let mut latent = [0f32; LATENT];
        for (i, o) in latent.iter_mut().enumerate() {
            let w = &self.w2[i * MAP_HIDDEN..(i + 1) * MAP_HIDDEN];
            *o = w.iter().zip(&z).map(|(a, b)| a * b).sum::<f32>();
        }
        match &self.embed {
            None => {
                for ((o, l), m) in out.iter_mut().zip(&latent).zip(&self.offset_mean) {
                    *o = l + m;
                }
            }
            Some(e) => {
                for ((o, row), m) in out
                    .iter_mut()
                    .zip(e.chunks_exact(LATENT))
                    .zip(&self.offset_mean)
                {
                    *o = row.iter().zip(&latent).map(|(a, b)| a * b).sum::<f32>() + m;
                }
            }
        }
    }
}

/// A `rows` × `cols` matrix (row-major, rows ≥ cols) with orthonormal columns scaled by
/// √(rows / cols): Gram–Schmidt (twice, in f64) on Gaussian draws. The scale keeps every
/// dimension's signal at the latent's level, as the noise's √(D/64) does.
fn orthonormal_columns(r: &mut Rng, rows: usize, cols: usize) -> Vec<f32> {
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(cols);
    for _ in 0..cols {
        let mut v: Vec<f64> = (0..rows).map(|_| f64::from(r.normal())).collect();
        for _ in 0..2 {
            for u in &q {
                let d: f64 = u.iter().zip(&v).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(u).for_each(|(x, a)| *x -= d * a);
            }
        }
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= n);
        q.push(v);
    }
    let scale = (rows as f64 / cols as f64).sqrt();
    let mut out = vec![0f32; rows * cols];
    for (j, u) in q.iter().enumerate() {
        for (i, x) in u.iter().enumerate() {
            out[i * cols + j] = (scale * x) as f32;
        }
    }
    out
}

/// Noise of each hidden layer relative to the difficulty's: the first layer the noisiest, the
/// middle one the cleanest, the last in between.
pub(super) fn layer_noise(index: usize, layers: usize) -> f32 {
    match (index, layers) {
        (_, 1) => 1.0,
        (0, _) => 1.8,
        (i, n) if i == n - 1 && n > 2 => 1.3,
        _ => 1.0,
    }
}

impl PositionCode {
    /// The world as the policy's hidden state sees it (see the module's documentation).
    pub(super) fn features(
        &self,
        d: &Difficulty,
        ep: &Episode,
        world: &World,
        intent: &Intent,
    ) -> [f32; FEATURES] {
        let c = self;
        let mut s = [0f32; FEATURES];
        let mut at = 0;
        let mut put = |v: &[f32]| {
            s[at..at + v.len()].copy_from_slice(v);
            at += v.len();
        };
        let b = centred(grasp_point(world, intent.belief));
        let lin = d.probe_linear_gain;
        let share = d.probe_linear_share;
        put(&[
            lin * share[0] * b[0],
            lin * share[1] * b[1],
            lin * share[2] * b[2],
        ]);
        for k in 0..CODES {
            let w = c.omega[k];
            put(&[(w[0] * b[0] + w[1] * b[1] + w[2] * b[2] + c.phase[k]).sin()]);
        }
        put(&centred(world.tool));
        let phase = world.phase as u32;
        put(&[
            f32::from(u8::from(world.gripper_closed)),
            f32::from(u8::from(world.held.is_some())),
            f32::from(u8::from(phase == 1)),
            f32::from(u8::from(phase == 2)),
            f32::from(u8::from(phase == 3)),
            (world.step as f32 / 30.0).min(3.0),
        ]);
        let kind = |k: u32| c.kinds[(k % KINDS) as usize];
        put(&kind(ep.instructed_kind));
        put(&kind(world.objects[intent.belief].kind));
        for slot in 0..SLOTS {
            match world.objects.get(slot) {
                Some(o) => {
                    let w = d.slot_weight;
                    put(&centred(o.position).map(|v| w * v));
                    put(&kind(o.kind).map(|v| w * v));
                }
                None => put(&[0.0; 3 + KIND_DIM]),
            }
        }
        put(&[1.0]);
        s
    }
}
