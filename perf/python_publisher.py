#!/usr/bin/env python3
"""The Python publisher's cost per frame (`vigil_tools.Publisher`), beside its floors.

- small signals: an `action` chunk (7 × 7 f32) and a pooled `hidden` row (4096 f32) — loan,
  header, payload, send and notify — each call timed;
- tensor writes: full `hidden` states of openvla's shape (284 × 4096 bf16, 2.3 MB) and a
  `k_vis` block (256 × 32 × 128 bf16, 2.1 MB);

beside floors measured in the same run: the bare iceoryx2 loan + send + notify of the same
blocks through the Python binding (what any Python publisher pays), the same plus one
`memmove` of the tensor into the loaned sample, `np.copyto` of the same bytes into one
preallocated array (which stays in cache), and `np.copyto` into as many arrays in turn as the
publisher cycles through distinct samples (counted from the loans' addresses in this run): the
same bytes written to the same footprint of memory, without iceoryx2.

Every case and floor runs in rounds of 10 calls, round-robin, so a noisy neighbour's spell
(these are shared VMs) falls on all of them alike rather than on whichever ran then.

One subscriber per service is attached (a frame then really goes somewhere). It takes and
releases each frame between calls (untimed), as the sidecar does once it has read one: the
publisher's next loan then finds a sample still in cache. The tensor writes are also timed to
a subscriber that never takes a frame, so the publisher cycles through every sample its
buffer holds. Prints one JSON object (p50 / p99 / p99.9 / max µs per
case, from `hdrhistogram` when installed, else numpy percentiles).

  .venv/bin/python perf/python_publisher.py [--calls 3000]
"""

import ctypes
import json
import os
import sys
import tempfile
import time

os.environ.setdefault("VIGIL_IOX2_ROOT", tempfile.mkdtemp(prefix="vigil-pypub-"))
os.environ.setdefault("VIGIL_IOX2_PREFIX", f"pp{os.getpid()}_")

import numpy as np  # noqa: E402

from vigil_tools import Publisher  # noqa: E402
from vigil_tools.ipc import create_node, open_pubsub, service_for  # noqa: E402


def quantiles(ns):
    ns = np.asarray(ns, dtype=np.int64)
    try:
        from hdrh.histogram import HdrHistogram

        h = HdrHistogram(1, 60_000_000_000, 3)
        for v in ns:
            h.record_value(max(int(v), 1))
        q = {f"p{k}_us": h.get_value_at_percentile(p) / 1e3
             for k, p in (("50", 50), ("99", 99), ("999", 99.9))}
        q["max_us"] = h.get_max_value() / 1e3
    except ImportError:
        q = {f"p{k}_us": float(np.percentile(ns, p)) / 1e3
             for k, p in (("50", 50), ("99", 99), ("999", 99.9))}
        q["max_us"] = float(ns.max()) / 1e3
    q["count"] = int(ns.size)
    return q


def timed(calls, cases, batch=10):
    """Per-call ns of each case — `cases` maps a name to (call, untimed follow-up or None) —
    the cases interleaved `batch` calls at a time, after a tenth of `calls` of warm-up each."""
    for f, after in cases.values():
        for _ in range(calls // 10):
            f()
            if after is not None:
                after()
    out = {name: np.empty(calls, dtype=np.int64) for name in cases}
    for start in range(0, calls, batch):
        for name, (f, after) in cases.items():
            o = out[name]
            for i in range(start, min(start + batch, calls)):
                t = time.perf_counter_ns()
                f()
                o[i] = time.perf_counter_ns() - t
                if after is not None:
                    after()
    return out


def raw_subscriber(node, prefix, signal, layer=None):
    """A bare iceoryx2 subscriber of `signal` and a function that takes and releases every
    frame it holds (as the sidecar does once it has read one), without copying them."""
    sub = open_pubsub(node, service_for(prefix, "robot0", "base", signal, layer), signal)
    sub = sub.subscriber_builder().create()

    def drain():
        while sub.receive() is not None:
            pass
    return sub, drain


def distinct_samples(port, blocks, loans=200):
    """How many distinct samples `port` cycles through when it sends `loans` frames in a row
    and nothing takes them."""
    seen = set()
    for _ in range(loans):
        sample = port.publisher.loan_slice_uninit(blocks)
        seen.add(sample.payload_ptr)
        sample.assume_init().send()
    return len(seen)


def main(argv):
    calls = int(argv[argv.index("--calls") + 1]) if "--calls" in argv else 3000
    rng = np.random.default_rng(1)
    prefix = "pp"
    pub = Publisher(prefix=prefix, model_id=1)
    chunk = rng.standard_normal((7, 7), dtype=np.float32)
    pooled = rng.standard_normal((1, 4096), dtype=np.float32)
    full = (rng.standard_normal((284, 4096), dtype=np.float32).view(np.uint32) >> 16).astype(np.uint16)
    keys = (rng.standard_normal((256, 32, 128), dtype=np.float32).view(np.uint32) >> 16).astype(np.uint16)
    positions = np.arange(1, 257, dtype=np.int32)
    k_bytes = keys.nbytes + positions.nbytes
    # Layer 16's services have a subscriber that takes each frame; layer 24's one that never
    # does, so their publisher cycles through every sample its subscriber's buffer holds.
    pub.open("action", max_payload=chunk.nbytes)
    pub.open("hidden", 8, max_payload=pooled.nbytes)
    for layer in (16, 24):
        pub.open("hidden", layer, max_payload=full.nbytes)
        pub.open("k_vis", layer, max_payload=k_bytes)
    node = create_node("vigil-perf-sub")
    subs = {key: raw_subscriber(node, prefix, *key)
            for key in (("action",), ("hidden", 8), ("hidden", 16), ("k_vis", 16),
                        ("hidden", 24), ("k_vis", 24))}
    drained = {key: drain for key, (_, drain) in subs.items() if key[-1] != 24}
    pub.wait_for_subscribers(1, timeout=10)
    step = iter(range(10**9))
    cameras = [(0, 16, 16)]

    def hidden(layer):
        return lambda: pub.hidden(layer, full, episode=1, step=next(step), dtype="bf16")

    def k_vis(layer):
        return lambda: pub.k_vis(layer, keys, positions, episode=1, step=next(step),
                                 cameras=cameras, dtype="bf16")

    def bare(signal, layer, src=None):
        port = pub.open(signal, layer)
        n = 0 if src is None else src.nbytes + (positions.nbytes if signal == "k_vis" else 0)
        blocks = max(1, -(-n // 64))

        def send():
            sample = port.publisher.loan_slice_uninit(blocks)
            if src is not None:
                ctypes.memmove(sample.payload_ptr, src.ctypes.data, src.nbytes)
            sample.assume_init().send()
            port.notifier.notify()
        return send

    def rotating(src, count):
        dsts = [np.empty_like(src) for _ in range(count)]
        turn = iter(range(10**12))
        return lambda: np.copyto(dsts[next(turn) % count], src)

    cycle = {"2.3 MB": distinct_samples(pub.open("hidden", 24), -(-full.nbytes // 64)),
             "2.1 MB": distinct_samples(pub.open("k_vis", 24), -(-k_bytes // 64))}
    cases = {
        "action 7x7 f32": (lambda: pub.action(chunk, episode=1, step=next(step), exec_horizon=1,
                                              control_period_ns=50_000_000), drained[("action",)]),
        "hidden pooled 4096 f32": (lambda: pub.hidden(8, pooled, episode=1, step=next(step)),
                                   drained[("hidden", 8)]),
        "hidden full 284x4096 bf16": (hidden(16), drained[("hidden", 16)]),
        "k_vis 256x32x128 bf16": (k_vis(16), drained[("k_vis", 16)]),
        "hidden full 284x4096 bf16, nothing reads": (hidden(24), None),
        "k_vis 256x32x128 bf16, nothing reads": (k_vis(24), None),
        "floor: iceoryx2 loan + send + notify (action's blocks)": (bare("action", None),
                                                                   drained[("action",)]),
        "floor: loan + memmove 2.3 MB + send + notify": (bare("hidden", 16, full),
                                                         drained[("hidden", 16)]),
        "floor: loan + memmove 2.1 MB + send + notify": (bare("k_vis", 16, keys),
                                                         drained[("k_vis", 16)]),
    }
    for what, src in (("2.3 MB", full), ("2.1 MB", keys)):
        dst = np.empty_like(src)
        cases[f"floor: np.copyto {what}"] = (lambda dst=dst, src=src: np.copyto(dst, src), None)
        cases[f"floor: np.copyto {what} into {cycle[what]} arrays in turn"] = (
            rotating(src, cycle[what]), None)
    try:
        times = timed(calls, cases)
    except (TypeError, ValueError) as e:  # an API the cases do not match: say so
        print(json.dumps({"calls": calls, "error": str(e)}))
        return 1
    out = {"calls": calls, "samples_cycled": cycle,
           "cases": {name: quantiles(ns) for name, ns in times.items()}}
    del subs
    pub.close()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
