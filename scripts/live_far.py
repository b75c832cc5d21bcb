#!/usr/bin/env python3
"""The live clean false-alarm rate, measured as a robot would run vigil: `vigil sim`,
`vigil sidecar` (the shipped models and thresholds of a profile, default settings) and
`vigil record` as processes, with busy-loop processes keeping every core loaded, then the
episodes read back from the log. An episode alarms when any of its monitor results triggers
(the `any` rule of `vigil calibrate`'s report); a clean episode has no failure mode and succeeded.

    .venv/bin/python scripts/live_far.py --episodes 500 --seed 424242 --hog 2 --json

Prints the rate with its Wilson 95% interval beside the one `vigil calibrate` measured
in-process (the profile's detection.json), and exits 1 when the live interval lies wholly
outside it.
"""

import argparse
import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import uuid

REPO = pathlib.Path(__file__).resolve().parents[1]


def wilson(k, n, z=1.96):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--profile", default="tiny")
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=424242)
    ap.add_argument("--hz", type=float, default=200.0)
    ap.add_argument("--hog", type=int, default=os.cpu_count() or 2, help="busy-loop processes")
    ap.add_argument("--vigil", default=str(REPO / "target" / "debug" / "vigil"))
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    from vigil_tools.log import load

    tag = uuid.uuid4().hex[:10]
    root = pathlib.Path(tempfile.mkdtemp(prefix=f"vigil-far-{tag}-"))
    env = dict(os.environ, VIGIL_IOX2_ROOT=str(root / "iox"), VIGIL_IOX2_PREFIX=f"far{tag}_")
    prefix = f"far{tag}"
    models = REPO / "monitor-models" / a.profile
    out = root / "run.mcap"
    hogs = [subprocess.Popen(["sh", "-c", "while :; do :; done"]) for _ in range(a.hog)]
    procs = []

    def spawn(*args):
        p = subprocess.Popen([a.vigil, *args, "--prefix", prefix], env=env, text=True,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        procs.append(p)
        return p

    def first(p, event):
        for line in p.stdout:
            try:
                v = json.loads(line)
            except json.JSONDecodeError:
                continue
            if v.get("event") == event:
                return v
        raise SystemExit(f"no {event} event: {p.stderr.read()}")

    try:
        rec = spawn("record", "--out", str(out), "--tensors", "none", "--json")
        first(rec, "recording")
        side = spawn("sidecar", "--models", str(models), "--json")
        first(side, "sidecar")
        sim = spawn("sim", "--profile", a.profile, "--episodes", str(a.episodes), "--seed",
                    str(a.seed), "--hz", str(a.hz), "--wait-for", "vigil-record")
        episodes = {}
        for line in sim.stdout:
            v = json.loads(line)
            if v.get("event") == "episode":
                episodes[v["episode"]] = v
        if sim.wait() != 0:
            raise SystemExit(f"sim failed: {sim.stderr.read()}")
        side.terminate()
        side_summary = first(side, "summary")
        rec.terminate()
        rec_summary = first(rec, "summary")["record"]
    finally:
        for h in hogs:
            h.kill()
        for p in procs:
            if p.poll() is None:
                p.kill()
    log = load(str(out))
    heads = log.channels["/base/monitor"].headers
    alarmed = {int(e) for e, t in zip(heads["common"]["episode"], heads["triggers"]) if t}
    clean = [e for e, v in episodes.items() if v["failure"] == "none" and v["success"]]
    k, n = sum(e in alarmed for e in clean), len(clean)
    lo, hi = wilson(k, n)
    detection = json.loads((models / "detection.json").read_text())
    calibrated = next((r["clean_episodes"] for r in detection["evaluation"]["rules"]
                       if r["rule"] == "any"), None)
    report = {
        "profile": a.profile, "seed": a.seed, "episodes": len(episodes), "hz": a.hz, "hog": a.hog,
        "clean": n, "clean_alarmed": k, "far": k / n if n else None, "far_95": [lo, hi],
        "calibrated_clean": calibrated,
        "results": int(len(heads)),
        "sidecar": {key: side_summary[key] for key in ("published", "counters", "join")},
        "recorder": {key: rec_summary[key] for key in ("rejected", "dropped_queue", "steps_missed")},
        "cpu": open("/proc/cpuinfo").read().split("model name")[1].split("\n")[0].strip(": "),
    }
    shutil.rmtree(root, ignore_errors=True)
    print(json.dumps(report) if a.json else json.dumps(report, indent=2))
    if calibrated and (hi < calibrated["low"] or lo > calibrated["high"]):
        sys.exit(1)


if __name__ == "__main__":
    main()
