//! The attention monitor's share of an attempt (docs/MONITORS.md §2), for the one layer and head
//! `attention.toml` chose: `k_vis` arrival widens, rotates and transposes that head's KV block
//! only, `q_act` arrival keeps that head's emitting queries (rotated) and log-sum-exp, and once
//! both are in, M_t is built over every camera's visual keys.
//!
//! Data flow: [`ActionAttention::keys`] and [`ActionAttention::queries`] fill an attempt's
//! [`SlotAttention`] in whichever order the frames come; each returns whether M_t can now be built,
//! and [`ActionAttention::map`] builds it into the slot. Buffers are sized at start-up from the
//! limits, so nothing allocates per step; a RoPE table is built once per (head_dim, base) the VLA
//! uses.

use ipc_schemas::validate::{
    finite_k_head, finite_q_head, validate_k_vis_layout, validate_q_act_layout, Expect, FrameError,
    Limits,
};
use ipc_schemas::{CameraTokens, Dtype, KVisHeader, QActHeader, RopeStyle, MAX_CAMERAS};

use crate::kernels::attention::{
    one_head, prepare_keys, targeted_attention, AttentionError, Heads, Inputs, PrepareError,
    Scratch, Shape,
};
use crate::kernels::convert::{to_f32, ConvertError};
use crate::kernels::rope::{RopeError, RopeTable};

/// The two frames the attention monitor reads, alike to the monitor: which join part each
/// fills, how it validates, and which [`ActionAttention`] call takes it.
pub trait AttentionFrame {
    /// Bit of `join::part` the frame fills.
    const PART: u8;
    /// Fault kind counted when the attender refuses it.
    const FAULT: &'static str;
    fn common(&self) -> &ipc_schemas::Common;
    fn layer(&self) -> u32;
    /// Validates the frame and hands its sections to the attender; Ok(whether M_t can now be
    /// built), or the frame's validation error.
    fn feed(
        &self,
        payload: &[u8],
        check: (&Limits, &Expect),
        att: &mut ActionAttention,
        slot: &mut SlotAttention,
    ) -> Result<Result<bool, ActionAttentionError>, FrameError>;
}

/// Both frames implement [`AttentionFrame`] the same way, differing only in their part, fault
/// kind, validator and attender calls. The validator checks the layout; the finiteness of the
/// tensor is checked for the head the attender reads only (one of 32 on openvla: 4 MB of keys
/// that nothing reads need not be read), so a NaN elsewhere in the frame changes nothing vigil
/// computes and is not a fault.
macro_rules! attention_frame {
    ($header:ty, $part:ident, $fault:literal, $validate:ident, $check:ident, $take:ident) => {
        impl AttentionFrame for $header {
            const PART: u8 = super::join::part::$part;
            const FAULT: &'static str = $fault;
            fn common(&self) -> &ipc_schemas::Common {
                &self.common
            }
            fn layer(&self) -> u32 {
                self.layer
            }
            fn feed(
                &self,
                payload: &[u8],
                (limits, expect): (&Limits, &Expect),
                att: &mut ActionAttention,
                slot: &mut SlotAttention,
            ) -> Result<Result<bool, ActionAttentionError>, FrameError> {
                let secs = $validate(self, payload, limits, expect)?;
                if let Err(e) = att.$check(self, &secs)? {
                    return Ok(Err(e));
                }
                Ok(att.$take(slot, self, secs))
            }
        }
    };
}

attention_frame!(
    KVisHeader,
    K_VIS,
    "keys",
    validate_k_vis_layout,
    check_keys,
    keys
);
attention_frame!(
    QActHeader,
    Q_ACT,
    "queries",
    validate_q_act_layout,
    check_queries,
    queries
);

/// Why an attempt's attention could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ActionAttentionError {
    #[error("{what} = {got} exceeds the sidecar's limit {limit}")]
    Limit {
        what: &'static str,
        got: usize,
        limit: usize,
    },
    #[error("head {head} does not exist: the layer has {n_heads} query heads")]
    Head { head: usize, n_heads: usize },
    #[error("k_vis has {n_kv_heads} KV heads and no query head count is known yet (attention.toml without n_heads, no q_act seen)")]
    UnknownGroups { n_kv_heads: usize },
    #[error("q_act has {got} query heads, the keys were prepared for {want}")]
    HeadsChanged { got: usize, want: usize },
    #[error("k_vis and q_act disagree on head_dim: {keys} / {queries}")]
    HeadDim { keys: usize, queries: usize },
    #[error("bad {0} code")]
    Code(&'static str),
    #[error("a position is negative or beyond the RoPE table")]
    Position,
    #[error("k_vis: {0}")]
    Keys(#[from] PrepareError),
    #[error("q_act: {0}")]
    Convert(#[from] ConvertError),
    #[error("RoPE: {0}")]
    Rope(#[from] RopeError),
    #[error("attention: {0}")]
    Attention(#[from] AttentionError),
    #[error("M_t is not finite")]
    NotFinite,
}

#[derive(Clone, Copy, Debug)]
struct KeysMeta {
    n_vis: usize,
    head_dim: usize,
    n_kv_heads: usize,
    /// The query heads the KV head was chosen for; None when any count maps to it (one KV
    /// head) and none was known.
    n_heads: Option<usize>,
}

#[derive(Clone, Copy, Debug)]
struct QueriesMeta {
    n_act: usize,
    n_heads: usize,
    head_dim: usize,
    scale: f32,
    lse: bool,
}

/// One attempt's keys, queries and map.
pub struct SlotAttention {
    kt: Vec<f32>,
    q: Vec<f32>,
    lse: Vec<f32>,
    map: Vec<f32>,
    keys: Option<KeysMeta>,
    queries: Option<QueriesMeta>,
    /// The K block's camera table (where each camera's grid starts in M_t).
    pub cameras: [CameraTokens; MAX_CAMERAS],
    pub n_cameras: usize,
    /// n_vis once M_t is built; M_t is `map()`.
    built: Option<usize>,
    /// The vision share, when the log-sum-exp came.
    pub share: Option<f32>,
}

impl SlotAttention {
    pub fn new(limits: &Limits) -> SlotAttention {
        let (vis, hd, act) = (
            limits.max_vis as usize,
            limits.max_head_dim as usize,
            limits.max_act as usize,
        );
        SlotAttention {
            kt: vec![0.0; vis * hd],
            q: vec![0.0; act * hd],
            lse: vec![0.0; act],
            map: vec![0.0; vis],
            keys: None,
            queries: None,
            cameras: [CameraTokens::default(); MAX_CAMERAS],
            n_cameras: 0,
            built: None,
            share: None,
        }
    }

    pub fn clear(&mut self) {
        (self.keys, self.queries, self.built, self.share) = (None, None, None, None);
        self.n_cameras = 0;
    }

    /// M_t over all cameras' visual keys, once built.
    pub fn map(&self) -> Option<&[f32]> {
        self.built.map(|n| &self.map[..n])
    }

    /// Whether keys and queries are both in and M_t is not built yet.
    pub fn ready(&self) -> bool {
        self.keys.is_some() && self.queries.is_some() && self.built.is_none()
    }
}

/// What the monitor shares across attempts: the chosen head, the RoPE table, the scores
/// scratch and a positions buffer.
pub struct ActionAttention {
    pub head: usize,
    /// Query heads of the layer: from `attention.toml`, else learnt from the first `q_act`.
    n_heads: Option<usize>,
    limits: Limits,
    rope: Option<(usize, u32, RopeTable)>,
    scratch: Scratch,
    positions: Vec<i32>,
}

fn limit(what: &'static str, got: usize, limit: u32) -> Result<(), ActionAttentionError> {
    if got > limit as usize {
        return Err(ActionAttentionError::Limit {
            what,
            got,
            limit: limit as usize,
        });
    }
    Ok(())
}

impl ActionAttention {
    pub fn new(head: usize, n_heads: Option<usize>, limits: &Limits) -> ActionAttention {
        let (vis, act) = (limits.max_vis as usize, limits.max_act as usize);
        ActionAttention {
            head,
            n_heads,
            limits: *limits,
            rope: None,
            scratch: Scratch::new(act, vis),
            positions: vec![0; vis.max(act)],
        }
    }

    /// Copies `n` i32 positions out of `bytes` (the frame's section may sit at any address).
    fn read_positions(&mut self, bytes: &[u8], n: usize) -> Result<&[i32], ActionAttentionError> {
        if bytes.len() != n * 4 || n > self.positions.len() {
            return Err(ActionAttentionError::Position);
        }
        for (p, b) in self.positions.iter_mut().zip(bytes.chunks_exact(4)) {
            *p = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        }
        Ok(&self.positions[..n])
    }

    /// Builds the RoPE table for (`head_dim`, `base`) unless it is the one kept (once per
    /// model: a VLA's layers share one).
    fn ensure_table(&mut self, head_dim: usize, base: f32) -> Result<(), ActionAttentionError> {
        let key = (head_dim, base.to_bits());
        if self.rope.as_ref().is_none_or(|(d, b, _)| (*d, *b) != key) {
            let positions = self.limits.max_tokens as usize + 1;
            self.rope = Some((head_dim, key.1, RopeTable::new(head_dim, base, positions)?));
        }
        Ok(())
    }

    /// The kept table with `style`, when the VLA left rotation to vigil.
    fn rope(&self, style: Option<RopeStyle>) -> Option<(&RopeTable, RopeStyle)> {
        style.and_then(|s| self.rope.as_ref().map(|(_, _, t)| (t, s)))
    }

    fn style(applied: u32, code: u32) -> Result<Option<RopeStyle>, ActionAttentionError> {
        match applied {
            0 => RopeStyle::try_from(code)
                .map(Some)
                .map_err(|_| ActionAttentionError::Code("rope_style")),
            _ => Ok(None),
        }
    }

    /// The query heads of the layer, for keys of `n_kv` KV heads, with the chosen head among
    /// them.
    fn query_heads(&self, n_kv: usize) -> Result<usize, ActionAttentionError> {
        let n_heads = match self.n_heads {
            Some(n) => n,
            // Every query head reads the one KV head.
            None if n_kv == 1 => self.head + 1,
            None => return Err(ActionAttentionError::UnknownGroups { n_kv_heads: n_kv }),
        };
        if self.head >= n_heads {
            return Err(ActionAttentionError::Head {
                head: self.head,
                n_heads,
            });
        }
        Ok(n_heads)
    }

    /// The finiteness of the KV head [`Self::keys`] reads (head h reads KV head
    /// h / (n_heads / n_kv_heads)); the inner error when it cannot tell which.
    pub fn check_keys(
        &self,
        h: &KVisHeader,
        (k, _): &(&[u8], &[u8]),
    ) -> Result<Result<(), ActionAttentionError>, FrameError> {
        let n_kv = h.n_kv_heads as usize;
        let n_heads = match self.query_heads(n_kv) {
            Ok(n) => n,
            Err(e) => return Ok(Err(e)),
        };
        if n_kv == 0 || !n_heads.is_multiple_of(n_kv) {
            return Ok(Err(AttentionError::Groups {
                n_heads,
                n_kv_heads: n_kv,
            }
            .into()));
        }
        finite_k_head(h, k, self.head / (n_heads / n_kv)).map(Ok)
    }

    /// The finiteness of the chosen head's queries, which [`Self::queries`] reads.
    pub fn check_queries(
        &self,
        h: &QActHeader,
        [q, _, _]: &[&[u8]; 3],
    ) -> Result<Result<(), ActionAttentionError>, FrameError> {
        if self.head >= h.n_heads as usize {
            return Ok(Err(ActionAttentionError::Head {
                head: self.head,
                n_heads: h.n_heads as usize,
            }));
        }
        finite_q_head(h, q, self.head).map(Ok)
    }

    /// Files a validated `k_vis` (K bytes, position bytes) into `slot`; true when M_t can be
    /// built now.
    pub fn keys(
        &mut self,
        slot: &mut SlotAttention,
        h: &KVisHeader,
        (k, pos): (&[u8], &[u8]),
    ) -> Result<bool, ActionAttentionError> {
        let (n_vis, d, n_kv) = (h.n_vis as usize, h.head_dim as usize, h.n_kv_heads as usize);
        limit("n_vis", n_vis, self.limits.max_vis)?;
        limit("head_dim", d, self.limits.max_head_dim)?;
        let n_heads = self.query_heads(n_kv)?;
        let dtype =
            Dtype::try_from(h.dtype).map_err(|_| ActionAttentionError::Code("k_vis dtype"))?;
        let style = Self::style(h.rope_applied, h.rope_style)?;
        if style.is_some() {
            self.ensure_table(d, h.rope_base)?;
        }
        self.read_positions(pos, n_vis)?;
        let shape = Shape {
            n_act: 0,
            n_heads,
            n_kv_heads: n_kv,
            head_dim: d,
            n_vis,
        };
        prepare_keys(
            shape,
            Heads::One(self.head),
            k,
            dtype,
            &self.positions[..n_vis],
            self.rope(style),
            &mut slot.kt[..d * n_vis],
        )?;
        let n_cam = (h.n_cameras as usize).min(MAX_CAMERAS);
        slot.cameras[..n_cam].copy_from_slice(&h.cameras[..n_cam]);
        slot.n_cameras = n_cam;
        slot.keys = Some(KeysMeta {
            n_vis,
            head_dim: d,
            n_kv_heads: n_kv,
            n_heads: self.n_heads,
        });
        Ok(slot.ready())
    }

    /// Files a validated `q_act` (Q, position and log-sum-exp bytes; the last empty when
    /// absent) into `slot`: the chosen head's queries, rotated, and its log-sum-exp. True when
    /// M_t can be built now.
    pub fn queries(
        &mut self,
        slot: &mut SlotAttention,
        h: &QActHeader,
        [q, pos, lse]: [&[u8]; 3],
    ) -> Result<bool, ActionAttentionError> {
        let (n_act, n_heads, d) = (h.n_act as usize, h.n_heads as usize, h.head_dim as usize);
        limit("n_act", n_act, self.limits.max_act)?;
        limit("head_dim", d, self.limits.max_head_dim)?;
        if self.head >= n_heads {
            return Err(ActionAttentionError::Head {
                head: self.head,
                n_heads,
            });
        }
        match self.n_heads {
            Some(want) if want != n_heads => {
                return Err(ActionAttentionError::HeadsChanged { got: n_heads, want })
            }
            Some(_) => {}
            None => self.n_heads = Some(n_heads),
        }
        let dtype =
            Dtype::try_from(h.dtype).map_err(|_| ActionAttentionError::Code("q_act dtype"))?;
        let es = dtype.size();
        let style = Self::style(h.rope_applied, h.rope_style)?;
        if style.is_some() {
            self.ensure_table(d, h.rope_base)?;
        }
        self.read_positions(pos, n_act)?;
        let row = d * es;
        for a in 0..n_act {
            let at = (a * n_heads + self.head) * row;
            let src = q.get(at..at + row).ok_or(ActionAttentionError::Position)?;
            let dst = &mut slot.q[a * d..(a + 1) * d];
            to_f32(src, dtype, dst)?;
            if let Some((table, s)) = self.rope(style) {
                table.rotate_head(dst, self.positions[a], s)?;
            }
        }
        let has_lse = !lse.is_empty();
        if has_lse {
            for a in 0..n_act {
                let at = (a * n_heads + self.head) * 4;
                let b = lse.get(at..at + 4).ok_or(ActionAttentionError::Position)?;
                slot.lse[a] = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        slot.queries = Some(QueriesMeta {
            n_act,
            n_heads,
            head_dim: d,
            scale: h.softmax_scale,
            lse: has_lse,
        });
        Ok(slot.ready())
    }

    /// Builds M_t in `slot` from its keys and queries (call when [`SlotAttention::ready`]).
    pub fn map(&mut self, slot: &mut SlotAttention) -> Result<(), ActionAttentionError> {
        let (Some(k), Some(q)) = (slot.keys, slot.queries) else {
            return Ok(());
        };
        if k.head_dim != q.head_dim {
            return Err(ActionAttentionError::HeadDim {
                keys: k.head_dim,
                queries: q.head_dim,
            });
        }
        if let Some(want) = k.n_heads.filter(|&n| n != q.n_heads) {
            return Err(ActionAttentionError::HeadsChanged {
                got: q.n_heads,
                want,
            });
        }
        let shape = Shape {
            n_act: q.n_act,
            n_heads: q.n_heads,
            n_kv_heads: k.n_kv_heads,
            head_dim: k.head_dim,
            n_vis: k.n_vis,
        };
        if k.n_kv_heads == 0 || q.n_heads % k.n_kv_heads != 0 {
            return Err(AttentionError::Groups {
                n_heads: q.n_heads,
                n_kv_heads: k.n_kv_heads,
            }
            .into());
        }
        let (d, n_vis, n_act) = (k.head_dim, k.n_vis, q.n_act);
        let inputs = Inputs {
            shape: one_head(shape),
            q: &slot.q[..n_act * d],
            kt: &slot.kt[..d * n_vis],
            scale: q.scale,
            heads: Heads::One(0),
            lse: q.lse.then_some(&slot.lse[..n_act]),
        };
        let share = targeted_attention(&inputs, &mut self.scratch, &mut slot.map[..n_vis])?;
        if !slot.map[..n_vis].iter().all(|m| m.is_finite()) {
            return Err(ActionAttentionError::NotFinite);
        }
        slot.share = share;
        slot.built = Some(n_vis);
        Ok(())
    }
}
