//! Camera geometry and attention consistency on the target region (docs/MONITORS.md §2).
//!
//! Projection of a base-frame point p with camera pose T_base←cam = (R, t): p_c = Rᵀ(p − t) in
//! the OpenCV camera frame (x right, y down, z forward); behind the camera when z ≤ 0. Pinhole
//! with OpenCV distortion: x = X/Z, y = Y/Z, r² = x² + y²,
//! x'' = x(1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2x²),
//! y'' = y(1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2y²) + 2 p2 x y, u = fx x'' + cx, v = fy y'' + cy;
//! then the model-input affine [u' v']ᵀ = A [u v 1]ᵀ and the patch (⌊v'/patch⌋, ⌊u'/patch⌋).
//!
//! Region Ω per camera: the patches whose centres lie within a radius (model-input pixels) of
//! the projected point, always including the patch that contains it; or the `context` target
//! mask. Scores over M_t (which sums to 1 over all cameras' n_vis patches):
//! c_t = Σ_{u∈Ω} M_t(u) over the cameras that see the target, lift = c_t / (|Ω| / n_vis),
//! the peak patch, and the entropy −Σ M ln M. No camera sees the target: `target_not_visible`.

use ipc_schemas::{CameraInfo, Pose};

use super::geometry::{quat_conj, quat_rotate, sub};

/// Where a point lands in one camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Image pixel (u, v).
    pub pixel: [f32; 2],
    /// Model-input pixel (u', v').
    pub model_px: [f32; 2],
    /// Patch (row, col) in the camera's grid.
    pub patch: (usize, usize),
}

/// Why a point is not visible in a camera.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum NotVisible {
    #[error("the point is behind the camera")]
    Behind,
    #[error("the point projects outside the image")]
    OutsideImage,
    #[error("the point falls outside the model input or its patch grid")]
    OutsideModelInput,
}

/// Projects base-frame `point` into `cam` posed at `t_base_cam`.
pub fn project(
    point: [f32; 3],
    cam: &CameraInfo,
    t_base_cam: &Pose,
) -> Result<Projection, NotVisible> {
    let pc = quat_rotate(
        quat_conj(t_base_cam.quat_xyzw),
        sub(point, t_base_cam.position),
    );
    if pc[2] <= 0.0 {
        return Err(NotVisible::Behind);
    }
    let (x, y) = (pc[0] / pc[2], pc[1] / pc[2]);
    let [k1, k2, p1, p2, k3] = cam.distortion;
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
    let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
    let (u, v) = (cam.fx * xd + cam.cx, cam.fy * yd + cam.cy);
    if !(0.0..cam.image_width as f32).contains(&u) || !(0.0..cam.image_height as f32).contains(&v) {
        return Err(NotVisible::OutsideImage);
    }
    let a = &cam.affine;
    let (mu, mv) = (a[0] * u + a[1] * v + a[2], a[3] * u + a[4] * v + a[5]);
    if !(0.0..cam.model_width as f32).contains(&mu) || !(0.0..cam.model_height as f32).contains(&mv)
    {
        return Err(NotVisible::OutsideModelInput);
    }
    let patch = cam.patch_size.max(1) as f32;
    let (row, col) = ((mv / patch) as usize, (mu / patch) as usize);
    if row >= cam.grid_rows as usize || col >= cam.grid_cols as usize {
        return Err(NotVisible::OutsideModelInput);
    }
    Ok(Projection {
        pixel: [u, v],
        model_px: [mu, mv],
        patch: (row, col),
    })
}

/// Marks Ω in `mask` (grid_rows × grid_cols, 1 = in Ω): patches whose centres lie within
/// `radius_px` of the projection, plus the patch containing it. Returns |Ω|.
pub fn region_by_radius(
    p: &Projection,
    radius_px: f32,
    cam: &CameraInfo,
    mask: &mut [u8],
) -> usize {
    let (rows, cols) = (cam.grid_rows as usize, cam.grid_cols as usize);
    let patch = cam.patch_size.max(1) as f32;
    let r2 = radius_px * radius_px;
    let mut n = 0;
    for (i, m) in mask.iter_mut().enumerate().take(rows * cols) {
        let (r, c) = (i / cols, i % cols);
        let (cu, cv) = ((c as f32 + 0.5) * patch, (r as f32 + 0.5) * patch);
        let (du, dv) = (cu - p.model_px[0], cv - p.model_px[1]);
        let inside = du * du + dv * dv <= r2 || (r, c) == p.patch;
        *m = u8::from(inside);
        n += usize::from(inside);
    }
    n
}

/// One camera's slice of M_t and its region (None: the target is not visible there).
#[derive(Clone, Copy, Debug)]
pub struct CameraMap<'a> {
    pub camera_index: u32,
    pub cols: usize,
    pub map: &'a [f32],
    pub region: Option<&'a [u8]>,
}

/// Scores of M_t on Ω.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Consistency {
    pub c_t: f32,
    pub lift: f32,
    /// |Ω| over the cameras that see the target.
    pub region_size: usize,
    /// Camera index, row, column of the largest entry of M_t.
    pub peak: (u32, usize, usize),
    /// −Σ M ln M, nats.
    pub entropy: f32,
}

/// Why consistency could not be scored.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ConsistencyError {
    #[error("no camera sees the target")]
    TargetNotVisible,
    #[error("camera {0}'s region does not match its map")]
    RegionSize(u32),
    #[error("the target region is empty")]
    EmptyRegion,
}

/// Scores the per-camera maps on their regions.
pub fn consistency(cameras: &[CameraMap<'_>]) -> Result<Consistency, ConsistencyError> {
    let n_vis: usize = cameras.iter().map(|c| c.map.len()).sum();
    let (mut c_t, mut omega, mut entropy, mut seen) = (0f32, 0usize, 0f32, false);
    let mut peak = (0u32, 0usize, 0usize, f32::NEG_INFINITY);
    for cam in cameras {
        for (i, &m) in cam.map.iter().enumerate() {
            if m > 0.0 {
                entropy -= m * m.ln();
            }
            if m > peak.3 {
                peak = (
                    cam.camera_index,
                    i / cam.cols.max(1),
                    i % cam.cols.max(1),
                    m,
                );
            }
        }
        if let Some(region) = cam.region {
            if region.len() != cam.map.len() {
                return Err(ConsistencyError::RegionSize(cam.camera_index));
            }
            seen = true;
            for (&m, &r) in cam.map.iter().zip(region) {
                if r != 0 {
                    c_t += m;
                    omega += 1;
                }
            }
        }
    }
    if !seen {
        return Err(ConsistencyError::TargetNotVisible);
    }
    if omega == 0 {
        return Err(ConsistencyError::EmptyRegion);
    }
    Ok(Consistency {
        c_t,
        lift: c_t * n_vis as f32 / omega as f32,
        region_size: omega,
        peak: (peak.0, peak.1, peak.2),
        entropy,
    })
}
