"""The SAFE failure score's LSTM head (docs/MONITORS.md §3, after SAFE's `failure_prob/model/lstm.py`):
one LSTM layer over an episode's pooled features, a linear read-out and a sigmoid at every step,
so the score p_t of step t depends on every step so far.

Data flow: features [T, D] → the input map (standardise, or whitened PCA) → LSTM (hidden H, gates
in ONNX order i, o, f, c) → p_t = σ(v · h_t + v₀). SAFE's loss (its `cumsum = False` branch):
binary cross-entropy per step with failure the positive class, a failed episode's steps weighted
by w_t = 5 e^{−3t/T} + 1 (mean 1), averaged over each episode's steps, episodes weighted by their
class's inverse frequency. Trained in numpy by back-propagation through time over mini-batches of
episodes padded to the longest (padding is masked out of the loss; the LSTM is causal, so it never
reaches a real step), with Adam and gradient-norm clipping.

Exported for streaming (`graph`): one step per call — `hidden_pooled` [1, D] with the state `h`,
`c` [1, 1, H] in; `p_fail` [1, 1] and the new state `h_out`, `c_out` out — so the sidecar's cost
per step is constant; the state starts at zeros at each episode's first step.
"""

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from .nn import Adam, InputMap, class_weights, fit_input_map, sigmoid, time_weights
from .onnx_graph import Graph

INPUT, OUTPUT, STATE = "hidden_pooled", "p_fail", ("h", "c")
STATE_OUT = ("h_out", "c_out")


@dataclass
class Lstm:
    inputs: InputMap
    W: np.ndarray  # [4H, k]  gates i, o, f, c
    R: np.ndarray  # [4H, H]
    b: np.ndarray  # [4H]
    v: np.ndarray  # [H]
    v0: np.ndarray  # [1]

    @property
    def hidden(self):
        return self.R.shape[1]

    def params(self):
        return [self.W, self.R, self.b, self.v, self.v0]

    def forward(self, x, keep=False):
        """x: [B, T, k] mapped inputs. Returns logits [B, T] (and the cache for `backward`)."""
        B, T, _ = x.shape
        H = self.hidden
        xg = x @ self.W.T + self.b
        h, c = np.zeros((B, H)), np.zeros((B, H))
        cache = []
        hs = np.empty((B, T, H))
        for t in range(T):
            g = xg[:, t] + h @ self.R.T
            i, o, f = sigmoid(g[:, :H]), sigmoid(g[:, H : 2 * H]), sigmoid(g[:, 2 * H : 3 * H])
            cc = np.tanh(g[:, 3 * H :])
            c_prev, h_prev = c, h
            c = f * c + i * cc
            tc = np.tanh(c)
            h = o * tc
            hs[:, t] = h
            if keep:
                cache.append((i, o, f, cc, c_prev, tc, h_prev))
        z = hs @ self.v + self.v0[0]
        return (z, (x, hs, cache)) if keep else z

    def backward(self, dz, state):
        """Gradients of the loss whose derivative by the logits is dz [B, T], in `params` order."""
        x, hs, cache = state
        H = self.hidden
        dv, dv0 = np.einsum("bt,bth->h", dz, hs), np.array([dz.sum()])
        dh_out = dz[:, :, None] * self.v
        B, T, _ = hs.shape
        dG = np.empty((B, T, 4 * H))
        dh_next, dc_next = np.zeros((B, H)), np.zeros((B, H))
        dR = np.zeros_like(self.R)
        for t in range(T - 1, -1, -1):
            i, o, f, cc, c_prev, tc, h_prev = cache[t]
            dh = dh_out[:, t] + dh_next
            dc = dh * o * (1 - tc * tc) + dc_next
            dg = np.concatenate(
                [dc * cc * i * (1 - i), dh * tc * o * (1 - o), dc * c_prev * f * (1 - f), dc * i * (1 - cc * cc)], axis=1
            )
            dG[:, t] = dg
            dR += dg.T @ h_prev
            dh_next, dc_next = dg @ self.R, dc * f
        flat = dG.reshape(-1, 4 * H)
        return [flat.T @ x.reshape(-1, x.shape[2]), dR, flat.sum(0), dv, dv0]

    def p(self, x):
        """p_t for every step of one episode's raw features [T, D]."""
        return sigmoid(self.forward(self.inputs(x.astype(np.float64))[None])[0])

    score = p  # SAFE's LSTM score is the per-step probability itself, not a running sum


def batch(xs, failed, cw):
    """Pads episodes ([T, k] each) to the longest; returns inputs, targets and per-step weights
    (time weights on failures, 1/T per episode, the class weight, 0 on padding)."""
    T = max(len(x) for x in xs)
    x = np.zeros((len(xs), T, xs[0].shape[1]))
    y, w = np.zeros((len(xs), T)), np.zeros((len(xs), T))
    for n, (e, f) in enumerate(zip(xs, failed)):
        x[n, : len(e)] = e
        y[n, : len(e)] = float(f)
        w[n, : len(e)] = (time_weights(len(e)) if f else np.ones(len(e))) * cw[bool(f)] / len(e)
    return x, y, w / len(xs)


def loss_and_grads(model, x, y, w, weight_decay=0.0):
    """Weighted per-step BCE (failure positive) over a padded batch, and its gradients."""
    z, state = model.forward(x, keep=True)
    # log σ(z) and log(1 − σ(z)) without overflow.
    bce = np.logaddexp(0.0, z) - y * z
    decayed = (model.W, model.R, model.v)
    loss = float((w * bce).sum()) + 0.5 * weight_decay * sum(float((p * p).sum()) for p in decayed)
    grads = model.backward(w * (sigmoid(z) - y), state)
    for n in (0, 1, 3):
        grads[n] = grads[n] + weight_decay * model.params()[n]
    return loss, grads


def init(inputs: InputMap, hidden, rng):
    """PyTorch's LSTM initialisation: every weight uniform in ±1/√H."""
    a, k = 1.0 / np.sqrt(hidden), inputs.width
    u = lambda *s: rng.uniform(-a, a, s)  # noqa: E731
    return Lstm(inputs, u(4 * hidden, k), u(4 * hidden, hidden), u(4 * hidden), u(hidden), u(1))


def train_lstm(feats, failed, hidden=256, epochs=10, lr=1e-3, weight_decay=1e-4, seed=0, components=0, batch_size=16, clip=1.0):
    # One BLAS thread: the step-by-step products are small, and threads fighting over two cores
    # made them three times slower (measured).
    with threadpool_limits(1, user_api="blas"):
        return _train(feats, failed, hidden, epochs, lr, weight_decay, seed, components, batch_size, clip)


def _train(feats, failed, hidden, epochs, lr, weight_decay, seed, components, batch_size, clip):
    rng = np.random.default_rng(seed)
    model = init(fit_input_map(feats, components, seed), hidden, rng)
    xs = [model.inputs(f.astype(np.float64)) for f in feats]  # once: the input map is fixed
    cw = class_weights(failed)
    opt = Adam(model.params(), lr, clip)
    for _ in range(epochs):
        # Episodes of similar length share a batch so little is padding; the batches' order is random.
        order = sorted(rng.permutation(len(xs)), key=lambda e: len(xs[e]))
        chunks = [order[i : i + batch_size] for i in range(0, len(order), batch_size)]
        for n in rng.permutation(len(chunks)):
            idx = chunks[n]
            x, y, w = batch([xs[e] for e in idx], failed[idx], cw)
            _, grads = loss_and_grads(model, x, y, w, weight_decay)
            opt.step(model.params(), grads)
    return model


def graph(model: Lstm):
    """The streaming graph: one step's features and state in, p_fail and the new state out."""
    g = Graph()
    H, k = model.hidden, model.inputs.width
    z = model.inputs.nodes(g, INPUT)
    seq = g.op("Reshape", z, g.ints("shape.seq", [1, 1, k]))  # [seq 1, batch 1, k]
    W, R = g.const("lstm.W", model.W[None]), g.const("lstm.R", model.R[None])
    B = g.const("lstm.B", np.concatenate([model.b, np.zeros(4 * H)])[None])
    g.node("LSTM", [seq, W, R, B, "", STATE[0], STATE[1]], ["", STATE_OUT[0], STATE_OUT[1]], hidden_size=H)
    h = g.op("Reshape", STATE_OUT[0], g.ints("shape.row", [1, H]))
    g.dense(h, model.v[:, None], model.v0, "logistic", "readout", name=OUTPUT)
    doc = "vigil SAFE LSTM head: one step's pooled hidden state and (h, c) -> p_fail and the new (h, c); start at zeros"
    state = [(n, (1, 1, H)) for n in STATE]
    return g.model([(INPUT, (1, model.inputs.dim)), *state], [(OUTPUT, (1, 1)), *[(n, (1, 1, H)) for n in STATE_OUT]], doc)
