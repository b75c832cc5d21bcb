#!/usr/bin/env python3
"""The Python publisher's cost per frame (`vigil_tools.Publisher`), beside its floors.

- small signals: an `action` chunk (7 × 7 f32) and a pooled `hidden` row (4096 f32) — loan,
  header, payload, send and notify — each call timed;
- tensor writes: full `hidden` states of openvla's shape (284 × 4096 bf16, 2.3 MB) and a
  `k_vis` block (256 × 32 × 128 bf16, 2.1 MB);

beside floors measured in the same run: the bare iceoryx2 loan + send + notify of the same
blocks through the Python binding (what any Python publisher pays), the same plus one
`memmove` of the tensor into the loaned sample, and `np.copyto` of the same bytes into one
preallocated array (which stays in cache, unlike the publisher's rotating samples).

One subscriber per service is attached (a frame then really goes somewhere); nothing reads
it, so its buffer is overwritten. Prints one JSON object (p50 / p99 / p99.9 / max µs per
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

from vigil_tools import Publisher, Subscriber  # noqa: E402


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


def timed(calls, f):
    for _ in range(calls // 10):
        f()
    out = np.empty(calls, dtype=np.int64)
    for i in range(calls):
        t = time.perf_counter_ns()
        f()
        out[i] = time.perf_counter_ns() - t
    return out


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
    pub.open("action", max_payload=chunk.nbytes)
    pub.open("hidden", 8, max_payload=pooled.nbytes)
    pub.open("hidden", 16, max_payload=full.nbytes)
    pub.open("k_vis", 16, max_payload=keys.nbytes + positions.nbytes)
    subs = [Subscriber("action", prefix=prefix), Subscriber("hidden", prefix=prefix, layer=8),
            Subscriber("hidden", prefix=prefix, layer=16), Subscriber("k_vis", prefix=prefix, layer=16)]
    pub.wait_for_subscribers(1, timeout=10)
    step = iter(range(10**9))
    cameras = [(0, 16, 16)]
    cases = {
        "action 7x7 f32": lambda: pub.action(chunk, episode=1, step=next(step), exec_horizon=1,
                                             control_period_ns=50_000_000),
        "hidden pooled 4096 f32": lambda: pub.hidden(8, pooled, episode=1, step=next(step)),
        "hidden full 284x4096 bf16": lambda: pub.hidden(16, full, episode=1, step=next(step), dtype="bf16"),
        "k_vis 256x32x128 bf16": lambda: pub.k_vis(16, keys, positions, episode=1, step=next(step),
                                                   cameras=cameras, dtype="bf16"),
    }
    out = {"calls": calls, "cases": {}}
    for name, f in cases.items():
        try:
            out["cases"][name] = quantiles(timed(calls, f))
        except (TypeError, ValueError) as e:  # an API the case does not match: say so
            out["cases"][name] = {"error": str(e)}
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

    floors = {
        "floor: iceoryx2 loan + send + notify (action's blocks)": bare("action", None),
        "floor: loan + memmove 2.3 MB + send + notify": bare("hidden", 16, full),
        "floor: loan + memmove 2.1 MB + send + notify": bare("k_vis", 16, keys),
    }
    for name, f in floors.items():
        out["cases"][name] = quantiles(timed(calls, f))
    for name, src in (("floor: np.copyto 2.3 MB", full), ("floor: np.copyto 2.1 MB", keys)):
        dst = np.empty_like(src)
        out["cases"][name] = quantiles(timed(calls, lambda: np.copyto(dst, src)))
    for s in subs:
        del s
    pub.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv)
