"""`vigil replay`'s outputs read by public readers: its vigil log through PyPI `mcap` (with the
descriptor set the file carries) and its CSV through Python's `csv`. Both hold the same
attempts with the same scores, and every attempt of the simulated run is there with its
episode's outcome.
"""

import csv
import math
import struct
import subprocess

from conftest import HANG_GUARD_S, MODELS_TINY, VIGIL
from vigil_tools.log import load


def f32(x):
    """A float as the f32 it was written from (the CSV holds the shortest round-trip form)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def test_replayed_results_read_back_through_mcap_and_csv(tmp_path):
    log = tmp_path / "all.mcap"
    subprocess.run([VIGIL, "sim", "--offline", "--profile", "tiny", "--episodes", "3",
                    "--seed", "21", "--tensors", "all", "--out", str(log)],
                   capture_output=True, timeout=HANG_GUARD_S, check=True)
    out, table = tmp_path / "replay.mcap", tmp_path / "replay.csv"
    subprocess.run([VIGIL, "replay", str(log), "--models", MODELS_TINY, "--out", str(out),
                    "--csv", str(table)], capture_output=True, timeout=HANG_GUARD_S, check=True)

    with open(table, newline="") as f:
        rows = list(csv.DictReader(f))
    steps = {(int(r["episode"]), int(r["step"])) for r in rows}
    source = load(log)
    sim_steps = {(int(c["episode"]), int(c["step"]))
                 for c in source.channels["/base/action"].headers["common"]}
    assert steps == sim_steps, "one row per step the simulator ran"
    # No sidecar ran: every row is the replay's alone, labelled with its episode's outcome.
    assert {r["comparison"] for r in rows} == {"replay_only"}
    assert all(r["outcome"] in ("success", "failure") for r in rows)

    replayed = load(out)
    assert replayed.complete
    monitor = replayed.channels["/base/monitor"].headers
    assert len(monitor) == len(rows)
    by_key = {(int(r["episode"]), int(r["step"]), int(r["attempt"])): r for r in rows}
    for h in monitor:
        c = h["common"]
        r = by_key[(int(c["episode"]), int(c["step"]), int(c["attempt"]))]
        for name in ("safe_score", "d_t", "c_t", "lift"):
            want, got = float(r[name]), float(h[name])
            assert (math.isnan(want) and math.isnan(got)) or f32(want) == got, (name, r)
        assert int(r["reasons"]) == int(h["reasons"])
        assert int(r["triggers"]) == int(h["triggers"])
    assert len(replayed.channels["/shared/episode"].headers) == 2 * 3
