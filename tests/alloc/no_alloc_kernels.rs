//! One monitor step's kernels allocate nothing once their buffers exist: pooling, key
//! preparation, query rotation, attention, projection, region scores, decoding and the probe
//! distance — counted with a counting global allocator over many steps.

use ipc_schemas::*;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::camera::{consistency, project, region_by_radius, CameraMap};
use vigil::kernels::convert::to_f32;
use vigil::kernels::decode::{chunk_motion, decode_chunk, probe_distance};
use vigil::kernels::pool::mean_pool;
use vigil::kernels::rope::RopeTable;
use vigil::sim::profile::{libero_decoding, overhead_camera};

use crate::counting;

#[test]
fn a_monitor_step_of_kernels_does_not_allocate() {
    let _serial = counting::serial();
    assert!(
        counting::counts_allocations(),
        "the counting allocator counts"
    );
    // Start-up: every buffer and table, sized for the openvla shape.
    let shape = Shape {
        n_act: 7,
        n_heads: 32,
        n_kv_heads: 32,
        head_dim: 128,
        n_vis: 256,
    };
    let (n_tok, dim) = (284, 4096);
    let hidden: Vec<u8> = (0..n_tok * dim)
        .flat_map(|i| {
            half::bf16::from_f32((i % 97) as f32 * 0.01)
                .to_bits()
                .to_le_bytes()
        })
        .collect();
    let k_raw: Vec<u8> = (0..256 * 32 * 128)
        .flat_map(|i| {
            half::bf16::from_f32((i % 31) as f32 * 0.03 - 0.4)
                .to_bits()
                .to_le_bytes()
        })
        .collect();
    let q_raw: Vec<u8> = (0..7 * 32 * 128)
        .flat_map(|i| {
            half::bf16::from_f32((i % 13) as f32 * 0.05 - 0.3)
                .to_bits()
                .to_le_bytes()
        })
        .collect();
    let k_pos: Vec<i32> = (1..=256).collect();
    let q_pos: Vec<i32> = (277..284).collect();
    let table = RopeTable::new(128, 10_000.0, 4096).expect("table");
    let mut pooled = vec![0f32; dim];
    let mut kt = vec![0f32; 256 * 32 * 128];
    let mut q = vec![0f32; 7 * 32 * 128];
    let mut scratch = Scratch::new(7, 256);
    let mut map = vec![0f32; 256];
    let mut mask = [0u8; 256];
    let (cam, pose) = overhead_camera([-0.875, 0.0, 224.0, 0.0, -0.875, 224.0]);
    let dec = libero_decoding(DeltaFrame::Ee, 0.0);
    let raw_chunk = [0.3f32, -0.1, 0.05, 0.0, 0.0, 0.0, -1.0];
    let mut decoded = [0f32; 7];

    let mut step = |heads: Heads| {
        mean_pool(&hidden, Dtype::Bf16, n_tok, dim, 1..257, &mut pooled).expect("pool");
        prepare_keys(
            shape,
            heads,
            &k_raw,
            Dtype::Bf16,
            &k_pos,
            Some((&table, RopeStyle::HalfSplit)),
            &mut kt,
        )
        .expect("keys");
        to_f32(&q_raw, Dtype::Bf16, &mut q).expect("q");
        table
            .rotate(&mut q, 32, &q_pos, RopeStyle::HalfSplit)
            .expect("rotate q");
        let inputs = Inputs {
            shape,
            q: &q,
            kt: &kt,
            scale: 1.0 / 128f32.sqrt(),
            heads,
            lse: None,
        };
        targeted_attention(&inputs, &mut scratch, &mut map).expect("attention");
        let p = project([0.05, -0.02, 0.0], &cam, &pose).expect("visible");
        region_by_radius(&p, 21.0, &cam, &mut mask);
        let s = consistency(&[CameraMap {
            camera_index: 0,
            cols: 16,
            map: &map,
            region: Some(&mask),
        }])
        .expect("scores");
        decode_chunk(&raw_chunk, 1, &dec, &mut decoded).expect("decode");
        let m = chunk_motion(&decoded, 1, &dec, [0.0, 0.0, 0.0, 1.0]).expect("motion");
        let (_, d) = probe_distance([0.5, 0.1, 0.05], [0.4, 0.0, 0.3], &m);
        assert!(s.c_t > 0.0 && d.is_finite());
    };
    step(Heads::Mean);
    counting::count(true);
    for _ in 0..5 {
        step(Heads::Mean);
        step(Heads::One(5));
    }
    counting::count(false);
    assert_eq!(counting::allocs(), 0);
}
