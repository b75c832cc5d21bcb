//! The sidecar's numerics as pure functions over slices: no iceoryx2, no allocation (callers
//! pass preallocated buffers; tables are built once at start-up).
//!
//! Data flows through them in the order of a step: [`pool`] averages a layer's hidden states
//! over a token range; [`decode`] turns the raw action chunk into metric motion and measures the
//! probe's distance d_t; [`rope`] rotates keys when `k_vis` arrives and queries when `q_act`
//! arrives; [`attention`] builds the targeted action-to-vision map M_t; [`camera`] projects the
//! probe's target p̂ into each camera's patch grid and scores the map on the region Ω (c_t,
//! lift, peak, entropy). Each module's doc states its formulas.

pub mod attention;
pub mod camera;
pub mod convert;
pub mod decode;
pub mod fastmath;
pub mod geometry;
pub mod pool;
pub mod rope;
pub mod scores;
