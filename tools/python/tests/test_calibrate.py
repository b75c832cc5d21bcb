"""`vigil calibrate` against outside implementations, on the scores it writes (`--scores`):

- the episode-level SAFE threshold (split conformal on each clean episode's largest score) equals
  MAPIE's split-conformal quantile (`SplitConformalRegressor`, absolute conformity score, a
  constant-zero prefit estimator: the residuals are the scores) at the same confidence;
- the step-level thresholds (conformal risk control of the per-step rate, Angelopoulos et al.)
  equal a direct numpy reading of the paper's rule, λ̂ = inf{λ : (Σᵢ Lᵢ(λ) + 1)/(n + 1) ≤ α};
- the SAFE band equals SAFE's functional CP written out in numpy (mean and ddof-1 standard
  deviation per step from one half of the clean episodes, each carried past its end; width the
  conformal quantile of the other half's largest standardised excess);
- the plots decode with Python's zlib (PNG) and XML parser (SVG) at their stated size, with
  the curves drawn.
"""

import csv
import struct
import xml.etree.ElementTree as ET
import zlib
import json
import math
from collections import defaultdict

import numpy as np
import pytest
from mapie.regression import SplitConformalRegressor
from sklearn.dummy import DummyRegressor

from conftest import MODELS_TINY, run_vigil

ALPHA = 0.1


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    d = tmp_path_factory.mktemp("calibrate")
    scores, out = d / "scores.csv", d / "th.toml"
    r = run_vigil("calibrate", "--sim", "tiny", "--models", MODELS_TINY, "--episodes", "400",
                  "--eval-episodes", "0", "--seed", "4242", "--alpha", str(ALPHA), "--safe-rule", "band",
                  "--scores", str(scores), "--out", str(out), "--json")
    report = json.loads(r)
    episodes = defaultdict(list)
    with open(scores) as f:
        for row in csv.DictReader(f):
            if row["split"] == "calibration" and row["group"] == "clean":
                episodes[(row["run"], int(row["episode"]))].append(row)
    return report, [episodes[k] for k in sorted(episodes)]


def f32(x):
    return float(np.float32(x))


def col(steps, name, keep=lambda s: True):
    return [float(s[name]) for s in steps if s[name] != "" and keep(s)]


def trigger(report, key):
    return next(t for t in report["triggers"] if t["key"] == key)


def test_the_episode_threshold_equals_mapies_split_conformal_quantile(calibrated):
    report, clean = calibrated
    maxima = np.array([max(v) for v in (col(e, "safe") for e in clean) if v])
    x = np.zeros((len(maxima), 1))
    est = DummyRegressor(strategy="constant", constant=0.0).fit(x, np.zeros(len(maxima)))
    mapie = SplitConformalRegressor(estimator=est, confidence_level=1 - ALPHA, prefit=True,
                                    conformity_score="absolute")
    mapie.conformalize(x, maxima)
    _, interval = mapie.predict_interval(np.zeros((1, 1)))
    t = trigger(report, "safe_alarm")
    assert t["method"] == "split_conformal_episode_extreme"
    assert f32(t["threshold"]) == f32(interval[0, 1, 0]), (t, interval)
    assert report["thresholds"]["safe_alarm"] == t["threshold"]


def risk_control(units, alpha, low_is_bad):
    """The paper's rule over candidate thresholds (the scores themselves), written out."""
    units = [np.array(u) for u in units if len(u)]
    n = len(units)
    budget = alpha * (n + 1) - 1
    cands = np.unique(np.concatenate(units))
    def loss(t):
        return sum(float(np.mean(u < t if low_is_bad else u > t)) for u in units)
    ok = [t for t in cands if loss(t) <= budget + 1e-9]
    return max(ok) if low_is_bad else min(ok)


@pytest.mark.parametrize("key,phase,score,share,low", [
    ("probe_approach_m", lambda p: p == 1, "d_t", 0.25, False),
    ("probe_close_m", lambda p: p == 2, "d_t", 0.25, False),
    ("min_lift", lambda p: p != 3, "lift", 0.5, True),
])
def test_step_thresholds_follow_conformal_risk_control(calibrated, key, phase, score, share, low):
    report, clean = calibrated
    units = [col(e, score, lambda s: phase(int(s["phase"]))) for e in clean]
    want = risk_control(units, ALPHA * share, low)
    t = trigger(report, key)
    assert t["method"] == "conformal_risk_control"
    assert math.isclose(t["alpha"], ALPHA * share)
    assert f32(t["threshold"]) == f32(want), (key, t, want)


def test_the_band_is_safes_functional_conformal_prediction(calibrated):
    report, clean = calibrated
    trajectories = []
    for e in clean:
        by_step = {int(s["step"]): float(s["safe"]) for s in e if s["safe"] != ""}
        if by_step:
            last = max(by_step)
            trajectories.append([by_step.get(t, math.nan) for t in range(last + 1)])
    shape, width = trajectories[0::2], trajectories[1::2]
    length = max(len(t) for t in shape)
    def carried(t):
        v = np.array(t, dtype=np.float64)
        first = np.flatnonzero(~np.isnan(v))[0]
        v[:first] = v[first]
        for i in range(1, len(v)):
            if np.isnan(v[i]):
                v[i] = v[i - 1]
        return np.concatenate([v, np.full(length - len(v), v[-1])])
    m = np.stack([carried(t) for t in shape])
    mu = m.mean(axis=0)
    sigma = np.maximum(m.std(axis=0, ddof=1), 1e-6)
    def excess(t):
        v = np.array(t)
        idx = np.minimum(np.arange(len(v)), length - 1)
        ok = ~np.isnan(v)
        return np.max((v[ok] - mu[idx][ok]) / sigma[idx][ok])
    h = np.sort([excess(t) for t in width])[math.ceil((1 - ALPHA) * (len(width) + 1) - 1e-9) - 1]
    band = report["band"]["band"]
    assert report["band"]["shape_episodes"] == len(shape)
    assert report["band"]["width_episodes"] == len(width)
    assert np.allclose(band["mean"], mu, rtol=1e-5, atol=1e-6)
    assert np.allclose(band["modulation"], sigma, rtol=1e-4, atol=1e-6)
    assert math.isclose(band["width"], h, rel_tol=1e-4), (band["width"], h)
    assert np.allclose(band["upper"], mu + h * sigma, rtol=1e-4, atol=1e-5)
    # The sidecar runs the band: the thresholds carry it.
    assert report["safe_rule"] == "band"
    assert np.allclose(report["thresholds"]["safe_band"], band["upper"])


def png_pixels(path):
    """An RGB PNG's pixels, unfiltered (filter types 0 and 1, the ones vigil writes)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    i, idat, size = 8, b"", None
    while i < len(data):
        n = struct.unpack(">I", data[i:i + 4])[0]
        kind, body = data[i + 4:i + 8], data[i + 8:i + 8 + n]
        assert zlib.crc32(kind + body) == struct.unpack(">I", data[i + 8 + n:i + 12 + n])[0]
        if kind == b"IHDR":
            size = struct.unpack(">II", body[:8])
            assert body[8:10] == b"\x08\x02", "8-bit RGB"
        elif kind == b"IDAT":
            idat += body
        i += 12 + n
    w, h = size
    raw = zlib.decompress(idat)
    assert len(raw) == (3 * w + 1) * h
    rows = []
    for y in range(h):
        line = bytearray(raw[y * (3 * w + 1):(y + 1) * (3 * w + 1)])
        kind, px = line[0], line[1:]
        assert kind in (0, 1)
        if kind == 1:
            for x in range(3, len(px)):
                px[x] = (px[x] + px[x - 3]) & 0xFF
        rows.append(bytes(px))
    return w, h, rows


def test_the_plots_decode_and_show_their_curves(tmp_path):
    run_vigil("calibrate", "--sim", "tiny", "--models", MODELS_TINY, "--episodes", "150",
              "--eval-episodes", "150", "--seed", "77", "--alpha", "0.2",
              "--out", str(tmp_path / "th.toml"), "--plots", str(tmp_path / "plots"))
    for name in ["roc", "safe_over_time", "hist_min_lift", "hist_probe_approach_m",
                 "hist_probe_close_m"]:
        w, h, rows = png_pixels(tmp_path / "plots" / f"{name}.png")
        assert (w, h) == (900, 520)
        # The first curve's colour (matplotlib's C0) is drawn, and most of the chart is white.
        flat = b"".join(rows)
        pixels = [flat[i:i + 3] for i in range(0, len(flat), 3)]
        assert pixels.count(bytes([0x1F, 0x77, 0xB4])) > 50, name
        assert pixels.count(b"\xff\xff\xff") > 0.6 * w * h, name
        svg = ET.parse(tmp_path / "plots" / f"{name}.svg").getroot()
        assert svg.get("width") == "900" and svg.get("height") == "520"
        assert len(svg.findall("{http://www.w3.org/2000/svg}polyline")) >= 2, name
