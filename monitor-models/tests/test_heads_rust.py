"""`vigil heads`: the Rust heads module runs the trainer's ONNX files on both runtimes — tract
built in, and ONNX Runtime loaded from the PyPI wheel's library — and gives Python ONNX
Runtime's outputs (the SAFE LSTM streamed one step at a time); a manifest that does not match
its ONNX file, or frames of another model, are refused with exit 2 naming what differs."""

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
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
    feats = [f.tolist() for f in safe.collect([log], layer=2).features[:3]]
    path = root / "features.json"
    path.write_text(json.dumps({"episodes": feats}))
    return out, path, [np.array(f, np.float32) for f in feats]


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
