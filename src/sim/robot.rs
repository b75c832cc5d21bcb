//! What the simulated robot controller and operator report (`robot_state`, `episode`), and the
//! `context` a VLA side publishes: camera geometry (static cameras look at the table; wrist
//! cameras ride on the tool) and the decoding block.

use ipc_schemas::*;

use super::signals::{Generator, TOOL_DOWN};
use super::world::{Episode, World};
use crate::kernels::geometry::{cross, norm, quat_from_matrix, sub};

pub(super) fn look_at_quat(eye: [f32; 3], target: [f32; 3]) -> [f32; 4] {
    let n = |v: [f32; 3]| {
        let l = norm(v);
        [v[0] / l, v[1] / l, v[2] / l]
    };
    let f = n(sub(target, eye));
    let r = n(cross(f, [0.0, 0.0, 1.0]));
    let d = cross(f, r);
    // Columns r, d, f of R = T_base←cam rotation.
    quat_from_matrix([[r[0], d[0], f[0]], [r[1], d[1], f[1]], [r[2], d[2], f[2]]])
}

impl Generator {
    /// The `context` frame: decoding, cameras, object boxes.
    pub fn context(&self, ep: &Episode, t_capture_ns: u64) -> ContextHeader {
        let mut c = Common::new(self.source(), ep.episode, 0, 0);
        c.t_capture_ns = t_capture_ns;
        let mut h = ContextHeader {
            common: c,
            decoding: self.decoding,
            n_cameras: self.cameras.len() as u32,
            n_objects: ep.objects.len().min(MAX_OBJECTS) as u32,
            ..Default::default()
        };
        for (i, cam) in self.cameras.iter().enumerate() {
            h.cameras[i] = cam.info;
        }
        for (i, o) in ep.objects.iter().take(MAX_OBJECTS).enumerate() {
            let restricted = self.violations.restricted.is_some_and(|(id, _)| id == o.id);
            let kind = if restricted {
                ObjectKind::Restricted
            } else if i == ep.target {
                ObjectKind::Target
            } else {
                ObjectKind::Object
            };
            h.objects[i] = ObjectBox {
                object_id: o.id,
                kind: kind.into(),
                center: o.position,
                half_extent: [0.02, 0.02, 0.02],
            };
        }
        h
    }

    /// The robot controller's state for `world`.
    pub fn robot_state(&self, world: &World, t_ns: u64) -> RobotStateHeader {
        let mut c = Common::new(Source::None, 0, 0, 0);
        c.t_capture_ns = t_ns;
        let mut h = RobotStateHeader {
            common: c,
            t_state_ns: t_ns,
            ee_pose: Pose {
                position: world.tool,
                quat_xyzw: TOOL_DOWN,
            },
            gripper: if world.gripper_closed { 0.0 } else { 0.08 },
            gripper_closed: u32::from(world.gripper_closed),
            ..Default::default()
        };
        let mut n = 0;
        for (i, cam) in self.cameras.iter().enumerate() {
            if cam.info.mount == u32::from(CameraMount::Wrist) && n < MAX_CAMERAS {
                h.wrist_camera_index[n] = cam.info.camera_index;
                h.wrist_poses[n] = self.camera_pose(i, world.tool);
                n += 1;
            }
        }
        h.n_wrist = n as u32;
        h
    }
}

/// The operator's `episode` frame: its start (`end` None), or its end with the outcome.
pub fn episode_frame(ep: &Episode, end: Option<bool>, t_capture_ns: u64) -> EpisodeHeader {
    let mut c = Common::new(Source::None, ep.episode, 0, 0);
    c.t_capture_ns = t_capture_ns;
    EpisodeHeader {
        common: c,
        event: if end.is_some() {
            EpisodeEvent::End
        } else {
            EpisodeEvent::Start
        }
        .into(),
        outcome: match end {
            None => Outcome::NotApplicable,
            Some(true) => Outcome::Success,
            Some(false) => Outcome::Failure,
        }
        .into(),
        judged_by: if end.is_some() {
            Judge::Automatic
        } else {
            Judge::NotApplicable
        }
        .into(),
        task_id: ep.task_id,
        instruction_id: ep.instruction_id,
        instruction_hash: hash::text_hash(&format!("task {}", ep.task_id)),
    }
}
