//! Kernel properties and agreement with naive references written here from the formulas
//! (no code shared with the kernels): pooling, decoding, probe distance, RoPE, attention,
//! projection and region scores, including the edge cases (zero-area region, target behind the
//! camera, one visual token, all-equal scores).

use ipc_schemas::*;
use proptest::prelude::*;
use vigil::kernels::attention::{
    one_head, prepare_keys, targeted_attention, transpose_keys, AttentionError, Heads, Inputs,
    Scratch, Shape,
};
use vigil::kernels::camera::{consistency, project, region_by_radius, CameraMap, NotVisible};
use vigil::kernels::decode::{chunk_motion, decode_chunk, probe_distance, Motion};
use vigil::kernels::pool::mean_pool;
use vigil::kernels::rope::RopeTable;
use vigil::sim::profile::{libero_decoding, overhead_camera};

fn naive_rope(
    x: &[f32],
    heads: usize,
    d: usize,
    pos: &[i32],
    base: f32,
    style: RopeStyle,
) -> Vec<f32> {
    let mut out = x.to_vec();
    for (r, &p) in pos.iter().enumerate() {
        for h in 0..heads {
            let o = (r * heads + h) * d;
            for i in 0..d / 2 {
                let theta = p as f64 * (base as f64).powf(-2.0 * i as f64 / d as f64);
                let (s, c) = (theta.sin(), theta.cos());
                let (a, b) = match style {
                    RopeStyle::HalfSplit => (o + i, o + i + d / 2),
                    RopeStyle::Interleaved => (o + 2 * i, o + 2 * i + 1),
                };
                let (x0, x1) = (x[a] as f64, x[b] as f64);
                out[a] = (x0 * c - x1 * s) as f32;
                out[b] = (x1 * c + x0 * s) as f32;
            }
        }
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn naive_attention(
    n_act: usize,
    n_heads: usize,
    n_kv: usize,
    d: usize,
    n_vis: usize,
    q: &[f32],
    k: &[f32],
    scale: f32,
    heads: &[usize],
) -> Vec<f64> {
    let mut map = vec![0f64; n_vis];
    for &h in heads {
        let kv = h / (n_heads / n_kv);
        for a in 0..n_act {
            let s: Vec<f64> = (0..n_vis)
                .map(|j| {
                    (0..d)
                        .map(|l| {
                            q[(a * n_heads + h) * d + l] as f64 * k[(j * n_kv + kv) * d + l] as f64
                        })
                        .sum::<f64>()
                        * scale as f64
                })
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let z: f64 = s.iter().map(|v| (v - m).exp()).sum();
            for j in 0..n_vis {
                map[j] += (s[j] - m).exp() / z / (heads.len() * n_act) as f64;
            }
        }
    }
    map
}

#[allow(clippy::too_many_arguments)]
fn attend(
    shape: Shape,
    q: &[f32],
    k: &[f32],
    scale: f32,
    heads: Heads,
    lse: Option<&[f32]>,
    scratch: &mut Scratch,
    map: &mut [f32],
) -> Result<Option<f32>, AttentionError> {
    let mut kt = vec![0f32; k.len()];
    transpose_keys(shape, k, &mut kt)?;
    targeted_attention(
        &Inputs {
            shape,
            q,
            kt: &kt,
            scale,
            heads,
            lse,
        },
        scratch,
        map,
    )
}

fn shape_strategy() -> impl Strategy<Value = (usize, usize, usize, usize, usize)> {
    (1usize..5, 1usize..4, 1usize..3, 1usize..5, 1usize..40)
        .prop_map(|(n_act, group, n_kv, half, n_vis)| (n_act, n_kv * group, n_kv, half * 2, n_vis))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn attention_matches_the_naive_reference((n_act, n_heads, n_kv, d, n_vis) in shape_strategy(), seed in any::<u64>(), interleaved in any::<bool>()) {
        let mut rng = seed | 1;
        let mut f = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; (rng >> 40) as f32 / (1u64 << 23) as f32 - 1.0 };
        let mut q: Vec<f32> = (0..n_act * n_heads * d).map(|_| f()).collect();
        let mut k: Vec<f32> = (0..n_vis * n_kv * d).map(|_| f()).collect();
        let qpos: Vec<i32> = (0..n_act as i32).map(|i| 300 + i).collect();
        let kpos: Vec<i32> = (1..=n_vis as i32).collect();
        let style = if interleaved { RopeStyle::Interleaved } else { RopeStyle::HalfSplit };
        let q_ref = naive_rope(&q, n_heads, d, &qpos, 10000.0, style);
        let k_ref = naive_rope(&k, n_kv, d, &kpos, 10000.0, style);
        let table = RopeTable::new(d, 10000.0, 512).expect("table");
        table.rotate(&mut q, n_heads, &qpos, style).expect("rotate q");
        table.rotate(&mut k, n_kv, &kpos, style).expect("rotate k");
        for (a, b) in q.iter().zip(&q_ref).chain(k.iter().zip(&k_ref)) {
            prop_assert!((a - b).abs() < 1e-5, "rope {a} vs {b}");
        }
        let scale = 1.0 / (d as f32).sqrt();
        let mut map = vec![0f32; n_vis];
        let mut scratch = Scratch::new(n_act, n_vis);
        let shape = Shape { n_act, n_heads, n_kv_heads: n_kv, head_dim: d, n_vis };
        attend(shape, &q, &k, scale, Heads::Mean, None, &mut scratch, &mut map).expect("attention");
        let want = naive_attention(n_act, n_heads, n_kv, d, n_vis, &q, &k, scale, &(0..n_heads).collect::<Vec<_>>());
        let total: f32 = map.iter().sum();
        prop_assert!((total - 1.0).abs() < 1e-5);
        for (m, w) in map.iter().zip(&want) {
            prop_assert!(*m >= 0.0 && (*m as f64 - w).abs() < 1e-5, "{m} vs {w}");
        }
        let last = n_heads - 1;
        attend(shape, &q, &k, scale, Heads::One(last), None, &mut scratch, &mut map).expect("one head");
        let want = naive_attention(n_act, n_heads, n_kv, d, n_vis, &q, &k, scale, &[last]);
        for (m, w) in map.iter().zip(&want) {
            prop_assert!((*m as f64 - w).abs() < 1e-5);
        }
        // The sidecar's way: only the selected head's KV block (compact) and its own queries.
        let h = (seed as usize) % n_heads;
        let k_bytes: Vec<u8> = k.iter().flat_map(|x| x.to_le_bytes()).collect();
        let mut kt_one = vec![0f32; d * n_vis];
        prepare_keys(shape, Heads::One(h), &k_bytes, Dtype::F32, &kpos, None, &mut kt_one).expect("compact keys");
        let q_one: Vec<f32> = (0..n_act).flat_map(|a| q[(a * n_heads + h) * d..][..d].to_vec()).collect();
        let inputs = Inputs { shape: one_head(shape), q: &q_one, kt: &kt_one, scale, heads: Heads::One(0), lse: None };
        targeted_attention(&inputs, &mut scratch, &mut map).expect("compact head");
        let want = naive_attention(n_act, n_heads, n_kv, d, n_vis, &q, &k, scale, &[h]);
        for (m, w) in map.iter().zip(&want) {
            prop_assert!((*m as f64 - w).abs() < 1e-5, "compact head {h}: {m} vs {w}");
        }
    }

    #[test]
    fn pooling_matches_f64_means(n in 1usize..20, dim in 1usize..300, seed in any::<u64>(), dtype in prop::sample::select(vec![Dtype::F32, Dtype::F16, Dtype::Bf16])) {
        let mut rng = seed | 1;
        let mut f = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; (rng >> 40) as f32 / (1u64 << 20) as f32 - 8.0 };
        let vals: Vec<f32> = (0..n * dim).map(|_| f()).collect();
        let (bytes, exact): (Vec<u8>, Vec<f64>) = match dtype {
            Dtype::F32 => (vals.iter().flat_map(|v| v.to_le_bytes()).collect(), vals.iter().map(|&v| v as f64).collect()),
            Dtype::F16 => {
                let h: Vec<half::f16> = vals.iter().map(|&v| half::f16::from_f32(v)).collect();
                (h.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect(), h.iter().map(|v| v.to_f64()).collect())
            }
            Dtype::Bf16 => {
                let h: Vec<half::bf16> = vals.iter().map(|&v| half::bf16::from_f32(v)).collect();
                (h.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect(), h.iter().map(|v| v.to_f64()).collect())
            }
        };
        let start = n / 3;
        let mut out = vec![0f32; dim];
        mean_pool(&bytes, dtype, n, dim, start..n, &mut out).expect("pool");
        for (j, o) in out.iter().enumerate() {
            let want: f64 = (start..n).map(|i| exact[i * dim + j]).sum::<f64>() / (n - start) as f64;
            prop_assert!((*o as f64 - want).abs() < 1e-5 * (1.0 + want.abs()), "{o} vs {want}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Key preparation (widen, rotate, transpose to [kv, d, n_vis]) against the formulas: head
    /// dims and key counts on both sides of the 8 × 8 register blocks and the 16-key tiles.
    #[test]
    fn prepared_keys_are_the_rotated_keys_transposed(
        half_d in prop::sample::select(vec![1usize, 3, 4, 7, 8, 12, 32, 64, 68]),
        n_vis in 1usize..50,
        n_kv in 1usize..4,
        seed in any::<u64>(),
        style in prop::sample::select(vec![None, Some(RopeStyle::HalfSplit), Some(RopeStyle::Interleaved)]),
        bf16 in any::<bool>(),
        one in any::<bool>(),
    ) {
        let d = half_d * 2;
        let mut rng = seed | 1;
        let mut f = || { rng ^= rng << 13; rng ^= rng >> 7; rng ^= rng << 17; (rng >> 40) as f32 / (1u64 << 22) as f32 - 2.0 };
        let raw: Vec<f32> = (0..n_vis * n_kv * d).map(|_| f()).collect();
        let (bytes, dtype, k): (Vec<u8>, _, Vec<f32>) = if bf16 {
            let h: Vec<half::bf16> = raw.iter().map(|&v| half::bf16::from_f32(v)).collect();
            (h.iter().flat_map(|v| v.to_bits().to_le_bytes()).collect(), Dtype::Bf16, h.iter().map(|v| v.to_f32()).collect())
        } else {
            (raw.iter().flat_map(|v| v.to_le_bytes()).collect(), Dtype::F32, raw.clone())
        };
        let pos: Vec<i32> = (0..n_vis as i32).map(|j| 3 * j + 1).collect();
        let rotated = match style {
            Some(s) => naive_rope(&k, n_kv, d, &pos, 10_000.0, s),
            None => k.clone(),
        };
        let table = RopeTable::new(d, 10_000.0, 256).expect("table");
        let shape = Shape { n_act: 1, n_heads: n_kv, n_kv_heads: n_kv, head_dim: d, n_vis };
        let (heads, kv_heads, compact) = if one {
            let h = (seed >> 7) as usize % n_kv;
            (Heads::One(h), h..h + 1, true)
        } else {
            (Heads::Mean, 0..n_kv, false)
        };
        let mut kt = vec![f32::NAN; if compact { d * n_vis } else { n_kv * d * n_vis }];
        prepare_keys(shape, heads, &bytes, dtype, &pos, style.map(|s| (&table, s)), &mut kt).expect("prepare");
        for kv in kv_heads {
            let block = if compact { 0 } else { kv * d * n_vis };
            for l in 0..d {
                for j in 0..n_vis {
                    let (got, want) = (kt[block + l * n_vis + j], rotated[(j * n_kv + kv) * d + l]);
                    prop_assert!((got - want).abs() <= 1e-5 * (1.0 + want.abs()), "kv {kv} dim {l} key {j}: {got} vs {want}");
                }
            }
        }
    }
}

#[test]
fn attention_edge_cases() {
    let mut scratch = Scratch::new(4, 16);
    // One visual token: all mass on it.
    let mut map = [0f32; 1];
    let shape = Shape {
        n_act: 2,
        n_heads: 2,
        n_kv_heads: 1,
        head_dim: 4,
        n_vis: 1,
    };
    attend(
        shape,
        &[0.3; 16],
        &[0.7; 4],
        0.5,
        Heads::Mean,
        None,
        &mut scratch,
        &mut map,
    )
    .expect("one token");
    assert!((map[0] - 1.0).abs() < 1e-6);
    // All-equal scores: uniform map, and given the log-sum-exp the vision share is exact.
    let shape = Shape {
        n_act: 3,
        n_heads: 4,
        n_kv_heads: 2,
        head_dim: 2,
        n_vis: 16,
    };
    let mut map = [0f32; 16];
    let lse = vec![(32f32).ln(); 12]; // 16 visual keys of score 0 among 32 keys of score 0
    let share = attend(
        shape,
        &[0.0; 24],
        &[1.0; 64],
        1.0,
        Heads::Mean,
        Some(&lse),
        &mut scratch,
        &mut map,
    )
    .expect("equal");
    assert!(map.iter().all(|m| (m - 1.0 / 16.0).abs() < 1e-7));
    assert!((share.expect("share") - 0.5).abs() < 1e-6);
    // Bad shapes are errors, not panics.
    let bad = Shape {
        n_heads: 3,
        ..shape
    };
    assert!(attend(
        bad,
        &[0.0; 18],
        &[1.0; 64],
        1.0,
        Heads::Mean,
        None,
        &mut scratch,
        &mut map
    )
    .is_err());
    assert!(attend(
        shape,
        &[0.0; 24],
        &[1.0; 64],
        1.0,
        Heads::One(4),
        None,
        &mut scratch,
        &mut map
    )
    .is_err());
    assert!(attend(
        shape,
        &[0.0; 24],
        &[1.0; 64],
        1.0,
        Heads::Mean,
        None,
        &mut Scratch::new(1, 1),
        &mut map
    )
    .is_err());
    let table = RopeTable::new(2, 10000.0, 8).expect("table");
    assert!(table
        .rotate(&mut [0.0; 2], 1, &[9], RopeStyle::HalfSplit)
        .is_err());
    assert!(RopeTable::new(3, 10000.0, 8).is_err());
}

#[test]
fn projection_region_and_scores() {
    let (cam, pose) = overhead_camera([0.875, 0.0, 0.0, 0.0, 0.875, 0.0]);
    let p = project([0.0, 0.0, 0.0], &cam, &pose).expect("visible");
    assert_eq!(p.pixel, [128.0, 128.0]);
    assert_eq!(p.patch, (8, 8));
    assert_eq!(
        project([0.0, 0.0, 2.0], &cam, &pose),
        Err(NotVisible::Behind)
    );
    assert_eq!(
        project([5.0, 0.0, 0.0], &cam, &pose),
        Err(NotVisible::OutsideImage)
    );
    // Zero-area region: just the containing patch.
    let mut mask = [0u8; 256];
    assert_eq!(region_by_radius(&p, 0.0, &cam, &mut mask), 1);
    assert_eq!(mask[8 * 16 + 8], 1);
    let n = region_by_radius(&p, 14.0, &cam, &mut mask);
    assert!(n > 1 && n < 20, "{n}");
    // A map with all its mass in Ω scores lift n_vis / |Ω|; a uniform map scores lift 1.
    let mut map = [0f32; 256];
    let inside: Vec<usize> = (0..256).filter(|&i| mask[i] == 1).collect();
    for &i in &inside {
        map[i] = 1.0 / inside.len() as f32;
    }
    let s = consistency(&[CameraMap {
        camera_index: 0,
        cols: 16,
        map: &map,
        region: Some(&mask),
    }])
    .expect("scores");
    assert!((s.c_t - 1.0).abs() < 1e-5 && (s.lift - 256.0 / n as f32).abs() < 1e-3);
    assert!((s.entropy - (n as f32).ln()).abs() < 1e-4);
    let uniform = [1.0 / 256.0; 256];
    let s = consistency(&[CameraMap {
        camera_index: 0,
        cols: 16,
        map: &uniform,
        region: Some(&mask),
    }])
    .expect("scores");
    assert!((s.lift - 1.0).abs() < 1e-4);
    assert_eq!(
        consistency(&[CameraMap {
            camera_index: 0,
            cols: 16,
            map: &uniform,
            region: None
        }]),
        Err(vigil::kernels::camera::ConsistencyError::TargetNotVisible)
    );
}

#[test]
fn probe_distance_by_phase() {
    let dec = libero_decoding(DeltaFrame::Base, 0.0);
    // Two rows moving +x 1 cm each, gripper open; then a closing row.
    let raw = [
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0,
        0.0, 0.0, 1.0,
    ];
    let mut out = [0f32; 21];
    decode_chunk(&raw, 3, &dec, &mut out).expect("decode");
    assert!((out[0] - 0.01).abs() < 1e-7);
    let m = chunk_motion(&out, 2, &dec, [0.0, 0.0, 0.0, 1.0]).expect("motion");
    assert_eq!(m.close_row, None);
    let (phase, d) = probe_distance([0.5, 0.1, 0.0], [0.0; 3], &m);
    assert_eq!(phase, Phase::Approach);
    assert!(
        (d - 0.1).abs() < 1e-6,
        "perpendicular distance to the +x ray: {d}"
    );
    let (_, away) = probe_distance([-0.5, 0.0, 0.0], [0.0; 3], &m);
    assert!(away.is_infinite());
    let m = chunk_motion(&out, 3, &dec, [0.0, 0.0, 0.0, 1.0]).expect("motion");
    assert_eq!(m.close_row, Some(2));
    let (phase, d) = probe_distance([0.02, 0.0, 0.03], [0.0; 3], &m);
    assert_eq!(phase, Phase::Grasp);
    assert!((d - 0.03).abs() < 1e-6);
    let still = Motion {
        net_translation: [0.0; 3],
        close_row: None,
        to_close: [0.0; 3],
    };
    assert!((probe_distance([0.3, 0.4, 0.0], [0.0; 3], &still).1 - 0.5).abs() < 1e-6);
    assert!(decode_chunk(&raw[..20], 3, &dec, &mut out).is_err());
    assert!(chunk_motion(&out, 4, &dec, [0.0, 0.0, 0.0, 1.0]).is_err());
}

/// Shapes come from frames: lengths that do not fit, products that overflow and empty shapes
/// with huge counts are typed errors or no-ops, never a panic, a wrap or a loop over the count
/// (each case was a panic or a hang the fuzzer's `kernels` target found, or a public assert).
#[test]
fn untrusted_shapes_are_errors_not_panics() {
    use vigil::kernels::attention::PrepareError;
    use vigil::kernels::scores::{scale_q_kt, softmax_accumulate, ScoresError};
    let big = usize::MAX / 2;
    let mut out = [0f32; 4];
    assert!(matches!(
        scale_q_kt(&[0.0; 3], 4, &[0.0; 4], 1, 4, 1, 1.0, &mut out),
        Err(ScoresError::TooShort { what: "q", .. })
    ));
    assert_eq!(
        scale_q_kt(&[0.0; 8], 4, &[0.0; 4], 2, 4, big, 1.0, &mut out),
        Err(ScoresError::Overflow)
    );
    // No keys: nothing to compute, however many queries (this once looped n_act times).
    assert_eq!(scale_q_kt(&[], 0, &[], big, 0, 0, 1.0, &mut []), Ok(()));
    assert_eq!(
        softmax_accumulate(&mut [0.0; 3], 1.0, None, &mut [0.0; 2]),
        Err(ScoresError::RowAndMap { row: 3, map: 2 })
    );

    let huge = Shape {
        n_act: 1,
        n_heads: 1,
        n_kv_heads: big,
        head_dim: 4,
        n_vis: 4,
    };
    assert_eq!(
        transpose_keys(huge, &[], &mut []),
        Err(AttentionError::Overflow { what: "k" })
    );
    let empty = Shape { n_vis: 0, ..huge };
    assert_eq!(transpose_keys(empty, &[], &mut []), Ok(()));
    let prepare = prepare_keys(
        Shape {
            n_heads: big,
            ..empty
        },
        Heads::Mean,
        &[],
        Dtype::F32,
        &[],
        None,
        &mut [],
    );
    assert!(prepare.is_ok(), "{prepare:?}");
    let inputs = Inputs {
        shape: Shape {
            n_heads: big,
            ..huge
        },
        q: &[],
        kt: &[],
        scale: 1.0,
        heads: Heads::Mean,
        lse: None,
    };
    assert_eq!(
        targeted_attention(&inputs, &mut Scratch::new(1, 4), &mut [0.0; 4]),
        Err(AttentionError::Overflow { what: "q" })
    );
    assert!(matches!(
        prepare_keys(
            Shape {
                n_heads: big,
                ..huge
            },
            Heads::Mean,
            &[],
            Dtype::F32,
            &[0; 4],
            None,
            &mut []
        ),
        Err(PrepareError::Shape(AttentionError::Overflow { .. }))
    ));

    assert!(mean_pool(&[], Dtype::F16, big, 4, 0..1, &mut [0.0; 4]).is_err());
    let table = RopeTable::new(4, 10_000.0, 8).expect("table");
    // No heads: nothing to rotate (this once split the rows into zero-sized chunks).
    assert_eq!(
        table.rotate(&mut [], 0, &[0, 1], RopeStyle::HalfSplit),
        Ok(())
    );
    assert!(table
        .rotate(&mut [0.0; 4], big, &[0, 1, 2, 3], RopeStyle::HalfSplit)
        .is_err());
    assert!(RopeTable::new(4, 10_000.0, usize::MAX).is_err());
    let dec = libero_decoding(DeltaFrame::Base, 0.5);
    assert!(decode_chunk(&[0.0; 7], usize::MAX / 4, &dec, &mut [0.0; 7]).is_err());
}

proptest::proptest! {
    /// A rotation matrix built by rotating the basis with `q` gives `q` back (or −q, the same
    /// rotation), whichever of Shepperd's four branches it takes.
    #[test]
    fn quat_from_matrix_inverts_rotation(x in -1.0f32..1.0, y in -1.0f32..1.0, z in -1.0f32..1.0, w in -1.0f32..1.0) {
        use vigil::kernels::geometry::{quat_from_matrix, quat_rotate};
        let l = (x * x + y * y + z * z + w * w).sqrt();
        proptest::prop_assume!(l > 0.1);
        let q = [x / l, y / l, z / l, w / l];
        let cols = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].map(|e| quat_rotate(q, e));
        let m = [0, 1, 2].map(|r| [cols[0][r], cols[1][r], cols[2][r]]);
        let back = quat_from_matrix(m);
        let same = (0..4).all(|i| (back[i] - q[i]).abs() < 1e-4);
        let flipped = (0..4).all(|i| (back[i] + q[i]).abs() < 1e-4);
        proptest::prop_assert!(same || flipped, "{q:?} -> {back:?}");
    }
}
