//! The attention trigger's lift median (docs/MONITORS.md §2 triggers on a low lift): the lifts of
//! an episode's last `lift_window` attention-valid steps, and their median. With a window of 1 the
//! trigger is the step's own lift, as the design states; a longer window trades a delay of about
//! half its length for robustness to single steps whose attention misses the region (measured on
//! the `openvla` profile, where 12% of clean episodes have one such step). The sidecar keeps one
//! per attempt in a [`super::history::History`], so only approved attempts advance it; `vigil
//! calibrate` reduces an episode with the same window, so the threshold and the live trigger agree.

/// Longest window (steps).
pub const MAX_LIFT_STEPS: usize = 32;

/// The last lifts, oldest first once full (a ring). Fixed-size: copying never allocates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LiftMedian {
    values: [f32; MAX_LIFT_STEPS],
    len: usize,
    next: usize,
}

impl Default for LiftMedian {
    fn default() -> Self {
        LiftMedian {
            values: [0.0; MAX_LIFT_STEPS],
            len: 0,
            next: 0,
        }
    }
}

impl LiftMedian {
    pub fn push(&mut self, lift: f32) {
        self.values[self.next] = lift;
        self.next = (self.next + 1) % MAX_LIFT_STEPS;
        self.len = (self.len + 1).min(MAX_LIFT_STEPS);
    }

    /// The median of the last `k` lifts (the mean of the two middle ones for an even `k`);
    /// None until `k` were pushed, or for `k` = 0 or above [`MAX_LIFT_STEPS`].
    pub fn median(&self, k: usize) -> Option<f32> {
        if k == 0 || k > MAX_LIFT_STEPS || self.len < k {
            return None;
        }
        let mut last = [0f32; MAX_LIFT_STEPS];
        for (j, v) in last[..k].iter_mut().enumerate() {
            *v = self.values[(self.next + MAX_LIFT_STEPS - 1 - j) % MAX_LIFT_STEPS];
        }
        let w = &mut last[..k];
        w.sort_unstable_by(f32::total_cmp);
        Some(if k % 2 == 1 {
            w[k / 2]
        } else {
            0.5 * (w[k / 2 - 1] + w[k / 2])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_median_is_over_the_last_k_and_waits_for_them() {
        let mut w = LiftMedian::default();
        assert_eq!(w.median(1), None);
        for x in [5.0, 1.0, 3.0] {
            w.push(x);
        }
        assert_eq!(w.median(1), Some(3.0));
        assert_eq!(w.median(3), Some(3.0));
        assert_eq!(w.median(2), Some(2.0), "mean of 1 and 3");
        assert_eq!(w.median(4), None);
        assert_eq!(w.median(0), None);
        // Past the ring's length only the newest count.
        for x in 0..40 {
            w.push(x as f32);
        }
        assert_eq!(w.median(3), Some(38.0));
        assert_eq!(w.median(MAX_LIFT_STEPS), Some(23.5));
        assert_eq!(w.median(MAX_LIFT_STEPS + 1), None);
    }
}
