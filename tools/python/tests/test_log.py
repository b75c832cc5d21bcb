"""A Python VLA's frames through `vigil record` and back into numpy with `vigil_tools.log`:
exact bf16 tensors, per-role means, headers with the contract's layout, run metadata."""

import signal
import time

import ml_dtypes
import numpy as np

import vigil_ipc as ipc
from vigil_tools import Publisher
from vigil_tools.log import load

EXAMPLE_MODEL = ipc.model_id("example-vla", 8, "mean")
ROLES = dict(visual=(1, 5), text=(5, 8), action=(8, 10))


def test_published_hidden_states_load_back_exactly(env, vigil, tmp_path):
    out = tmp_path / "py.mcap"
    rec = vigil("record", "--out", str(out), "--tensors", "all", "--json", "--meta", "profile=py")
    rec.wait_event("recording")
    pub = Publisher(prefix=env.prefix, model_id=EXAMPLE_MODEL, node_name="py-pub")
    rng = np.random.default_rng(3)
    frames = [rng.standard_normal((10, 16)).astype(ml_dtypes.bfloat16) for _ in range(12)]
    pub.open("hidden", 8, max_payload=frames[0].nbytes)
    # Episode 0 warms up until the recorder has subscribed.
    deadline = time.monotonic() + 60
    while pub.hidden(8, frames[0], episode=0, step=0, **ROLES) == 0:
        assert time.monotonic() < deadline, "the recorder never subscribed"
        time.sleep(0.05)
    for step, h in enumerate(frames):
        pub.hidden(8, h, episode=1, step=step, **ROLES)
        time.sleep(0.02)  # paced: the subscriber buffer holds 4 samples
    time.sleep(0.3)
    rec.p.send_signal(signal.SIGTERM)
    summary = rec.wait_event("summary")
    assert rec.wait() == 0
    assert summary["record"]["dropped_queue"] == 0

    log = load(out)
    assert log.complete
    assert log.run["profile"] == "py" and log.run["tensors"] == "all"
    full = log.channels["/base/hidden/8"]
    eps = full.headers["common"]["episode"]
    got = [t for t, e in zip(full.tensors("hidden"), eps) if e == 1]
    assert len(got) == len(frames)
    for g, want in zip(got, frames):
        assert g.dtype == ml_dtypes.bfloat16 and g.shape == (10, 16)
        assert g.tobytes() == want.tobytes()
    assert (full.headers["n_tokens"] == 10).all() and (full.headers["dim"] == 16).all()
    assert (full.headers["common"]["model_id"] == EXAMPLE_MODEL).all()
    structs = full.header_structs()
    assert type(structs[0]) is ipc.HiddenHeader

    pooled = log.channels["/base/hidden_pooled/8"]
    keep = pooled.headers["common"]["episode"] == 1
    for role, (a, b) in [("other", (0, 1)), *ROLES.items()]:
        means = pooled.role_means(role)[keep]
        want = np.stack([f.astype(np.float32)[a:b].mean(axis=0) for f in frames])
        np.testing.assert_allclose(means, want, rtol=1e-6, atol=1e-6)
        assert (pooled.role_counts(role)[keep] == b - a).all()
    # Whole roles recombine into the mean over every token.
    counts = {r: pooled.role_counts(r)[keep][:, None] for r in ("other", *ROLES)}
    recombined = sum(counts[r] * pooled.role_means(r)[keep] for r in counts) / 10
    np.testing.assert_allclose(recombined, np.stack([f.astype(np.float32).mean(0) for f in frames]),
                               rtol=1e-5, atol=1e-6)
