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
//! uniformly. Every head also sends part of its mass outside the visual tokens (an attention
//! sink: the BOS and prompt tokens the simulator does not publish), and the log-sum-exp over
//! the full key set is published with the queries, so the vision share exp(s − ℓ) summed over
//! visual keys is the share the model drew: per head a fixed level, and in the informative
//! head a high share on normal steps and a low one on weak steps, where the mass goes to the
//! sink. What is fixed for a run — every key of every layer except the informative KV
//! head's, the other heads' query structure — is computed once in [`AttentionModel::new`], so
//! a step only writes the informative head's rows and the queries.

use super::difficulty::Difficulty;
use super::profile::Profile;
use super::world::Rng;
use crate::kernels::attention::{transpose_keys, AttentionError, Shape};
use crate::kernels::rope::{RopeError, RopeTable};
use crate::kernels::scores::scale_q_kt;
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
/// Logit of the informative head's vision share on a normal step (σ(0.4) ≈ 0.60) and on a
/// weak one (σ(−1.5) ≈ 0.18), and of the other heads' per-head levels (mean, spread).
const SHARE_LOGIT: f32 = 0.4;
const WEAK_SHARE_LOGIT: f32 = -1.5;
const HEAD_SHARE_LOGIT: (f32, f32) = (-0.5, 0.8);
/// Step-to-step spread of every share's logit.
const SHARE_SPREAD: f32 = 0.4;

/// Why the attention model could not be built.
#[derive(Debug, thiserror::Error)]
pub enum AttentionModelError {
    #[error(transparent)]
    Rope(#[from] RopeError),
    #[error(transparent)]
    Attention(#[from] AttentionError),
}

/// Per-step working buffers of [`AttentionModel::step`], kept between steps.
#[derive(Clone, Debug, Default)]
pub struct Scratch {
    /// The informative KV head's keys [n_vis, d], rotated, and transposed [d, n_vis].
    rows: Vec<f32>,
    rows_t: Vec<f32>,
    /// One query head's scores [n_act, n_vis].
    scores: Vec<f32>,
}

/// Fixed per-run tensors of one attention layer, already un-rotated for publishing.
#[derive(Clone, Debug)]
struct LayerBase {
    layer: u32,
    /// Keys [n_vis, n_kv, d], un-rotated.
    k: Vec<f32>,
    /// Queries [n_act, n_heads, d] in the rotated space (noise is added per step).
    q: Vec<f32>,
    /// Keys in the rotated space, transposed [n_kv, d, n_vis], for the log-sum-exp.
    kt: Vec<f32>,
    /// Per query head, the logit of its vision share.
    share_logit: Vec<f32>,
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
    n_vis: usize,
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
    ) -> Result<AttentionModel, AttentionModelError> {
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
            let shape = Shape {
                n_act,
                n_heads,
                n_kv_heads: n_kv,
                head_dim: d,
                n_vis,
            };
            let mut kt = vec![0f32; k.len()];
            transpose_keys(shape, &k, &mut kt)?;
            // Its own stream, so the sink leaves every other draw of the run as it was.
            let mut rs = Rng::new(&[0x51AC, hash(p.name), u64::from(layer)]);
            let share_logit = (0..n_heads)
                .map(|_| HEAD_SHARE_LOGIT.0 + HEAD_SHARE_LOGIT.1 * rs.normal())
                .collect();
            for (j, &pos) in key_positions.iter().enumerate() {
                for h in 0..n_kv {
                    rope.unrotate_head(
                        &mut k[(j * n_kv + h) * d..(j * n_kv + h + 1) * d],
                        pos,
                        STYLE,
                    )?;
                }
            }
            layers.push(LayerBase {
                layer,
                k,
                q,
                kt,
                share_logit,
            });
        }
        // Every query position must be in the table too (`step` relies on it).
        for &pos in &query_positions {
            rope.unrotate_head(&mut vec![0.0; d], pos, STYLE)?;
        }
        let n_vis = key_positions.len();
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
            n_vis,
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
    /// queries [n_act, n_heads, d], both un-rotated, and the log-sum-exp ℓ [n_act, n_heads]
    /// over the full key set. `sink` draws the vision shares (its own stream, so `r`'s draws
    /// are those of a run without a sink).
    #[allow(clippy::too_many_arguments)]
    pub fn step(
        &self,
        layer: u32,
        region: &Region,
        u: &[f32],
        (r, sink): (&mut Rng, &mut Rng),
        rope: &RopeTable,
        scratch: &mut Scratch,
        (k_out, q_out, lse_out): (&mut Vec<f32>, &mut Vec<f32>, &mut Vec<f32>),
    ) {
        let Some(base) = self.layers.iter().find(|l| l.layer == layer) else {
            return;
        };
        let Scratch {
            rows,
            rows_t,
            scores,
        } = scratch;
        let mut weak = false;
        let (d, n_kv, n_heads) = (self.d, self.n_kv, self.n_heads);
        k_out.clear();
        k_out.extend_from_slice(&base.k);
        q_out.clear();
        q_out.extend(base.q.iter().map(|x| x + 0.3 * r.normal()));
        let informative = layer == self.informative_layer;
        if informative {
            weak = r.uniform() < WEAK_RATE;
            let m = self.margin
                * (MARGIN_SPREAD * r.normal()).exp()
                * if weak { WEAK_SCALE } else { 1.0 };
            // q · k / √d = m at the attended point: each side carries √(m √d).
            let g = (m.max(0.0) * (d as f32).sqrt()).sqrt();
            rows.clear();
            rows.extend(self.informative_k.iter().map(|x| x + 0.2 * r.normal()));
            for &(j, dist) in region {
                let w = (-0.5 * dist * dist).exp();
                let row = &mut rows[j * d..(j + 1) * d];
                row.iter_mut().zip(u).for_each(|(x, ui)| *x += w * g * ui);
            }
            let n_vis = self.n_vis;
            rows_t.resize(d * n_vis, 0.0);
            for (j, row) in rows.chunks_exact(d).enumerate() {
                for (l, x) in row.iter().enumerate() {
                    rows_t[l * n_vis + j] = *x;
                }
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
        // The log-sum-exp, from the rotated queries and keys the receiver will rebuild.
        let (n_act, n_vis) = (self.n_act, self.n_vis);
        let group = n_heads / n_kv;
        let scale = 1.0 / (d as f32).sqrt();
        lse_out.clear();
        lse_out.resize(n_act * n_heads, 0.0);
        scores.resize(n_act * n_vis, 0.0);
        for h in 0..n_heads {
            let kv = h / group;
            let kt = if informative && kv == self.kv_head {
                &rows_t[..]
            } else {
                &base.kt[kv * d * n_vis..(kv + 1) * d * n_vis]
            };
            let fits = scale_q_kt(
                &q_out[h * d..],
                n_heads * d,
                kt,
                n_act,
                d,
                n_vis,
                scale,
                scores,
            );
            debug_assert!(fits.is_ok(), "buffers are sized from the profile");
            let level = if informative && h == self.head {
                if weak {
                    WEAK_SHARE_LOGIT
                } else {
                    SHARE_LOGIT
                }
            } else {
                base.share_logit[h]
            };
            for (a, row) in scores.chunks_exact(n_vis).enumerate() {
                let logit = level + SHARE_SPREAD * sink.normal();
                let share = 1.0 / (1.0 + (-f64::from(logit)).exp());
                lse_out[a * n_heads + h] = (log_sum_exp(row) - share.ln()) as f32;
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

/// ln Σ exp(x), in f64 and shifted by the maximum.
fn log_sum_exp(x: &[f32]) -> f64 {
    let m = x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let sum: f64 = x.iter().map(|&v| f64::from(v - m).exp()).sum();
    f64::from(m) + sum.ln()
}

fn hash(s: &str) -> u64 {
    xxhash_rust::xxh3::xxh3_64(s.as_bytes())
}
