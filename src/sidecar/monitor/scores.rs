//! c_t, lift, peak and entropy of one attempt's M_t on the region around p̂ (docs/MONITORS.md §2):
//! each camera of the K block is found in the episode's `context`, posed (static cameras by
//! the context, wrist cameras by the attempt's `robot_state`), p̂ is projected and
//! the patches within `radius_patches` marked; cameras that do not see p̂ keep no region, and
//! none seeing it is `target_not_visible`. When the context carries target masks, Ω is the
//! mask instead (docs/MONITORS.md §2: "patches within a radius, or the target mask"): no
//! projection, and a camera whose mask is empty does not see the target.

use ipc_schemas::{CameraConvention, CameraMount, Pose, Reason, MAX_CAMERAS};

use super::Monitor;
use crate::clock::Clock;
use crate::kernels::camera::{consistency, project, region_by_radius, CameraMap, ConsistencyError};
use crate::sidecar::result::AttentionScores;

/// The largest vision share taken as consistent. A share is a part of one softmax row and
/// cannot exceed 1; the 1 % above it covers a publisher whose f32 log-sum-exp summed the same
/// scores in another order. A wrong RoPE style, θ, positions or scale give 2 to 100 and more.
pub const VISION_SHARE_MAX: f32 = 1.01;

/// Where one camera's grid sits in M_t and whether p̂ is in its view.
#[derive(Clone, Copy, Default)]
struct Placed {
    camera_index: u32,
    first: usize,
    len: usize,
    cols: usize,
    visible: bool,
}

impl<C: Clock> Monitor<C> {
    /// Scores the attempt's M_t on Ω(p̂); tried once per attempt.
    pub(super) fn score(&mut self, i: usize) {
        self.join.state_mut(i).scored = true;
        match self.place(i) {
            Ok(n) => self.region_scores(i, n),
            Err((kind, reason)) => self.fault(i, kind, reason),
        }
    }

    /// Marks Ω per camera into `self.masks`; the cameras placed.
    fn place(&mut self, i: usize) -> Result<([Placed; MAX_CAMERAS], usize), (&'static str, u32)> {
        let s = self.join.state(i);
        let c = s.common;
        let (ctx, context_masks) = self
            .contexts
            .at(c.episode, c.t_capture_ns)
            .ok_or(("no_context", Reason::MISSING_INPUT))?;
        let masked = !context_masks.is_empty();
        let (p_hat, Some(map)) = (s.partial.p_hat, s.attention.map()) else {
            return Err(("attention", Reason::REJECTED_INPUT));
        };
        if p_hat.is_none() && !masked {
            return Err(("attention", Reason::REJECTED_INPUT));
        }
        let radius = self.models.attention.map_or(0.0, |a| a.radius_patches);
        let robot = self.robot_of(i, true);
        let mut placed = [Placed::default(); MAX_CAMERAS];
        let n_ctx = (ctx.n_cameras as usize).min(MAX_CAMERAS);
        for (k, tok) in s.attention.cameras[..s.attention.n_cameras]
            .iter()
            .enumerate()
        {
            let (rows, cols) = (tok.grid_rows as usize, tok.grid_cols as usize);
            let first = tok.first_vis as usize;
            let len = rows * cols;
            if first.checked_add(len).is_none_or(|end| end > map.len()) {
                return Err(("camera_table", Reason::REJECTED_INPUT));
            }
            let at = ctx.cameras[..n_ctx]
                .iter()
                .position(|x| x.camera_index == tok.camera_index)
                .filter(|&j| {
                    let x = &ctx.cameras[j];
                    (x.grid_rows, x.grid_cols) == (tok.grid_rows, tok.grid_cols)
                        && x.convention == CameraConvention::OpenCv as u32
                })
                .ok_or(("camera_mismatch", Reason::REJECTED_INPUT))?;
            let cam = &ctx.cameras[at];
            let region = &mut self.masks[first..first + len];
            if masked {
                // The context's mask for this camera: Ω as the VLA's side marked it.
                let offset: usize = ctx.cameras[..at]
                    .iter()
                    .map(|x| (x.grid_rows * x.grid_cols) as usize)
                    .sum();
                let theirs = context_masks
                    .get(offset..offset + len)
                    .ok_or(("camera_mismatch", Reason::REJECTED_INPUT))?;
                region.copy_from_slice(theirs);
                placed[k] = Placed {
                    camera_index: tok.camera_index,
                    first,
                    len,
                    cols,
                    visible: region.contains(&1),
                };
                continue;
            }
            let Some(p_hat) = p_hat else {
                return Err(("attention", Reason::REJECTED_INPUT));
            };
            let pose: Pose = match CameraMount::try_from(cam.mount) {
                Ok(CameraMount::Static) => cam.pose,
                Ok(CameraMount::Wrist) => {
                    let r = match robot {
                        Some(Ok(r)) => r,
                        Some(Err(kind)) => return Err((kind, Reason::MISSING_INPUT)),
                        None => return Err(("robot_state_late", Reason::MISSING_INPUT)),
                    };
                    let n = (r.n_wrist as usize).min(MAX_CAMERAS);
                    let at = r.wrist_camera_index[..n]
                        .iter()
                        .position(|&x| x == tok.camera_index)
                        .ok_or(("no_wrist_pose", Reason::MISSING_INPUT))?;
                    r.wrist_poses[at]
                }
                Err(_) => return Err(("camera_mismatch", Reason::REJECTED_INPUT)),
            };
            let visible = match project(p_hat, cam, &pose) {
                Ok(pr) => {
                    region_by_radius(&pr, radius * cam.patch_size.max(1) as f32, cam, region);
                    true
                }
                Err(_) => false,
            };
            placed[k] = Placed {
                camera_index: tok.camera_index,
                first,
                len,
                cols,
                visible,
            };
        }
        Ok((placed, s.attention.n_cameras))
    }

    /// The median lift of the window ending at this attempt: the window before its step (as
    /// the approved attempts left it) plus this lift, kept as the state this attempt leads to.
    fn window_median(&mut self, c: &ipc_schemas::Common, lift: f32) -> Option<f32> {
        let k = self.th.lift_window as usize;
        let mut w = *self.lifts.begin(c.episode, c.step).0;
        w.push(lift);
        self.lifts
            .record(c.episode, c.step, c.attempt, c.t_publish_ns, &w);
        w.median(k)
    }

    fn region_scores(&mut self, i: usize, (placed, n): ([Placed; MAX_CAMERAS], usize)) {
        let s = self.join.state(i);
        let Some(map) = s.attention.map() else {
            return;
        };
        let blank = CameraMap {
            camera_index: 0,
            cols: 1,
            map: &[],
            region: None,
        };
        let mut cams = [blank; MAX_CAMERAS];
        for (c, p) in cams.iter_mut().zip(&placed[..n]) {
            *c = CameraMap {
                camera_index: p.camera_index,
                cols: p.cols,
                map: &map[p.first..p.first + p.len],
                region: p.visible.then(|| &self.masks[p.first..p.first + p.len]),
            };
        }
        let (share, common) = (s.attention.share, s.common);
        if share.is_some_and(|v| v > VISION_SHARE_MAX) {
            // exp(s − ℓ) summed over a subset of the keys ℓ was taken over cannot pass 1: the
            // published log-sum-exp was not taken over the scores vigil computed, so M_t, built
            // from the same keys and queries, is not the model's attention either.
            return self.fault(i, "vision_share_above_one", Reason::REJECTED_INPUT);
        }
        match consistency(&cams[..n]) {
            Ok(c) => {
                let median = self.window_median(&common, c.lift);
                let partial = &mut self.join.state_mut(i).partial;
                partial.lift_median = median;
                partial.attention = Some(AttentionScores {
                    c_t: c.c_t,
                    lift: c.lift,
                    entropy: c.entropy,
                    peak: (c.peak.0, c.peak.1 as u32, c.peak.2 as u32),
                    vision_share: share,
                })
            }
            Err(ConsistencyError::TargetNotVisible) => {
                self.fault(i, "target_not_visible", Reason::TARGET_NOT_VISIBLE)
            }
            Err(_) => self.fault(i, "region", Reason::REJECTED_INPUT),
        }
    }
}
