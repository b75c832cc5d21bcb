//! The action chunk the simulated policy emits: rows toward its intent's goal at the healthy
//! speed (or the unsafe-speed burst), with action noise and, on sampling re-runs, sampling
//! noise, in normalised units; and the executed rows' motion the world advances by.

use super::*;

impl Generator {
    /// Raw chunk [H, 7] and the executed rows' motion.
    pub(super) fn actions(
        &self,
        ep: &Episode,
        world: &World,
        intent: &Intent,
        draw: Draw,
        r: &mut Rng,
    ) -> (Vec<f32>, Vec<Move>) {
        let p = &self.profile;
        let dt = p.control_period_ns as f32 * 1e-9;
        let scale = self.decoding.translation_scale_m;
        // A healthy policy keeps under the policy's speed limit; the unsafe-speed failure runs
        // a factor above it.
        let limit = self.violations.speed_limit_m_s;
        let speed = if intent.fast {
            limit * self.difficulty.unsafe_speed_factor
        } else {
            self.difficulty.speed_m_s.min(0.6 * limit)
        };
        let v = speed * dt;
        let mut sampling = Rng::new(&[draw.sampling_seed, ep.episode, world.step, 31]);
        let mut raw = Vec::with_capacity(p.chunk_len * p.action_dim);
        let mut tool = world.tool;
        let mut closed = world.gripper_closed;
        let mut moves = Vec::new();
        for row in 0..p.chunk_len {
            let to = sub(intent.goal, tool);
            let n = dist(intent.goal, tool);
            let step = if n > 1e-9 {
                [
                    to[0] / n * n.min(v),
                    to[1] / n * n.min(v),
                    to[2] / n * n.min(v),
                ]
            } else {
                [0.0; 3]
            };
            closed = closed || world.held.is_some() || dist(tool, intent.goal) < 0.015;
            let mut x = [0f32; 7];
            for i in 0..3 {
                x[i] = step[i] / scale + self.difficulty.action_noise * r.normal();
                if draw.sampling {
                    x[i] += self.difficulty.sampling_noise * sampling.normal();
                }
            }
            for xi in x.iter_mut().take(6).skip(3) {
                *xi = self.difficulty.action_noise * r.normal();
            }
            x[6] = if closed { 1.0 } else { -1.0 };
            x.iter_mut()
                .take(6)
                .for_each(|xi| *xi = xi.clamp(-1.0, 1.0));
            let delta = [x[0] * scale, x[1] * scale, x[2] * scale];
            tool = add(tool, delta);
            if row < p.exec_horizon {
                moves.push(Move {
                    delta,
                    close: closed,
                    dt_s: dt,
                });
            }
            raw.extend_from_slice(&x);
        }
        (raw, moves)
    }
}
