//! Validation of the VLA frames: `hidden`, `k_vis`, `q_act`, `action`, `context`.

use super::*;

/// `hidden`: N × D tensor of `dtype`.
pub fn validate_hidden(
    h: &HiddenHeader,
    payload: &[u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<Dtype, FrameError> {
    identity(&h.common, payload, expect, true)?;
    payload_limit(payload, limits)?;
    at_most("layer", h.layer, limits.max_layer)?;
    let dtype = Dtype::try_from(h.dtype)?;
    let n = dim("n_tokens", h.n_tokens, limits.max_tokens)?;
    let d = dim("dim", h.dim, limits.max_dim)?;
    let pooled = flag("pooled", h.pooled)?;
    if pooled && n != 1 {
        return Err(FrameError::Invalid {
            field: "n_tokens",
            value: n,
            why: "a pooled frame has one row",
        });
    }
    let bound = if pooled {
        limits.max_tokens
    } else {
        h.n_tokens
    };
    range("visual", &h.visual, bound)?;
    range("text", &h.text, bound)?;
    range("action", &h.action, bound)?;
    if pooled {
        range("pooled_range", &h.pooled_range, limits.max_tokens)?;
    }
    exact_len(payload, n * d * dtype.size() as u64)?;
    finite_bytes("hidden", dtype, payload)?;
    Ok(dtype)
}

/// `k_vis`: K [n_vis, n_kv_heads, head_dim] then i32 positions; every key finite.
pub fn validate_k_vis<'a>(
    h: &KVisHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<(&'a [u8], &'a [u8]), FrameError> {
    let (k, pos) = validate_k_vis_layout(h, payload, limits, expect)?;
    finite_bytes("k", Dtype::try_from(h.dtype)?, k)?;
    Ok((k, pos))
}

/// `k_vis` as [`validate_k_vis`] without the finiteness of K: for a reader that uses some KV
/// heads only and checks those with [`finite_k_head`] (the sidecar reads one of 32).
pub fn validate_k_vis_layout<'a>(
    h: &KVisHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<(&'a [u8], &'a [u8]), FrameError> {
    identity(&h.common, payload, expect, true)?;
    payload_limit(payload, limits)?;
    at_most("layer", h.layer, limits.max_layer)?;
    let dtype = Dtype::try_from(h.dtype)?;
    let heads = dim("n_kv_heads", h.n_kv_heads, limits.max_heads)?;
    let hd = dim("head_dim", h.head_dim, limits.max_head_dim)?;
    if hd % 2 != 0 {
        return Err(FrameError::Invalid {
            field: "head_dim",
            value: hd,
            why: "RoPE needs an even head_dim",
        });
    }
    let n_vis = dim("n_vis", h.n_vis, limits.max_vis)?;
    dim("n_cameras", h.n_cameras, MAX_CAMERAS as u32)?;
    rope(h.rope_applied, h.rope_style, h.rope_base)?;
    let mut covered = 0u64;
    for (i, c) in h.cameras.iter().enumerate().take(h.n_cameras as usize) {
        let cells = dim("grid_rows", c.grid_rows, limits.max_grid)?
            * dim("grid_cols", c.grid_cols, limits.max_grid)?;
        if u64::from(c.first_vis) != covered {
            return Err(FrameError::Invalid {
                field: "cameras.first_vis",
                value: i as u64,
                why: "camera blocks must be contiguous, in table order",
            });
        }
        covered += cells;
    }
    if covered != n_vis {
        return Err(FrameError::Invalid {
            field: "n_vis",
            value: n_vis,
            why: "does not equal the cameras' patch counts",
        });
    }
    let k_len = n_vis * heads * hd * dtype.size() as u64;
    let [k, pos] = sections(
        payload,
        [
            Section {
                name: "k",
                offset: h.k_offset,
                len: h.k_bytes,
                expected_len: k_len,
                align: dtype.size() as u64,
            },
            Section {
                name: "positions",
                offset: h.pos_offset,
                len: h.pos_bytes,
                expected_len: n_vis * 4,
                align: 4,
            },
        ],
    )?;
    positions(pos)?;
    Ok((k, pos))
}

/// Every key of KV head `kv` in a layout-checked `k_vis`'s K section is finite.
pub fn finite_k_head(h: &KVisHeader, k: &[u8], kv: usize) -> Result<(), FrameError> {
    let rows = h.n_vis as usize;
    finite_head(
        ("k", "n_kv_heads"),
        h.dtype,
        k,
        (rows, h.n_kv_heads, h.head_dim),
        kv,
    )
}

/// One head's rows of a [rows, heads, head_dim] section (named, with the header field that
/// counts its heads) are finite.
fn finite_head(
    (section, field): (&'static str, &'static str),
    dtype: u32,
    bytes: &[u8],
    (rows, heads, hd): (usize, u32, u32),
    head: usize,
) -> R {
    let (heads, hd) = (heads as usize, hd as usize);
    if head >= heads {
        return Err(FrameError::Invalid {
            field,
            value: heads as u64,
            why: "the head checked does not exist",
        });
    }
    let runs = (rows, heads * hd, head * hd, hd);
    finite_runs(section, Dtype::try_from(dtype)?, bytes, runs)
}

pub(crate) fn rope(applied: u32, style: u32, base: f32) -> R {
    RopeStyle::try_from(style)?;
    let applied = flag("rope_applied", applied)?;
    if !(applied || base.is_finite() && base > 1.0) {
        return Err(FrameError::Invalid {
            field: "rope_base",
            value: base.to_bits().into(),
            why: "must be finite and > 1 (value is f32 bits)",
        });
    }
    Ok(())
}

pub(crate) fn positions(pos: &[u8]) -> R {
    match pos
        .chunks_exact(4)
        .position(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) < 0)
    {
        Some(index) => Err(FrameError::Invalid {
            field: "positions",
            value: index as u64,
            why: "negative position id (value is its index)",
        }),
        None => Ok(()),
    }
}

/// `q_act`: Q [n_act, n_heads, head_dim], i32 positions, optional f32 log-sum-exp; every
/// query finite.
pub fn validate_q_act<'a>(
    h: &QActHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<[&'a [u8]; 3], FrameError> {
    let secs = validate_q_act_layout(h, payload, limits, expect)?;
    finite_bytes("q", Dtype::try_from(h.dtype)?, secs[0])?;
    Ok(secs)
}

/// `q_act` as [`validate_q_act`] without the finiteness of Q (positions and the log-sum-exp
/// are checked): for a reader that uses some heads only and checks those with
/// [`finite_q_head`].
pub fn validate_q_act_layout<'a>(
    h: &QActHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<[&'a [u8]; 3], FrameError> {
    identity(&h.common, payload, expect, true)?;
    payload_limit(payload, limits)?;
    at_most("layer", h.layer, limits.max_layer)?;
    let dtype = Dtype::try_from(h.dtype)?;
    let heads = dim("n_heads", h.n_heads, limits.max_heads)?;
    let hd = dim("head_dim", h.head_dim, limits.max_head_dim)?;
    if hd % 2 != 0 {
        return Err(FrameError::Invalid {
            field: "head_dim",
            value: hd,
            why: "RoPE needs an even head_dim",
        });
    }
    let n_act = dim("n_act", h.n_act, limits.max_act)?;
    rope(h.rope_applied, h.rope_style, h.rope_base)?;
    if !(h.softmax_scale.is_finite() && h.softmax_scale > 0.0) {
        return Err(FrameError::Invalid {
            field: "softmax_scale",
            value: h.softmax_scale.to_bits().into(),
            why: "must be finite and > 0 (value is f32 bits)",
        });
    }
    let lse = flag("lse_present", h.lse_present)?;
    let lse_len = if lse { n_act * heads * 4 } else { 0 };
    let secs = sections(
        payload,
        [
            Section {
                name: "q",
                offset: h.q_offset,
                len: h.q_bytes,
                expected_len: n_act * heads * hd * dtype.size() as u64,
                align: dtype.size() as u64,
            },
            Section {
                name: "positions",
                offset: h.pos_offset,
                len: h.pos_bytes,
                expected_len: n_act * 4,
                align: 4,
            },
            Section {
                name: "lse",
                offset: if lse { h.lse_offset } else { 0 },
                len: h.lse_bytes,
                expected_len: lse_len,
                align: 4,
            },
        ],
    )?;
    positions(secs[1])?;
    finite_bytes("lse", Dtype::F32, secs[2])?;
    Ok(secs)
}

/// Every query of head `head` in a layout-checked `q_act`'s Q section is finite.
pub fn finite_q_head(h: &QActHeader, q: &[u8], head: usize) -> Result<(), FrameError> {
    let rows = h.n_act as usize;
    finite_head(
        ("q", "n_heads"),
        h.dtype,
        q,
        (rows, h.n_heads, h.head_dim),
        head,
    )
}

/// `action`: H × d_a f32, optional H × d_a f32 entropy.
pub fn validate_action<'a>(
    h: &ActionHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<[&'a [u8]; 2], FrameError> {
    identity(&h.common, payload, expect, true)?;
    payload_limit(payload, limits)?;
    let rows = dim("chunk_len", h.chunk_len, limits.max_chunk)?;
    dim("exec_horizon", h.exec_horizon, h.chunk_len)?;
    let d = dim("action_dim", h.action_dim, MAX_ACTION_DIM as u32)?;
    ActionSpace::try_from(h.action_space)?;
    if Dtype::try_from(h.dtype)? != Dtype::F32 {
        return Err(FrameError::Invalid {
            field: "dtype",
            value: h.dtype.into(),
            why: "actions must be f32",
        });
    }
    if h.control_period_ns == 0 {
        return Err(FrameError::ZeroDim {
            field: "control_period_ns",
        });
    }
    let ent = flag("entropy_present", h.entropy_present)?;
    let secs = sections(
        payload,
        [
            Section {
                name: "actions",
                offset: h.actions_offset,
                len: h.actions_bytes,
                expected_len: rows * d * 4,
                align: 4,
            },
            Section {
                name: "entropy",
                offset: if ent { h.entropy_offset } else { 0 },
                len: h.entropy_bytes,
                expected_len: if ent { rows * d * 4 } else { 0 },
                align: 4,
            },
        ],
    )?;
    finite_bytes("actions", Dtype::F32, secs[0])?;
    finite_bytes("entropy", Dtype::F32, secs[1])?;
    Ok(secs)
}

/// `context`: decoding block, cameras, objects, optional per-camera target masks.
pub fn validate_context<'a>(
    h: &ContextHeader,
    payload: &'a [u8],
    limits: &Limits,
    expect: &Expect,
) -> Result<&'a [u8], FrameError> {
    identity(&h.common, payload, expect, false)?;
    payload_limit(payload, limits)?;
    let dec = &h.decoding;
    let d = dim("decoding.action_dim", dec.action_dim, MAX_ACTION_DIM as u32)? as usize;
    ActionSpace::try_from(dec.action_space)?;
    RotationRepr::try_from(dec.rotation_repr)?;
    DeltaFrame::try_from(dec.delta_frame)?;
    finite(
        "decoding",
        &[
            dec.translation_scale_m,
            dec.rotation_scale_rad,
            dec.gripper_threshold,
            dec.gripper_sign,
        ],
    )?;
    finite("decoding.low", &dec.low[..d])?;
    finite("decoding.high", &dec.high[..d])?;
    if dec.gripper_index < -1 || dec.gripper_index >= d as i32 {
        return Err(FrameError::Invalid {
            field: "decoding.gripper_index",
            value: dec.gripper_index as u64,
            why: "must be -1 or a valid dim",
        });
    }
    if dec.gripper_index >= 0 && dec.gripper_sign.abs() != 1.0 {
        return Err(FrameError::Invalid {
            field: "decoding.gripper_sign",
            value: dec.gripper_sign.to_bits().into(),
            why: "must be +1 or -1",
        });
    }
    if dec.translation_index as usize + 3 > d {
        return Err(FrameError::Invalid {
            field: "decoding.translation_index",
            value: dec.translation_index.into(),
            why: "three translation dims must fit",
        });
    }
    for i in 0..d {
        match dec.unnormalize_mask[i] {
            0 => {}
            1 if dec.low[i] < dec.high[i] => {}
            1 => {
                return Err(FrameError::Invalid {
                    field: "decoding.low",
                    value: i as u64,
                    why: "low must be below high (value is the dim)",
                })
            }
            v => {
                return Err(FrameError::Invalid {
                    field: "decoding.unnormalize_mask",
                    value: v.into(),
                    why: "must be 0 or 1",
                })
            }
        }
    }
    at_most("n_cameras", h.n_cameras, MAX_CAMERAS as u32)?;
    at_most("n_objects", h.n_objects, MAX_OBJECTS as u32)?;
    let mut cells = 0u64;
    for c in h.cameras.iter().take(h.n_cameras as usize) {
        CameraMount::try_from(c.mount)?;
        CameraConvention::try_from(c.convention)?;
        for (field, v) in [
            ("image_width", c.image_width),
            ("image_height", c.image_height),
            ("model_width", c.model_width),
            ("model_height", c.model_height),
            ("patch_size", c.patch_size),
        ] {
            dim(field, v, 1 << 16)?;
        }
        cells += dim("grid_rows", c.grid_rows, limits.max_grid)?
            * dim("grid_cols", c.grid_cols, limits.max_grid)?;
        finite("camera.intrinsics", &[c.fx, c.fy, c.cx, c.cy])?;
        if c.fx <= 0.0 || c.fy <= 0.0 {
            return Err(FrameError::Invalid {
                field: "camera.fx",
                value: c.camera_index.into(),
                why: "focal lengths must be > 0 (value is the camera)",
            });
        }
        finite("camera.distortion", &c.distortion)?;
        finite("camera.affine", &c.affine)?;
        pose("camera.pose", &c.pose)?;
    }
    for o in h.objects.iter().take(h.n_objects as usize) {
        ObjectKind::try_from(o.kind)?;
        finite("object.center", &o.center)?;
        finite("object.half_extent", &o.half_extent)?;
    }
    let expected = if h.mask_bytes == 0 { 0 } else { cells };
    let [mask] = sections(
        payload,
        [Section {
            name: "mask",
            offset: h.mask_offset,
            len: h.mask_bytes,
            expected_len: expected,
            align: 1,
        }],
    )?;
    if let Some(index) = mask.iter().position(|&m| m > 1) {
        return Err(FrameError::Invalid {
            field: "mask",
            value: index as u64,
            why: "mask cells must be 0 or 1 (value is the index)",
        });
    }
    Ok(mask)
}
