use ipc_schemas::*;

use super::choice::AttentionChoice;
use super::maps::{HeadMaps, MapBuilder};
use super::*;
use crate::sim::profile::overhead_camera;

const N_VIS: usize = 256;

/// A context with the 16 × 16 overhead camera; (0, 0, 0) lands in patch (8, 8).
fn context() -> ContextHeader {
    let (mut cam, pose) = overhead_camera([0.875, 0.0, 0.0, 0.0, 0.875, 0.0]);
    cam.pose = pose;
    let mut h = ContextHeader {
        n_cameras: 1,
        ..Default::default()
    };
    h.cameras[0] = cam;
    h
}

/// Two heads: head 0 uniform, head 1 with `peak` of its mass on `patch` (row-major index).
fn maps(layer: u32, patch: usize, peak: f32) -> HeadMaps {
    let mut m = vec![1.0 / N_VIS as f32; 2 * N_VIS];
    for (i, v) in m[N_VIS..].iter_mut().enumerate() {
        *v = if i == patch {
            peak
        } else {
            (1.0 - peak) / (N_VIS - 1) as f32
        };
    }
    let mut cameras = [CameraTokens::default(); MAX_CAMERAS];
    cameras[0] = CameraTokens {
        camera_index: 0,
        first_vis: 0,
        grid_rows: 16,
        grid_cols: 16,
    };
    HeadMaps {
        layer,
        model_id: 0xabc0 + u64::from(layer),
        n_heads: 2,
        n_vis: N_VIS,
        cameras,
        n_cameras: 1,
        maps: m,
        shares: None,
    }
}

/// A controller's state: it knows no episode (`common.episode` stays 0).
fn robot(closed: bool) -> RobotStateHeader {
    RobotStateHeader {
        gripper_closed: u32::from(closed),
        ..Default::default()
    }
}

fn start(episode: u64) -> EpisodeHeader {
    let mut h = EpisodeHeader {
        event: EpisodeEvent::Start as u32,
        ..Default::default()
    };
    h.common.episode = episode;
    h
}

fn end(episode: u64, outcome: Outcome) -> EpisodeHeader {
    let mut h = EpisodeHeader {
        event: EpisodeEvent::End as u32,
        outcome: outcome as u32,
        ..Default::default()
    };
    h.common.episode = episode;
    h
}

/// One episode: `approach` steps with head 1 on the target, then a close, then `after` steps.
fn episode(s: &mut Selector, ep: u64, outcome: Outcome, peak: f32) {
    s.episode(&start(ep));
    s.robot_state(&robot(false));
    for step in 0..5 {
        s.maps(ep, step, 0, maps(3, 8 * 16 + 8, peak));
    }
    s.robot_state(&robot(true));
    // After the close the policy attends elsewhere: these steps must not count.
    for step in 5..9 {
        s.maps(ep, step, 0, maps(3, 0, 0.9));
    }
    s.episode(&end(ep, outcome));
}

#[test]
fn the_head_that_looks_at_the_target_wins() {
    let mut s = Selector::new(Config::default());
    s.context(&context());
    for (ep, peak) in [(1, 0.5), (2, 0.4), (3, 0.6)] {
        episode(&mut s, ep, Outcome::Success, peak);
    }
    let r = s.finish().expect("ranking");
    assert_eq!((r.candidates[0].layer, r.candidates[0].head), (3, 1));
    assert_eq!(r.candidates[0].episodes, 3);
    assert_eq!(r.candidates[0].steps, 15);
    assert_eq!(r.model_id, 0xabc3);
    assert!(r.margin_se > 3.0, "{}", r.margin_se);
    // The uniform head's mass is |Ω| / n_vis and its lift 1.
    let uniform = &r.candidates[1];
    assert!((uniform.lift - 1.0).abs() < 1e-4, "{uniform:?}");
    assert!(r.candidates[0].mass > 0.4);
    assert_eq!(r.counts.scored, 3);
}

#[test]
fn failed_episodes_and_episodes_without_a_close_do_not_count() {
    let mut s = Selector::new(Config::default());
    s.context(&context());
    episode(&mut s, 1, Outcome::Success, 0.5);
    // A failed rollout that looked elsewhere during its approach.
    s.episode(&start(2));
    s.robot_state(&robot(false));
    for step in 0..5 {
        s.maps(2, step, 0, maps(3, 0, 0.9));
    }
    s.robot_state(&robot(true));
    s.episode(&end(2, Outcome::Failure));
    // A success that never closed the gripper.
    s.episode(&start(3));
    s.maps(3, 0, 0, maps(3, 0, 0.9));
    s.episode(&end(3, Outcome::Success));
    let r = s.finish().expect("ranking");
    assert_eq!(r.candidates[0].episodes, 1);
    assert_eq!((r.counts.successful, r.counts.no_close), (2, 1));
}

#[test]
fn missing_inputs_are_named() {
    let s = Selector::new(Config::default());
    assert!(matches!(s.finish(), Err(SelectError::NoTensors)));
    let mut s = Selector::new(Config::default());
    episode(&mut s, 1, Outcome::Success, 0.5);
    assert!(matches!(s.finish(), Err(SelectError::NoContext)));
    let mut s = Selector::new(Config::default());
    s.context(&context());
    episode(&mut s, 1, Outcome::Failure, 0.5);
    assert!(matches!(s.finish(), Err(SelectError::NoEvidence { .. })));
}

#[test]
fn a_target_out_of_view_is_counted_not_scored() {
    let mut s = Selector::new(Config::default());
    s.context(&context());
    let mut closed = robot(true);
    closed.ee_pose.position = [0.0, 0.0, 2.0]; // above the camera
    s.episode(&start(1));
    s.maps(1, 0, 0, maps(3, 0, 0.9));
    s.robot_state(&closed);
    s.episode(&end(1, Outcome::Success));
    assert_eq!(s.counts.steps_not_visible, 1);
    assert!(matches!(s.finish(), Err(SelectError::NoEvidence { .. })));
}

#[test]
fn the_choice_round_trips_and_unknown_keys_are_refused() {
    let mut s = Selector::new(Config::default());
    s.context(&context());
    episode(&mut s, 1, Outcome::Success, 0.5);
    episode(&mut s, 2, Outcome::Success, 0.6);
    let r = s.finish().expect("ranking");
    let c = AttentionChoice::from_ranking(&r, 1.5, &["a.mcap".into()]).expect("choice");
    let dir = std::env::temp_dir().join(format!("vigil-attention_select-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let path = dir.join("attention.toml");
    c.save(&path).expect("save");
    assert_eq!(AttentionChoice::load(&path).expect("load"), c);
    let text = std::fs::read_to_string(&path).expect("read");
    std::fs::write(&path, format!("colour = 1\n{text}")).expect("write");
    let err = AttentionChoice::load(&path).expect_err("unknown key");
    assert!(err.to_string().contains("colour"), "{err}");
    std::fs::write(&path, text.replace("schema = 1", "schema = 9")).expect("write");
    assert!(AttentionChoice::load(&path).is_err());
    std::fs::remove_dir_all(&dir).ok();
}

/// Two heads over MHA keys: head 0's query is the first key, so with a large scale it puts
/// (almost) all its mass there; head 1's query is zero, so its map is uniform. RoPE is marked
/// applied, so the known answer is the plain softmax.
#[test]
fn maps_are_the_softmax_of_the_rotated_scores() {
    let (n_vis, d) = (4usize, 8usize);
    let mut kh = KVisHeader {
        layer: 5,
        dtype: Dtype::F32 as u32,
        n_kv_heads: 2,
        head_dim: d as u32,
        n_vis: n_vis as u32,
        n_cameras: 1,
        rope_applied: 1,
        rope_style: RopeStyle::HalfSplit as u32,
        rope_base: 10_000.0,
        ..Default::default()
    };
    kh.cameras[0] = CameraTokens {
        camera_index: 0,
        first_vis: 0,
        grid_rows: 2,
        grid_cols: 2,
    };
    let qh = QActHeader {
        layer: 5,
        dtype: Dtype::F32 as u32,
        n_heads: 2,
        head_dim: d as u32,
        n_act: 1,
        rope_applied: 1,
        rope_style: RopeStyle::HalfSplit as u32,
        rope_base: 10_000.0,
        softmax_scale: 20.0,
        ..Default::default()
    };
    // K [n_vis, kv, d]: key j of both KV heads is the unit vector e_j.
    let mut k = vec![0f32; n_vis * 2 * d];
    for j in 0..n_vis {
        for kv in 0..2 {
            k[(j * 2 + kv) * d + j] = 1.0;
        }
    }
    let mut q = vec![0f32; 2 * d];
    q[0] = 1.0;
    let pos: Vec<i32> = (0..n_vis as i32).collect();
    let bytes = |v: &[f32]| bytemuck::cast_slice::<f32, u8>(v).to_vec();
    let m = MapBuilder::default()
        .maps(
            &kh,
            (&bytes(&k), bytemuck::cast_slice(&pos)),
            &qh,
            (&bytes(&q), bytemuck::cast_slice(&pos[..1]), &[]),
        )
        .expect("maps");
    let e = 20f32.exp();
    let want0 = e / (e + 3.0);
    assert!((m.head(0)[0] - want0).abs() < 1e-6, "{:?}", m.head(0));
    for &v in m.head(1) {
        assert!((v - 0.25).abs() < 1e-6);
    }
    // A mismatched pair is an error, not a map.
    let mut other = qh;
    other.head_dim = 4;
    assert!(MapBuilder::default()
        .maps(
            &kh,
            (&bytes(&k), bytemuck::cast_slice(&pos)),
            &other,
            (&bytes(&q), bytemuck::cast_slice(&pos[..1]), &[]),
        )
        .is_err());
}

#[test]
fn a_start_opens_a_fresh_episode_when_logs_reuse_ids() {
    let mut s = Selector::new(Config::default());
    s.context(&context());
    // A first log cut short after its episode 1 closed the gripper: no end record.
    s.episode(&start(1));
    s.maps(1, 0, 0, maps(3, 0, 0.9));
    s.robot_state(&robot(true));
    // The next log starts its own episode 1.
    episode(&mut s, 1, Outcome::Success, 0.5);
    let r = s.finish().expect("ranking");
    assert_eq!((r.candidates[0].head, r.candidates[0].steps), (1, 5));
}
