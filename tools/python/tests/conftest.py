"""Fixtures: an isolated iceoryx2 environment per test and `vigil` child processes."""

import gc
import json
import os
import queue
import shutil
import subprocess
import threading
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[3]
VIGIL = os.environ.get("VIGIL_BIN", str(REPO / "target" / "debug" / "vigil"))
MODELS_TINY = str(REPO / "monitor-models" / "tiny")
HANG_GUARD_S = 60.0  # guards against hangs only; no test asserts how long anything takes


class Env:
    def __init__(self, tag):
        self.root = f"/tmp/vigil-py-{tag}"
        self.iox_prefix = f"vp{tag}_"
        self.prefix = f"p{tag}"

    def shm_files(self):
        return [f for f in os.listdir("/dev/shm") if f.startswith(self.iox_prefix)]

    def remove(self):
        """Deletes the environment's iceoryx2 files and shared memory."""
        shutil.rmtree(self.root, ignore_errors=True)
        for f in self.shm_files():
            try:
                os.remove(f"/dev/shm/{f}")
            except OSError:
                pass


@pytest.fixture
def env(monkeypatch):
    e = Env(uuid.uuid4().hex[:12])
    monkeypatch.setenv("VIGIL_IOX2_ROOT", e.root)
    monkeypatch.setenv("VIGIL_IOX2_PREFIX", e.iox_prefix)
    yield e
    gc.collect()  # drop the test's ports before their files go
    e.remove()


class Child:
    """A child process whose JSON-lines stdout is read on a thread."""

    def __init__(self, cmd):
        self.p = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True, env=os.environ.copy())
        self.q = queue.Queue()
        self.seen = []
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self):
        for line in self.p.stdout:
            try:
                self.q.put(json.loads(line))
            except json.JSONDecodeError:
                pass
        self.q.put(None)

    def wait_event(self, event):
        while True:
            try:
                v = self.q.get(timeout=HANG_GUARD_S)
            except queue.Empty:
                raise AssertionError(f"no {event!r} event; stderr: {self.stderr()}")
            if v is None:
                raise AssertionError(f"process ended before {event!r}; seen {self.seen}; "
                                     f"stderr: {self.stderr()}")
            self.seen.append(v)
            if v.get("event") == event:
                return v

    def frames(self):
        return [v for v in self.seen if v.get("event") == "frame"]

    def wait(self):
        rc = self.p.wait(timeout=HANG_GUARD_S)
        while True:
            try:
                v = self.q.get(timeout=1)
            except queue.Empty:
                break
            if v is None:
                break
            self.seen.append(v)
        return rc

    def stderr(self):
        if self.p.poll() is None:
            return "(running)"
        return self.p.stderr.read()

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


class Proc(Child):
    """A `vigil` child in `env`'s service prefix."""

    def __init__(self, env, *args):
        super().__init__([VIGIL, *args, "--prefix", env.prefix])


@pytest.fixture
def vigil(env):
    procs = []

    def spawn(*args):
        p = Proc(env, *args)
        procs.append(p)
        return p

    yield spawn
    for p in procs:
        p.kill()


def run_vigil(*args):
    out = subprocess.run([VIGIL, *args], capture_output=True, text=True, timeout=HANG_GUARD_S,
                         env=os.environ.copy())
    assert out.returncode == 0, out.stderr
    return out.stdout
