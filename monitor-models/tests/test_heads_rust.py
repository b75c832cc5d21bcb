"""`vigil heads`: the Rust heads module runs the trainer's ONNX files on both runtimes — tract
built in, and ONNX Runtime loaded from the PyPI wheel's library — and gives Python ONNX
Runtime's outputs (the SAFE LSTM streamed one step at a time); a manifest that does not match
its ONNX file, or frames of another model, are refused with exit 2 naming what differs."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import simlog

from vigil_train import safe

ORT_LIB = next((Path(ort.__file__).parent / "capi").glob("libonnxruntime.so.*"))
BACKENDS = {"tract": [], "onnxruntime": ["--ort-lib", str(ORT_LIB)]}


def vigil(*args):
    return subprocess.run([simlog.VIGIL, "heads", *map(str, args)], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """A model directory with all three heads, and features of three episodes."""
    root = tmp_path_factory.mktemp("heads")
    log = simlog.train_log()
    out = root / "models"
    for head, args in (
        ("probe", ["--components", "16", "--hidden", "32", "--max-iter", "30", "--no-baseline"]),
        ("safe", ["--head", "mlp", "--epochs", "1", "--hidden", "32", "--seeds", "0"]),
        ("safe", ["--head", "lstm", "--epochs", "1", "--hidden", "16", "--seeds", "0"]),
    ):
        r = simlog.train(head, "--log", log, "--layer", 2, "--out", out, *args)
        assert r.returncode == 0, r.stderr
    return (out, *episode_features(root, log))


def episode_features(root, log):
    """The first three episodes' layer-2 features of `log`, as `vigil heads eval` reads them
    (`root/features.json`) and as arrays."""
    feats = [f.tolist() for f in safe.collect([log], layer=2).features[:3]]
    path = root / "features.json"
    path.write_text(json.dumps({"episodes": feats}))
    return path, [np.array(f, np.float32) for f in feats]


def python_outputs(onnx_path, episodes):
    s = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    names = [i.name for i in s.get_inputs()]
    out = []
    for x in episodes:
        state = {n: np.zeros(i.shape, np.float32) for n, i in zip(names[1:], s.get_inputs()[1:])}
        rows = []
        for row in x:
            res = s.run(None, {"hidden_pooled": row[None], **state})
            state = dict(zip(names[1:], res[1:]))
            rows.append(res[0].ravel())
        out.append(np.array(rows))
    return out


@pytest.mark.parametrize("backend", sorted(BACKENDS))
def test_both_backends_give_python_onnx_runtimes_outputs(models, backend):
    out, features, episodes = models
    r = vigil("eval", out, "--features", features, "--backend", backend, *BACKENDS[backend])
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    assert got["backend"] == backend and set(got["heads"]) == {"probe", "safe_mlp", "safe_lstm"}
    for head, per_episode in got["heads"].items():
        want = python_outputs(out / f"{head}.onnx", episodes)
        for g, w in zip(per_episode, want):
            assert np.abs(np.array(g) - w).max() <= 1e-5, (backend, head)
    r = vigil("check", out, "--backend", backend, *BACKENDS[backend])
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stdout.splitlines()]
    assert [(h["head"], h["streaming"]) for h in lines] == [("probe", False), ("safe_mlp", False), ("safe_lstm", True)]


def edited(models, tmp_path, name, edit):
    """A copy of the model directory with `edit(manifest)` applied to `<name>.json`."""
    d = tmp_path / "edited"
    shutil.copytree(models[0], d)
    m = json.loads((d / f"{name}.json").read_text())
    edit(m)
    (d / f"{name}.json").write_text(json.dumps(m))
    return d


def test_a_manifest_that_differs_from_its_onnx_file_is_refused(models, tmp_path):
    def shape(m):
        m["inputs"][0]["shape"] = [1, 65]

    r = vigil("check", edited(models, tmp_path / "a", "safe_mlp", shape))
    assert r.returncode == 2 and "the manifest's inputs are [hidden_pooled [1, 65]]" in r.stderr, r.stderr
    assert "the ONNX graph's are [hidden_pooled [1, 64]]" in r.stderr

    def sha(m):
        m["onnx_sha256"] = "0" * 64

    r = vigil("check", edited(models, tmp_path / "b", "probe", sha))
    assert r.returncode == 2 and "onnx_sha256 says 000" in r.stderr and "probe.onnx hashes to" in r.stderr, r.stderr

    def state(m):
        m["state"]["outputs"] = ["h_out", "c_next"]

    r = vigil("check", edited(models, tmp_path / "c", "safe_lstm", state))
    assert r.returncode == 2 and 'state output "c_next" is not an output after the score' in r.stderr, r.stderr
    r = vigil("check", tmp_path)
    assert r.returncode == 2 and "no head manifest" in r.stderr, r.stderr


def test_frames_of_another_model_bad_features_and_a_missing_runtime_are_refused(models, tmp_path):
    out, features, episodes = models
    mine = json.loads((out / "probe.json").read_text())["model_id"]
    assert vigil("check", out, "--model-id", mine).returncode == 0
    other = f"{int(mine, 16) ^ 1:016x}"
    r = vigil("check", out, "--model-id", other)
    assert r.returncode == 2 and f"trained on model_id {mine}, the frames carry {other}" in r.stderr, r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"episodes": [[episodes[0][0].tolist()[:-1]]]}))
    r = vigil("eval", out, "--features", bad)
    assert r.returncode == 2 and "63 features, the head reads 64" in r.stderr, r.stderr
    r = vigil("check", out, "--backend", "onnxruntime", "--ort-lib", tmp_path / "libonnxruntime.so")
    assert r.returncode == 2 and "cannot load ONNX Runtime" in r.stderr, r.stderr
    r = vigil("check", out, "--backend", "onnxruntime", "--ort-lib", ORT_LIB.parent / "libonnxruntime_providers_shared.so")
    assert r.returncode == 2 and "is not ONNX Runtime" in r.stderr, r.stderr


def test_the_model_card_copies_the_manifests_and_the_attention_choice(models, tmp_path):
    out, _, _ = models
    d = tmp_path / "card"
    shutil.copytree(out, d)
    log = simlog.offline(tmp_path / "val.mcap", 12, seed=9, attention=True)
    r = subprocess.run([simlog.VIGIL, "attn-select", str(log), "--out", str(d / "attention.toml")],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    r = simlog.train("card", d)
    assert r.returncode == 0, r.stderr
    text = (d / "MODEL_CARD.md").read_text()
    probe = json.loads((d / "probe.json").read_text())
    r2 = " / ".join(f"{v:.3f}" for v in probe["metrics"]["mlp"]["r2"])
    assert r2 in text
    assert f"`{probe['model_id']}`" in text
    lstm = json.loads((d / "safe_lstm.json").read_text())["metrics"]["summary"]["unseen"]["lstm"]["roc_auc"]
    assert f"{lstm['mean']:.3f} ± {lstm['sd']:.3f}" in text
    assert "## Attention layer and head" in text and "Layer 2, head 1" in text
    # The noise curve gathers each point's held-out metrics; the card shows them per scale.
    r = simlog.train("curve", d, f"1={out}", f"2.5={out}", "--command", "test", "--data", "vigil sim S")
    assert r.returncode == 0, r.stderr
    c = json.loads((d / "noise_curve.json").read_text())
    assert [p["hidden_noise_scale"] for p in c["points"]] == [1.0, 2.5]
    assert c["points"][1]["probe"]["mlp"]["r2"] == probe["metrics"]["mlp"]["r2"]
    assert simlog.train("card", d).returncode == 0
    text = (d / "MODEL_CARD.md").read_text()
    assert "## Against the simulator's noise" in text and f"| 2.5 | {r2} |" in text, text
    r = simlog.train("curve", d, "loud", "--command", "test", "--data", "x")
    assert r.returncode == 2 and "is not SCALE=DIR" in r.stderr, r.stderr
    r = simlog.train("curve", d, f"1={tmp_path}", "--command", "test", "--data", "x")
    assert r.returncode == 2 and "cannot gather the curve" in r.stderr, r.stderr
    # A directory it cannot describe is exit 2, not a traceback.
    (d / "probe.json").write_text("{}")
    r = simlog.train("card", d)
    assert r.returncode == 2 and "cannot write a card" in r.stderr, r.stderr


def test_half_precision_projections_run_on_both_backends_within_their_recorded_difference(models, tmp_path):
    out, features, episodes = models
    d = tmp_path / "half"
    shutil.copytree(out, d)
    # An LSTM that reads whitened PCA components (the wide profiles' heads); the fixture's
    # standardises, with no MatMul before its LSTM node.
    r = simlog.train("safe", "--log", simlog.train_log(), "--layer", 2, "--out", d, "--head", "lstm", "--epochs", 1, "--hidden", 16, "--seeds", 0, "--components", 16)
    assert r.returncode == 0, r.stderr
    orig = tmp_path / "orig"
    shutil.copytree(d, orig)
    before = {h: python_outputs(d / f"{h}.onnx", episodes) for h in ("probe", "safe_mlp", "safe_lstm")}
    # tiny's projections are 64 rows (the shipped rule, 1024, leaves them in float32).
    r = simlog.train("half", d, "--log", simlog.train_log(), "--episodes", 20)
    assert r.returncode == 0, r.stderr
    assert set(json.loads(r.stdout)["half"].values()) == {"no MatMul with 1024 or more rows: left in float32"}
    assert all((d / f"{h}.onnx").read_bytes() == (orig / f"{h}.onnx").read_bytes() for h in before)
    r = simlog.train("half", d, "--log", simlog.train_log(), "--episodes", 20, "--min-rows", 64)
    assert r.returncode == 0, r.stderr
    again = tmp_path / "again"
    shutil.copytree(orig, again)
    assert simlog.train("half", again, "--log", simlog.train_log(), "--episodes", 20, "--min-rows", 64).returncode == 0
    for head, want in before.items():
        m = json.loads((d / f"{head}.json").read_text())
        p = m["precision"]
        # The one MatMul that reads the 64 features (the PCA projection, or the SAFE MLP's first
        # layer when it standardises instead), and nothing else.
        g = onnx.load(d / f"{head}.onnx").graph
        halved = [i for i in g.initializer if i.data_type == onnx.TensorProto.FLOAT16]
        assert [(i.name, i.dims[0]) for i in halved] == [(p["float16"][0], 64)] and len(p["float16"]) == 1, p
        assert p["check"]["episodes"] == 20, p
        # Converting the same files twice gives the same bytes.
        assert (again / f"{head}.onnx").read_bytes() == (d / f"{head}.onnx").read_bytes()
        worst = max(p["check"]["max_abs_diff"].values())
        # The weights did change, and the outputs moved by about float16's rounding.
        assert 0 < worst < 5e-3, (head, p)
        got = python_outputs(d / f"{head}.onnx", episodes)
        moved = max(np.abs(g - w).max() for g, w in zip(got, want))
        assert 0 < moved < 5e-3, (head, moved)
    for backend in sorted(BACKENDS):
        r = vigil("check", d, "--backend", backend, *BACKENDS[backend])
        assert r.returncode == 0, (backend, r.stderr)
        r = vigil("eval", d, "--features", features, "--backend", backend, *BACKENDS[backend])
        assert r.returncode == 0, (backend, r.stderr)
        # Each runtime rounds the float16 product its own way: near Python ONNX Runtime's outputs
        # of the same graph, and no further from the float32 graph's than the check recorded
        # (its episodes include these), with room for that rounding.
        for head, per_episode in json.loads(r.stdout)["heads"].items():
            worst = max(json.loads((d / f"{head}.json").read_text())["precision"]["check"]["max_abs_diff"].values())
            for g, w, f32 in zip(per_episode, python_outputs(d / f"{head}.onnx", episodes), before[head]):
                assert np.abs(np.array(g) - w).max() <= 5e-4, (backend, head)
                assert np.abs(np.array(g) - f32).max() <= 2 * worst, (backend, head)
    # Converted heads are not converted again; a file its manifest does not describe is refused.
    bytes_before = (d / "probe.onnx").read_bytes()
    r = simlog.train("half", d, "--log", simlog.train_log(), "--min-rows", 64)
    assert r.returncode == 0 and set(json.loads(r.stdout)["half"].values()) == {"already converted"}, r.stdout
    assert (d / "probe.onnx").read_bytes() == bytes_before
    (again / "safe_mlp.onnx").write_bytes((orig / "safe_mlp.onnx").read_bytes())
    r = simlog.train("half", again, "--log", simlog.train_log(), "--min-rows", 64)
    assert r.returncode == 2 and "its SHA-256 is not the manifest's" in r.stderr, r.stderr
