"""`vigil_train half` on a streaming LSTM head: the LSTM's step written out (`unroll_lstm`) is
ONNX's `LSTM` operator to float32 rounding, score and state alike; converted to float16 it runs
on both Rust backends near Python ONNX Runtime's outputs of the same graph and within the change
its manifest records. A mutation that wrote the gates in another order, or dropped the
recurrent product, fails the first test."""

import json
import shutil

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import simlog
from test_heads_rust import BACKENDS, episode_features, python_outputs, vigil

from vigil_train import half


@pytest.fixture(scope="module")
def lstm(tmp_path_factory):
    """A directory with one SAFE LSTM head on whitened PCA components, and features of three
    episodes."""
    root = tmp_path_factory.mktemp("half_lstm")
    log = simlog.train_log()
    out = root / "models"
    r = simlog.train("safe", "--log", log, "--layer", 2, "--out", out, "--head", "lstm", "--epochs", 1, "--hidden", 16, "--seeds", 0, "--components", 16)
    assert r.returncode == 0, r.stderr
    return (out, *episode_features(root, log))


def streamed(model, episodes):
    """Every output of `model` (ONNX Runtime, one step at a time, the state fed back) per step."""
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    ins, outs = s.get_inputs(), [o.name for o in s.get_outputs()]
    rows = []
    for x in episodes:
        state = {i.name: np.zeros(i.shape, np.float32) for i in ins[1:]}
        for row in x:
            res = s.run(None, {ins[0].name: row[None], **state})
            state = {i.name: v for i, v in zip(ins[1:], res[1:])}
            rows.append(np.concatenate([v.ravel() for v in res]))
    assert outs == ["p_fail", "h_out", "c_out"]
    return np.array(rows)


def test_the_written_out_step_is_the_lstm_operator(lstm):
    out, _, episodes = lstm
    model = onnx.load(out / "safe_lstm.onnx")
    step = onnx.ModelProto()
    step.CopyFrom(model)
    assert half.unroll_lstm(step.graph, 0) == ["lstm.W.WR"]
    onnx.checker.check_model(step, full_check=True)
    assert [n.op_type for n in step.graph.node].count("LSTM") == 0
    assert {"lstm.W", "lstm.R", "lstm.B"}.isdisjoint(i.name for i in step.graph.initializer)
    want, got = streamed(model, episodes), streamed(step, episodes)
    # Float32 both, the products summed in another order: rounding, no more — over every step,
    # the state included, which would drift if the step were not the operator's.
    assert got.shape == want.shape and np.abs(want).max() > 0.05
    assert np.abs(got - want).max() < 1e-5, np.abs(got - want).max()
    # Below its size, an LSTM is left as it is.
    again = onnx.ModelProto()
    again.CopyFrom(model)
    assert half.unroll_lstm(again.graph, 10**9) == [] and again == model


def test_a_large_lstm_runs_in_float16_on_both_backends_within_its_recorded_change(lstm, tmp_path):
    out, features, episodes = lstm
    d = tmp_path / "half"
    shutil.copytree(out, d)
    before = python_outputs(out / "safe_lstm.onnx", episodes)
    # Without --lstm the LSTM stays ONNX's operator (the shipped default).
    plain = tmp_path / "plain"
    shutil.copytree(out, plain)
    r = simlog.train("half", plain, "--log", simlog.train_log(), "--episodes", 20, "--min-rows", 8)
    assert r.returncode == 0, r.stderr
    assert "LSTM" in [n.op_type for n in onnx.load(plain / "safe_lstm.onnx").graph.node]
    assert "lstm.W.WR" not in json.loads((plain / "safe_lstm.json").read_text())["precision"]["float16"]
    # 8 rows: the 64-row projection and the 16-row read-out, and 8 × 256 = 2 048 values, the
    # LSTM's 4 × 16 × (16 + 16).
    r = simlog.train("half", d, "--log", simlog.train_log(), "--episodes", 20, "--min-rows", 8, "--lstm")
    assert r.returncode == 0, r.stderr
    p = json.loads((d / "safe_lstm.json").read_text())["precision"]
    assert "lstm.W.WR" in p["float16"], p
    g = onnx.load(d / "safe_lstm.onnx").graph
    assert "LSTM" not in [n.op_type for n in g.node]
    wr = next(i for i in g.initializer if i.name == "lstm.W.WR")
    assert wr.data_type == onnx.TensorProto.FLOAT16 and list(wr.dims) == [32, 64]
    worst = max(p["check"]["max_abs_diff"].values())
    assert 0 < worst < 5e-3, p
    for backend in sorted(BACKENDS):
        r = vigil("eval", d, "--features", features, "--backend", backend, *BACKENDS[backend])
        assert r.returncode == 0, (backend, r.stderr)
        per_episode = json.loads(r.stdout)["heads"]["safe_lstm"]
        for g, w, f32 in zip(per_episode, python_outputs(d / "safe_lstm.onnx", episodes), before):
            assert np.abs(np.array(g) - w).max() <= 5e-4, backend
            assert np.abs(np.array(g) - f32).max() <= 2 * worst, backend
