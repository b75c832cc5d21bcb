"""The SAFE failure score's heads (docs/MONITORS.md §3) — the MLP here, after SAFE's
`failure_prob/model/indep.py`, the LSTM in `lstm.py` — and SAFE's evaluation protocol, with a
training-free baseline beside them.

Data flow: `collect` keeps every episode with an outcome as (features [T, D], failed, task);
`protocol` repeats, over seeds, a random split of the *tasks* into seen (~70 %) and unseen, trains
on most of the seen tasks' episodes and scores the rest of them (seen) and every episode of the
unseen tasks. The head maps each step's pooled features to p_t ∈ (0, 1) (standardise → 2 ReLU
layers of 256 → sigmoid) and the episode's score is s_t = Σ_{τ≤t} p_τ. SAFE's loss on a whole
episode: the mean over its steps of s_t for a success (pushed down) and of w_t · (−s_t) for a
failure (pushed up, early steps weighted more: w_t = 5 e^{−3 t/T} + 1, normalised to mean 1),
the classes weighted by their inverse frequency. Trained here by full-batch-per-episode Adam in
numpy, so no deep-learning framework is needed; exported as the per-step graph (`hidden_pooled`
[1, D] → `p_fail` [1, 1]) — the caller sums. (The LSTM's score is its per-step p_t itself.)

Metrics (SAFE's): for each evaluated task, its shortest evaluated rollout's length T_min; each
episode's score is max_{t < T_min} s_t (the head's score at step t); ROC-AUC and PR-AUC (average precision) of failure (and,
beside them, the ROC-AUC of the max over the whole episode, `roc_auc_full`); and
the mean detection time (first step over the threshold that lets 5 % of the evaluated successes
alarm, as a fraction of the episode) of the failures that alarm. Baseline: the Mahalanobis
distance of each step's features (PCA 32, whitened) to the training successes, running max.
"""

import os
from dataclasses import dataclass

import numpy as np

from vigil_tools.dataset import episodes, log_files, run_metadata

from . import TrainError, lstm, manifest
from .nn import Adam, InputMap, class_weights, fit_input_map, sigmoid, time_weights
from .onnx_graph import Graph, save

INPUT, OUTPUT = "hidden_pooled", "p_fail"
MIN_PER_CLASS = 5


@dataclass
class Data:
    features: list  # [T, D] float32 per episode
    failed: np.ndarray  # [E] bool
    task: np.ndarray  # [E] int
    files: list
    model_id: int
    profile: str | None
    action_model_id: int | None = None


def collect(logs, layer, tokens=None, source="base") -> Data:
    feats, failed, task, files, ids, profiles = [], [], [], [], set(), set()
    action_ids = set()
    for log in logs:
        fs = log_files(log)
        files += fs
        profiles.add(run_metadata(fs).get("profile"))
        for ep in episodes(fs, layer=layer, tokens=tokens, source=source):
            if feats and ep.features.shape[1] != feats[0].shape[1]:
                raise TrainError(f"{log}: episode {ep.episode} has {ep.features.shape[1]} features, earlier ones {feats[0].shape[1]}")
            feats.append(ep.features.astype(np.float32))
            failed.append(not ep.success)
            task.append(ep.task_id)
            ids.add(ep.model_id)
            action_ids.add(ep.action_model_id)
    failed = np.array(failed, dtype=bool)
    if failed.sum() < MIN_PER_CLASS or (~failed).sum() < MIN_PER_CLASS:
        raise TrainError(
            f"a failure head needs at least {MIN_PER_CLASS} failed and {MIN_PER_CLASS} successful episodes; "
            f"the logs have {int(failed.sum())} failed and {int((~failed).sum())} successful"
        )
    if len(ids) > 1:
        raise TrainError("the logs mix hidden states of several models: train one at a time")
    profiles.discard(None)
    try:
        action_id = manifest.action_model_id(action_ids)
    except ValueError as e:
        raise TrainError(str(e)) from None
    return Data(feats, failed, np.array(task), files, ids.pop(), ",".join(sorted(profiles)) or None,
                action_id)


@dataclass
class Mlp:
    inputs: InputMap
    layers: list  # [(W, b)], ReLU between, sigmoid after the last

    def logits(self, x, keep=False, projected=False):
        """The last layer's output per row of `x` (features, or `inputs(x)` when `projected`)."""
        h = x if projected else self.inputs(x)
        acts = [h]
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
            acts.append(h)
        return (h[:, 0], acts) if keep else h[:, 0]

    def p(self, x):
        return sigmoid(self.logits(x))

    def score(self, x):
        """s_t: the running sum of p over the episode's steps."""
        return np.cumsum(self.p(x))


def loss_and_grads(mlp, x, failed, weight=1.0, weight_decay=0.0, projected=False):
    """SAFE's loss on one episode and its gradients, [dW, db] per layer in order."""
    x, T = x.astype(np.float64), len(x)
    z, acts = mlp.logits(x, keep=True, projected=projected)
    p = 1.0 / (1.0 + np.exp(-z))
    s = np.cumsum(p)
    # dL/ds_t: the loss is the mean over steps of s_t (success) or of -w_t s_t (failure).
    ds = (-time_weights(T) if failed else np.ones(T)) * weight / T
    loss = float((ds * s).sum()) + 0.5 * weight_decay * sum(float((w * w).sum()) for w, _ in mlp.layers)
    # Through the cumsum (a reverse cumsum) and the sigmoid, then the layers.
    g = (np.cumsum(ds[::-1])[::-1] * p * (1 - p))[:, None]
    grads = []
    for i in range(len(mlp.layers) - 1, -1, -1):
        w, _ = mlp.layers[i]
        grads = [acts[i].T @ g + weight_decay * w, g.sum(0)] + grads
        if i:
            g = (g @ w.T) * (acts[i] > 0)
    return loss, grads


def train_mlp(feats, failed, hidden=256, n_layers=2, epochs=60, lr=1e-3, weight_decay=1e-4, seed=0, components=0):
    """SAFE's MLP head on standardised features, or on `components` whitened PCA scores (0: none)."""
    inputs = fit_input_map(feats, components, seed)
    rng = np.random.default_rng(seed)
    dims = [inputs.width] + [hidden] * (n_layers - 1) + [1]
    layers = [
        (rng.normal(0, np.sqrt(2.0 / a), (a, b)), np.zeros(b)) for a, b in zip(dims[:-1], dims[1:])
    ]
    mlp = Mlp(inputs, layers)
    params = [p for wb in layers for p in wb]
    opt = Adam(params, lr)
    class_w = class_weights(failed)
    xs = [inputs(f.astype(np.float64)) for f in feats]  # once: the input map is fixed
    for _ in range(epochs):
        for e in rng.permutation(len(feats)):
            f = bool(failed[e])
            _, grads = loss_and_grads(mlp, xs[e], f, class_w[f], weight_decay, projected=True)
            opt.step(params, grads)
    return mlp


def early_scores(scores, task):
    """Each episode's max score before its task's shortest rollout ends (SAFE's early metric)."""
    t_min = {t: min(len(s) for s, k in zip(scores, task) if k == t) for t in set(task.tolist())}
    return np.array([s[: t_min[k]].max() for s, k in zip(scores, task)])


def metrics(scores, failed, task, alarm_rate=0.05):
    from sklearn.metrics import average_precision_score, roc_auc_score  # slow to import: probe.fit

    early = early_scores(scores, task)
    if failed.all() or (~failed).all():
        return None
    thr = np.quantile([s.max() for s, f in zip(scores, failed) if not f], 1 - alarm_rate)
    times = [np.argmax(s > thr) / len(s) for s, f in zip(scores, failed) if f and s.max() > thr]
    full = np.array([s.max() for s in scores])
    return {
        "roc_auc": round(float(roc_auc_score(failed, early)), 6),
        "roc_auc_full": round(float(roc_auc_score(failed, full)), 6),
        "pr_auc": round(float(average_precision_score(failed, early)), 6),
        "detected": round(len(times) / int(failed.sum()), 6),
        "mean_detection_time": round(float(np.mean(times)), 6) if times else None,
        "episodes": int(len(failed)),
        "failed": int(failed.sum()),
    }


def mahalanobis(train_ok, feats, components=32, seed=0):
    from sklearn.decomposition import PCA  # slow to import: probe.fit

    pca = PCA(n_components=min(components, train_ok.shape[1]), whiten=True, random_state=seed).fit(train_ok)
    return [np.maximum.accumulate(np.linalg.norm(pca.transform(x), axis=1)) for x in feats]


def protocol(data: Data, head="mlp", seeds=(0, 1, 2), unseen_share=0.3, val_share=0.2, **options):
    """SAFE's evaluation over random seen/unseen task splits: per seed, the head (`HEADS[head]`,
    fitted with `options`) and the baseline scored on held-out seen-task episodes and on every
    episode of the unseen tasks."""
    tasks = np.unique(data.task)
    if len(tasks) < 3:
        raise TrainError(f"the protocol splits tasks into seen and unseen: the logs have {len(tasks)} task(s)")
    runs = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        unseen = set(rng.permutation(tasks)[: max(1, int(round(unseen_share * len(tasks))))].tolist())
        seen_eps = np.flatnonzero([t not in unseen for t in data.task])
        val = set(rng.permutation(seen_eps)[: int(round(val_share * len(seen_eps)))].tolist())
        train = [e for e in seen_eps if e not in val]
        f_train = data.failed[train]
        if f_train.sum() < 2 or (~f_train).sum() < 2:
            raise TrainError(f"seed {seed}: the seen tasks' training episodes hold {int(f_train.sum())} failures")
        model = HEADS[head].fit([data.features[e] for e in train], f_train, seed=seed, **options)
        ok = np.concatenate([data.features[e] for e in train if not data.failed[e]])
        run = {"seed": seed, "unseen_tasks": sorted(int(t) for t in unseen)}
        for name, idx in (("seen", sorted(val)), ("unseen", np.flatnonzero([t in unseen for t in data.task]))):
            fe, fl, tk = [data.features[e] for e in idx], data.failed[idx], data.task[idx]
            run[name] = {
                head: metrics([model.score(x) for x in fe], fl, tk),
                "mahalanobis": metrics(mahalanobis(ok, fe, seed=seed), fl, tk),
            }
        runs.append(run)
    return runs


def summary(runs):
    """Mean and standard deviation over seeds of each split's, head's and metric's value."""
    out = {}
    for split in ("seen", "unseen"):
        for head in runs[0][split]:
            for k in ("roc_auc", "roc_auc_full", "pr_auc"):
                v = [r[split][head][k] for r in runs if r[split][head] is not None]
                if v:
                    out.setdefault(split, {}).setdefault(head, {})[k] = {
                        "mean": round(float(np.mean(v)), 6),
                        "sd": round(float(np.std(v)), 6),
                        "seeds": len(v),
                    }
    return out


def graph(mlp: Mlp):
    g = Graph()
    dim = mlp.inputs.dim
    z = mlp.inputs.nodes(g, INPUT)
    for i, (w, b) in enumerate(mlp.layers):
        last = i == len(mlp.layers) - 1
        z = g.dense(z, w, b, "logistic" if last else "relu", f"mlp.{i}", name=OUTPUT if last else None)
    doc = "vigil SAFE MLP head: one step's pooled hidden state -> p_fail; the episode's score is the running sum"
    return g.model([(INPUT, (1, dim))], [(OUTPUT, (1, 1))], doc)


@dataclass(frozen=True)
class Head:
    fit: object  # (feats, failed, seed=, hidden=, epochs=, components=, lr=) -> model with .score(x)
    graph: object  # model -> onnx.ModelProto
    loss: str
    output: str  # how the caller turns p_fail into the episode's score


HEADS = {
    "mlp": Head(
        train_mlp, graph,
        "SAFE indep: mean s_t for successes, mean -w_t s_t for failures, w_t = 5 exp(-3 t/T) + 1, inverse-frequency class weights",
        "accumulate: the episode's score is the running sum of p_fail over its steps",
    ),
    "lstm": Head(
        lstm.train_lstm, lstm.graph,
        "SAFE lstm (cumsum off): per-step BCE, failure positive, failures' steps weighted w_t = 5 exp(-3 t/T) + 1, mean per episode, inverse-frequency class weights",
        "stream: p_fail is the episode's score at this step; feed h_out, c_out back as h, c; zeros at an episode's first step",
    ),
}


def _io(model, kind):
    """The manifest's inputs and outputs of a head's exported graph."""
    feature = {"name": INPUT, "shape": [1, model.inputs.dim], "dtype": "float32", "what": "mean of the layer's hidden state over the token range"}
    p = {"name": OUTPUT, "shape": [1, 1], "dtype": "float32", "what": "per-step failure probability"}
    if kind == "mlp":
        return [feature], [p]
    st = lambda n, w: {"name": n, "shape": [1, 1, model.hidden], "dtype": "float32", "what": w}  # noqa: E731
    return (
        [feature, st(lstm.STATE[0], "LSTM hidden state after the previous step (zeros first)"), st(lstm.STATE[1], "LSTM cell state after the previous step (zeros first)")],
        [p, st(lstm.STATE_OUT[0], "hidden state after this step"), st(lstm.STATE_OUT[1], "cell state after this step")],
    )


def train(logs, layer, out, tokens=None, source="base", head="mlp", seeds=(0, 1, 2), seed=0, **options):
    """Runs the protocol (metrics over `seeds`), then fits the exported head on every episode of
    the logs (seed `seed`); writes `out/safe_<head>.onnx` and `out/safe_<head>.json`.
    `options`: the head's `hidden`, `epochs`, `components`, `lr` (and the LSTM's `batch_size`)."""
    data = collect(logs, layer, tokens, source)
    spec = HEADS[head]
    runs = protocol(data, head, seeds=seeds, **options)
    model = spec.fit(data.features, data.failed, seed=seed, **options)
    inputs, outputs = _io(model, head)
    os.makedirs(out, exist_ok=True)
    name = f"safe_{head}"
    path = os.path.join(out, f"{name}.onnx")
    save(spec.graph(model), path)
    m = {
        "schema": manifest.SCHEMA,
        "kind": name,
        "onnx": f"{name}.onnx",
        "onnx_sha256": manifest.sha256_file(path),
        "profile": data.profile,
        "model_id": manifest.model_id_text(data.model_id),
        "source": source,
        "layer": layer,
        "tokens": list(tokens) if tokens else None,
        "inputs": inputs,
        "outputs": outputs,
        "normalisation": {
            "input": "none outside the graph: standardisation (or whitened PCA with components) is its first nodes",
            "output": spec.output,
        },
        "training": {**options, "seed": seed, "loss": spec.loss, "episodes": "every episode of the logs"},
        "data": {**manifest.data_record(data.files), "episodes": len(data.features), "failed": int(data.failed.sum()), "tasks": sorted(int(t) for t in np.unique(data.task))},
        "metrics": {"protocol": "random seen/unseen task splits (30 % unseen), 20 % of the seen tasks' episodes held out", "summary": summary(runs), "runs": runs},
        "versions": manifest.versions(),
    }
    if head == "lstm":
        m["state"] = {"inputs": list(lstm.STATE), "outputs": list(lstm.STATE_OUT), "initial": "zeros"}
    manifest.write(os.path.join(out, f"{name}.json"), manifest.with_action_model_id(m, data.action_model_id))
    return m
