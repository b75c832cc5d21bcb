//! A frame's payload as named tensors in their native dtype: validation first (any `model_id`
//! is accepted — the recorder logs every model), then one section per part the header
//! describes (`hidden`; `k` and `positions`; `q`, `positions`, `lse`; `actions`, `entropy`;
//! `masks`; one grid per camera; `chunk`; `trace`; raw `histograms`). Borrowed, on the stack.

use ipc_schemas::validate::*;
use ipc_schemas::*;

/// A tensor section of a payload, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct TensorRef<'a> {
    pub name: &'static str,
    pub dtype: &'static str,
    pub shape: [u64; 3],
    pub rank: usize,
    pub data: &'a [u8],
}

/// The tensors of one frame (at most [`Tensors::MAX`]), kept on the stack.
#[derive(Clone, Copy, Debug, Default)]
pub struct Tensors<'a> {
    items: [Option<TensorRef<'a>>; Tensors::MAX],
}

impl<'a> Tensors<'a> {
    /// Most sections a frame has (an attention map with 4 cameras).
    pub const MAX: usize = 4;

    fn push(&mut self, t: TensorRef<'a>) {
        if let Some(slot) = self.items.iter_mut().find(|s| s.is_none()) {
            *slot = Some(t);
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = &TensorRef<'a>> {
        self.items.iter().flatten()
    }

    pub fn is_empty(&self) -> bool {
        self.items[0].is_none()
    }
}

fn tensor<'a>(
    name: &'static str,
    dtype: &'static str,
    shape: &[u64],
    data: &'a [u8],
) -> TensorRef<'a> {
    let mut s = [0; 3];
    s[..shape.len()].copy_from_slice(shape);
    TensorRef {
        name,
        dtype,
        shape: s,
        rank: shape.len(),
        data,
    }
}

fn read<H: bytemuck::Pod>(header: &[u8]) -> Result<H, FrameError> {
    bytemuck::try_pod_read_unaligned(header).map_err(|_| FrameError::Invalid {
        field: "header",
        value: header.len() as u64,
        why: "header size does not match the signal",
    })
}

fn dtype_name(code: u32) -> &'static str {
    Dtype::try_from(code).map_or("u8", Dtype::as_str)
}

fn section(payload: &[u8], offset: u64, len: u64) -> &[u8] {
    usize::try_from(offset)
        .ok()
        .zip(usize::try_from(len).ok())
        .and_then(|(o, l)| payload.get(o..o.checked_add(l)?))
        .unwrap_or(&[])
}

/// Validates a frame (any `model_id` is accepted) and names its payload's sections.
pub fn frame_tensors<'a>(
    signal: Signal,
    header: &[u8],
    payload: &'a [u8],
    limits: &Limits,
    source: Option<Source>,
) -> Result<Tensors<'a>, FrameError> {
    let expect = Expect {
        source,
        model_id: None,
    };
    let mut t = Tensors::default();
    let u = |v: u32| u64::from(v);
    match signal {
        Signal::Hidden => {
            let h: HiddenHeader = read(header)?;
            let dt = validate_hidden(&h, payload, limits, &expect)?;
            t.push(tensor(
                "hidden",
                dt.as_str(),
                &[u(h.n_tokens), u(h.dim)],
                payload,
            ));
        }
        Signal::KVis => {
            let h: KVisHeader = read(header)?;
            let (k, pos) = validate_k_vis(&h, payload, limits, &expect)?;
            let shape = [u(h.n_vis), u(h.n_kv_heads), u(h.head_dim)];
            t.push(tensor("k", dtype_name(h.dtype), &shape, k));
            t.push(tensor("positions", "i32", &[u(h.n_vis)], pos));
        }
        Signal::QAct => {
            let h: QActHeader = read(header)?;
            let [q, pos, lse] = validate_q_act(&h, payload, limits, &expect)?;
            let shape = [u(h.n_act), u(h.n_heads), u(h.head_dim)];
            t.push(tensor("q", dtype_name(h.dtype), &shape, q));
            t.push(tensor("positions", "i32", &[u(h.n_act)], pos));
            if !lse.is_empty() {
                t.push(tensor("lse", "f32", &[u(h.n_act), u(h.n_heads)], lse));
            }
        }
        Signal::Action => {
            let h: ActionHeader = read(header)?;
            let [actions, entropy] = validate_action(&h, payload, limits, &expect)?;
            let shape = [u(h.chunk_len), u(h.action_dim)];
            t.push(tensor("actions", "f32", &shape, actions));
            if !entropy.is_empty() {
                t.push(tensor("entropy", "f32", &shape, entropy));
            }
        }
        Signal::Context => {
            let h: ContextHeader = read(header)?;
            let masks = validate_context(&h, payload, limits, &expect)?;
            if !masks.is_empty() {
                t.push(tensor("masks", "u8", &[masks.len() as u64], masks));
            }
        }
        Signal::AttentionMap => {
            let h: AttentionMapHeader = read(header)?;
            validate_raw(signal, header, payload, limits, &expect)?;
            const NAMES: [&str; 4] = ["camera0", "camera1", "camera2", "camera3"];
            for (c, name) in h.cameras.iter().take(h.n_cameras as usize).zip(NAMES) {
                let grid = section(payload, c.offset, c.bytes);
                t.push(tensor(name, "f32", &[u(c.rows), u(c.cols)], grid));
            }
        }
        Signal::Command => {
            let h: CommandHeader = read(header)?;
            validate_raw(signal, header, payload, limits, &expect)?;
            t.push(tensor(
                "chunk",
                "f32",
                &[u(h.chunk_len), u(h.action_dim)],
                payload,
            ));
        }
        Signal::Trace => {
            let h: TraceHeader = read(header)?;
            validate_raw(signal, header, payload, limits, &expect)?;
            t.push(tensor("trace", "f32", &[u(h.length), 2], payload));
        }
        Signal::Stats => {
            validate_raw(signal, header, payload, limits, &expect)?;
            if !payload.is_empty() {
                t.push(tensor("histograms", "u8", &[payload.len() as u64], payload));
            }
        }
        _ => validate_raw(signal, header, payload, limits, &expect)?,
    }
    Ok(t)
}
