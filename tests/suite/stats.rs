//! Statistics the simulator's tests measure, as an outside statistician would: a ridge linear
//! probe cross-validated by episode, R² per coordinate, and ROC-AUC by ranks.

#![allow(dead_code)]

/// Ridge regression (λ = `lambda` · n) of 3-D labels on `train`'s rows (a bias column is
/// added); returns the weights, one column per output.
pub fn ridge(train: &[(Vec<f64>, [f64; 3])], lambda: f64) -> Vec<[f64; 3]> {
    let d = train[0].0.len() + 1;
    let mut a = vec![0f64; d * d];
    let mut b = vec![[0f64; 3]; d];
    let mut v = vec![0f64; d];
    for (h, y) in train {
        v[..d - 1].copy_from_slice(h);
        v[d - 1] = 1.0;
        for i in 0..d {
            if v[i] == 0.0 {
                continue;
            }
            let row = &mut a[i * d..(i + 1) * d];
            for (aij, vj) in row.iter_mut().zip(&v) {
                *aij += v[i] * vj;
            }
            for k in 0..3 {
                b[i][k] += v[i] * y[k];
            }
        }
    }
    for i in 0..d - 1 {
        a[i * d + i] += lambda * train.len() as f64;
    }
    a[(d - 1) * d + d - 1] += 1e-9;
    // Cholesky: A = L Lᵀ, then two triangular solves per output.
    let mut l = vec![0f64; d * d];
    for i in 0..d {
        for j in 0..=i {
            let s: f64 = (0..j).map(|k| l[i * d + k] * l[j * d + k]).sum();
            l[i * d + j] = if i == j {
                (a[i * d + i] - s).max(1e-12).sqrt()
            } else {
                (a[i * d + j] - s) / l[j * d + j]
            };
        }
    }
    let mut w = vec![[0f64; 3]; d];
    for k in 0..3 {
        let mut z = vec![0f64; d];
        for i in 0..d {
            z[i] = (b[i][k] - (0..i).map(|j| l[i * d + j] * z[j]).sum::<f64>()) / l[i * d + i];
        }
        for i in (0..d).rev() {
            w[i][k] =
                (z[i] - (i + 1..d).map(|j| l[j * d + i] * w[j][k]).sum::<f64>()) / l[i * d + i];
        }
    }
    w
}

/// R² of each coordinate of `w`'s predictions on `test`.
pub fn r2(w: &[[f64; 3]], test: &[(Vec<f64>, [f64; 3])]) -> [f64; 3] {
    let d = w.len();
    let mut out = [0f64; 3];
    for (k, o) in out.iter_mut().enumerate() {
        let mean = test.iter().map(|t| t.1[k]).sum::<f64>() / test.len() as f64;
        let (mut ss_res, mut ss_tot) = (0.0, 0.0);
        for (h, y) in test {
            let pred: f64 = h.iter().zip(w).map(|(v, wi)| v * wi[k]).sum::<f64>() + w[d - 1][k];
            ss_res += (y[k] - pred).powi(2);
            ss_tot += (y[k] - mean).powi(2);
        }
        *o = 1.0 - ss_res / ss_tot;
    }
    out
}

/// ROC-AUC of scores where `positive` ranks above negatives (ties count half).
pub fn auc(positive: &[f64], negative: &[f64]) -> f64 {
    if positive.is_empty() || negative.is_empty() {
        return 0.5;
    }
    let mut all: Vec<(f64, bool)> = positive
        .iter()
        .map(|&s| (s, true))
        .chain(negative.iter().map(|&s| (s, false)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Mid-ranks over ties.
    let mut rank_sum = 0.0;
    let mut i = 0;
    while i < all.len() {
        let mut j = i;
        while j < all.len() && all[j].0 == all[i].0 {
            j += 1;
        }
        let mid = (i + j + 1) as f64 / 2.0;
        rank_sum += mid * all[i..j].iter().filter(|x| x.1).count() as f64;
        i = j;
    }
    let (p, n) = (positive.len() as f64, negative.len() as f64);
    (rank_sum - p * (p + 1.0) / 2.0) / (p * n)
}

/// The larger of AUC and 1 − AUC: how well a score separates in either direction.
pub fn separation(positive: &[f64], negative: &[f64]) -> f64 {
    let a = auc(positive, negative);
    a.max(1.0 - a)
}

/// Standardises every feature column by the mean and standard deviation of `train` (what
/// scikit-learn's `StandardScaler` does), in place in both sets.
pub fn standardise(train: &mut [(Vec<f64>, [f64; 3])], test: &mut [(Vec<f64>, [f64; 3])]) {
    let d = train[0].0.len();
    let n = train.len() as f64;
    let mut mean = vec![0f64; d];
    let mut var = vec![0f64; d];
    for (h, _) in train.iter() {
        mean.iter_mut().zip(h).for_each(|(m, v)| *m += v / n);
    }
    for (h, _) in train.iter() {
        var.iter_mut()
            .zip(h.iter().zip(&mean))
            .for_each(|(s, (v, m))| *s += (v - m).powi(2) / n);
    }
    let sd: Vec<f64> = var.iter().map(|v| v.sqrt().max(1e-12)).collect();
    for (h, _) in train.iter_mut().chain(test.iter_mut()) {
        for ((v, m), s) in h.iter_mut().zip(&mean).zip(&sd) {
            *v = (*v - m) / s;
        }
    }
}

/// Principal-component scores of `train` and `test` (rows of width D) on the top `k`
/// directions of `train`, found by a randomized range finder with one power step (Halko et al.
/// 2011), both sets centred by `train`'s mean. What a statistician does before a ridge fit on
/// thousands of dimensions; with the hidden states' large gap between the latent's directions
/// and the noise it keeps the whole signal (a Gaussian sketch instead would fold the noise of
/// every other dimension into it).
pub fn pca_scores(
    train: &[Vec<f32>],
    test: &[Vec<f32>],
    k: usize,
    seed: u64,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let d = train[0].len();
    let n = train.len() as f64;
    let mut mean = vec![0f64; d];
    for h in train {
        mean.iter_mut()
            .zip(h)
            .for_each(|(m, v)| *m += f64::from(*v) / n);
    }
    let mean: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
    let centred = |h: &Vec<f32>| -> Vec<f32> { h.iter().zip(&mean).map(|(v, m)| v - m).collect() };
    let xc: Vec<Vec<f32>> = train.iter().map(centred).collect();
    let mut r = vigil::sim::world::Rng::new(&[0x00CA_5CAD, seed]);
    // Ω is D × k, stored by column.
    let omega: Vec<Vec<f32>> = (0..k)
        .map(|_| (0..d).map(|_| r.normal()).collect())
        .collect();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    // Z = Xᶜᵀ (Xᶜ Ω), accumulated row by row: column j of Z gains xᵢ (xᵢ · ωⱼ).
    let mut z = vec![vec![0f32; d]; k];
    for x in &xc {
        for (zj, oj) in z.iter_mut().zip(&omega) {
            let y = dot(x, oj);
            zj.iter_mut().zip(x).for_each(|(a, b)| *a += y * b);
        }
    }
    // Orthonormal columns (Gram–Schmidt twice, in f64).
    let mut q: Vec<Vec<f64>> = Vec::with_capacity(k);
    for zj in &z {
        let mut v: Vec<f64> = zj.iter().map(|&x| f64::from(x)).collect();
        for _ in 0..2 {
            for u in &q {
                let p: f64 = u.iter().zip(&v).map(|(a, b)| a * b).sum();
                v.iter_mut().zip(u).for_each(|(x, a)| *x -= p * a);
            }
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
        v.iter_mut().for_each(|x| *x /= norm);
        q.push(v);
    }
    let q: Vec<Vec<f32>> = q
        .iter()
        .map(|u| u.iter().map(|&x| x as f32).collect())
        .collect();
    let scores = |x: &[f32]| -> Vec<f64> { q.iter().map(|u| f64::from(dot(x, u))).collect() };
    let tr = xc.iter().map(|x| scores(x)).collect();
    let te = test.iter().map(|h| scores(&centred(h))).collect();
    (tr, te)
}
