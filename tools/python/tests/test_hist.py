"""`vigil hist` against an outside HdrHistogram reader (PyPI `hdrhistogram`).

A real sidecar judges a short simulated run and writes its stage histograms with `--hist-log`;
`vigil hist --json` reports per stage what the Python HdrHistogram implementation computes from
the same file (every interval of a tag added into one histogram of the sidecar's bounds):
count, p50, p90, p99, p99.9 and max — a percentile being the smallest value with at least
⌈q·N⌉ samples at or below it (the Rust crate's and current Java HdrHistogram's rule; the Python
package rounds q·N instead, and agrees wherever both rules pick the same rank), and with `--period-ms` the coordinated-omission-corrected
percentiles (Java's correction rule, written out here over Python's histogram). The SVG plot has a
curve per stage.
"""

import json
import math
import subprocess
import xml.etree.ElementTree as ET
from collections import defaultdict

from hdrh.histogram import HdrHistogram
from hdrh.log import HistogramLogReader

from conftest import HANG_GUARD_S, MODELS_TINY, VIGIL

LOW, HIGH, DIGITS = 1, 60_000_000_000, 3


def python_histograms(path):
    """Every tag's intervals added into one histogram."""
    reader = HistogramLogReader(str(path), HdrHistogram(LOW, HIGH, DIGITS))
    merged = defaultdict(lambda: HdrHistogram(LOW, HIGH, DIGITS))
    intervals = 0
    while True:
        h = reader.get_next_interval_histogram()
        if h is None:
            break
        merged[h.get_tag() or "all"].add(h)
        intervals += 1
    reader.close()
    return merged, intervals


def corrected(h, period):
    """HdrHistogram's copy corrected for coordinated omission, as Java's
    `copyCorrectedForCoordinatedOmission` defines it: each value v also records v − P, v − 2P, …
    while at least P. (The Python package's `record_corrected_value` goes one step further,
    recording the last remainder below P too, so it is not used.)"""
    out = HdrHistogram(LOW, HIGH, DIGITS)
    for item in h.get_recorded_iterator():
        v, n = item.value_iterated_to, item.count_at_value_iterated_to
        out.record_value(v, n)
        missing = v - period
        while missing >= period:
            out.record_value(missing, n)
            missing -= period
    return out


QUANTILES = {"p50": 0.5, "p90": 0.9, "p99": 0.99, "p999": 0.999}


def nearest_rank(h, q):
    """The smallest recorded value with at least ceil(q·N) samples at or below it (as the Rust
    crate and current Java HdrHistogram define a percentile), over Python's decoded buckets."""
    target = max(1, math.ceil(q * h.get_total_count()))
    seen = 0
    for item in h.get_recorded_iterator():
        seen += item.count_at_value_iterated_to
        if seen >= target:
            return h.get_highest_equivalent_value(item.value_iterated_to)
    return 0


def percentiles(h):
    out = {k: nearest_rank(h, q) for k, q in QUANTILES.items()}
    out.update(count=h.get_total_count(), max=h.get_max_value())
    return out


def python_rule_agrees(h, q):
    """Whether the Python package's own rule (round q·N to the nearest count) picks the same
    rank as the nearest-rank rule."""
    n = h.get_total_count()
    return max(1, int(q * n + 0.5)) == max(1, math.ceil(q * n))


def test_vigil_hist_percentiles_equal_the_python_hdrhistogram_readers(env, vigil, tmp_path):
    hist_log = tmp_path / "sidecar.hlog"
    side = vigil("sidecar", "--models", MODELS_TINY, "--json", "--stats-ms", "200",
                 "--hist-log", str(hist_log))
    side.wait_event("sidecar")
    sim = vigil("sim", "--profile", "tiny", "--hz", "50", "--episodes", "3", "--seed", "5",
                "--wait-for", "vigil-sidecar")
    sim.wait_event("summary")
    assert sim.wait() == 0
    side.p.send_signal(15)
    side.wait_event("summary")
    assert side.wait() == 0

    theirs, intervals = python_histograms(hist_log)
    assert intervals > 0 and "critical_path" in theirs, theirs.keys()
    period = 20_000_000
    out = subprocess.run([VIGIL, "hist", str(hist_log), "--json", "--period-ms", "20"],
                         capture_output=True, text=True, timeout=HANG_GUARD_S, check=True)
    ours = json.loads(out.stdout)["runs"][0]
    assert ours["intervals"] == intervals
    assert sorted(ours["series"]) == sorted(f"sidecar/base/{t}" for t in theirs)
    for tag, h in theirs.items():
        got = ours["series"][f"sidecar/base/{tag}"]
        raw = {k: got["raw"][k] for k in ("count", "p50", "p90", "p99", "p999", "max")}
        assert raw == percentiles(h), tag
        for k, q in QUANTILES.items():
            if python_rule_agrees(h, q):
                assert raw[k] == h.get_value_at_percentile(100 * q), (tag, k)
        cor = {k: got["corrected"][k] for k in ("count", "p50", "p90", "p99", "p999", "max")}
        assert cor == percentiles(corrected(h, period)), tag

    # The plot: one curve per stage, named.
    svg = tmp_path / "p.svg"
    subprocess.run([VIGIL, "hist", str(hist_log), "--svg", str(svg)], capture_output=True,
                   timeout=HANG_GUARD_S, check=True)
    root = ET.parse(svg).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    assert root.tag == f"{ns}svg" and float(root.get("width")) > 0
    assert len(root.findall(f"{ns}polyline")) == len(theirs)
    texts = {t.text for t in root.iter(f"{ns}text")}
    assert all(f"sidecar/base/{tag}" in texts for tag in theirs)
