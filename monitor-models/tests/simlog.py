"""What the trainer's tests share: the `vigil` binary, offline simulator logs, the trainer's CLI."""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
VIGIL = os.environ.get("VIGIL_BIN", str(REPO / "target" / "debug" / "vigil"))
# The log every trainer test reads (conftest.py's `train_log`, simulated once per run).
TRAIN_EPISODES = 160
TRAIN_SEED = 8


def offline(out, episodes, seed, attention=False):
    """A `tiny` log of `episodes` episodes written by `vigil sim --offline` (attention tensors
    only when asked)."""
    cmd = [VIGIL, "sim", "--offline", "--profile", "tiny", "--seed", str(seed), "--out", str(out),
           "--episodes", str(episodes)]
    cmd += ["--tensors", "all"] if attention else ["--without-attention"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    return out


def train(head, *args):
    """`python -m vigil_train <head> ARGS…`, its output captured."""
    return subprocess.run([sys.executable, "-m", "vigil_train", head, *map(str, args)],
                          capture_output=True, text=True, timeout=900)
