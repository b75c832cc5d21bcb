"""What the SAFE heads share: the input map from pooled features to the network's inputs, SAFE's
time weights, and Adam — plain numpy, so training needs no deep-learning framework.

The input map is fitted once on the training episodes' steps and is the first nodes of every
exported graph: standardisation per feature (SAFE's choice), or, for wide features, whitened PCA
scores (`components`), which keeps a 4096-wide layer cheap to train and to run.
"""

from dataclasses import dataclass

import numpy as np


@dataclass
class InputMap:
    mean: np.ndarray  # [D]
    sd: np.ndarray  # [D]
    #: [D, k]: whitened PCA scores instead of standardised features, or None.
    projection: np.ndarray | None = None

    @property
    def dim(self):
        return len(self.mean)

    @property
    def width(self):
        return self.dim if self.projection is None else self.projection.shape[1]

    def __call__(self, x):
        return (x - self.mean) @ self.projection if self.projection is not None else (x - self.mean) / self.sd

    def nodes(self, g, x):
        """Appends this map to graph `g` after tensor `x` [1, D]; returns the output's name."""
        z = g.op("Sub", x, g.const("input.mean", self.mean[None]))
        if self.projection is None:
            return g.op("Mul", z, g.const("input.inv_sd", (1.0 / self.sd)[None]))
        return g.op("MatMul", z, g.const("pca.projection", self.projection))


def fit_input_map(feats, components=0, seed=0):
    """Fitted on every step of `feats` (a list of [T, D] float32 episodes)."""
    x_all = np.concatenate(feats)  # float32: at openvla's width a float64 copy is gigabytes
    mean, sd = x_all.mean(0, dtype=np.float64), x_all.std(0, dtype=np.float64) + 1e-6
    if not components:
        return InputMap(mean, sd)
    from sklearn.decomposition import PCA  # slow to import: probe.fit

    pca = PCA(n_components=components, whiten=True, svd_solver="randomized", random_state=seed).fit(x_all)
    projection = (pca.components_ / np.sqrt(pca.explained_variance_)[:, None]).T.astype(np.float64)
    return InputMap(pca.mean_.astype(np.float64), sd, projection)


def time_weights(T):
    """SAFE's weights on a failed episode's steps: early steps count more (mean 1)."""
    w = 5.0 * np.exp(-3.0 * np.arange(T) / T) + 1.0
    return w / w.mean()


def class_weights(failed):
    """Inverse-frequency weights of the failed and successful episodes (SAFE's `weights`)."""
    n_fail, n_ok = int(failed.sum()), int((~failed).sum())
    return {True: len(failed) / (2.0 * n_fail), False: len(failed) / (2.0 * n_ok)}


def sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z))


class Adam:
    def __init__(self, params, lr, clip=0.0):
        self.lr, self.t, self.clip = lr, 0, clip
        self.m = [np.zeros_like(p) for p in params]
        self.v = [np.zeros_like(p) for p in params]

    def step(self, params, grads, b1=0.9, b2=0.999):
        """One update; with `clip`, the gradients' global norm is capped first."""
        if self.clip:
            norm = np.sqrt(sum(float((g * g).sum()) for g in grads))
            if norm > self.clip:
                grads = [g * (self.clip / norm) for g in grads]
        self.t += 1
        for p, g, m, v in zip(params, grads, self.m, self.v):
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            p -= self.lr * (m / (1 - b1**self.t)) / (np.sqrt(v / (1 - b2**self.t)) + 1e-8)
