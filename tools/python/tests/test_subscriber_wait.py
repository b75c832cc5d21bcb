"""`Subscriber.wait` returns within its timeout for every value, with nothing coming.

iceoryx2's timed wait truncates its timeout to whole microseconds and waits for ever on zero:
a VLA loop whose time left reached a few hundred nanoseconds used to hang there. Each wait runs
in a child process, so a hang fails the test (the guard's timeout) instead of hanging the suite.
"""

import subprocess
import sys

import pytest

HANG_GUARD_S = 30.0

CHILD = """
import sys, time
from vigil_tools import Subscriber
sub = Subscriber.command(prefix=sys.argv[1], node_name="py-wait")
start = time.monotonic()
frames = sub.wait(float(sys.argv[2]))
took = time.monotonic() - start
assert frames == [], frames
print(took)
"""


@pytest.mark.parametrize("timeout", ["0", "1e-9", "1e-7", "9.99e-7", "1e-6", "1.5e-6",
                                     "0.02", "-1", "nan"])
def test_wait_returns_for_every_timeout(env, timeout):
    out = subprocess.run([sys.executable, "-c", CHILD, env.prefix, timeout],
                         capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert out.returncode == 0, out.stderr
    took = float(out.stdout.strip())
    if float(timeout) >= 0.02:
        # A positive timeout is slept, not skipped (a lower bound: no scheduler makes it less).
        assert took >= 0.015, took
