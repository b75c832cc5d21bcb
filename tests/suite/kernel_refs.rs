//! The kernels against the reference cases of `tools/python/refs/kernel_refs.py`, which says per
//! file which references are outside implementations (scipy's `Rotation` for frames, an ONNX
//! Runtime `Cast` + `RotaryEmbedding` + `MatMul` + `Softmax` graph with transformers' RoPE
//! schedule, `cv2.projectPoints`, numpy/ml_dtypes, scipy's entropy) and which transcribe the
//! spec (decoding, Ω, c_t, lift). This test runs the script with the project's venv
//! (`scripts/setup.sh`) and compares.
//!
//! Tolerances: frames 2e-6 relative; pooling 1e-5 relative (f32 accumulation against f64);
//! decoding 1e-6 absolute and distances 1e-5 relative; RoPE 1e-6 relative (both sides rotate in
//! f32 from f32 tables); attention maps 2e-6 absolute and vision share 1e-5 (ONNX Runtime
//! computes in f32 too); projection 2e-3 px (f32 against OpenCV's f64); scores 1e-5 relative,
//! masks and peaks exact.

use std::path::PathBuf;
use std::process::Command;
use std::sync::OnceLock;

use ipc_schemas::*;
use serde_json::Value;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::camera::{
    consistency, project, region_by_radius, CameraMap, ConsistencyError, NotVisible, Projection,
};
use vigil::kernels::decode::{chunk_motion, decode_chunk, probe_distance};
use vigil::kernels::geometry::{add, quat_conj, quat_rotate, sub};
use vigil::kernels::pool::mean_pool;
use vigil::kernels::rope::RopeTable;

fn refs_dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let repo = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        let python = std::env::var_os("VIGIL_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| repo.join(".venv/bin/python"));
        assert!(
            python.exists(),
            "{} is missing: run scripts/setup.sh first (scripts/test.sh does)",
            python.display()
        );
        let dir = std::env::temp_dir().join(format!("vigil-kernel-refs-{}", std::process::id()));
        let out = Command::new(&python)
            .arg(repo.join("tools/python/refs/kernel_refs.py"))
            .arg(&dir)
            .output()
            .expect("run kernel_refs.py");
        assert!(
            out.status.success(),
            "kernel_refs.py failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        dir
    })
}

fn cases(file: &str) -> Vec<Value> {
    let text = std::fs::read_to_string(refs_dir().join(file)).expect("reference file");
    let v: Value = serde_json::from_str(&text).expect("json");
    let cases = v["cases"].as_array().expect("cases").clone();
    assert!(!cases.is_empty(), "{file} has no cases");
    cases
}

fn f32s(v: &Value) -> Vec<f32> {
    v.as_array()
        .expect("array")
        .iter()
        .map(|x| x.as_f64().expect("number") as f32)
        .collect()
}

fn f3(v: &Value) -> [f32; 3] {
    let x = f32s(v);
    [x[0], x[1], x[2]]
}

fn u(v: &Value) -> usize {
    v.as_u64().expect("unsigned") as usize
}

/// A vector or point moved by the pose (q, t) as frames.json names the move.
fn moved(what: &str, q: [f32; 4], t: [f32; 3], v: [f32; 3]) -> [f32; 3] {
    match what {
        "rotated" => quat_rotate(q, v),
        "inverse_rotated" => quat_rotate(quat_conj(q), v),
        "frame_to_base" => add(t, quat_rotate(q, v)),
        "base_to_frame" => quat_rotate(quat_conj(q), sub(v, t)),
        other => panic!("unknown move {other}"),
    }
}

#[test]
fn quaternion_frames_match_scipy() {
    for c in cases("frames.json") {
        let name = &c["name"];
        let q = f32s(&c["quat_xyzw"]);
        let q = [q[0], q[1], q[2], q[3]];
        let t = f3(&c["position"]);
        let vectors = f32s(&c["vectors"]);
        for what in [
            "rotated",
            "inverse_rotated",
            "frame_to_base",
            "base_to_frame",
        ] {
            let want = f32s(&c["expected"][what]);
            for (v, w) in vectors.chunks_exact(3).zip(want.chunks_exact(3)) {
                let got = moved(what, q, t, [v[0], v[1], v[2]]);
                for (g, w) in got.iter().zip(w) {
                    assert!(
                        (g - w).abs() <= 2e-6 * (1.0 + w.abs()),
                        "{name} {what}: {g} vs {w}"
                    );
                }
            }
        }
    }
}

#[test]
fn pooling_matches_numpy() {
    for c in cases("pool.json") {
        let dtype = Dtype::from_name(c["dtype"].as_str().expect("dtype")).expect("dtype name");
        let bits = c["data_bits"].as_array().expect("bits");
        let bytes: Vec<u8> = match dtype {
            Dtype::F32 => bits
                .iter()
                .flat_map(|b| (b.as_u64().expect("bits") as u32).to_le_bytes())
                .collect(),
            _ => bits
                .iter()
                .flat_map(|b| (b.as_u64().expect("bits") as u16).to_le_bytes())
                .collect(),
        };
        let (n, dim) = (u(&c["n_tokens"]), u(&c["dim"]));
        let mut out = vec![0f32; dim];
        mean_pool(
            &bytes,
            dtype,
            n,
            dim,
            u(&c["start"])..u(&c["end"]),
            &mut out,
        )
        .expect("pool");
        for (o, e) in out.iter().zip(f32s(&c["expected"])) {
            assert!(
                (o - e).abs() <= 1e-5 * (1.0 + e.abs()),
                "{}: {o} vs {e}",
                c["name"]
            );
        }
    }
}

#[test]
fn decoding_and_probe_distance_match_numpy() {
    for c in cases("decode.json") {
        let name = &c["name"];
        let d = u(&c["action_dim"]);
        let mut dec = ActionDecoding {
            action_dim: d as u32,
            action_space: ActionSpace::DeltaEe.into(),
            rotation_repr: RotationRepr::EulerXyz.into(),
            delta_frame: DeltaFrame::from_name(c["delta_frame"].as_str().expect("frame"))
                .expect("frame name")
                .into(),
            translation_scale_m: c["translation_scale_m"].as_f64().expect("scale") as f32,
            rotation_scale_rad: c["rotation_scale_rad"].as_f64().expect("scale") as f32,
            gripper_index: c["gripper_index"].as_i64().expect("index") as i32,
            gripper_threshold: c["gripper_threshold"].as_f64().expect("threshold") as f32,
            gripper_sign: c["gripper_sign"].as_f64().expect("sign") as f32,
            translation_index: 0,
            rotation_index: 3,
            ..Default::default()
        };
        for (i, ((lo, hi), m)) in f32s(&c["low"])
            .into_iter()
            .zip(f32s(&c["high"]))
            .zip(f32s(&c["mask"]))
            .enumerate()
        {
            dec.low[i] = lo;
            dec.high[i] = hi;
            dec.unnormalize_mask[i] = m as u8;
        }
        let raw = f32s(&c["raw"]);
        let rows = u(&c["chunk_len"]);
        let mut out = vec![0f32; raw.len()];
        decode_chunk(&raw, rows, &dec, &mut out).expect("decode");
        let e = &c["expected"];
        for (o, w) in out.iter().zip(f32s(&e["decoded"])) {
            assert!((o - w).abs() < 1e-6, "{name}: decoded {o} vs {w}");
        }
        let q = f32s(&c["ee_quat_xyzw"]);
        let m = chunk_motion(&out, u(&c["exec_horizon"]), &dec, [q[0], q[1], q[2], q[3]])
            .expect("motion");
        assert_eq!(
            m.close_row.map_or(-1, |r| r as i64),
            e["close_row"].as_i64().expect("row"),
            "{name}"
        );
        for (o, w) in m.net_translation.iter().zip(f32s(&e["net_translation"])) {
            assert!((o - w).abs() < 1e-6, "{name}: net {o} vs {w}");
        }
        let (phase, dist) = probe_distance(f3(&c["p_hat"]), f3(&c["ee_position"]), &m);
        assert_eq!(
            phase.as_str(),
            e["phase"].as_str().expect("phase"),
            "{name}"
        );
        match e["distance"].as_f64() {
            Some(w) => assert!(
                (f64::from(dist) - w).abs() <= 1e-5 * (1.0 + w),
                "{name}: {dist} vs {w}"
            ),
            None => assert!(
                dist.is_infinite() && e["distance"] == "inf",
                "{name}: {dist} vs {}",
                e["distance"]
            ),
        }
    }
}

#[test]
fn rope_matches_onnx_runtime_with_the_transformers_schedule() {
    for c in cases("rope.json") {
        let name = &c["name"];
        let (d, heads) = (u(&c["head_dim"]), u(&c["heads"]));
        let style =
            RopeStyle::from_name(c["rope_style"].as_str().expect("style")).expect("style name");
        let positions: Vec<i32> = c["positions"]
            .as_array()
            .expect("positions")
            .iter()
            .map(|p| p.as_i64().expect("pos") as i32)
            .collect();
        let max_pos = positions.iter().copied().max().unwrap_or(0) as usize + 1;
        let table = RopeTable::new(d, c["rope_base"].as_f64().expect("base") as f32, max_pos)
            .expect("table");
        let (x, want) = (f32s(&c["x"]), f32s(&c["expected"]));
        let mut got = x.clone();
        table
            .rotate(&mut got, heads, &positions, style)
            .expect("rotate");
        // Both sides multiply-add in f32 from f32 tables, so an f32-computed table (off by
        // ~1e-7·p rad) or a wrong exponent shows up far above this.
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-6 * (1.0 + w.abs()),
                "{name}[{i}]: {g} vs {w}"
            );
        }
        // Rotating back by −θ returns the input.
        let mut back = want.clone();
        for (row, &p) in back.chunks_exact_mut(heads * d).zip(&positions) {
            for head in row.chunks_exact_mut(d) {
                table.unrotate_head(head, p, style).expect("unrotate");
            }
        }
        for (i, (b, x)) in back.iter().zip(&x).enumerate() {
            assert!(
                (b - x).abs() <= 2e-6 * (1.0 + x.abs()),
                "{name}[{i}] unrotated: {b} vs {x}"
            );
        }
    }
}

#[test]
fn attention_matches_onnx_runtime() {
    for c in cases("attention.json") {
        let name = &c["name"];
        let shape = Shape {
            n_act: u(&c["n_act"]),
            n_heads: u(&c["n_heads"]),
            n_kv_heads: u(&c["n_kv_heads"]),
            head_dim: u(&c["head_dim"]),
            n_vis: u(&c["n_vis"]),
        };
        let style =
            RopeStyle::from_name(c["rope_style"].as_str().expect("style")).expect("style name");
        let positions = |v: &Value| -> Vec<i32> {
            v.as_array()
                .expect("pos")
                .iter()
                .map(|p| p.as_i64().expect("pos") as i32)
                .collect()
        };
        let (q_pos, k_pos) = (positions(&c["q_pos"]), positions(&c["k_pos"]));
        let max_pos = q_pos.iter().chain(&k_pos).copied().max().unwrap_or(0) as usize + 1;
        let table = RopeTable::new(
            shape.head_dim,
            c["rope_base"].as_f64().expect("base") as f32,
            max_pos,
        )
        .expect("table");
        let mut q = f32s(&c["q"]);
        if c["q_rotated"] != true {
            table
                .rotate(&mut q, shape.n_heads, &q_pos, style)
                .expect("rotate q");
        }
        let heads = match c["head"].as_i64().expect("head") {
            -1 => Heads::Mean,
            h => Heads::One(h as usize),
        };
        // Keys go through the arrival path (only the KV heads the selected heads read): raw bytes
        // as published (f32, or the bf16/f16 bit patterns), widened, rotated (unless pre-rotated)
        // and transposed in one pass.
        let k_dtype = Dtype::from_name(c["k_dtype"].as_str().expect("k_dtype")).expect("dtype");
        let k_bytes: Vec<u8> = match k_dtype {
            Dtype::F32 => f32s(&c["k"]).iter().flat_map(|x| x.to_le_bytes()).collect(),
            _ => c["k_bits"]
                .as_array()
                .expect("k_bits")
                .iter()
                .flat_map(|b| (b.as_u64().expect("bits") as u16).to_le_bytes())
                .collect(),
        };
        let rope = (c["k_rotated"] != true).then_some((&table, style));
        let mut kt = vec![0f32; shape.n_vis * shape.n_kv_heads * shape.head_dim];
        prepare_keys(shape, heads, &k_bytes, k_dtype, &k_pos, rope, &mut kt).expect("prepare keys");
        let lse = c["lse"].as_array().map(|_| f32s(&c["lse"]));
        let mut scratch = Scratch::new(shape.n_act, shape.n_vis);
        let mut map = vec![0f32; shape.n_vis];
        let inputs = Inputs {
            shape,
            q: &q,
            kt: &kt,
            scale: c["scale"].as_f64().expect("scale") as f32,
            heads,
            lse: lse.as_deref(),
        };
        let share = targeted_attention(&inputs, &mut scratch, &mut map).expect("attention");
        for (m, w) in map.iter().zip(f32s(&c["expected_map"])) {
            assert!((m - w).abs() < 2e-6, "{name}: map {m} vs {w}");
        }
        match (share, c["expected_vision_share"].as_f64()) {
            (Some(s), Some(w)) => {
                assert!((f64::from(s) - w).abs() < 1e-5, "{name}: share {s} vs {w}")
            }
            (None, None) => {}
            other => panic!("{name}: vision share {other:?}"),
        }
    }
}

#[test]
fn projection_matches_opencv() {
    for c in cases("projection.json") {
        let name = &c["name"];
        let dist = f32s(&c["distortion"]);
        let aff = f32s(&c["affine"]);
        let cam = CameraInfo {
            image_width: u(&c["image_width"]) as u32,
            image_height: u(&c["image_height"]) as u32,
            model_width: u(&c["model_width"]) as u32,
            model_height: u(&c["model_height"]) as u32,
            patch_size: u(&c["patch_size"]) as u32,
            grid_rows: u(&c["grid_rows"]) as u32,
            grid_cols: u(&c["grid_cols"]) as u32,
            fx: c["fx"].as_f64().expect("fx") as f32,
            fy: c["fy"].as_f64().expect("fy") as f32,
            cx: c["cx"].as_f64().expect("cx") as f32,
            cy: c["cy"].as_f64().expect("cy") as f32,
            distortion: [dist[0], dist[1], dist[2], dist[3], dist[4]],
            affine: [aff[0], aff[1], aff[2], aff[3], aff[4], aff[5]],
            ..Default::default()
        };
        let q = f32s(&c["cam_quat_xyzw"]);
        let pose = Pose {
            position: f3(&c["cam_position"]),
            quat_xyzw: [q[0], q[1], q[2], q[3]],
        };
        let e = &c["expected"];
        let got = project(f3(&c["point_base"]), &cam, &pose);
        if e["visible"] == true {
            let p = got.unwrap_or_else(|err| panic!("{name}: {err}"));
            for (g, w) in p
                .pixel
                .iter()
                .chain(&p.model_px)
                .zip(f32s(&e["pixel"]).iter().chain(&f32s(&e["model_px"])))
            {
                assert!((g - w).abs() < 2e-3, "{name}: {g} vs {w}");
            }
            let patch = e["patch"].as_array().expect("patch");
            assert_eq!(
                (p.patch.0, p.patch.1),
                (u(&patch[0]), u(&patch[1])),
                "{name}"
            );
        } else {
            let err = got.expect_err("visible but should not be");
            assert_eq!(
                err == NotVisible::Behind,
                e["pixel"].is_null(),
                "{name}: {err}"
            );
        }
    }
}

#[test]
fn region_by_radius_matches_numpy() {
    for c in cases("region.json") {
        let name = &c["name"];
        let cam = CameraInfo {
            patch_size: u(&c["patch_size"]) as u32,
            grid_rows: u(&c["grid_rows"]) as u32,
            grid_cols: u(&c["grid_cols"]) as u32,
            ..Default::default()
        };
        let (px, patch) = (f32s(&c["model_px"]), c["patch"].as_array().expect("patch"));
        let p = Projection {
            pixel: [px[0], px[1]],
            model_px: [px[0], px[1]],
            patch: (u(&patch[0]), u(&patch[1])),
        };
        let mut mask = vec![7u8; u(&c["grid_rows"]) * u(&c["grid_cols"])];
        let n = region_by_radius(
            &p,
            c["radius_px"].as_f64().expect("radius") as f32,
            &cam,
            &mut mask,
        );
        let want: Vec<u8> = c["expected_mask"]
            .as_array()
            .expect("mask")
            .iter()
            .map(|m| m.as_u64().expect("0/1") as u8)
            .collect();
        assert_eq!(mask, want, "{name}");
        assert_eq!(n, u(&c["expected_size"]), "{name}");
    }
}

#[test]
fn region_scores_match_numpy_and_scipy() {
    for c in cases("scores.json") {
        let name = &c["name"];
        let cams = c["cameras"].as_array().expect("cameras");
        let maps: Vec<Vec<f32>> = cams.iter().map(|m| f32s(&m["map"])).collect();
        let regions: Vec<Option<Vec<u8>>> = cams
            .iter()
            .map(|m| {
                m["region"].as_array().map(|r| {
                    r.iter()
                        .map(|x| x.as_u64().expect("mask value") as u8)
                        .collect()
                })
            })
            .collect();
        let views: Vec<CameraMap<'_>> = cams
            .iter()
            .zip(&maps)
            .zip(&regions)
            .map(|((m, map), region)| CameraMap {
                camera_index: u(&m["camera_index"]) as u32,
                cols: u(&m["cols"]),
                map,
                region: region.as_deref(),
            })
            .collect();
        let e = &c["expected"];
        match (consistency(&views), e["error"].as_str()) {
            (Ok(s), None) => {
                let close = |got: f32, key: &str, tol: f64| {
                    let w = e[key].as_f64().expect("number");
                    assert!(
                        (f64::from(got) - w).abs() <= tol * (1.0 + w.abs()),
                        "{name}: {key} {got} vs {w}"
                    );
                };
                // f32 running sums over up to 512 cells against float64.
                close(s.c_t, "c_t", 1e-5);
                close(s.lift, "lift", 1e-5);
                close(s.entropy, "entropy", 1e-5);
                assert_eq!(s.region_size, u(&e["region_size"]), "{name}");
                let peak = e["peak"].as_array().expect("peak");
                assert_eq!(
                    (s.peak.0 as usize, s.peak.1, s.peak.2),
                    (u(&peak[0]), u(&peak[1]), u(&peak[2])),
                    "{name}: peak"
                );
            }
            (Err(err), Some(want)) => {
                let got = match err {
                    ConsistencyError::TargetNotVisible => "target_not_visible",
                    ConsistencyError::EmptyRegion => "empty_region",
                    ConsistencyError::RegionSize(cam) => {
                        assert_eq!(cam as usize, u(&e["camera"]), "{name}");
                        "region_size"
                    }
                };
                assert_eq!(got, want, "{name}");
            }
            (got, want) => panic!("{name}: got {got:?}, expected {want:?}"),
        }
    }
}
