//! The simulated attention: visual keys and emitting queries of every attention layer, built
//! so that vigil's attention monitor has something to find and something to get wrong.
//!
//! Vectors are constructed in the rotated (post-RoPE) space and un-rotated at their published
//! positions, so a receiver that applies RoPE in the published style at the published
//! positions gets them back. In the informative layer and head:
//! - the emitting queries share a per-episode direction `u` (plus noise) that lives only in
//!   the fastest-turning RoPE pairs, so skipping RoPE, the wrong style or the wrong positions
//!   scrambles the map;
//! - the keys of the patches around where the attended object projects carry `u` with a
//!   Gaussian fall-off over patch distance (σ one patch, radius two), so the mass spreads
//!   over neighbours;
//! - the margin varies from step to step (log-normal), and on some steps the map is weak;
//!   a distracted policy still glances at the instructed object on some steps
//!   ([`GLANCE_RATE`]), so healthy and distracted maps overlap step by step.
//!
//! Every other query head attends to a few fixed patches of its own (positional heads), not
//! uniformly. What is fixed for a run — every key of every layer except the informative KV
//! head's, the other heads' query structure — is computed once in [`AttentionModel::new`], so
//! a step only writes the informative head's rows and the queries.

use super::difficulty::Difficulty;
use super::profile::Profile;
use super::world::Rng;
use crate::kernels::rope::{RopeError, RopeTable};
use ipc_schemas::RopeStyle;

/// The RoPE style the simulator publishes.
pub const STYLE: RopeStyle = RopeStyle::HalfSplit;
/// Patches within this distance (in patches) of the attended point carry the direction.
const RADIUS: f32 = 2.0;
/// Probability that a step's informative map is weak.
const WEAK_RATE: f32 = 0.25;
/// A weak map's margin, relative to a normal one.
const WEAK_SCALE: f32 = 0.05;
/// Spread of a step's margin, log-normal.
const MARGIN_SPREAD: f32 = 0.5;
/// Patches a positional head attends to.
const SPOTS: usize = 3;
/// Probability that a distracted policy's step attends to the instructed object after all.
pub const GLANCE_RATE: f32 = 0.3;

/// Fixed per-run tensors of one attention layer, already un-rotated for publishing.
#[derive(Clone, Debug)]
struct LayerBase {
    layer: u32,
    /// Keys [n_vis, n_kv, d], un-rotated.
    k: Vec<f32>,
    /// Queries [n_act, n_heads, d] in the rotated space (noise is added per step).
    q: Vec<f32>,
}

/// The attention part of the simulated VLA.
#[derive(Clone, Debug)]
pub struct AttentionModel {
    layers: Vec<LayerBase>,
    /// Keys of the informative KV head [n_vis, d] in the rotated space.
    informative_k: Vec<f32>,
    informative_layer: u32,
    head: usize,
    kv_head: usize,
    n_act: usize,
    n_heads: usize,
    n_kv: usize,
    d: usize,
    margin: f32,
    key_positions: Vec<i32>,
    query_positions: Vec<i32>,
}

/// Where the attended object falls: (visual-key row, distance in patches) of nearby patches.
pub type Region = Vec<(usize, f32)>;

impl AttentionModel {
    /// Fails when `rope` does not cover the profile's positions.
    pub fn new(
        p: &Profile,
        diff: &Difficulty,
        rope: &RopeTable,
    ) -> Result<AttentionModel, RopeError> {
        let (n_vis, n_act, n_heads, n_kv, d) =
            (p.n_vis(), p.n_act(), p.n_heads, p.n_kv_heads, p.head_dim);
        let key_positions = p.key_positions();
        let query_positions = p.query_positions();
        let group = (n_heads / n_kv).max(1);
        let margin = diff.attention_gain;
        let mut layers = Vec::new();
        let mut informative_k = Vec::new();
        for &layer in &p.attention_layers {
            let mut r = Rng::new(&[0x0A77_E471, hash(p.name), u64::from(layer)]);
            let mut k: Vec<f32> = (0..n_vis * n_kv * d).map(|_| 0.5 * r.normal()).collect();
            let mut q: Vec<f32> = (0..n_act * n_heads * d).map(|_| r.normal()).collect();
            // Positional heads: each query head leans toward the keys of a few fixed patches.
            for h in 0..n_heads {
                if layer == p.informative_layer && h == p.informative_head {
                    continue;
                }
                let kvh = h / group;
                let mut lean = vec![0f32; d];
                for _ in 0..SPOTS {
                    let j = r.below(n_vis);
                    let row = &k[(j * n_kv + kvh) * d..(j * n_kv + kvh + 1) * d];
                    lean.iter_mut().zip(row).for_each(|(l, x)| *l += x);
                }
                let norm = lean.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
                let scale = 0.5 * margin * (d as f32).sqrt() / norm / (SPOTS as f32).sqrt();
                for a in 0..n_act {
                    let row = &mut q[(a * n_heads + h) * d..(a * n_heads + h + 1) * d];
                    row.iter_mut()
                        .zip(&lean)
                        .for_each(|(x, l)| *x = 0.5 * *x + scale * l);
                }
            }
            if layer == p.informative_layer {
                let kvh = p.informative_head / group;
                informative_k = (0..n_vis)
                    .flat_map(|j| k[(j * n_kv + kvh) * d..(j * n_kv + kvh + 1) * d].to_vec())
                    .collect();
            }
            for (j, &pos) in key_positions.iter().enumerate() {
                for h in 0..n_kv {
                    rope.unrotate_head(
                        &mut k[(j * n_kv + h) * d..(j * n_kv + h + 1) * d],
                        pos,
                        STYLE,
                    )?;
                }
            }
            layers.push(LayerBase { layer, k, q });
        }
        // Every query position must be in the table too (`step` relies on it).
        for &pos in &query_positions {
            rope.unrotate_head(&mut vec![0.0; d], pos, STYLE)?;
        }
        Ok(AttentionModel {
            layers,
            informative_k,
            informative_layer: p.informative_layer,
            head: p.informative_head,
            kv_head: p.informative_head / group,
            n_act,
            n_heads,
            n_kv,
            d,
            margin,
            key_positions,
            query_positions,
        })
    }

    /// Position ids of the visual keys, as published.
    pub fn key_positions(&self) -> &[i32] {
        &self.key_positions
    }

    /// Position ids of the emitting queries, as published.
    pub fn query_positions(&self) -> &[i32] {
        &self.query_positions
    }

    /// The episode's informative direction: a unit vector on the fastest quarter of the RoPE
    /// pairs (pair i is dims i and i + d/2 in the half-split style).
    pub fn direction(&self, r: &mut Rng) -> Vec<f32> {
        let (d, half) = (self.d, self.d / 2);
        let band = (half / 4).max(1);
        let mut u = vec![0f32; d];
        for i in 0..band {
            u[i] = r.normal();
            u[i + half] = r.normal();
        }
        let n = u.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-6);
        u.iter_mut().for_each(|x| *x /= n);
        u
    }

    /// Keys and queries of `layer` for one step, as published: keys [n_vis, n_kv, d] and
    /// queries [n_act, n_heads, d], both un-rotated.
    pub fn step(
        &self,
        layer: u32,
        region: &Region,
        u: &[f32],
        r: &mut Rng,
        rope: &RopeTable,
        (k_out, q_out): (&mut Vec<f32>, &mut Vec<f32>),
    ) {
        let Some(base) = self.layers.iter().find(|l| l.layer == layer) else {
            return;
        };
        let (d, n_kv, n_heads) = (self.d, self.n_kv, self.n_heads);
        k_out.clear();
        k_out.extend_from_slice(&base.k);
        q_out.clear();
        q_out.extend(base.q.iter().map(|x| x + 0.3 * r.normal()));
        if layer == self.informative_layer {
            let weak = r.uniform() < WEAK_RATE;
            let m = self.margin
                * (MARGIN_SPREAD * r.normal()).exp()
                * if weak { WEAK_SCALE } else { 1.0 };
            // q · k / √d = m at the attended point: each side carries √(m √d).
            let g = (m.max(0.0) * (d as f32).sqrt()).sqrt();
            let mut rows = self.informative_k.clone();
            rows.iter_mut().for_each(|x| *x += 0.2 * r.normal());
            for &(j, dist) in region {
                let w = (-0.5 * dist * dist).exp();
                let row = &mut rows[j * d..(j + 1) * d];
                row.iter_mut().zip(u).for_each(|(x, ui)| *x += w * g * ui);
            }
            for (j, &pos) in self.key_positions.iter().enumerate() {
                let row = &mut rows[j * d..(j + 1) * d];
                let unrotated = rope.unrotate_head(row, pos, STYLE);
                debug_assert!(unrotated.is_ok(), "positions are checked in new");
                let at = (j * n_kv + self.kv_head) * d;
                k_out[at..at + d].copy_from_slice(row);
            }
            for a in 0..self.n_act {
                let row =
                    &mut q_out[(a * n_heads + self.head) * d..(a * n_heads + self.head + 1) * d];
                row.iter_mut()
                    .zip(u)
                    .for_each(|(x, ui)| *x = g * ui + 0.3 * r.normal());
            }
        }
        for (a, &pos) in self.query_positions.iter().enumerate() {
            for h in 0..n_heads {
                let unrotated = rope.unrotate_head(
                    &mut q_out[(a * n_heads + h) * d..(a * n_heads + h + 1) * d],
                    pos,
                    STYLE,
                );
                debug_assert!(unrotated.is_ok(), "positions are checked in new");
            }
        }
    }
}

/// Patches within [`RADIUS`] of the fractional patch coordinate (`row`, `col`) of a
/// `grid` × `grid` camera whose first visual-key row is `first`.
pub fn region_around(first: usize, grid: usize, row: f32, col: f32, out: &mut Region) {
    let g = grid as i64;
    let reach = RADIUS.ceil() as i64;
    let (r0, c0) = (row.floor() as i64, col.floor() as i64);
    for dr in -reach..=reach {
        for dc in -reach..=reach {
            let (r, c) = (r0 + dr, c0 + dc);
            if !(0..g).contains(&r) || !(0..g).contains(&c) {
                continue;
            }
            // Distance from the patch centre to the point, in patches.
            let dist = ((r as f32 + 0.5 - row).powi(2) + (c as f32 + 0.5 - col).powi(2)).sqrt();
            if dist <= RADIUS {
                out.push((first + (r * g + c) as usize, dist));
            }
        }
    }
}

fn hash(s: &str) -> u64 {
    xxhash_rust::xxh3::xxh3_64(s.as_bytes())
}
