"""A Python VLA's frames through `vigil record` and back into numpy with `vigil_tools.log`:
exact bf16 tensors, per-role means, headers with the contract's layout, run metadata."""

import signal
import time

import ml_dtypes
import numpy as np

import vigil_ipc as ipc
from vigil_tools import Publisher, Subscriber
from vigil_tools.log import load

EXAMPLE_MODEL = ipc.model_id("example-vla", 8, "mean")
ROLES = dict(visual=(1, 5), text=(5, 8), action=(8, 10))


def wait_recorded(stats, n, timeout=60.0):
    """Waits on the recorder's published counters until it has received `n` frames."""
    deadline = time.monotonic() + timeout
    seen = 0
    while seen < n:
        assert time.monotonic() < deadline, f"the recorder reported {seen} of {n} frames"
        for f in stats.wait(0.5):
            if f.header.process == ipc.ProcessKind.RECORD:
                seen = f.header.counters[ipc.Counter.FRAMES_IN]
    return seen


def test_published_hidden_states_load_back_exactly(env, vigil, tmp_path):
    out = tmp_path / "py.mcap"
    stats = Subscriber("stats", prefix=env.prefix, node_name="py-stats")
    # The recorder subscribes before the publisher exists (--expect); the publisher waits for
    # it before its first frame, so nothing is lost and nothing needs warming up.
    rec = vigil("record", "--out", str(out), "--tensors", "all", "--json", "--meta", "profile=py",
                "--expect", "base/hidden/8", "--stats-ms", "20")
    rec.wait_event("recording")
    pub = Publisher(prefix=env.prefix, model_id=EXAMPLE_MODEL, node_name="py-pub")
    rng = np.random.default_rng(3)
    frames = [rng.standard_normal((10, 16)).astype(ml_dtypes.bfloat16) for _ in range(12)]
    pub.open("hidden", 8, max_payload=frames[0].nbytes)
    pub.wait_for_subscribers(1, timeout=60)
    for step, h in enumerate(frames):
        assert pub.hidden(8, h, episode=1, step=step, **ROLES) == 1
        # The subscriber buffer holds 8 samples: wait for each frame to be taken.
        wait_recorded(stats, step + 1)
    rec.p.send_signal(signal.SIGTERM)
    summary = rec.wait_event("summary")
    assert rec.wait() == 0
    assert summary["record"]["dropped_queue"] == 0
    assert summary["record"]["steps_missed"] == 0

    log = load(out)
    assert log.complete
    assert log.run["profile"] == "py" and log.run["tensors"] == "all"
    full = log.channels["/base/hidden/8"]
    eps = full.headers["common"]["episode"]
    got = [t for t, e in zip(full.tensors("hidden"), eps) if e == 1]
    assert (eps == 1).all(), "no warm-up frames any more"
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
    every = np.stack([f.astype(np.float32).mean(0) for f in frames])
    np.testing.assert_allclose(recombined, every, rtol=1e-5, atol=1e-6)
    # And the recorder's own mean over every token (what a head over every token reads).
    np.testing.assert_allclose(pooled.all_means()[keep], every, rtol=1e-6, atol=1e-6)
