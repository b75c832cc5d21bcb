"""`python -m vigil_train safe`: SAFE's loss has the gradients it is trained with, the early metric
cuts each task at its shortest rollout, the exported per-step graph gives the head's outputs, one
seed reproduces the same files, and logs without enough failures exit 2 saying so."""

import functools
import json

import numpy as np
import onnxruntime as ort
import pytest
import simlog

from vigil_train import TrainError, safe
from vigil_train.onnx_graph import save

FAST = ["--epochs", "2", "--hidden", "32", "--seeds", "0,1"]


offline = functools.partial(simlog.offline, seed=8)
train = functools.partial(simlog.train, "safe")


@pytest.fixture(scope="module")
def log():
    return simlog.train_log()


def test_the_loss_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(9, 5)).astype(np.float32)
    mlp = safe.train_mlp([x, -x], np.array([False, True]), hidden=6, epochs=0, seed=2)
    for failed in (False, True):
        loss, grads = safe.loss_and_grads(mlp, x, failed, 1.7, 1e-3)
        params = [p for wb in mlp.layers for p in wb]
        for p, g in zip(params, grads):
            for idx in [tuple(rng.integers(0, n) for n in p.shape) for _ in range(4)]:
                p[idx] += 1e-6
                up, _ = safe.loss_and_grads(mlp, x, failed, 1.7, 1e-3)
                p[idx] -= 1e-6
                assert abs((up - loss) / 1e-6 - g[idx]) < 1e-5 * max(1.0, abs(g[idx])), (failed, idx)


def test_the_early_metric_cuts_each_task_at_its_shortest_rollout():
    up = lambda n, at: np.r_[np.zeros(at), np.ones(n - at)].cumsum()  # noqa: E731
    # Task 0's shortest rollout has 4 steps: a failure whose score rises only at step 6 looks
    # like a success to the early metric, and not to the whole-episode one.
    scores = [up(4, 4), up(10, 10), up(10, 6), up(8, 1), up(12, 12), up(12, 2)]
    failed = np.array([False, False, True, True, False, True])
    task = np.array([0, 0, 0, 1, 1, 1])
    m = safe.metrics(scores, failed, task)
    assert m["roc_auc_full"] == 1.0 and m["roc_auc"] < 1.0
    assert m["failed"] == 3 and m["episodes"] == 6


def test_the_exported_graph_gives_the_heads_outputs(log, tmp_path):
    data = safe.collect([log], layer=2)
    assert data.profile == "tiny" and data.failed.sum() >= safe.MIN_PER_CLASS
    for components in (0, 16):
        head = safe.train_mlp(data.features[:60], data.failed[:60], hidden=32, epochs=2, components=components)
        path = str(tmp_path / f"safe{components}.onnx")
        save(safe.graph(head), path)
        s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
        x = data.features[100]
        got = np.concatenate([s.run(["p_fail"], {"hidden_pooled": r[None]})[0][:, 0] for r in x])
        assert np.abs(got - head.p(x)).max() <= 1e-5, components


def test_one_seed_reproduces_the_same_files_and_the_manifest_holds_the_protocol(log, tmp_path):
    # The second run in a process of its own: what differs between interpreters (the hash
    # seed, import order) must not reach the files either.
    for name, run in (("a", train), ("b", functools.partial(simlog.train_process, "safe"))):
        r = run("--log", log, "--layer", 2, "--out", tmp_path / name, *FAST)
        assert r.returncode == 0, r.stderr
    for f in ("safe_mlp.json", "safe_mlp.onnx"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    m = json.loads((tmp_path / "a" / "safe_mlp.json").read_text())
    assert m["kind"] == "safe_mlp" and m["outputs"][0]["name"] == "p_fail"
    assert [r["seed"] for r in m["metrics"]["runs"]] == [0, 1]
    for run in m["metrics"]["runs"]:
        assert len(run["unseen_tasks"]) == 3 and run["unseen"]["mlp"]["episodes"] > 0
    assert m["metrics"]["summary"]["unseen"]["mahalanobis"]["roc_auc"]["seeds"] == 2


def test_logs_without_enough_failures_exit_2_saying_so(tmp_path):
    few = offline(tmp_path / "few.mcap", 6)
    r = train("--log", few, "--layer", 2, "--out", tmp_path / "never")
    assert r.returncode == 2 and "failed and 5 successful episodes" in r.stderr, r.stderr
    assert not (tmp_path / "never").exists()
    # A split with one class has no AUC; the protocol needs tasks to split.
    assert safe.metrics([np.ones(3)], np.array([True]), np.array([0])) is None
    one_task = safe.Data([np.ones((3, 2), np.float32)] * 10, np.array([True, False] * 5), np.zeros(10, int), [], 0, None)
    with pytest.raises(TrainError, match="1 task"):
        safe.protocol(one_task)


def synthetic(seed, episodes=240, steps=16, dim=12):
    """Episodes whose failures show in the features from a random step on (a shift along a
    direction, as a failure's hidden states drift), with as much noise as signal per step."""
    rng = np.random.default_rng(seed)
    failed = rng.random(episodes) < 0.4
    direction = np.eye(dim)[0] + np.eye(dim)[1]
    feats = []
    for f in failed:
        x = rng.normal(size=(steps, dim))
        if f:
            x[rng.integers(steps // 4, steps // 2):] += 1.0 * direction
        feats.append(x.astype(np.float32))
    return feats, failed


def test_the_mlp_head_learns_a_failure_signal():
    from sklearn.metrics import roc_auc_score
    feats, failed = synthetic(0)
    held, held_failed = synthetic(1)
    head = safe.train_mlp(feats, failed, hidden=32, epochs=30, seed=0)
    auc = roc_auc_score(held_failed, [head.p(x).max() for x in held])
    # Chance is 0.5; a head that did not learn (epochs=0) scores near it.
    assert auc > 0.85, auc
