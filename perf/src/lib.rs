//! Benchmark cases for vigil's kernels at the `openvla` and `pi0` shapes, each paired with the
//! floor it should be judged against, measured in the same run: reading the same bytes once
//! for memory-bound kernels (and, for those that write f32, widening them once: read and
//! write), and the bare QKᵀ GEMMs (matrixmultiply, the tuned GEMM vigil uses) for attention. Both the criterion bench (`benches/kernels.rs`) and the percentile harness
//! (`src/bin/kernel_latency.rs`) run these same cases.

use std::hint::black_box;

pub mod floor;
pub mod harness;
pub mod procs;
pub mod steps;

use ipc_schemas::validate::{finite_k_head, validate_hidden};
use ipc_schemas::*;
use vigil::kernels::attention::{
    prepare_keys, targeted_attention, transpose_keys, Heads, Inputs, Scratch, Shape,
};
use vigil::kernels::camera::{consistency, project, region_by_radius, CameraMap};
use vigil::kernels::convert::to_f32;
use vigil::kernels::decode::{chunk_motion, decode_chunk, probe_distance};
use vigil::kernels::pool::mean_pool;
use vigil::kernels::rope::RopeTable;
use vigil::sim::profile::{libero_decoding, overhead_camera};

/// LIBERO's model input: the 256 px image scaled to 224 and rotated by 180°.
const LIBERO_AFFINE: [f32; 6] = [-0.875, 0.0, 224.0, 0.0, -0.875, 224.0];

/// One benchmark: a name, the floor it is compared with, and the work of one call.
pub struct Case {
    pub name: &'static str,
    /// Name of the floor case, when this case has one.
    pub floor: Option<&'static str>,
    /// Bytes the call reads, for throughput.
    pub bytes: usize,
    pub run: Box<dyn FnMut()>,
}

fn rng(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

fn tensor_bytes(n: usize, dtype: Dtype, seed: u64) -> Vec<u8> {
    let mut f = rng(seed);
    match dtype {
        Dtype::F32 => (0..n).flat_map(|_| f().to_le_bytes()).collect(),
        Dtype::F16 => (0..n)
            .flat_map(|_| half::f16::from_f32(f()).to_bits().to_le_bytes())
            .collect(),
        Dtype::Bf16 => (0..n)
            .flat_map(|_| half::bf16::from_f32(f()).to_bits().to_le_bytes())
            .collect(),
    }
}

/// The floor of memory-bound kernels: read every byte once (a wide XOR fold).
fn read_once(bytes: &[u8]) -> u64 {
    bytes.chunks_exact(8).fold(0u64, |acc, c| {
        acc ^ u64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])
    })
}

/// The floor of a kernel that widens to f32 (key preparation, rotation): every bf16 read once
/// and written once as f32, `rows` runs of `run` values `stride` values apart (the KV head's
/// share of each key, or everything), with no rotation or transpose. Read-once does not count
/// the f32 writes, twice the bytes read; this does.
fn widen_case(name: &'static str, bytes: Vec<u8>, rows: usize, run: usize, stride: usize) -> Case {
    let mut out = vec![0f32; rows * run];
    Case {
        name,
        floor: None,
        bytes: rows * run * 2,
        run: Box::new(move || {
            let src = black_box(&bytes);
            for (r, dst) in out.chunks_exact_mut(run).enumerate() {
                let row = &src[r * stride * 2..(r * stride + run) * 2];
                for (o, b) in dst.iter_mut().zip(row.chunks_exact(2)) {
                    *o = f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16);
                }
            }
            black_box(&out);
        }),
    }
}

fn read_case(name: &'static str, bytes: Vec<u8>) -> Case {
    Case {
        name,
        floor: None,
        bytes: bytes.len(),
        run: Box::new(move || {
            black_box(read_once(black_box(&bytes)));
        }),
    }
}

fn pool_case(
    name: &'static str,
    floor: &'static str,
    n: usize,
    dim: usize,
    dtype: Dtype,
) -> [Case; 2] {
    let data = tensor_bytes(n * dim, dtype, 1);
    let mut out = vec![0f32; dim];
    let bytes = data.len();
    let floor_case = read_case(floor, data.clone());
    let run = Box::new(move || {
        mean_pool(black_box(&data), dtype, n, dim, 0..n, &mut out).ok();
        black_box(&out);
    });
    [
        Case {
            name,
            floor: Some(floor),
            bytes,
            run,
        },
        floor_case,
    ]
}

/// Validation of a `hidden` frame of `n` × `dim` `dtype` as the sidecar runs it
/// (`validate_hidden`: the header's checks, then every value's exponent), judged against
/// reading the same bytes once (the floor `floor`, made by [`pool_case`] for the same shape).
fn validate_hidden_case(
    name: &'static str,
    floor: &'static str,
    n: usize,
    dim: usize,
    dtype: Dtype,
) -> Case {
    let data = tensor_bytes(n * dim, dtype, 1);
    let mut h: HiddenHeader = bytemuck::Zeroable::zeroed();
    h.common.schema_version = SCHEMA_VERSION;
    h.common.source = Source::Base as u32;
    h.common.payload_len = data.len() as u64;
    (h.layer, h.dtype, h.n_tokens, h.dim) = (16, dtype as u32, n as u32, dim as u32);
    let (limits, expect) = (
        Limits::default(),
        Expect {
            source: Some(Source::Base),
            model_id: None,
        },
    );
    // A frame that failed early would time an error path, not the scan.
    if let Err(e) = validate_hidden(&h, &data, &limits, &expect) {
        panic!("{name}: the benchmark's frame is invalid: {e}");
    }
    Case {
        name,
        floor: Some(floor),
        bytes: data.len(),
        run: Box::new(move || {
            black_box(validate_hidden(
                black_box(&h),
                black_box(&data),
                &limits,
                &expect,
            ))
            .ok();
        }),
    }
}

/// The finiteness check of one KV head's keys in a `k_vis` frame (`finite_k_head`: what the
/// sidecar validates of K, the head it reads), judged against reading that head's bytes once.
fn validate_k_head_case(name: &'static str, floor: &'static str, shape: Shape) -> Case {
    let raw = tensor_bytes(
        shape.n_vis * shape.n_kv_heads * shape.head_dim,
        Dtype::Bf16,
        9,
    );
    let mut h: KVisHeader = bytemuck::Zeroable::zeroed();
    h.dtype = Dtype::Bf16 as u32;
    (h.n_vis, h.n_kv_heads, h.head_dim) = (
        shape.n_vis as u32,
        shape.n_kv_heads as u32,
        shape.head_dim as u32,
    );
    if let Err(e) = finite_k_head(&h, &raw, 5) {
        panic!("{name}: the benchmark's keys are not finite: {e}");
    }
    Case {
        name,
        floor: Some(floor),
        bytes: raw.len() / shape.n_kv_heads,
        run: Box::new(move || {
            black_box(finite_k_head(black_box(&h), black_box(&raw), 5)).ok();
        }),
    }
}

/// The attention floor: the same per-head QKᵀ GEMMs (for the heads attention computes), nothing
/// else.
fn gemm_floor(shape: Shape, heads: core::ops::Range<usize>, q: &[f32], k: &[f32], c: &mut [f32]) {
    let Shape {
        n_act,
        n_heads,
        n_kv_heads,
        head_dim: d,
        n_vis,
    } = shape;
    assert!(
        q.len() == n_act * n_heads * d
            && k.len() == n_vis * n_kv_heads * d
            && c.len() >= n_act * n_vis
    );
    assert!(heads.end <= n_heads);
    for h in heads {
        let kv = h / (n_heads / n_kv_heads);
        // SAFETY: the asserts bound every element read — q[a·n_heads·d + h·d + l] and
        // k[j·n_kv·d + kv·d + l] for a < n_act, j < n_vis, l < d, h < n_heads — and written —
        // c[a·n_vis + j].
        unsafe {
            matrixmultiply::sgemm(
                n_act,
                d,
                n_vis,
                1.0,
                q.as_ptr().add(h * d),
                (n_heads * d) as isize,
                1,
                k.as_ptr().add(kv * d),
                1,
                (n_kv_heads * d) as isize,
                0.0,
                c.as_mut_ptr(),
                n_vis as isize,
                1,
            );
        }
    }
}

fn attention_cases(
    name: &'static str,
    floor: &'static str,
    shape: Shape,
    heads: Heads,
) -> [Case; 2] {
    let mut f = rng(7);
    let q: Vec<f32> = (0..shape.n_act * shape.n_heads * shape.head_dim)
        .map(|_| f())
        .collect();
    let k: Vec<f32> = (0..shape.n_vis * shape.n_kv_heads * shape.head_dim)
        .map(|_| f())
        .collect();
    let bytes = (q.len() + k.len()) * 4;
    let (q2, k2) = (q.clone(), k.clone());
    let range = match heads {
        Heads::Mean => 0..shape.n_heads,
        Heads::One(h) => h..h + 1,
    };
    let mut c = vec![0f32; shape.n_act * shape.n_vis];
    let floor_case = Case {
        name: floor,
        floor: None,
        bytes,
        run: Box::new(move || {
            gemm_floor(shape, range.clone(), black_box(&q2), black_box(&k2), &mut c);
            black_box(&c);
        }),
    };
    let mut scratch = Scratch::new(shape.n_act, shape.n_vis);
    let mut map = vec![0f32; shape.n_vis];
    let scale = 1.0 / (shape.head_dim as f32).sqrt();
    // Keys are prepared when k_vis arrives (see keys_case); the critical path sees them ready.
    let mut kt = vec![0f32; k.len()];
    transpose_keys(shape, &k, &mut kt).unwrap_or_else(|e| panic!("{e}"));
    let run = Box::new(move || {
        let inputs = Inputs {
            shape,
            q: black_box(&q),
            kt: black_box(&kt),
            scale,
            heads,
            lse: None,
        };
        targeted_attention(&inputs, &mut scratch, &mut map).ok();
        black_box(&map);
    });
    [
        Case {
            name,
            floor: Some(floor),
            bytes,
            run,
        },
        floor_case,
    ]
}

fn rope_case(
    [name, floor, widen]: [&'static str; 3],
    rows: usize,
    heads: usize,
    d: usize,
    dtype: Dtype,
) -> [Case; 3] {
    let table = RopeTable::new(d, 10_000.0, 4096).unwrap_or_else(|e| panic!("{e}"));
    let raw = tensor_bytes(rows * heads * d, dtype, 3);
    let positions: Vec<i32> = (1..=rows as i32).collect();
    let mut x = vec![0f32; rows * heads * d];
    let floor_case = read_case(floor, raw.clone());
    let widen_case = widen_case(widen, raw.clone(), 1, rows * heads * d, 0);
    let bytes = raw.len();
    let run = Box::new(move || {
        to_f32(black_box(&raw), dtype, &mut x).ok();
        table
            .rotate(&mut x, heads, &positions, RopeStyle::HalfSplit)
            .ok();
        black_box(&x);
    });
    [
        Case {
            name,
            floor: Some(floor),
            bytes,
            run,
        },
        floor_case,
        widen_case,
    ]
}

/// What `k_vis` arrival costs: convert bf16 → f32, rotate, transpose for the score kernel.
fn keys_case([name, floor, widen]: [&'static str; 3], shape: Shape, heads: Heads) -> [Case; 3] {
    let d = shape.head_dim;
    let table = RopeTable::new(d, 10_000.0, 4096).unwrap_or_else(|e| panic!("{e}"));
    let raw = tensor_bytes(shape.n_vis * shape.n_kv_heads * d, Dtype::Bf16, 9);
    let positions: Vec<i32> = (1..=shape.n_vis as i32).collect();
    let mut kt = vec![0f32; shape.n_vis * shape.n_kv_heads * d];
    // The floor reads the bytes the kernel reads: all of K, or one KV head's share of it.
    let touched = match heads {
        Heads::Mean => raw.len(),
        Heads::One(_) => raw.len() / shape.n_kv_heads,
    };
    let floor_case = read_case(floor, raw[..touched].to_vec());
    let (row, stride) = (shape.n_kv_heads * d, shape.n_kv_heads * d);
    let widen_case = match heads {
        Heads::Mean => widen_case(widen, raw.clone(), shape.n_vis, row, stride),
        Heads::One(_) => widen_case(widen, raw.clone(), shape.n_vis, d, stride),
    };
    let bytes = touched;
    let run = Box::new(move || {
        let rope = Some((&table, RopeStyle::HalfSplit));
        prepare_keys(
            shape,
            heads,
            black_box(&raw),
            Dtype::Bf16,
            &positions,
            rope,
            &mut kt,
        )
        .ok();
        black_box(&kt);
    });
    [
        Case {
            name,
            floor: Some(floor),
            bytes,
            run,
        },
        floor_case,
        widen_case,
    ]
}

fn region_case() -> Case {
    let (cam, pose) = overhead_camera(LIBERO_AFFINE);
    let mut f = rng(11);
    let map: Vec<f32> = (0..256).map(|_| f().abs() / 128.0).collect();
    let mut mask = [0u8; 256];
    Case {
        name: "project_region_score/openvla",
        floor: None,
        bytes: 256 * 4,
        run: Box::new(move || {
            if let Ok(p) = project(black_box([0.05, -0.02, 0.0]), &cam, &pose) {
                region_by_radius(&p, 21.0, &cam, &mut mask);
                let s = consistency(&[CameraMap {
                    camera_index: 0,
                    cols: 16,
                    map: &map,
                    region: Some(&mask),
                }]);
                black_box(s.ok());
            }
        }),
    }
}

fn decode_case(name: &'static str, rows: usize, exec: usize) -> Case {
    let dec = libero_decoding(DeltaFrame::Ee, 0.0);
    let mut f = rng(5);
    let raw: Vec<f32> = (0..rows * 7).map(|_| f()).collect();
    let mut out = vec![0f32; rows * 7];
    Case {
        name,
        floor: None,
        bytes: raw.len() * 4,
        run: Box::new(move || {
            decode_chunk(black_box(&raw), rows, &dec, &mut out).ok();
            if let Ok(m) = chunk_motion(&out, exec, &dec, [0.0, 0.0, 0.0, 1.0]) {
                black_box(probe_distance([0.5, 0.1, 0.05], [0.4, 0.0, 0.3], &m));
            }
        }),
    }
}

/// OpenVLA: 1 BOS + 256 patches + a 20-token prompt + 7 action tokens; D 4096; 32 heads × 128.
pub const OPENVLA_TOKENS: usize = 284;
/// π0: 3 cameras × 256 patches + 48 prompt tokens; D 2048; 8 query heads, 1 KV head × 256.
pub const PI0_TOKENS: usize = 816;

/// Every case, kernels before their floors.
pub fn cases() -> Vec<Case> {
    let openvla = Shape {
        n_act: 7,
        n_heads: 32,
        n_kv_heads: 32,
        head_dim: 128,
        n_vis: 256,
    };
    let pi0 = Shape {
        n_act: 50,
        n_heads: 8,
        n_kv_heads: 1,
        head_dim: 256,
        n_vis: 768,
    };
    let mut v = Vec::new();
    v.extend(pool_case(
        "pool/openvla_bf16",
        "read/openvla_hidden_bf16",
        OPENVLA_TOKENS,
        4096,
        Dtype::Bf16,
    ));
    v.extend(pool_case(
        "pool/openvla_f32",
        "read/openvla_hidden_f32",
        OPENVLA_TOKENS,
        4096,
        Dtype::F32,
    ));
    v.extend(pool_case(
        "pool/pi0_bf16",
        "read/pi0_hidden_bf16",
        PI0_TOKENS,
        2048,
        Dtype::Bf16,
    ));
    v.extend(pool_case(
        "pool/pi0_f16",
        "read/pi0_hidden_f16",
        PI0_TOKENS,
        2048,
        Dtype::F16,
    ));
    v.push(validate_hidden_case(
        "validate/openvla_hidden_bf16",
        "read/openvla_hidden_bf16",
        OPENVLA_TOKENS,
        4096,
        Dtype::Bf16,
    ));
    v.push(validate_hidden_case(
        "validate/openvla_hidden_f32",
        "read/openvla_hidden_f32",
        OPENVLA_TOKENS,
        4096,
        Dtype::F32,
    ));
    v.push(validate_hidden_case(
        "validate/pi0_hidden_f16",
        "read/pi0_hidden_f16",
        PI0_TOKENS,
        2048,
        Dtype::F16,
    ));
    v.push(validate_k_head_case(
        "validate/openvla_k_head_bf16",
        "read/openvla_k_bf16_one_head",
        openvla,
    ));
    v.extend(keys_case(
        [
            "keys_prepare/openvla_bf16",
            "read/openvla_k_bf16",
            "widen/openvla_k_bf16",
        ],
        openvla,
        Heads::Mean,
    ));
    v.extend(keys_case(
        [
            "keys_prepare/openvla_head_bf16",
            "read/openvla_k_bf16_one_head",
            "widen/openvla_k_bf16_one_head",
        ],
        openvla,
        Heads::One(5),
    ));
    v.extend(rope_case(
        [
            "rope_q/openvla_bf16",
            "read/openvla_q_bf16",
            "widen/openvla_q_bf16",
        ],
        7,
        32,
        128,
        Dtype::Bf16,
    ));
    v.extend(keys_case(
        [
            "keys_prepare/pi0_bf16",
            "read/pi0_k_bf16",
            "widen/pi0_k_bf16",
        ],
        pi0,
        Heads::Mean,
    ));
    v.extend(rope_case(
        ["rope_q/pi0_bf16", "read/pi0_q_bf16", "widen/pi0_q_bf16"],
        50,
        8,
        256,
        Dtype::Bf16,
    ));
    v.extend(attention_cases(
        "attention/openvla",
        "gemm_qk/openvla",
        openvla,
        Heads::Mean,
    ));
    v.extend(attention_cases(
        "attention/openvla_head",
        "gemm_qk/openvla_head",
        openvla,
        Heads::One(5),
    ));
    v.extend(attention_cases(
        "attention/pi0",
        "gemm_qk/pi0",
        pi0,
        Heads::Mean,
    ));
    v.extend(attention_cases(
        "attention/pi0_head",
        "gemm_qk/pi0_head",
        pi0,
        Heads::One(5),
    ));
    v.push(region_case());
    v.push(decode_case("decode_probe/openvla_h1", 1, 1));
    v.push(decode_case("decode_probe/pi0_h50", 50, 5));
    v
}
