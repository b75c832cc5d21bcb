"""The hidden-state 3D target probe (docs/MONITORS.md §1): pooled layer features → PCA_k (whitened) →
MLP → the grasp target in the base frame, trained with squared error on successful episodes.

Data flow: `collect` walks the logs episode by episode (`vigil_tools.dataset`, bounded
memory) and keeps, for each successful episode with a gripper close, its steps up to the first
one whose robot state reports the gripper closed (the approach and the closing step, where the
sidecar checks the probe's distance), labelled with the tool position at that close; `split`
holds out whole episodes; `fit` fits PCA and the MLP on the rest and scores them beside a ridge
linear probe on the same rows; `export` writes the fitted pipeline as one ONNX graph
(`hidden_pooled` [1, D] → `target` [1, 3], metres) and its manifest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sklearn.decomposition import PCA
    from sklearn.neural_network import MLPRegressor

from vigil_tools.dataset import episodes, grasp_target, log_files, run_metadata

from . import TrainError, manifest
from .onnx_graph import Graph, save

#: Fewest successful episodes (with a gripper close) a probe is fitted on.
MIN_EPISODES = 20
INPUT, OUTPUT = "hidden_pooled", "target"


@dataclass
class Rows:
    x: np.ndarray  # [n, D] float32
    y: np.ndarray  # [n, 3] float64, metres
    group: np.ndarray  # [n] episode index among the kept episodes
    files: list
    episodes: int
    successful: int
    skipped_no_state: int
    model_id: int
    profile: str | None
    tokens: list | None
    action_model_id: int | None = None


def collect(logs, layer, tokens=None, source="base") -> Rows:
    xs, ys, gs, files = [], [], [], []
    n_eps = n_ok = no_state = 0
    model_ids, action_ids, profiles = set(), set(), set()
    for log in logs:
        fs = log_files(log)
        files += fs
        profiles.add(run_metadata(fs).get("profile"))
        for ep in episodes(fs, layer=layer, tokens=tokens, source=source):
            n_eps += 1
            model_ids.add(ep.model_id)
            action_ids.add(ep.action_model_id)
            target = grasp_target(ep)
            if target is None:
                continue
            if not np.all(np.isfinite(target)):
                no_state += 1
                continue
            close = int(np.flatnonzero(ep.gripper_closed)[0])
            if close == 0:
                continue
            if xs and ep.features.shape[1] != xs[0].shape[1]:
                raise TrainError(
                    f"{log}: episode {ep.episode} has {ep.features.shape[1]} features, earlier ones {xs[0].shape[1]}"
                )
            xs.append(ep.features[:close].astype(np.float32))
            ys.append(np.repeat(np.asarray(target, dtype=np.float64)[None], close, 0))
            gs.append(np.full(close, n_ok))
            n_ok += 1
    if len(model_ids) > 1:
        ids = ", ".join(manifest.model_id_text(m) for m in sorted(model_ids))
        raise TrainError(f"the logs mix hidden states of several models (model_id {ids}): train one at a time")
    if n_ok < MIN_EPISODES:
        raise TrainError(
            f"a probe needs at least {MIN_EPISODES} successful episodes with a gripper close; "
            f"the logs have {n_ok} (of {n_eps} episodes with an outcome)"
        )
    profiles.discard(None)
    return Rows(
        x=np.concatenate(xs),
        y=np.concatenate(ys),
        group=np.concatenate(gs),
        files=files,
        episodes=n_eps,
        successful=n_ok,
        skipped_no_state=no_state,
        model_id=model_ids.pop(),
        profile=",".join(sorted(profiles)) or None,
        tokens=list(tokens) if tokens else None,
        action_model_id=_action_id(action_ids),
    )


def _action_id(ids):
    try:
        return manifest.action_model_id(ids)
    except ValueError as e:
        raise TrainError(str(e)) from None


def split(n_groups, holdout, seed):
    """A boolean mask over groups: True for the held-out episodes (at least 2)."""
    n_test = max(2, int(round(holdout * n_groups)))
    if n_test >= n_groups - 2:
        raise TrainError(f"holding out {n_test} of {n_groups} episodes leaves too few to train on")
    test = np.zeros(n_groups, dtype=bool)
    test[np.random.default_rng(seed).permutation(n_groups)[:n_test]] = True
    return test


def scores(y, p):
    from sklearn.metrics import r2_score  # slow to import: fit

    err = np.linalg.norm(p - y, axis=1)
    r2 = [float(r2_score(y[:, i], p[:, i])) for i in range(3)]
    return {
        "r2": [round(v, 6) for v in r2],
        "r2_mean": round(float(np.mean(r2)), 6),
        "rmse_m": round(float(np.sqrt(np.mean(err**2))), 6),
        "median_error_m": round(float(np.median(err)), 6),
    }


@dataclass
class Probe:
    pca: PCA
    mlp: MLPRegressor
    y_mean: np.ndarray
    y_sd: np.ndarray

    def predict(self, x):
        z = self.pca.transform(x)
        return self.mlp.predict(z) * self.y_sd + self.y_mean


def fit(rows: Rows, components=64, hidden=(256, 256), holdout=0.2, seed=0, max_iter=200, baseline=True):
    # scikit-learn takes ≈ 1.4 s to import; imported where a fit needs it, so `card`, `half`, `curve`,
    # `--help` and the options' errors answer without it.
    from sklearn.decomposition import PCA
    from sklearn.linear_model import RidgeCV
    from sklearn.neural_network import MLPRegressor
    from sklearn.preprocessing import StandardScaler

    dim = rows.x.shape[1]
    if components > dim:
        raise TrainError(f"--components {components} is more than the {dim} features")
    test_groups = split(rows.successful, holdout, seed)
    test = test_groups[rows.group]
    xtr, ytr, xte, yte = rows.x[~test], rows.y[~test], rows.x[test], rows.y[test]
    solver = "full" if dim <= 1024 else "randomized"
    pca = PCA(n_components=components, whiten=True, svd_solver=solver, random_state=seed).fit(xtr)
    y_mean, y_sd = ytr.mean(0), ytr.std(0) + 1e-9
    mlp = MLPRegressor(
        hidden_layer_sizes=tuple(hidden),
        activation="relu",
        batch_size=256,
        max_iter=max_iter,
        early_stopping=True,
        n_iter_no_change=20,
        random_state=seed,
    ).fit(pca.transform(xtr), (ytr - y_mean) / y_sd)
    probe = Probe(pca, mlp, y_mean, y_sd)
    metrics = {
        "held_out": {"episodes": int(test_groups.sum()), "rows": int(test.sum())},
        "train": {"episodes": int((~test_groups).sum()), "rows": int((~test).sum())},
        "mlp": scores(yte, probe.predict(xte)),
        "pca_explained_variance": round(float(pca.explained_variance_ratio_.sum()), 6),
    }
    if baseline:
        sc = StandardScaler().fit(xtr)
        ridge = RidgeCV(alphas=np.logspace(-2, 5, 15)).fit(sc.transform(xtr), ytr)
        metrics["ridge"] = scores(yte, ridge.predict(sc.transform(xte)))
        metrics["ridge"]["alpha"] = float(ridge.alpha_)
    return probe, metrics, xte


def graph(probe: Probe, dim):
    g = Graph()
    pca = probe.pca
    proj = (pca.components_ / np.sqrt(pca.explained_variance_)[:, None]).T
    z = g.op("Sub", INPUT, g.const("pca.mean", pca.mean_[None]))
    z = g.op("MatMul", z, g.const("pca.projection", proj), name="pca")
    layers = list(zip(probe.mlp.coefs_, probe.mlp.intercepts_))
    for i, (w, b) in enumerate(layers):
        last = i == len(layers) - 1
        z = g.dense(z, w, b, "identity" if last else probe.mlp.activation, f"mlp.{i}")
    z = g.op("Mul", z, g.const("target.scale", probe.y_sd[None]))
    g.op("Add", z, g.const("target.offset", probe.y_mean[None]), name=OUTPUT)
    doc = "vigil probe: pooled hidden state -> grasp target (m, base frame)"
    return g.model([(INPUT, (1, dim))], [(OUTPUT, (1, 3))], doc)


def export_check(path, probe, x, n=64):
    """Largest |ONNX Runtime − scikit-learn| over `n` held-out rows, or None without onnxruntime."""
    try:
        import onnxruntime as ort
    except ImportError:
        return None
    s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    rows = x[:n]
    got = np.concatenate([s.run([OUTPUT], {INPUT: r[None].astype(np.float32)})[0] for r in rows])
    return float(np.abs(got - probe.predict(rows)).max())


def spread(runs):
    """Mean and standard deviation over seeds of each model's scores (`runs`: seed → metrics)."""
    out = {"seeds": sorted(runs)}
    for model in ("mlp", "ridge"):
        got = [m[model] for m in runs.values() if model in m]
        if not got:
            continue
        out[model] = {}
        for key in ("r2_mean", "rmse_m", "median_error_m"):
            v = np.array([g[key] for g in got])
            out[model][key] = {"mean": round(float(v.mean()), 6), "sd": round(float(v.std(ddof=1)) if len(v) > 1 else 0.0, 6)}
        r2 = np.array([g["r2"] for g in got])
        out[model]["r2"] = {
            "mean": [round(float(v), 6) for v in r2.mean(0)],
            "sd": [round(float(v), 6) for v in (r2.std(0, ddof=1) if len(got) > 1 else np.zeros(3))],
        }
    return out


def train(logs, layer, out, tokens=None, source="base", components=64, hidden=(256, 256), holdout=0.2, seed=0,
          max_iter=200, baseline=True, seeds=()):
    """Collects, fits and exports; returns the manifest written to `out/probe.json`. The exported
    probe is `seed`'s fit; with `seeds`, the split and the fit are repeated for each of them and
    the metrics' spread over `seed` and `seeds` is reported beside."""
    rows = collect(logs, layer, tokens, source)
    probe, metrics, xte = fit(rows, components, hidden, holdout, seed, max_iter, baseline)
    if seeds:
        runs = {seed: metrics}
        for s in seeds:
            if s not in runs:
                runs[s] = fit(rows, components, hidden, holdout, s, max_iter, baseline)[1]
        metrics = {**metrics, "spread": spread(runs)}
    dim = rows.x.shape[1]
    os.makedirs(out, exist_ok=True)
    onnx_path = os.path.join(out, "probe.onnx")
    save(graph(probe, dim), onnx_path)
    diff = export_check(onnx_path, probe, xte)
    m = {
        "schema": manifest.SCHEMA,
        "kind": "probe",
        "onnx": "probe.onnx",
        "onnx_sha256": manifest.sha256_file(onnx_path),
        "profile": rows.profile,
        "model_id": manifest.model_id_text(rows.model_id),
        "source": source,
        "layer": layer,
        "tokens": rows.tokens,
        "inputs": [{"name": INPUT, "shape": [1, dim], "dtype": "float32", "what": "mean of the layer's hidden state over the token range"}],
        "outputs": [{"name": OUTPUT, "shape": [1, 3], "dtype": "float32", "what": "grasp target, metres, robot base frame"}],
        "normalisation": {
            "input": "none outside the graph: PCA centring and whitening are its first nodes",
            "output": "metres: the target's standardisation is undone inside the graph",
        },
        "training": {
            "components": components,
            "hidden": list(hidden),
            "activation": probe.mlp.activation,
            "holdout": holdout,
            "seed": seed,
            "max_iter": max_iter,
            "iterations": int(probe.mlp.n_iter_),
            "rows": "steps of successful episodes before the first gripper close; label: the tool position there",
        },
        "data": {
            **manifest.data_record(rows.files),
            "episodes": rows.episodes,
            "successful": rows.successful,
            "skipped_no_state": rows.skipped_no_state,
            "rows": int(len(rows.x)),
        },
        "metrics": metrics,
        "export_check_max_abs_m": diff,
        "versions": manifest.versions(),
    }
    manifest.write(os.path.join(out, "probe.json"), manifest.with_action_model_id(m, rows.action_model_id))
    return m
