"""What the trainer's tests share: the `vigil` binary, offline simulator logs, the trainer's CLI."""

import atexit
import contextlib
import io
import os
import shutil
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
VIGIL = os.environ.get("VIGIL_BIN", str(REPO / "target" / "debug" / "vigil"))
# The log every trainer test reads (`train_log`, simulated once per pytest run).
TRAIN_EPISODES = 160
TRAIN_SEED = 8
_train_log = None


def offline(out, episodes, seed, attention=False):
    """A `tiny` log of `episodes` episodes written by `vigil sim --offline` (attention tensors
    only when asked)."""
    cmd = [VIGIL, "sim", "--offline", "--profile", "tiny", "--seed", str(seed), "--out", str(out),
           "--episodes", str(episodes)]
    cmd += ["--tensors", "all"] if attention else ["--without-attention"]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    return out


def train(head, *args):
    """`python -m vigil_train <head> ARGS…` run in this process — the module's `main`, as its
    `__main__` runs it — with its exit code, stdout and stderr captured as a process's would be.
    In-process because each interpreter's start-up and imports (≈ 0.5 s, and 1.4 s more for
    scikit-learn in every fit) were a third of these tests' time; `train_process` runs the real
    command, for the tests of exit codes and of what a process imports."""
    from vigil_train.__main__ import main

    argv = [head, *map(str, args)]
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as e:  # argparse's errors, as the interpreter would exit
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except Exception:  # what the interpreter would print before exiting 1
            traceback.print_exc()
            code = 1
    return subprocess.CompletedProcess(["vigil_train", *argv], code, out.getvalue(),
                                       err.getvalue())


def train_process(head, *args):
    """`python -m vigil_train <head> ARGS…` as a process, its output captured."""
    return subprocess.run([sys.executable, "-m", "vigil_train", head, *map(str, args)],
                          capture_output=True, text=True, timeout=900)


def train_log():
    """`TRAIN_EPISODES` episodes of `tiny` (seed `TRAIN_SEED`, no attention tensors), simulated
    the first time a test asks and shared by every trainer test of the run (they only read it).
    A module-level cache rather than a conftest fixture: two test directories run in one pytest
    process, and each `conftest` module would shadow the other's."""
    global _train_log
    if _train_log is None:
        root = Path(tempfile.mkdtemp(prefix="vigil-train-log-"))
        atexit.register(shutil.rmtree, root, ignore_errors=True)
        _train_log = offline(root / "sim.mcap", TRAIN_EPISODES, seed=TRAIN_SEED)
    return _train_log
