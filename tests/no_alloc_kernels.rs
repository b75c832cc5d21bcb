//! One monitor step's kernels allocate nothing once their buffers exist: pooling, key
//! preparation, query rotation, attention, projection, region scores, decoding and the probe
//! distance — counted with a counting global allocator over many steps.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use ipc_schemas::*;
use vigil::kernels::attention::{prepare_keys, targeted_attention, Heads, Inputs, Scratch, Shape};
use vigil::kernels::camera::{consistency, project, region_by_radius, CameraMap};
use vigil::kernels::convert::to_f32;
use vigil::kernels::decode::{chunk_motion, decode_chunk, probe_distance};
use vigil::kernels::pool::mean_pool;
use vigil::kernels::rope::RopeTable;

struct Counting;

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCS: AtomicU64 = AtomicU64::new(0);

// SAFETY: forwards every call unchanged to the system allocator; it only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as ours, passed through.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.load(Ordering::Relaxed) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: same contract as ours, passed through.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_monitor_step_of_kernels_does_not_allocate() {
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
    let cam = CameraInfo {
        image_width: 256,
        image_height: 256,
        model_width: 224,
        model_height: 224,
        patch_size: 14,
        grid_rows: 16,
        grid_cols: 16,
        fx: 200.0,
        fy: 200.0,
        cx: 128.0,
        cy: 128.0,
        affine: [-0.875, 0.0, 224.0, 0.0, -0.875, 224.0],
        ..Default::default()
    };
    let pose = Pose {
        position: [0.0, 0.0, 1.0],
        quat_xyzw: [1.0, 0.0, 0.0, 0.0],
    };
    let mut dec = ActionDecoding {
        action_dim: 7,
        rotation_repr: RotationRepr::EulerXyz.into(),
        delta_frame: DeltaFrame::Ee.into(),
        translation_scale_m: 0.01,
        rotation_scale_rad: 0.1,
        gripper_index: 6,
        gripper_sign: 1.0,
        rotation_index: 3,
        ..Default::default()
    };
    for i in 0..7 {
        (dec.low[i], dec.high[i], dec.unnormalize_mask[i]) = (-1.0, 1.0, u8::from(i < 6));
    }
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
    COUNTING.store(true, Ordering::SeqCst);
    for _ in 0..5 {
        step(Heads::Mean);
        step(Heads::One(5));
    }
    COUNTING.store(false, Ordering::SeqCst);
    assert_eq!(ALLOCS.load(Ordering::SeqCst), 0);
}
