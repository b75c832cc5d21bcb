"""`python -m vigil_train safe --head lstm`: back-propagation through time gives the loss's
gradients, the exported streaming graph — one step and (h, c) per call — reproduces the head's
evaluation of the whole episode, and one seed reproduces the same files."""

import functools
import json

import numpy as np
import onnxruntime as ort
import pytest
import simlog

from vigil_train import lstm, safe
from vigil_train.onnx_graph import save

FAST = ["--head", "lstm", "--epochs", "1", "--hidden", "16", "--seeds", "0,1"]

train = functools.partial(simlog.train, "safe")


@pytest.fixture(scope="module")
def log():
    return simlog.train_log()


def test_the_loss_gradients_match_finite_differences():
    rng = np.random.default_rng(3)
    feats = [rng.normal(size=(rng.integers(4, 11), 6)).astype(np.float32) for _ in range(5)]
    failed = np.array([False, True, True, False, True])
    model = lstm.train_lstm(feats, failed, hidden=5, epochs=0, seed=1)
    # Episodes of unequal length: the padding must not leak into the loss or the gradients.
    x, y, w = lstm.batch([model.inputs(f.astype(np.float64)) for f in feats], failed, {True: 1.4, False: 0.6})
    loss, grads = lstm.loss_and_grads(model, x, y, w, 1e-3)
    for p, g in zip(model.params(), grads):
        for idx in [tuple(rng.integers(0, n) for n in p.shape) for _ in range(5)]:
            p[idx] += 1e-6
            up, _ = lstm.loss_and_grads(model, x, y, w, 1e-3)
            p[idx] -= 2e-6
            down, _ = lstm.loss_and_grads(model, x, y, w, 1e-3)
            p[idx] += 1e-6
            assert abs((up - down) / 2e-6 - g[idx]) < 1e-6 * max(1.0, abs(g[idx])), idx
    # Padding a shorter episode leaves its logits as they were alone.
    alone = model.forward(x[:1, : len(feats[0])])[0]
    assert np.array_equal(model.forward(x)[0, : len(feats[0])], alone)


def test_streaming_one_step_at_a_time_equals_the_whole_episode(log, tmp_path):
    data = safe.collect([log], layer=2)
    for components in (0, 12):
        model = lstm.train_lstm(data.features[:40], data.failed[:40], hidden=24, epochs=1, components=components)
        path = str(tmp_path / f"lstm{components}.onnx")
        save(lstm.graph(model), path)
        s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        for e in (100, 101):
            x = data.features[e]
            h = c = np.zeros((1, 1, 24), np.float32)
            got = []
            for row in x:
                p, h, c = s.run(["p_fail", "h_out", "c_out"], {"hidden_pooled": row[None], "h": h, "c": c})
                got.append(p[0, 0])
            assert np.abs(np.array(got) - model.p(x)).max() <= 1e-5, (components, e)


def test_one_seed_reproduces_the_lstm_and_its_manifest_names_the_state(log, tmp_path):
    # The second run in a process of its own: what differs between interpreters (the hash
    # seed, import order) must not reach the files either.
    for name, run in (("a", train), ("b", functools.partial(simlog.train_process, "safe"))):
        r = run("--log", log, "--layer", 2, "--out", tmp_path / name, *FAST)
        assert r.returncode == 0, r.stderr
    for f in ("safe_lstm.json", "safe_lstm.onnx"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    m = json.loads((tmp_path / "a" / "safe_lstm.json").read_text())
    assert m["kind"] == "safe_lstm" and m["state"] == {"inputs": ["h", "c"], "outputs": ["h_out", "c_out"], "initial": "zeros"}
    assert [i["name"] for i in m["inputs"]] == ["hidden_pooled", "h", "c"] and m["inputs"][1]["shape"] == [1, 1, 16]
    assert [o["name"] for o in m["outputs"]] == ["p_fail", "h_out", "c_out"]
    assert set(m["metrics"]["summary"]["unseen"]) == {"lstm", "mahalanobis"}
    s = ort.InferenceSession(str(tmp_path / "a" / "safe_lstm.onnx"), providers=["CPUExecutionProvider"])
    assert [(i.name, i.shape) for i in s.get_inputs()] == [(i["name"], i["shape"]) for i in m["inputs"]]


def test_the_lstm_learns_a_failure_signal():
    from sklearn.metrics import roc_auc_score
    from test_train_safe import synthetic
    feats, failed = synthetic(0)
    held, held_failed = synthetic(1)
    model = lstm.train_lstm(feats, failed, hidden=16, epochs=30, seed=0)
    auc = roc_auc_score(held_failed, [model.p(x.astype(np.float64)).max() for x in held])
    assert auc > 0.85, auc
