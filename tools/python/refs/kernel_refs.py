"""Reference cases for vigil's numerical kernels, from outside implementations where one exists.

    python tools/python/refs/kernel_refs.py OUTDIR

writes eight JSON files, each `{"cases": [...]}`, that tests/suite/kernel_refs.rs reads and compares
against the Rust kernels. Per file, which references are independent (an outside library
computes them) and which transcribe the spec (docs/MONITORS.md §1–2 in numpy, written apart from the
Rust code but by us, so a misreading of the spec shared by both would not show):

- `frames.json` (geometry.rs): vectors and points moved by xyzw-quaternion poses: R v, R^-1 v,
  T_base<-frame p and its inverse. Independent: scipy's `Rotation`.
- `pool.json` (pool.rs): the mean of rows [start, end) of an f32/f16/bf16 tensor stored as raw
  bit patterns. Independent: numpy (f16) and ml_dtypes (bf16, round-to-nearest-even from f32)
  make the stored values; the mean is numpy's float64 `mean`.
- `decode.json` (decode.rs): OpenVLA/LIBERO action de-normalisation, the gripper-close test over
  the executed rows, the net base-frame translation and the probe distance. Transcribed: the
  de-normalisation, the gripper test and the phase-dependent distance (no package implements
  them). Independent: EE-frame deltas are rotated into the base frame by scipy's `Rotation`.
- `rope.json` (rope.rs): heads rotated at positions up to 16383, both styles. Independent: the
  rotation is onnxruntime's opset-23 `RotaryEmbedding`; its cos/sin caches, an input the op
  cannot build itself, follow HuggingFace transformers' default RoPE schedule, recomputed in
  numpy from transformers' code (not from our spec; see the RoPE section below).
- `attention.json` (attention.rs, scores.rs): targeted action-to-vision maps and vision shares,
  keys published as f32, f16 or bf16. Independent: the key `Cast` to float, RoPE, the GQA/MQA
  head gather, the scores and the softmax run in an onnxruntime graph (`Cast`,
  `RotaryEmbedding`, `Gather`, `MatMul`, `Softmax`) with the schedule of rope.json; pre-rotated
  inputs are rotated by transformers' Llama/GPT-J rotation recomputed in numpy and checked
  against the ONNX op. Transcribed: the mean over heads and queries, and the vision share from
  a given log-sum-exp.
- `projection.json` (camera.rs `project`): a base-frame point through the camera pose, pinhole
  and lens distortion to a pixel, the model-input affine and the patch. Independent:
  `cv2.projectPoints`, with T_cam<-base from scipy's `Rotation`. Transcribed: the affine, the
  in-image test and the patch index.
- `region.json` (camera.rs `region_by_radius`): the region Ω by radius. Transcribed.
- `scores.json` (camera.rs `consistency`): c_t, lift, |Ω|, the peak and the entropy of M_t on
  maps with known regions over one or two cameras, with ties, zero-mass cells and the error
  cases. Independent: the entropy (scipy.special.entr summed, 0 ln 0 = 0) and the peak's tie
  rule (numpy.argmax, the first maximum in camera then row-major order). Transcribed: c_t, lift
  and |Ω| (sums the spec defines), and which error is raised when scores cannot be computed.

Conventions shared by every file: arrays are flattened row-major; a float is written as the
Python float of a float32 value (so it parses back to that float32 exactly); every expected
value is computed from the float32-rounded inputs exactly as written, in float64 unless the
outside implementation works in float32 (onnxruntime); expected floats are then rounded to
float32. All randomness comes from `numpy.random.default_rng` with fixed seeds, so the output is
byte-for-byte deterministic.

Choices where the kernel spec leaves room:
- frames, decode, projection and scores cases keep their expected values in a nested
  `"expected"` object; pool and rope have an `"expected"` list; attention has top-level
  `expected_map` / `expected_vision_share`, and its keys as `k` (f32 values) or `k_bits` (f16 or
  bf16 bit patterns) by `k_dtype`; region has `expected_mask` / `expected_size`.
- decode: the translation/rotation scales apply to every delta dim, de-normalised or passed
  through; the gripper test uses the gripper value after the mask (never scaled), and a value
  exactly at the threshold is open; a probe distance to a ray pointing away is the JSON string
  "inf".
- quaternions: the contract promises unit quaternions and the kernels do not normalise; scipy
  does, so every case's quaternion is unit up to its float32 rounding.
- projection: a pixel is in the image when 0 <= u < width and 0 <= v < height (the same
  half-open test for the model input), consistent with patch = floor(coordinate / patch_size);
  `pixel` and `model_px` are null only behind the camera, `patch` whenever not visible.
"""

import json
import math
import sys
from pathlib import Path

import cv2
import ml_dtypes
import numpy as np
import onnx
import onnxruntime as ort
import scipy.special
from onnx import TensorProto, helper
from scipy.spatial.transform import Rotation

F32 = np.float32
F64 = np.float64


# ---------------------------------------------------------------- JSON encoding


def f32(x):
    """`x` as a float32 array: the exact values a case writes and its references start from."""
    return np.asarray(x, dtype=F32)


def floats(x):
    """A flat list of the Python floats of `x`'s float32 values."""
    return [float(v) for v in f32(x).ravel()]


def ints(x):
    return [int(v) for v in np.asarray(x).ravel()]


def write_cases(path, cases):
    with open(path, "w") as f:
        json.dump({"cases": cases}, f, allow_nan=False, separators=(",", ":"))
        f.write("\n")


# ---------------------------------------------------------------- rotations (xyzw quaternions)
# Every quaternion and frame transform goes through scipy's `Rotation`, whose quaternion order is
# x, y, z, w by default (the contract's), so no reference shares a hand-written formula with
# geometry.rs.


def rotation(q_xyzw):
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=F64))


def quat_of(r):
    """The xyzw quaternion of a scipy rotation, as float32."""
    return f32(r.as_quat())


IDENTITY_QUAT = f32([0.0, 0.0, 0.0, 1.0])


# ---------------------------------------------------------------- frames.json


def frames_case(name, seed, quat, position, n_vectors=4):
    """Random vectors and points moved by one pose T_base<-frame = (R, t): R v, R^-1 v, the
    frame-to-base point t + R v and the base-to-frame point R^-1 (v - t)."""
    v = f32(np.random.default_rng(seed).normal(0.0, 1.0, (n_vectors, 3)))
    quat, position = f32(quat), f32(position)
    r, t = rotation(quat), position.astype(F64)
    v64 = v.astype(F64)
    return {
        "name": name,
        "quat_xyzw": floats(quat),
        "position": floats(position),
        "vectors": floats(v),
        "expected": {
            "rotated": floats(r.apply(v64)),
            "inverse_rotated": floats(r.inv().apply(v64)),
            "frame_to_base": floats(t + r.apply(v64)),
            "base_to_frame": floats(r.inv().apply(v64 - t)),
        },
    }


def frames_cases():
    random = Rotation.random(3, rng=np.random.default_rng(301))
    quarter_z = Rotation.from_euler("z", 90, degrees=True)
    # LIBERO's end effector points down: half a turn about x, so w = 0.
    pointing_down = Rotation.from_euler("x", 180, degrees=True)
    tilted = Rotation.from_rotvec([0.3, -0.5, 0.8])
    return [
        frames_case("identity", 311, IDENTITY_QUAT, [0.1, -0.2, 0.3]),
        frames_case("quarter_turn_about_z", 312, quat_of(quarter_z), [0.0, 0.0, 0.0]),
        frames_case("half_turn_about_x_w0", 313, quat_of(pointing_down), [0.5, 0.0, 0.9]),
        # q and -q are the same rotation; a kernel that mixed up w's sign would rotate backwards.
        frames_case("negative_w_same_rotation", 314, -quat_of(tilted), [-0.3, 0.4, 1.1]),
        frames_case(
            "tiny_angle_1e-4_rad", 315, quat_of(Rotation.from_rotvec([1e-4, 0, 0])), [1, 2, 3]
        ),
    ] + [
        frames_case(f"random_{i}", 320 + i, quat_of(random[i]), rng_position)
        for i, rng_position in enumerate(np.random.default_rng(302).uniform(-1.0, 1.0, (3, 3)))
    ]


# ---------------------------------------------------------------- pool.json

STORAGE = {
    "f32": (F32, np.uint32),
    "f16": (np.float16, np.uint16),
    "bf16": (ml_dtypes.bfloat16, np.uint16),
}


def pool_case(name, seed, dtype, n_tokens, dim, start, end, offset=0.0):
    """Rows of N(offset, 1) stored as `dtype`; the expected value is numpy's float64 mean."""
    storage, bits = STORAGE[dtype]
    x = np.random.default_rng(seed).normal(offset, 1.0, (n_tokens, dim)).astype(F32).astype(storage)
    expected = x[start:end].astype(F64).mean(axis=0)
    return {
        "name": name,
        "dtype": dtype,
        "n_tokens": n_tokens,
        "dim": dim,
        "start": start,
        "end": end,
        "data_bits": ints(x.view(bits)),
        "expected": floats(expected),
    }


def pool_cases():
    return [
        pool_case("f32_full_range", 1, "f32", 16, 64, 0, 16),
        pool_case("f32_partial_range", 2, "f32", 20, 48, 3, 17),
        pool_case("f32_single_row", 3, "f32", 9, 32, 4, 5),
        pool_case("f32_dim37", 4, "f32", 12, 37, 2, 11),
        pool_case("f32_offset_1000_cancellation", 5, "f32", 50, 40, 0, 50, offset=1000.0),
        pool_case("f16_full_range", 6, "f16", 16, 64, 0, 16),
        pool_case("f16_partial_range", 7, "f16", 20, 48, 5, 19),
        pool_case("f16_single_row", 8, "f16", 9, 32, 8, 9),
        pool_case("f16_dim37", 9, "f16", 12, 37, 1, 12),
        pool_case("f16_big_n64_d4096", 10, "f16", 64, 4096, 0, 64),
        pool_case("bf16_full_range", 11, "bf16", 16, 64, 0, 16),
        pool_case("bf16_partial_range", 12, "bf16", 20, 48, 7, 13),
        pool_case("bf16_single_row", 13, "bf16", 9, 32, 0, 1),
        pool_case("bf16_dim37", 14, "bf16", 12, 37, 3, 9),
    ]


# ---------------------------------------------------------------- decode.json

ACTION_DIM = 7
GRIPPER_INDEX = 6
TRANSLATION_SCALE_M = 0.05
ROTATION_SCALE_RAD = 0.5
DEFAULT_MASK = (1, 1, 1, 1, 1, 1, 0)
# Percentile bounds in the style of OpenVLA's LIBERO statistics (asymmetric on purpose).
LOW = f32([-0.7454, -0.6616, -0.9375, -0.1071, -0.1994, -0.1875, -1.0])
HIGH = f32([0.9375, 0.8819, 0.9375, 0.1982, 0.3536, 0.1821, 1.0])
SYMMETRIC_LOW = f32([-0.9375, -0.8819, -0.9375, -0.1982, -0.3536, -0.1875, -1.0])
SYMMETRIC_HIGH = -SYMMETRIC_LOW
EE_ROTATION = quat_of(
    Rotation.from_rotvec(2.1 * np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))
)
EE_POINTING_DOWN = quat_of(Rotation.from_euler("xyz", [180, 0, 30], degrees=True))


def decode_actions(raw, low, high, mask, translation_scale, rotation_scale):
    """De-normalise masked dims to [low, high], pass the others through, scale the deltas."""
    x = raw.reshape(-1, ACTION_DIM).astype(F64)
    low, high = low.astype(F64), high.astype(F64)
    a = np.where(np.asarray(mask) == 1, 0.5 * (x + 1.0) * (high - low) + low, x)
    a[:, 0:3] *= F64(translation_scale)
    a[:, 3:6] *= F64(rotation_scale)
    return a


def first_closing_row(decoded, exec_horizon, threshold, sign):
    closed = sign * (decoded[:exec_horizon, GRIPPER_INDEX] - F64(threshold)) > 0
    return int(np.argmax(closed)) if closed.any() else -1


def base_frame_translations(decoded, delta_frame, ee_quat):
    t = decoded[:, 0:3]
    return rotation(ee_quat).apply(t) if delta_frame == "ee" else t


def probe_distance(p_hat, ee_position, translations, exec_horizon, close_row):
    """Distance from the probe's predicted point to the grasp point, or to the approach ray."""
    p_hat, ee_position = p_hat.astype(F64), ee_position.astype(F64)
    if close_row >= 0:
        p_close = ee_position + translations[: close_row + 1].sum(axis=0)
        return float(np.linalg.norm(p_hat - p_close))
    v = translations[:exec_horizon].sum(axis=0)
    w = p_hat - ee_position
    if np.linalg.norm(v) < 1e-9:
        return float(np.linalg.norm(w))
    if w @ v < 0:
        return math.inf
    return float(np.linalg.norm(w - (w @ v) / (v @ v) * v))


def gripper_column(schedule, rng, mask, low, high, threshold, sign):
    """Raw gripper values per row: 'o' open, 'c' closed, 't' exactly at the threshold."""
    if mask[GRIPPER_INDEX] == 1:
        assert "t" not in schedule, "'t' needs a pass-through gripper to hit the threshold exactly"
        lo, hi = F64(low[GRIPPER_INDEX]), F64(high[GRIPPER_INDEX])
        x_threshold = 2.0 * (F64(threshold) - lo) / (hi - lo) - 1.0
    else:
        x_threshold = F64(threshold)
    margin = rng.uniform(0.2, 0.6, len(schedule))
    direction = np.array([{"o": -1.0, "c": 1.0, "t": 0.0}[s] for s in schedule])
    column = f32(x_threshold + sign * direction * margin)
    assert np.all(np.abs(column) <= 1.0)
    return column


def decode_case(
    name,
    seed,
    gripper,
    exec_horizon,
    *,
    mask=DEFAULT_MASK,
    low=LOW,
    high=HIGH,
    threshold=0.0,
    sign=1,
    delta_frame="base",
    ee_quat=IDENTITY_QUAT,
    along=1.5,
    still=False,
):
    """One chunk of len(gripper) rows; p_hat sits `along` times the net motion ahead of the
    end effector, plus a small offset across it. `still` zeroes the raw translation."""
    rng = np.random.default_rng(seed)
    chunk_len = len(gripper)
    assert 1 <= exec_horizon <= chunk_len
    raw = f32(rng.uniform(-1.0, 1.0, (chunk_len, ACTION_DIM)))
    raw[:, GRIPPER_INDEX] = gripper_column(gripper, rng, mask, low, high, threshold, sign)
    if still:
        assert np.array_equal(low[:3], -high[:3]), "zero motion needs symmetric translation bounds"
        raw[:, 0:3] = 0.0
    threshold = F32(threshold)
    ee_position = f32(rng.uniform([0.3, -0.2, 0.1], [0.6, 0.2, 0.4]))

    decoded = decode_actions(
        raw, low, high, mask, F32(TRANSLATION_SCALE_M), F32(ROTATION_SCALE_RAD)
    )
    close_row = first_closing_row(decoded, exec_horizon, threshold, sign)
    translations = base_frame_translations(decoded, delta_frame, ee_quat)
    net = translations[:exec_horizon].sum(axis=0)
    if still:
        assert not net.any()
    lateral = rng.normal(0.0, 0.02, 3)
    if np.linalg.norm(net) > 0:
        lateral -= (lateral @ net) / (net @ net) * net
    p_hat = f32(ee_position + along * net + lateral)
    distance = probe_distance(p_hat, ee_position, translations, exec_horizon, close_row)
    return {
        "name": name,
        "action_dim": ACTION_DIM,
        "chunk_len": chunk_len,
        "exec_horizon": exec_horizon,
        "raw": floats(raw),
        "low": floats(low),
        "high": floats(high),
        "mask": list(mask),
        "translation_scale_m": float(F32(TRANSLATION_SCALE_M)),
        "rotation_scale_rad": float(F32(ROTATION_SCALE_RAD)),
        "gripper_index": GRIPPER_INDEX,
        "gripper_threshold": float(threshold),
        "gripper_sign": sign,
        "delta_frame": delta_frame,
        "ee_position": floats(ee_position),
        "ee_quat_xyzw": floats(ee_quat),
        "p_hat": floats(p_hat),
        "expected": {
            "decoded": floats(decoded),
            "closes": close_row >= 0,
            "close_row": close_row,
            "net_translation": floats(net),
            "phase": "grasp" if close_row >= 0 else "approach",
            "distance": "inf" if math.isinf(distance) else float(F32(distance)),
        },
    }


def decode_cases():
    return [
        decode_case("base_sign_pos_closes_row0", 101, "cccccccc", 4),
        decode_case("base_sign_pos_closes_row2", 102, "oocccccc", 4),
        decode_case("base_sign_pos_closes_row5_beyond_exec4_approach", 103, "oooooccc", 4),
        decode_case(
            "base_sign_neg_threshold_0.1_closes_row1", 104, "occccccc", 5, sign=-1, threshold=0.1
        ),
        decode_case("base_sign_neg_never_closes_approach", 105, "oooooooo", 6, sign=-1),
        decode_case(
            "ee_frame_rotated_closes_row3", 106, "ooocccc", 5, delta_frame="ee", ee_quat=EE_ROTATION
        ),
        decode_case(
            "ee_frame_rotated_approach", 107, "oooooooo", 8, delta_frame="ee", ee_quat=EE_ROTATION
        ),
        decode_case("approach_moving_away_inf", 108, "oooooooo", 4, along=-1.0),
        decode_case(
            "approach_zero_motion",
            109,
            "oooooo",
            3,
            low=SYMMETRIC_LOW,
            high=SYMMETRIC_HIGH,
            still=True,
        ),
        decode_case("mask_passthrough_dim2", 110, "oooooooo", 5, mask=(1, 1, 0, 1, 1, 1, 0)),
        decode_case(
            "gripper_denormalised_bounds_0_1_threshold_0.5_closes_row1",
            111,
            "occcc",
            3,
            mask=(1, 1, 1, 1, 1, 1, 1),
            low=np.concatenate([LOW[:6], f32([0.0])]),
            high=np.concatenate([HIGH[:6], f32([1.0])]),
            threshold=0.5,
        ),
        decode_case("gripper_exactly_at_threshold_is_open", 112, "ttttcccc", 4),
        decode_case("single_row_chunk_closes_row0", 113, "c", 1),
        decode_case(
            "ee_frame_pointing_down_w0_closes_row2",
            115,
            "oocccc",
            4,
            delta_frame="ee",
            ee_quat=EE_POINTING_DOWN,
        ),
        decode_case(
            "ee_frame_negative_w_approach",
            116,
            "oooooo",
            6,
            delta_frame="ee",
            ee_quat=-EE_ROTATION,
        ),
        decode_case(
            "ee_frame_exec_equals_chunk_closes_last_row",
            114,
            "ooooc",
            5,
            delta_frame="ee",
            ee_quat=EE_ROTATION,
        ),
    ]


ORT_OPTIONS = ort.SessionOptions()
ORT_OPTIONS.intra_op_num_threads = 1
ORT_OPTIONS.inter_op_num_threads = 1
ORT_OPTIONS.log_severity_level = 3


# ---------------------------------------------------------------- RoPE (rope.json, attention.json)
# The frequency schedule is HuggingFace transformers' default RoPE (`LlamaRotaryEmbedding` and
# `_compute_default_rope_parameters` in `modeling_rope_utils.py`), recomputed here from that code
# rather than from docs/MONITORS.md §2's formula:
#     inv_freq = 1.0 / (base ** (arange(0, dim, 2, dtype=int64).float() / dim))
#     freqs = outer(positions, inv_freq); emb = cat(freqs, freqs); cos, sin = emb.cos(), emb.sin()
# transformers evaluates it in float32, which puts its angle at position p off by up to about
# 1e-7 p rad; here the same expression is evaluated in float64, the precision rope.rs promises
# (tabulated in f64, stored in f32), so the cases can tell an f32 table from an f64 one.
# onnxruntime's RotaryEmbedding takes its cos/sin caches as inputs (it cannot build them), so it
# is fed these; the pairing of dims and the rotation itself are then onnxruntime's.


def hf_freqs(positions, head_dim, base):
    """[len(positions), head_dim/2] angles: transformers' inv_freq expression, in float64."""
    inv_freq = 1.0 / (
        F64(base) ** (np.arange(0, head_dim, 2, dtype=np.int64).astype(F64) / head_dim)
    )
    return np.outer(np.asarray(positions, dtype=F64), inv_freq)


def hf_rope(x, positions, base, style):
    """Rotate x[token, head, :] as transformers does, in float64: Llama's
    `x * cos + rotate_half(x) * sin` over emb = cat(freqs, freqs) for the half-split style,
    GPT-J's `x * cos + rotate_every_two(x) * sin` over repeat_interleave(freqs, 2) for the
    interleaved one. Used to pre-rotate inputs, and checked against onnxruntime every time."""
    freqs = hf_freqs(positions, x.shape[-1], base)[:, None, :]
    x = x.astype(F64)
    if style == "half_split":
        emb = np.concatenate([freqs, freqs], axis=-1)
        x1, x2 = np.split(x, 2, axis=-1)
        rotated = np.concatenate([-x2, x1], axis=-1)
    else:
        emb = np.repeat(freqs, 2, axis=-1)
        rotated = np.stack([-x[..., 1::2], x[..., 0::2]], axis=-1).reshape(x.shape)
    return f32(x * np.cos(emb) + rotated * np.sin(emb))


def ort_caches(max_position, head_dim, base):
    """RotaryEmbedding's cos_cache and sin_cache, [max_position + 1, head_dim/2] float32."""
    freqs = hf_freqs(np.arange(max_position + 1), head_dim, base)
    return f32(np.cos(freqs)), f32(np.sin(freqs))


def run_ort(model, feeds):
    session = ort.InferenceSession(
        model.SerializeToString(), ORT_OPTIONS, providers=["CPUExecutionProvider"]
    )
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, feeds)))


def rotary_model(tokens, heads, head_dim, interleaved):
    """x [1, tokens, heads*head_dim] rotated by an opset-23 RotaryEmbedding at `positions`."""
    fp, i64 = TensorProto.FLOAT, TensorProto.INT64
    inputs = [
        helper.make_tensor_value_info("x", fp, [1, tokens, heads * head_dim]),
        helper.make_tensor_value_info("cos", fp, ["max_pos", head_dim // 2]),
        helper.make_tensor_value_info("sin", fp, ["max_pos", head_dim // 2]),
        helper.make_tensor_value_info("positions", i64, [1, tokens]),
    ]
    node = helper.make_node(
        "RotaryEmbedding",
        ["x", "cos", "sin", "positions"],
        ["y"],
        num_heads=heads,
        interleaved=int(interleaved),
    )
    outputs = [helper.make_tensor_value_info("y", fp, [1, tokens, heads * head_dim])]
    graph = helper.make_graph([node], "rotary", inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 23)])
    onnx.checker.check_model(model, full_check=True)
    return model


def rope_case(name, seed, *, head_dim, heads, positions, base=10000.0, style="half_split"):
    """Random heads at `positions` rotated by onnxruntime with transformers' schedule."""
    positions = np.asarray(positions, dtype=np.int64)
    x = f32(np.random.default_rng(seed).normal(0.0, 1.0, (len(positions), heads, head_dim)))
    cos, sin = ort_caches(positions.max(), head_dim, base)
    model = rotary_model(len(positions), heads, head_dim, style == "interleaved")
    feeds = {"x": x.reshape(1, len(positions), -1), "cos": cos, "sin": sin}
    y = run_ort(model, feeds | {"positions": positions.reshape(1, -1)})["y"].reshape(x.shape)
    assert np.allclose(hf_rope(x, positions, base, style), y, rtol=0, atol=1e-5), name
    return {
        "name": name,
        "head_dim": head_dim,
        "heads": heads,
        "rope_base": base,
        "rope_style": style,
        "positions": ints(positions),
        "x": floats(x),
        "expected": floats(y),
    }


def rope_cases():
    return [
        rope_case(
            "llama2_d128_base1e4_half_split",
            401,
            head_dim=128,
            heads=2,
            positions=[0, 1, 2, 287, 4095],
        ),
        rope_case(
            "llama3_d128_base5e5_half_split",
            402,
            head_dim=128,
            heads=2,
            positions=[0, 17, 1000, 8191],
            base=500000.0,
        ),
        rope_case(
            "gptj_d64_base1e4_interleaved",
            403,
            head_dim=64,
            heads=3,
            positions=[0, 3, 255, 2047],
            style="interleaved",
        ),
        rope_case(
            "interleaved_d128_base1e6_far_position",
            404,
            head_dim=128,
            heads=1,
            positions=[1, 16383],
            base=1000000.0,
            style="interleaved",
        ),
        rope_case("gemma_d256_base1e4_half_split", 405, head_dim=256, heads=1, positions=[5, 511]),
        rope_case("smallest_d2_half_split", 406, head_dim=2, heads=4, positions=[0, 1, 100]),
    ]


# ---------------------------------------------------------------- attention.json


ONNX_TYPE = {"f32": TensorProto.FLOAT, "f16": TensorProto.FLOAT16, "bf16": TensorProto.BFLOAT16}


def attention_model(
    n_act, n_heads, n_kv_heads, head_dim, n_vis, *, interleaved, rotate_q, rotate_k, scale, k_dtype
):
    """The ONNX graph: K of `k_dtype` widened by a `Cast` to float, optional RotaryEmbedding on Q
    and K (fed as [1, tokens, heads*head_dim]), K's heads gathered per query head (GQA/MQA, in
    transformers' `repeat_kv` order), then scale * Q K^T and Softmax over the visual keys.
    Outputs `scores` and `probs` as [n_act, n_heads, n_vis], plus `q_rot`/`k_rot` for whichever
    was rotated."""
    fp, i64 = TensorProto.FLOAT, TensorProto.INT64
    group = n_heads // n_kv_heads
    k_input = "k" if k_dtype == "f32" else "k_stored"
    inputs = [
        helper.make_tensor_value_info("q", fp, [1, n_act, n_heads * head_dim]),
        helper.make_tensor_value_info(
            k_input, ONNX_TYPE[k_dtype], [1, n_vis, n_kv_heads * head_dim]
        ),
    ]
    initializers = [
        helper.make_tensor("q_shape", i64, [3], [n_act, n_heads, head_dim]),
        helper.make_tensor("k_shape", i64, [3], [n_vis, n_kv_heads, head_dim]),
        helper.make_tensor("kv_of_head", i64, [n_heads], [h // group for h in range(n_heads)]),
        helper.make_tensor("scale", fp, [], [scale]),
    ]
    nodes, outputs = [], []
    if k_dtype != "f32":
        nodes.append(helper.make_node("Cast", [k_input], ["k"], to=fp))
    if rotate_q or rotate_k:
        inputs += [
            helper.make_tensor_value_info(n, fp, ["max_pos", head_dim // 2]) for n in ("cos", "sin")
        ]

    def rotary(x, tokens, heads):
        inputs.append(helper.make_tensor_value_info(f"{x}_pos", i64, [1, tokens]))
        nodes.append(
            helper.make_node(
                "RotaryEmbedding",
                [x, "cos", "sin", f"{x}_pos"],
                [f"{x}_rot"],
                num_heads=heads,
                interleaved=int(interleaved),
            )
        )
        outputs.append(helper.make_tensor_value_info(f"{x}_rot", fp, [1, tokens, heads * head_dim]))
        return f"{x}_rot"

    q = rotary("q", n_act, n_heads) if rotate_q else "q"
    k = rotary("k", n_vis, n_kv_heads) if rotate_k else "k"
    nodes += [
        helper.make_node("Reshape", [q, "q_shape"], ["q3"]),
        helper.make_node("Transpose", ["q3"], ["q_heads"], perm=[1, 0, 2]),
        helper.make_node("Reshape", [k, "k_shape"], ["k3"]),
        helper.make_node("Transpose", ["k3"], ["k_t"], perm=[1, 2, 0]),
        helper.make_node("Gather", ["k_t", "kv_of_head"], ["k_heads"], axis=0),
        helper.make_node("MatMul", ["q_heads", "k_heads"], ["dots"]),
        helper.make_node("Mul", ["dots", "scale"], ["scores_h"]),
        helper.make_node("Softmax", ["scores_h"], ["probs_h"], axis=-1),
        helper.make_node("Transpose", ["scores_h"], ["scores"], perm=[1, 0, 2]),
        helper.make_node("Transpose", ["probs_h"], ["probs"], perm=[1, 0, 2]),
    ]
    outputs += [
        helper.make_tensor_value_info(n, fp, [n_act, n_heads, n_vis]) for n in ("scores", "probs")
    ]
    graph = helper.make_graph(nodes, "targeted_attention", inputs, outputs, initializers)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 23)])
    onnx.checker.check_model(model, full_check=True)
    return model


def run_attention(q, k, q_pos, k_pos, *, style, base, rotate_q, rotate_k, scale, k_dtype):
    """Run the ONNX graph; q is [n_act, n_heads, head_dim] float32, k is
    [n_vis, n_kv_heads, head_dim] stored as `k_dtype`."""
    (n_act, n_heads, head_dim), (n_vis, n_kv_heads, _) = q.shape, k.shape
    model = attention_model(
        n_act,
        n_heads,
        n_kv_heads,
        head_dim,
        n_vis,
        interleaved=style == "interleaved",
        rotate_q=rotate_q,
        rotate_k=rotate_k,
        scale=scale,
        k_dtype=k_dtype,
    )
    feeds = {"q": q.reshape(1, n_act, -1)}
    if k_dtype == "f32":
        feeds["k"] = k.reshape(1, n_vis, -1)
    else:
        # onnxruntime's numpy binding has no bfloat16: hand it the bit patterns with their type.
        bits = np.ascontiguousarray(k.reshape(1, n_vis, -1)).view(np.uint16)
        feeds["k_stored"] = ort.OrtValue.ortvalue_from_numpy_with_onnx_type(
            bits, ONNX_TYPE[k_dtype]
        )
    if rotate_q or rotate_k:
        cos, sin = ort_caches(max(q_pos.max(), k_pos.max()), head_dim, base)
        feeds |= {"cos": cos, "sin": sin}
    if rotate_q:
        feeds["q_pos"] = q_pos.astype(np.int64).reshape(1, -1)
    if rotate_k:
        feeds["k_pos"] = k_pos.astype(np.int64).reshape(1, -1)
    out = run_ort(model, feeds)
    for x, shape in (("q", q.shape), ("k", k.shape)):
        if f"{x}_rot" in out:
            out[f"{x}_rot"] = out[f"{x}_rot"].reshape(shape)
    return out


def log_sum_exp(s, axis):
    m = s.max(axis=axis, keepdims=True)
    return (m + np.log(np.exp(s - m).sum(axis=axis, keepdims=True))).squeeze(axis)


def attention_case(
    name,
    seed,
    *,
    n_act,
    n_heads,
    n_kv_heads,
    head_dim,
    n_vis,
    style="half_split",
    base=10000.0,
    q_rotated=False,
    k_rotated=False,
    head=-1,
    with_lse=False,
    zero_q=False,
    k_pos=None,
    q_pos=None,
    k_dtype="f32",
):
    """Random Q/K at sorted random positions (visual keys first, then the action queries).
    With `with_lse`, each (query, head) also attends to 2 * n_vis random non-visual keys, whose
    scores enter the log-sum-exp but not the map. K is stored as `k_dtype` (rounded to nearest
    even from float32 by numpy or ml_dtypes), the form in which the VLA publishes it; a
    pre-rotated K is rotated first, then stored."""
    rng = np.random.default_rng(seed)
    storage = STORAGE[k_dtype][0]
    q = f32(rng.normal(0.0, 1.0, (n_act, n_heads, head_dim)))
    if zero_q:
        q[:] = 0.0
    k = f32(rng.normal(0.0, 1.0, (n_vis, n_kv_heads, head_dim))).astype(storage)
    if k_pos is None:
        k_pos = np.sort(rng.choice(4 * n_vis + 8, n_vis, replace=False))
    if q_pos is None:
        q_pos = k_pos.max() + 1 + np.sort(rng.choice(4 * n_act + 8, n_act, replace=False))
    scale = float(F32(1.0 / math.sqrt(head_dim)))
    common = {"style": style, "base": base, "scale": scale, "k_dtype": k_dtype}

    # Every case checks the numpy (transformers) RoPE against the ONNX op on the unrotated inputs.
    full = run_attention(q, k, q_pos, k_pos, rotate_q=True, rotate_k=True, **common)
    q_np, k_np = hf_rope(q, q_pos, base, style), hf_rope(k, k_pos, base, style)
    assert np.allclose(q_np, full["q_rot"], rtol=0, atol=1e-5), name
    assert np.allclose(k_np, full["k_rot"], rtol=0, atol=1e-5), name
    q_in, k_in = (q_np if q_rotated else q), (k_np.astype(storage) if k_rotated else k)
    if q_rotated or k_rotated:
        out = run_attention(
            q_in, k_in, q_pos, k_pos, rotate_q=not q_rotated, rotate_k=not k_rotated, **common
        )
    else:
        out = full

    heads = slice(None) if head < 0 else slice(head, head + 1)
    probs = out["probs"].astype(F64)[:, heads, :]
    expected_map = probs.mean(axis=1).mean(axis=0)
    lse, share = None, None
    if with_lse:
        scores = out["scores"].astype(F64)
        extra = rng.normal(scores.mean(), scores.std() + 0.5, (n_act, n_heads, 2 * n_vis))
        lse = f32(log_sum_exp(np.concatenate([scores, extra], axis=-1), axis=-1))
        weights = np.exp(scores - lse.astype(F64)[..., None])[:, heads, :]
        share = float(F32(weights.sum(axis=-1).mean()))
        assert 0.0 < share < 1.0
    return {
        "name": name,
        "n_act": n_act,
        "n_heads": n_heads,
        "n_kv_heads": n_kv_heads,
        "head_dim": head_dim,
        "n_vis": n_vis,
        "q": floats(q_in),
        "k_dtype": k_dtype,
        **({"k": floats(k_in)} if k_dtype == "f32" else {"k_bits": ints(k_in.view(np.uint16))}),
        "q_pos": ints(q_pos),
        "k_pos": ints(k_pos),
        "rope_style": style,
        "rope_base": base,
        "q_rotated": q_rotated,
        "k_rotated": k_rotated,
        "scale": scale,
        "head": head,
        "lse": None if lse is None else floats(lse),
        "expected_map": floats(expected_map),
        "expected_vision_share": share,
    }


def attention_cases():
    small = {"n_act": 3, "n_heads": 4, "head_dim": 16, "n_vis": 10}
    grouped = {"n_act": 4, "n_heads": 8, "head_dim": 32, "n_vis": 12}
    return [
        attention_case("mha_half_split", 201, n_kv_heads=4, **small),
        attention_case("mha_interleaved", 202, n_kv_heads=4, style="interleaved", **small),
        attention_case("gqa_8h_2kv_half_split", 203, n_kv_heads=2, **grouped),
        attention_case(
            "gqa_8h_2kv_interleaved_base_500000",
            204,
            n_kv_heads=2,
            style="interleaved",
            base=500000.0,
            **grouped,
        ),
        attention_case("mqa_8h_1kv_half_split", 205, n_kv_heads=1, **grouped),
        attention_case("prerotated_q_only", 206, n_kv_heads=4, q_rotated=True, **small),
        attention_case(
            "prerotated_k_only_interleaved",
            207,
            n_kv_heads=4,
            style="interleaved",
            k_rotated=True,
            **small,
        ),
        attention_case(
            "prerotated_q_and_k_gqa", 208, n_kv_heads=2, q_rotated=True, k_rotated=True, **grouped
        ),
        attention_case("gqa_with_lse_all_heads", 209, n_kv_heads=2, with_lse=True, **grouped),
        attention_case("gqa_with_lse_head3", 210, n_kv_heads=2, head=3, with_lse=True, **grouped),
        attention_case("mha_single_head_2", 211, n_kv_heads=4, head=2, **small),
        attention_case(
            "one_visual_token_with_lse",
            212,
            n_act=3,
            n_heads=4,
            n_kv_heads=2,
            head_dim=16,
            n_vis=1,
            with_lse=True,
        ),
        attention_case("all_equal_scores_zero_q", 213, n_kv_heads=4, zero_q=True, **small),
        attention_case(
            "openvla_like_7act_8h_d128_64vis_with_lse",
            214,
            n_act=7,
            n_heads=8,
            n_kv_heads=8,
            head_dim=128,
            n_vis=64,
            with_lse=True,
            k_pos=np.arange(1, 65),
            q_pos=np.arange(287, 294),
        ),
    ] + attention_16bit_key_cases()


def attention_16bit_key_cases():
    """Keys published as bf16 or f16, so prepare_keys widens, rotates and transposes them in one
    pass while onnxruntime casts, rotates and multiplies in separate ops. n_vis = 37 leaves the
    pass's 16-key tiles a remainder of 5."""
    grouped = {"n_act": 4, "n_heads": 8, "head_dim": 64, "n_vis": 37}
    return [
        attention_case("bf16_keys_gqa_half_split", 221, n_kv_heads=2, k_dtype="bf16", **grouped),
        attention_case(
            "f16_keys_mqa_interleaved",
            222,
            n_kv_heads=1,
            style="interleaved",
            k_dtype="f16",
            **grouped,
        ),
        attention_case(
            "bf16_keys_gqa_head5_with_lse",
            223,
            n_kv_heads=2,
            head=5,
            with_lse=True,
            k_dtype="bf16",
            **grouped,
        ),
        attention_case(
            "f16_keys_prerotated_gqa_base_500000",
            224,
            n_kv_heads=4,
            k_rotated=True,
            base=500000.0,
            k_dtype="f16",
            **grouped,
        ),
        attention_case(
            "bf16_keys_prerotated_interleaved",
            225,
            n_kv_heads=2,
            style="interleaved",
            k_rotated=True,
            k_dtype="bf16",
            **grouped,
        ),
        attention_case(
            "openvla_like_bf16_keys_4h_d128_64vis_with_lse",
            226,
            n_act=7,
            n_heads=4,
            n_kv_heads=4,
            head_dim=128,
            n_vis=64,
            with_lse=True,
            k_dtype="bf16",
            k_pos=np.arange(1, 65),
            q_pos=np.arange(287, 294),
        ),
    ]


# ---------------------------------------------------------------- projection.json

IMAGE_SIZE = 256
# Pinhole of a 256x256 render with a 45 degree vertical field of view (LIBERO's agentview),
# principal point at the image centre in OpenCV's convention (integer coordinates are pixel
# centres), which also keeps the centred point off the patch edge at 128.
FOCAL = IMAGE_SIZE / 2 / math.tan(math.radians(45 / 2))
PRINCIPAL_POINT = (IMAGE_SIZE - 1) / 2
NO_DISTORTION = (0.0, 0.0, 0.0, 0.0, 0.0)
LENS_DISTORTION = (-0.12, 0.03, 0.0015, -0.0008, 0.004)
IDENTITY_AFFINE = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
# LIBERO's input: centre crop 224 of 256 (offset 16), then rotate 180: u' = 223 - (u - 16).
CROP224_ROT180_AFFINE = (-1.0, 0.0, 239.0, 0.0, -1.0, 239.0)
RESIZE_224_AFFINE = (0.875, 0.0, 0.0, 0.0, 0.875, 0.0)
# The same resize with pixel centres mapped to pixel centres: u' = (u + 0.5) * 0.875 - 0.5.
RESIZE_224_PIXEL_CENTRE_AFFINE = (0.875, 0.0, -0.0625, 0.0, 0.875, -0.0625)


def camera_looking_at(position, target, up=(0.0, 0.0, 1.0)):
    """T_base<-cam of an OpenCV camera (x right, y down, z forward) at `position`, facing `target`.

    Returns the position and the xyzw quaternion, both as float32."""
    z = np.subtract(target, position) / np.linalg.norm(np.subtract(target, position))
    x = np.cross(z, up) / np.linalg.norm(np.cross(z, up))
    return f32(position), quat_of(Rotation.from_matrix(np.column_stack([x, np.cross(z, x), z])))


CAM_POSITION, CAM_QUAT = camera_looking_at([1.0, 0.0, 1.45], [0.05, 0.0, 0.25])
# A wrist camera above the gripper looking down (its z along the base's -z), turned 30 degrees
# about the base z and tilted 10 degrees: a pose with w far from 1 and no axis-aligned column.
WRIST_POSITION = f32([0.45, 0.1, 0.6])
WRIST_QUAT = quat_of(Rotation.from_euler("zyx", [30, 10, 180], degrees=True))


def point_from_camera(xyz_cam, pose=(CAM_POSITION, CAM_QUAT)):
    """The base-frame point t + R p_cam with camera coordinates `xyz_cam` under `pose`."""
    position, quat = pose
    return f32(position.astype(F64) + rotation(quat).apply(np.asarray(xyz_cam, dtype=F64)))


def project_reference(
    point,
    cam_position,
    cam_quat,
    intrinsics,
    distortion,
    affine,
    image_size,
    model_size,
    patch_size,
):
    """`(visible, pixel, model_px, patch)` for a base-frame point, projected by OpenCV."""
    fx, fy, cx, cy = (F64(v) for v in intrinsics)
    # T_cam<-base, the inverse of the camera's pose, is what OpenCV's rvec/tvec describe.
    cam_from_base = rotation(cam_quat).inv()
    t_cam_base = -cam_from_base.apply(cam_position.astype(F64))
    if (cam_from_base.apply(point.astype(F64)) + t_cam_base)[2] <= 0:
        return False, None, None, None
    camera_matrix = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    pixel, _ = cv2.projectPoints(
        point.astype(F64).reshape(1, 1, 3),
        cam_from_base.as_rotvec(),
        t_cam_base,
        camera_matrix,
        distortion.astype(F64),
    )
    u, v = pixel.ravel()
    a = affine.astype(F64)
    model_px = np.array([a[0] * u + a[1] * v + a[2], a[3] * u + a[4] * v + a[5]])
    (width, height), (model_w, model_h) = image_size, model_size
    visible = bool(
        0 <= u < width
        and 0 <= v < height
        and 0 <= model_px[0] < model_w
        and 0 <= model_px[1] < model_h
    )
    patch = [int(model_px[1] // patch_size), int(model_px[0] // patch_size)] if visible else None
    if visible:
        edge_gap = np.abs(model_px / patch_size - np.round(model_px / patch_size)) * patch_size
        assert edge_gap.min() > 1e-3, "too close to a patch edge for a float32 kernel to agree"
    return visible, [u, v], model_px, patch


def projection_case(
    name,
    xyz_cam,
    *,
    distortion=NO_DISTORTION,
    affine=IDENTITY_AFFINE,
    model_size=IMAGE_SIZE,
    patch_size=16,
    pose=(CAM_POSITION, CAM_QUAT),
):
    point = point_from_camera(xyz_cam, pose)
    cam_position, cam_quat = pose
    intrinsics = f32([FOCAL, FOCAL, PRINCIPAL_POINT, PRINCIPAL_POINT])
    distortion, affine = f32(distortion), f32(affine)
    visible, pixel, model_px, patch = project_reference(
        point,
        cam_position,
        cam_quat,
        intrinsics,
        distortion,
        affine,
        (IMAGE_SIZE, IMAGE_SIZE),
        (model_size, model_size),
        patch_size,
    )
    return {
        "name": name,
        "point_base": floats(point),
        "cam_position": floats(cam_position),
        "cam_quat_xyzw": floats(cam_quat),
        "fx": float(intrinsics[0]),
        "fy": float(intrinsics[1]),
        "cx": float(intrinsics[2]),
        "cy": float(intrinsics[3]),
        "distortion": floats(distortion),
        "image_width": IMAGE_SIZE,
        "image_height": IMAGE_SIZE,
        "affine": floats(affine),
        "model_width": model_size,
        "model_height": model_size,
        "patch_size": patch_size,
        "grid_rows": model_size // patch_size,
        "grid_cols": model_size // patch_size,
        "expected": {
            "visible": visible,
            "pixel": None if pixel is None else floats(pixel),
            "model_px": None if model_px is None else floats(model_px),
            "patch": patch,
        },
    }


def projection_cases():
    crop_rot = {"affine": CROP224_ROT180_AFFINE, "model_size": 224, "patch_size": 14}
    wrist = (WRIST_POSITION, WRIST_QUAT)
    return [
        projection_case("centred_point_identity_affine", [0.0, 0.0, 1.2]),
        projection_case("off_centre_point_identity_affine", [0.17, -0.09, 1.1]),
        projection_case(
            "off_centre_point_with_distortion", [0.21, 0.14, 0.9], distortion=LENS_DISTORTION
        ),
        projection_case("behind_camera", [0.05, 0.02, -0.5]),
        projection_case("outside_image_right", [0.9, 0.0, 1.0]),
        projection_case("crop224_rot180_affine_u'=239-u_v'=239-v", [0.12, -0.2, 1.3], **crop_rot),
        projection_case("crop224_rot180_outside_crop_left_edge", [-0.4, 0.0, 1.0], **crop_rot),
        projection_case(
            "crop224_rot180_with_distortion",
            [-0.1, 0.16, 1.05],
            distortion=LENS_DISTORTION,
            **crop_rot,
        ),
        projection_case(
            "resize256to224_affine_u'=0.875u_v'=0.875v",
            [-0.23, 0.08, 1.15],
            affine=RESIZE_224_AFFINE,
            model_size=224,
            patch_size=14,
        ),
        projection_case(
            "resize256to224_pixel_centre_affine_u'=0.875u-0.0625",
            [0.3, 0.33, 1.4],
            affine=RESIZE_224_PIXEL_CENTRE_AFFINE,
            model_size=224,
            patch_size=14,
        ),
        projection_case(
            "wrist_camera_looking_down_with_distortion",
            [0.08, -0.11, 0.45],
            distortion=LENS_DISTORTION,
            pose=wrist,
        ),
        projection_case("wrist_camera_behind", [0.1, 0.1, -0.2], pose=wrist),
    ]


# ---------------------------------------------------------------- region.json, scores.json
# Ω by radius (region.json) is a numpy transcription of camera.rs's rule: the patches whose
# centres lie within the radius (inclusive) of the model-input point, plus the patch containing
# it. The scores (scores.json) use outside definitions where there are any: the entropy is
# scipy.special.entr summed (-x ln x with 0 ln 0 = 0), the peak is numpy.argmax over the cameras'
# maps in order (the first of tied maxima); c_t and lift are the spec's sums, transcribed.
# When scores cannot be computed, the expected error is camera.rs's (a transcription): a region
# whose length differs from its map, then no camera seeing the target, then an empty Ω.

GRID_PATCH = 14
GRID = 16


def radius_region(model_px, radius, patch_size=GRID_PATCH, rows=GRID, cols=GRID):
    """Ω as a [rows, cols] 0/1 mask, and the patch (row, col) containing `model_px`."""
    u, v = (F64(c) for c in f32(model_px))
    centres_v, centres_u = np.meshgrid(
        (np.arange(rows) + 0.5) * patch_size, (np.arange(cols) + 0.5) * patch_size, indexing="ij"
    )
    inside = (centres_u - u) ** 2 + (centres_v - v) ** 2 <= F64(F32(radius)) ** 2
    patch = (int(v // patch_size), int(u // patch_size))
    inside[patch] = True
    return inside.astype(np.uint8), patch


def region_case(name, model_px, radius):
    mask, patch = radius_region(model_px, radius)
    return {
        "name": name,
        "model_px": floats(model_px),
        "patch": list(patch),
        "radius_px": float(F32(radius)),
        "patch_size": GRID_PATCH,
        "grid_rows": GRID,
        "grid_cols": GRID,
        "expected_mask": ints(mask),
        "expected_size": int(mask.sum()),
    }


def region_cases():
    return [
        region_case("radius_0_containing_patch_only", [100.3, 60.7], 0.0),
        # Centres at (49, 49) and (63, 49) are exactly 7 px from (56, 49): the rule is inclusive.
        region_case("radius_exactly_to_centres_inclusive", [56.0, 49.0], 7.0),
        region_case("radius_20_interior", [100.3, 60.7], 20.0),
        region_case("radius_30_clipped_at_corner", [3.2, 218.9], 30.0),
        # A point at a patch corner with a small radius reaches no centre but its own patch's.
        region_case("radius_2_point_at_patch_corner", [42.01, 84.01], 2.0),
        region_case("radius_covers_whole_grid", [112.0, 112.0], 400.0),
    ]


def camera_map(camera_index, rows, cols, values, region=None):
    values = f32(values).reshape(rows * cols)
    return {
        "camera_index": camera_index,
        "rows": rows,
        "cols": cols,
        "map": values,
        "region": None if region is None else np.asarray(region, dtype=np.uint8).ravel(),
    }


def scores_reference(cameras):
    maps = [c["map"].astype(F64) for c in cameras]
    n_vis = sum(len(m) for m in maps)
    for c in cameras:
        if c["region"] is not None and len(c["region"]) != len(c["map"]):
            return {"error": "region_size", "camera": c["camera_index"]}
    seen = [c for c in cameras if c["region"] is not None]
    if not seen:
        return {"error": "target_not_visible"}
    omega = sum(int(np.count_nonzero(c["region"])) for c in seen)
    if omega == 0:
        return {"error": "empty_region"}
    c_t = sum(c["map"].astype(F64)[c["region"] != 0].sum() for c in seen)
    flat = np.concatenate(maps)
    at = int(np.argmax(flat))
    starts = np.cumsum([0] + [len(m) for m in maps])
    k = int(np.searchsorted(starts, at, side="right")) - 1
    row, col = divmod(at - int(starts[k]), cameras[k]["cols"])
    return {
        "c_t": float(F32(c_t)),
        "lift": float(F32(c_t / (omega / n_vis))),
        "region_size": omega,
        "peak": [cameras[k]["camera_index"], row, col],
        "entropy": float(F32(scipy.special.entr(flat).sum())),
    }


def scores_case(name, cameras):
    expected = scores_reference(cameras)
    return {
        "name": name,
        "cameras": [
            {
                "camera_index": c["camera_index"],
                "rows": c["rows"],
                "cols": c["cols"],
                "map": floats(c["map"]),
                "region": None if c["region"] is None else ints(c["region"]),
            }
            for c in cameras
        ],
        "expected": expected,
    }


def attention_like(rng, sizes, concentration=0.3):
    """Maps for cameras of `sizes` patches that together sum to 1, peaky like attention."""
    m = rng.gamma(concentration, 1.0, sum(sizes))
    return np.split(f32(m / m.sum()), np.cumsum(sizes)[:-1])


def scores_cases():
    rng = np.random.default_rng(501)
    ring, _ = radius_region([100.3, 60.7], 20.0)
    corner, _ = radius_region([3.2, 218.9], 30.0)
    small, _ = radius_region([30.0, 30.0], 10.0, rows=8, cols=8)
    n = GRID * GRID

    one = attention_like(rng, [n])[0]
    two = attention_like(rng, [n, 64])
    blind = attention_like(rng, [n, n])
    blind[1][37] = 2 * blind[0].max()  # the peak sits in the camera that does not see the target
    blind = [b / sum(x.sum() for x in blind) for b in blind]

    tied = f32(np.full(n, 0.5 / n))
    tied_other = tied.copy()
    tied[[40, 7]] = tied_other[0] = 4.0 / n  # ties within camera 0 (cells 7, 40), then camera 1
    tied_sum = tied.sum() + tied_other.sum()
    tied, tied_other = tied / tied_sum, tied_other / tied_sum

    sparse = np.zeros(n)
    sparse[[3, 77, 150, 151, 255]] = [0.1, 0.2, 0.3, 0.15, 0.25]
    mask_255 = np.zeros((GRID, GRID))
    mask_255[5:9, 2:12] = 255  # a target mask from `context`: any non-zero value is in Ω
    mask_255[9, 4] = 1

    return [
        scores_case("one_camera_radius_region", [camera_map(0, GRID, GRID, one, ring)]),
        scores_case(
            "two_cameras_both_see_target_16x16_and_8x8",
            [camera_map(0, GRID, GRID, two[0], corner), camera_map(1, 8, 8, two[1], small)],
        ),
        scores_case(
            "second_camera_blind_holds_the_peak_indices_1_0",
            [camera_map(1, GRID, GRID, blind[0], ring), camera_map(0, GRID, GRID, blind[1])],
        ),
        scores_case(
            "uniform_map_ties_everywhere_lift_1",
            [
                camera_map(0, GRID, GRID, np.full(n, 0.5 / n), ring),
                camera_map(1, GRID, GRID, np.full(n, 0.5 / n), corner),
            ],
        ),
        scores_case(
            "tied_maxima_first_in_camera_then_row_major",
            [camera_map(0, GRID, GRID, tied, ring), camera_map(1, GRID, GRID, tied_other, ring)],
        ),
        scores_case(
            "zero_mass_cells_and_no_mass_in_region",
            [camera_map(0, GRID, GRID, sparse, radius_region([200.0, 20.0], 15.0)[0])],
        ),
        scores_case(
            "all_mass_in_region_lift_n_vis_over_omega",
            [camera_map(0, GRID, GRID, np.where(ring == 1, 1.0 / ring.sum(), 0.0), ring)],
        ),
        scores_case("target_mask_values_255", [camera_map(0, GRID, GRID, one, mask_255)]),
        scores_case("all_zero_map", [camera_map(0, GRID, GRID, np.zeros(n), ring)]),
        scores_case(
            "error_no_camera_sees_target",
            [camera_map(0, GRID, GRID, np.full(n, 1.0 / n)), camera_map(1, 8, 8, np.zeros(64))],
        ),
        scores_case("error_empty_region", [camera_map(0, GRID, GRID, one, np.zeros(n))]),
        scores_case(
            "error_region_size_mismatch_camera_1",
            [camera_map(0, GRID, GRID, one, ring), camera_map(1, 8, 8, two[1], ring)],
        ),
    ]


# ---------------------------------------------------------------- main


def main(argv):
    if len(argv) != 2:
        sys.exit(f"usage: {argv[0]} OUTDIR")
    out_dir = Path(argv[1])
    out_dir.mkdir(parents=True, exist_ok=True)
    files = {
        "frames.json": frames_cases(),
        "pool.json": pool_cases(),
        "decode.json": decode_cases(),
        "rope.json": rope_cases(),
        "attention.json": attention_cases(),
        "projection.json": projection_cases(),
        "region.json": region_cases(),
        "scores.json": scores_cases(),
    }
    for file_name, cases in files.items():
        write_cases(out_dir / file_name, cases)
    counts = ", ".join(f"{name} ({len(cases)} cases)" for name, cases in files.items())
    print(f"kernel refs: wrote {counts} to {out_dir}")


if __name__ == "__main__":
    main(sys.argv)
