"""`tools/python/examples/vla_loop.py` — the VLA loop a user copies — against real `vigil`
processes: its robot executes only vigil's commands (never its own chunk), it answers every
re-run request with the requested attempt (same observation + greedy: the same chunk, bit for
bit), and its controller-side watchdog holds when commands stop.

The test watches shared memory with subscribers of its own (`Tap`), so what it checks is what
crossed the services, not only what the example says it did. No assert depends on how long
anything takes; waits are on events, bounded by the hang guard."""

import importlib.util
import queue
import signal
import sys
import time

import numpy as np

import vigil_ipc as ipc
from conftest import HANG_GUARD_S, REPO, Child
from vigil_tools import Frame, Subscriber, create_node

EXAMPLE = REPO / "tools" / "python" / "examples" / "vla_loop.py"
SAME_GREEDY = ["--set", "hierarchy.observation=same", "--set", "hierarchy.sampling=greedy"]


class Example(Child):
    """The example as a child process."""

    def __init__(self, env, *args):
        super().__init__([sys.executable, str(EXAMPLE), "--prefix", env.prefix, *args])

    def pump(self):
        while True:
            try:
                v = self.q.get_nowait()
            except queue.Empty:
                return
            if v is not None:  # the end of its output
                self.seen.append(v)

    def events(self, kind):
        return [e for e in self.seen if e["event"] == kind]


class Tap:
    """The test's own subscribers: every frame of these signals, as it crossed."""

    def __init__(self, env, signals=("action", "rerun", "command")):
        node = create_node("py-tap")
        self.subs = {s: Subscriber(s, prefix=env.prefix, node=node, port_name="py-tap")
                     for s in signals}
        self.got = {s: [] for s in signals}

    def poll(self):
        for s, sub in self.subs.items():
            self.got[s].extend(sub.drain())

    def close(self):
        for sub in self.subs.values():
            sub.close()


def watch(example, tap, until):
    """Polls the tap and the example's events until `until()` holds (or the example ends and
    has been read). The tap drains while the example lives: a gone publisher's samples are
    gone too."""
    end = time.monotonic() + HANG_GUARD_S
    while not until():
        tap.poll()
        example.pump()
        if example.p.poll() is not None and example.q.empty():
            tap.poll()
            example.pump()
            break
        assert time.monotonic() < end, f"hang guard: {example.seen[-5:]}"
        time.sleep(0.002)


def finish(example, tap):
    watch(example, tap, lambda: False)
    rc = example.p.wait(timeout=HANG_GUARD_S)
    assert rc == 0, example.p.stderr.read()


def identity(f):
    c = f.header.common
    return c.episode, c.step, c.attempt


def load_example():
    spec = importlib.util.spec_from_file_location("vla_loop", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def assert_every_rerun_answered(tap, example):
    actions = {identity(a): a for a in tap.got["action"]}
    assert tap.got["rerun"], "the router asked for no re-run"
    for r in tap.got["rerun"]:
        episode, step, attempt = identity(r)
        assert attempt > 0
        assert (episode, step, attempt) in actions, f"rerun {identity(r)} never answered"
        # Same observation, greedy decoding: the chunk of attempt 0, bit for bit.
        assert (r.header.observation, r.header.sampling) == (ipc.ObservationMode.SAME,
                                                             ipc.Sampling.GREEDY)
        assert actions[(episode, step, attempt)].payload == actions[(episode, step, 0)].payload
    assert example.events("rerun_ignored") == []


def test_without_a_sidecar_no_chunk_is_executed_and_the_router_stops(env, vigil):
    router = vigil("router", "--json", *SAME_GREEDY)
    router.wait_event("router")
    tap = Tap(env)
    ex = Example(env, "--steps", "3", "--command-timeout-s", "5")
    try:
        finish(ex, tap)
    finally:
        ex.kill()
        tap.close()
    steps = ex.events("step")
    # A sidecar that never speaks is a silent one: the first step ends in a latched stop
    # (`sidecar_dead`), and the operator ends the episode.
    assert steps and steps[0]["step"] == 0, steps
    assert any(d["latched"] == ipc.LatchCode.SIDECAR_DEAD for d in ex.events("decision")), \
        ex.events("decision")
    home = steps[0]["tool"]
    for s in steps:
        assert s["executed"] in ("hold", "no_command") and s["rows"] == 0, s
        assert s["tool"] == home, "the robot moved without an approved command"
    assert tap.got["command"], "the router sent nothing"
    attempts = {identity(a): a for a in tap.got["action"]}
    for c in tap.got["command"]:
        h = c.header
        assert h.flags & ipc.CommandFlags.HOLD and h.chunk_digest == 0, h.flags
        assert not c.chunk()[:, :3].any(), "a hold moves nowhere"
        assert (h.common.episode, h.common.step, 0) in attempts
    for d in ex.events("decision"):
        assert d["decision"] not in ("approve", "approve_purified"), d
        assert d["reasons"] & ipc.Reason.MISSING_INPUT, d  # no monitor result ever came
        assert d["violations"] == 0, d  # the chunks are inside the example policy
    assert_every_rerun_answered(tap, ex)


def test_shadow_commands_are_executed_and_the_watchdog_holds_when_they_stop(env, vigil):
    router = vigil("router", "--json", "--shadow")
    router.wait_event("router")
    tap = Tap(env)
    ex = Example(env, "--steps", "10", "--command-timeout-s", "0.5")
    try:
        watch(ex, tap, lambda: sum(s["executed"] == "command" for s in ex.events("step")) >= 3)
        router.kill()  # commands stop mid-run
        finish(ex, tap)
    finally:
        ex.kill()
        tap.close()
    steps = ex.events("step")
    assert len(steps) == 10
    chunks = {(a["episode"], a["step"], a["attempt"]): np.frombuffer(bytes.fromhex(a["chunk"]),
                                                                     np.float32).reshape(8, 7)
              for a in ex.events("attempt")}
    commands = {(c.header.common.episode, c.header.common.step): c for c in tap.got["command"]}
    tool, moved = np.array(load_example().HOME), 0
    for s in steps:
        if s["executed"] != "command":
            assert s["rows"] == 0 and s["tool"] == tool.tolist(), s
            continue
        # What the robot executed is the command's rows, and the command is the VLA's chunk
        # passed through unchanged (shadow), decoded to metres.
        c = commands[(s["episode"], s["step"])]
        assert c.header.flags == ipc.CommandFlags.SHADOW
        assert c.payload.hex() == s["command"]
        raw = chunks[(s["episode"], s["step"], 0)]
        assert c.header.chunk_digest == ipc.chunk_digest(s["episode"], s["step"], 0,
                                                         ipc.Source.BASE, raw)
        rows = c.chunk()
        np.testing.assert_allclose(rows[:, :3], raw[:, :3] * 0.01, rtol=1e-6)
        for row in rows[:c.header.exec_horizon]:
            tool += row[:3]
        assert s["tool"] == tool.tolist(), "the robot did not run the command's rows"
        moved += 1
    assert moved >= 3
    # After the router died: no command, so the controller holds — the last steps all hold
    # where the robot stopped.
    tail = steps[-3:]
    assert all(s["executed"] in ("no_command", "expired") for s in tail), tail
    assert all(s["tool"] == tail[0]["tool"] for s in tail)


def test_with_the_tiny_sidecar_results_arrive_but_nothing_unjudged_moves(env, vigil):
    sidecar = vigil("sidecar", "--models", str(REPO / "monitor-models" / "tiny"), "--json")
    sidecar.wait_event("sidecar")
    router = vigil("router", "--json", *SAME_GREEDY)
    router.wait_event("router")
    tap = Tap(env, ("action", "rerun", "command", "monitor"))
    # The tiny models' checkpoint, layer and width: the sidecar accepts the hidden states;
    # without k_vis/q_act every attempt lacks the attention inputs.
    ex = Example(env, "--steps", "2", "--episodes", "2", "--checkpoint", "vigil-sim-tiny",
                 "--layer", "2", "--dim", "64", "--command-timeout-s", "5")
    try:
        finish(ex, tap)
    finally:
        ex.kill()
        tap.close()
    actions = {identity(a): a for a in tap.got["action"]}
    assert tap.got["monitor"], "the sidecar judged nothing"
    for m in tap.got["monitor"]:
        a = actions[identity(m)]
        assert m.header.chunk_digest == ipc.chunk_digest(*identity(m), ipc.Source.BASE,
                                                         a.payload)
        assert m.header.reasons & ipc.Reason.MISSING_INPUT
    for s in ex.events("step"):
        assert s["executed"] in ("hold", "no_command") and s["rows"] == 0, s
    for c in tap.got["command"]:
        assert c.header.flags & ipc.CommandFlags.HOLD and c.header.chunk_digest == 0
    for d in ex.events("decision"):
        assert d["decision"] not in ("approve", "approve_purified"), d
    assert_every_rerun_answered(tap, ex)
    sidecar.p.terminate()
    assert sidecar.wait() == 0
    summary = next(v for v in sidecar.seen if v.get("event") == "summary")
    assert summary["counters"]["faults"] == {}, summary["fault_reasons"]


def test_sigint_ends_the_episode_and_the_loop(env, vigil):
    # vigil_tools nodes turn SIGINT into a termination request (no KeyboardInterrupt): the
    # loop must look for it, end the operator's episode and leave.
    router = vigil("router", "--json", "--shadow")
    router.wait_event("router")
    tap = Tap(env, ("episode",))
    ex = Example(env, "--steps", "1000")
    try:
        watch(ex, tap, lambda: len(ex.events("step")) >= 2)
        ex.p.send_signal(signal.SIGINT)
        watch(ex, tap, lambda: False)
        assert ex.p.wait(timeout=HANG_GUARD_S) == 130, ex.p.stderr.read()
    finally:
        ex.kill()
        tap.close()
    assert ex.events("interrupted") == [{"event": "interrupted", "episode": 1}]
    end = [f.header for f in tap.got["episode"] if f.header.event == ipc.EpisodeEvent.END]
    assert [(h.common.episode, h.outcome) for h in end] == [(1, ipc.Outcome.UNKNOWN)]


def test_the_watchdog_runs_only_valid_commands():
    vla_loop = load_example()

    class Null:  # a publisher (and its node) that sends nothing
        node = property(lambda self: self)

        def send_raw(self, *a, **kw):
            pass

        def wait(self, _duration):
            pass

    def command(valid_until_ns, flags=0):
        rows = np.zeros((8, 7), np.float32)
        rows[:, 0] = 0.001
        h = ipc.CommandHeader(valid_until_ns=valid_until_ns, chunk_len=8, action_dim=7,
                              exec_horizon=4, control_period_ns=1_000_000, flags=flags)
        return Frame("command", h, rows.tobytes())

    robot = vla_loop.Robot()
    ctl = vla_loop.Controller(robot, Null())
    home = robot.tool.copy()
    never = 2**64 - 1
    assert ctl.execute(None) == ("no_command", 0)
    assert ctl.execute(command(never, ipc.CommandFlags.HOLD | ipc.CommandFlags.SAFE_STOP)) == (
        "hold", 0)
    assert ctl.execute(command(vla_loop.now_ns() - 1)) == ("expired", 0)
    assert (robot.tool == home).all(), "an expired command or a hold moved the robot"
    assert ctl.execute(command(never)) == ("command", 4)
    np.testing.assert_allclose(robot.tool - home, [0.004, 0.0, 0.0], atol=1e-9)
