"""`python -m vigil_train probe` on logs written by `vigil sim --offline`: the exported ONNX
gives the fitted pipeline's outputs, the manifest describes the file it sits beside, one seed
reproduces the same bytes, and logs that cannot give a probe exit 2 saying why."""

import functools
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import simlog

import vigil_ipc as ipc
from vigil_train import TrainError, probe

FAST = ["--components", "32", "--hidden", "64", "--max-iter", "40"]


offline = functools.partial(simlog.offline, seed=3)
train = functools.partial(simlog.train, "probe")


@pytest.fixture(scope="module")
def log():
    return simlog.train_log()


def test_the_exported_graph_gives_the_fitted_pipelines_outputs(log, tmp_path):
    rows = probe.collect([log], layer=2)
    assert rows.profile == "tiny" and rows.model_id == ipc.model_id("vigil-sim-tiny", 2, "mean")
    fitted, metrics, xte = probe.fit(rows, components=32, hidden=(64,), max_iter=40)
    path = str(tmp_path / "probe.onnx")
    probe.save(probe.graph(fitted, rows.x.shape[1]), path)
    s = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    got = np.concatenate([s.run(["target"], {"hidden_pooled": r[None]})[0] for r in xte[:200]])
    want = fitted.predict(xte[:200])
    assert np.abs(got - want).max() <= 1e-5, np.abs(got - want).max()
    # The held-out metrics are of whole episodes, and the baseline reads the target in part.
    assert metrics["held_out"]["episodes"] >= 2 and metrics["train"]["episodes"] > metrics["held_out"]["episodes"]
    assert 0.5 < metrics["ridge"]["r2_mean"] < 1.0, metrics


def test_the_manifest_describes_the_model_beside_it(log, tmp_path):
    out = tmp_path / "m"
    r = train("--log", log, "--layer", 2, "--out", out, *FAST)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "probe.json").read_text())
    assert m["schema"] == "vigil.model/1" and m["kind"] == "probe" and m["layer"] == 2
    assert m["model_id"] == f"{ipc.model_id('vigil-sim-tiny', 2, 'mean'):016x}"
    data = (out / m["onnx"]).read_bytes()
    assert hashlib.sha256(data).hexdigest() == m["onnx_sha256"]
    assert m["data"]["logs"][0]["sha256"] == hashlib.sha256(Path(log).read_bytes()).hexdigest()
    g = onnx.load_from_string(data).graph
    dims = lambda v: [d.dim_value for d in v.type.tensor_type.shape.dim]  # noqa: E731
    assert [(i.name, dims(i)) for i in g.input] == [(i["name"], i["shape"]) for i in m["inputs"]]
    assert [(o.name, dims(o)) for o in g.output] == [(o["name"], o["shape"]) for o in m["outputs"]]
    assert m["inputs"][0]["shape"] == [1, 64]
    assert m["export_check_max_abs_m"] <= 1e-5
    assert set(m["metrics"]) >= {"mlp", "ridge", "held_out", "train"}
    assert m["data"]["successful"] >= probe.MIN_EPISODES and m["data"]["episodes"] == 160


def test_one_seed_reproduces_the_same_files(log, tmp_path):
    # The second run in a process of its own: what differs between interpreters (the hash
    # seed, import order) must not reach the files either.
    for name, run in (("a", train), ("b", functools.partial(simlog.train_process, "probe"))):
        r = run("--log", log, "--layer", 2, "--out", tmp_path / name, "--seed", 5, *FAST)
        assert r.returncode == 0, r.stderr
    for f in ("probe.json", "probe.onnx"):
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    other = train("--log", log, "--layer", 2, "--out", tmp_path / "c", "--seed", 6, *FAST)
    assert other.returncode == 0, other.stderr
    assert (tmp_path / "a" / "probe.onnx").read_bytes() != (tmp_path / "c" / "probe.onnx").read_bytes()


def test_more_seeds_give_the_spread_and_leave_the_exported_probe_alone(log, tmp_path):
    r = train("--log", log, "--layer", 2, "--out", tmp_path / "one", "--seed", 5, *FAST)
    assert r.returncode == 0, r.stderr
    r = train("--log", log, "--layer", 2, "--out", tmp_path / "three", "--seed", 5, "--seeds", "5,6,7", *FAST)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "one" / "probe.onnx").read_bytes() == (tmp_path / "three" / "probe.onnx").read_bytes()
    one = json.loads((tmp_path / "one" / "probe.json").read_text())["metrics"]
    three = json.loads((tmp_path / "three" / "probe.json").read_text())["metrics"]
    sp = three.pop("spread")
    assert three == one and sp["seeds"] == [5, 6, 7]
    rows = probe.collect([log], layer=2)
    r2 = [one["mlp"]["r2_mean"]] + [probe.fit(rows, 32, (64,), 0.2, s, 40)[1]["mlp"]["r2_mean"] for s in (6, 7)]
    assert sp["mlp"]["r2_mean"]["mean"] == pytest.approx(np.mean(r2), abs=1e-6)
    assert sp["mlp"]["r2_mean"]["sd"] == pytest.approx(np.std(r2, ddof=1), abs=1e-6) and sp["mlp"]["r2_mean"]["sd"] > 0
    assert len(sp["ridge"]["r2"]["mean"]) == 3


def test_logs_that_cannot_give_a_probe_exit_2_saying_why(log, tmp_path):
    few = offline(tmp_path / "few.mcap", 6)
    cases = [
        (["--log", few, "--layer", 2], "at least 20 successful episodes"),
        (["--log", log, "--layer", 7], "/base/hidden_pooled/7"),
        (["--log", tmp_path / "absent.mcap", "--layer", 2], "no log at"),
        (["--log", log, "--layer", 2, "--components", 65], "more than the 64 features"),
        (["--log", log, "--layer", 2, "--tokens", "5:2"], "START < END"),
    ]
    for args, says in cases:
        # The real command: these are its exit codes, from the interpreter.
        r = simlog.train_process("probe", *args, "--out", tmp_path / "never")
        assert r.returncode == 2 and says in r.stderr, (args, r.returncode, r.stderr)
    assert not (tmp_path / "never" / "probe.onnx").exists()
    with pytest.raises(TrainError):
        probe.split(5, 0.9, 0)


def test_what_fits_nothing_answers_without_importing_scikit_learn(tmp_path):
    # scikit-learn's import is 1.4 s of every `python -m vigil_train` that loads it: the
    # commands and errors that fit nothing must not (a module-level import anywhere fails this).
    (tmp_path / "probe.json").write_text("{}")
    code = (
        "import sys\n"
        "from vigil_train.__main__ import main\n"
        f"assert main(['probe', '--log', {str(tmp_path / 'absent.mcap')!r}, '--layer', '2', '--out', 'x']) == 2\n"
        f"assert main(['card', {str(tmp_path)!r}]) == 2\n"
        "print(sorted(m for m in sys.modules if m.split('.')[0] == 'sklearn'))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_the_mlp_learns_what_ridge_cannot_read():
    # Rows whose target is a non-linear function of the features: a probe that learned
    # nothing, or only the linear part (ridge), reads R² ≈ 0.
    rng = np.random.default_rng(4)
    episodes, steps, dim = 300, 8, 16
    z = rng.normal(size=(episodes * steps, dim))
    target = np.stack([z[:, 0] ** 2 - 1, z[:, 1] * z[:, 2], np.abs(z[:, 3]) - 0.8], axis=1) * 0.1
    rows = probe.Rows(x=z.astype(np.float32), y=target, group=np.repeat(np.arange(episodes), steps),
                      files=[], episodes=episodes, successful=episodes, skipped_no_state=0,
                      model_id=0, profile=None, tokens=None)
    _, metrics, _ = probe.fit(rows, components=16, hidden=(64, 64), max_iter=300)
    mlp, ridge = metrics["mlp"]["r2_mean"], metrics["ridge"]["r2_mean"]
    assert mlp > 0.7 and mlp > ridge + 0.5, metrics
