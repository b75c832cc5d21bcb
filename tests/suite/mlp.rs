//! A small fixed-seed MLP regressor (one tanh hidden layer, Adam, mini-batches, squared error)
//! for the probe tests: enough to show what a non-linear probe gains over ridge on the same
//! rows, without a Python or ML dependency in the Rust tests. Inputs are expected standardised;
//! targets are standardised inside.

#![allow(dead_code)]

use vigil::sim::world::Rng;

pub struct Mlp {
    d: usize,
    h: usize,
    w1: Vec<f32>,
    b1: Vec<f32>,
    w2: Vec<f32>,
    b2: [f32; 3],
    y_mean: [f64; 3],
    y_sd: [f64; 3],
}

/// Adam's state for one parameter vector.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
}

impl Adam {
    fn new(n: usize) -> Adam {
        Adam {
            m: vec![0.0; n],
            v: vec![0.0; n],
        }
    }

    fn step(&mut self, p: &mut [f32], g: &[f32], lr: f32, t: i32) {
        let (b1, b2) = (0.9f32, 0.999f32);
        let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
        for i in 0..p.len() {
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
            p[i] -= lr * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + 1e-8);
        }
    }
}

impl Mlp {
    /// Fits `hidden` tanh units on `rows` for `epochs` passes of mini-batches of 64.
    pub fn fit(rows: &[(Vec<f64>, [f64; 3])], hidden: usize, epochs: usize, seed: u64) -> Mlp {
        let d = rows[0].0.len();
        let n = rows.len() as f64;
        let mut y_mean = [0f64; 3];
        let mut y_sd = [0f64; 3];
        for k in 0..3 {
            y_mean[k] = rows.iter().map(|r| r.1[k]).sum::<f64>() / n;
            y_sd[k] = (rows
                .iter()
                .map(|r| (r.1[k] - y_mean[k]).powi(2))
                .sum::<f64>()
                / n)
                .sqrt()
                .max(1e-12);
        }
        let x: Vec<f32> = rows
            .iter()
            .flat_map(|r| r.0.iter().map(|&v| v as f32))
            .collect();
        let y: Vec<[f32; 3]> = rows
            .iter()
            .map(|r| [0, 1, 2].map(|k| ((r.1[k] - y_mean[k]) / y_sd[k]) as f32))
            .collect();
        // The simulator's SplitMix64 stream, for the initial weights and the batch order.
        let mut s = Rng::from_seed(seed);
        let mut init = |n: usize, fan_in: usize| -> Vec<f32> {
            let a = (6.0 / fan_in as f32).sqrt();
            (0..n).map(|_| a * (2.0 * s.uniform() - 1.0)).collect()
        };
        let mut m = Mlp {
            d,
            h: hidden,
            w1: init(hidden * d, d),
            b1: vec![0.0; hidden],
            w2: init(3 * hidden, hidden),
            b2: [0.0; 3],
            y_mean,
            y_sd,
        };
        let (mut a1, mut ab1, mut a2, mut ab2) = (
            Adam::new(hidden * d),
            Adam::new(hidden),
            Adam::new(3 * hidden),
            Adam::new(3),
        );
        let mut order: Vec<usize> = (0..rows.len()).collect();
        let (mut g1, mut gb1, mut g2) = (
            vec![0f32; hidden * d],
            vec![0f32; hidden],
            vec![0f32; 3 * hidden],
        );
        let (mut z, mut dz) = (vec![0f32; hidden], vec![0f32; hidden]);
        let mut t = 0;
        for epoch in 0..epochs {
            for i in (1..order.len()).rev() {
                order.swap(i, (s.next_u64() % (i as u64 + 1)) as usize);
            }
            // Step decay: the last third at a tenth of the rate.
            let lr = if epoch * 3 >= epochs * 2 { 2e-4 } else { 2e-3 };
            for batch in order.chunks(64) {
                g1.iter_mut().for_each(|g| *g = 0.0);
                gb1.iter_mut().for_each(|g| *g = 0.0);
                g2.iter_mut().for_each(|g| *g = 0.0);
                let mut gb2 = [0f32; 3];
                let scale = 1.0 / batch.len() as f32;
                for &r in batch {
                    let xr = &x[r * d..(r + 1) * d];
                    m.hidden_layer(xr, &mut z);
                    let out = m.output(&z);
                    let e = [0, 1, 2].map(|k| (out[k] - y[r][k]) * scale);
                    dz.iter_mut().for_each(|v| *v = 0.0);
                    for k in 0..3 {
                        gb2[k] += e[k];
                        let w = &m.w2[k * hidden..(k + 1) * hidden];
                        let g = &mut g2[k * hidden..(k + 1) * hidden];
                        for j in 0..hidden {
                            g[j] += e[k] * z[j];
                            dz[j] += e[k] * w[j];
                        }
                    }
                    for j in 0..hidden {
                        let dj = dz[j] * (1.0 - z[j] * z[j]);
                        gb1[j] += dj;
                        let g = &mut g1[j * d..(j + 1) * d];
                        g.iter_mut().zip(xr).for_each(|(g, xv)| *g += dj * xv);
                    }
                }
                t += 1;
                a1.step(&mut m.w1, &g1, lr, t);
                ab1.step(&mut m.b1, &gb1, lr, t);
                a2.step(&mut m.w2, &g2, lr, t);
                ab2.step(&mut m.b2, &gb2, lr, t);
            }
        }
        m
    }

    fn hidden_layer(&self, x: &[f32], z: &mut [f32]) {
        for (j, zj) in z.iter_mut().enumerate() {
            let w = &self.w1[j * self.d..(j + 1) * self.d];
            *zj = (w.iter().zip(x).map(|(a, b)| a * b).sum::<f32>() + self.b1[j]).tanh();
        }
    }

    fn output(&self, z: &[f32]) -> [f32; 3] {
        [0, 1, 2].map(|k| {
            let w = &self.w2[k * self.h..(k + 1) * self.h];
            w.iter().zip(z).map(|(a, b)| a * b).sum::<f32>() + self.b2[k]
        })
    }

    pub fn predict(&self, x: &[f64]) -> [f64; 3] {
        let xf: Vec<f32> = x.iter().map(|&v| v as f32).collect();
        let mut z = vec![0f32; self.h];
        self.hidden_layer(&xf, &mut z);
        let o = self.output(&z);
        [0, 1, 2].map(|k| f64::from(o[k]) * self.y_sd[k] + self.y_mean[k])
    }

    /// R² per coordinate on `test`.
    pub fn r2(&self, test: &[(Vec<f64>, [f64; 3])]) -> [f64; 3] {
        let n = test.len() as f64;
        let pred: Vec<[f64; 3]> = test.iter().map(|r| self.predict(&r.0)).collect();
        [0, 1, 2].map(|k| {
            let mean = test.iter().map(|r| r.1[k]).sum::<f64>() / n;
            let ss_tot: f64 = test.iter().map(|r| (r.1[k] - mean).powi(2)).sum();
            let ss_res: f64 = test
                .iter()
                .zip(&pred)
                .map(|(r, p)| (r.1[k] - p[k]).powi(2))
                .sum();
            1.0 - ss_res / ss_tot.max(1e-300)
        })
    }
}
