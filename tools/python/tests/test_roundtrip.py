"""Frames cross between Python and Rust processes through real shared memory, bit for bit."""

import ctypes
import time

import ml_dtypes
import numpy as np
import pytest

import vigil_ipc as ipc
from vigil_tools import Publisher, Subscriber
from vigil_tools.ipc import create_node, open_pubsub, service_for

N_SIGNALS = len(ipc.SIGNALS)
EXAMPLE_MODEL = ipc.model_id("example-vla", 8, "mean")
T_PUBLISH = slice(ipc.Common.t_publish_ns.offset, ipc.Common.t_publish_ns.offset + 8)


def layer_of(signal):
    return 8 if ipc.SIGNALS[signal].layered else None


def subscribe_all(env, source="base"):
    subs = {s: Subscriber(s, prefix=env.prefix, source=source, layer=layer_of(s),
                          node_name="py-sub") for s in ipc.SIGNALS}
    return subs


def collect(subs, n, deadline_s=60.0):
    got = {}
    end = time.monotonic() + deadline_s
    while len(got) < n and time.monotonic() < end:
        for s, sub in subs.items():
            for f in sub.wait(0.05) if s not in got else []:
                got[s] = f
    return got


def rust_examples_in_python(env, vigil):
    """Every signal's example frame, published by a Rust process and received in Python;
    returns (received frames, what Rust printed it sent)."""
    subs = subscribe_all(env)
    # The sender holds its ports until the test has collected: iceoryx2 subscribers connect
    # lazily, and a publisher that left before they did takes its samples with it.
    send = vigil("ipc", "send", "--all", "--hold")
    got = collect(subs, N_SIGNALS)
    send.p.terminate()
    assert send.wait() == 0
    for sub in subs.values():
        sub.close()
    return got, {f["signal"]: f for f in send.frames()}


def test_rust_to_python_every_signal_exact(env, vigil):
    got, sent = rust_examples_in_python(env, vigil)
    assert set(got) == set(ipc.SIGNALS)
    for s, frame in got.items():
        assert bytes(frame.header).hex() == sent[s]["header_hex"], s
        assert frame.payload.hex() == sent[s]["payload_hex"], s
        assert type(frame.header).type_name() == ipc.SIGNALS[s].header.type_name()
    assert got["hidden"].header.common.model_id == EXAMPLE_MODEL
    assert got["command"].chunk().shape == (4, 7)


def test_python_to_rust_every_signal_exact(env, vigil):
    # Take Rust's example frames (received in Python), then publish them again from Python.
    frames, _ = rust_examples_in_python(env, vigil)
    assert len(frames) == N_SIGNALS
    echo = vigil("ipc", "echo", "--all", "--model-id", f"{EXAMPLE_MODEL:x}", "--count",
                 str(N_SIGNALS))
    echo.wait_event("ready")
    pub = Publisher(prefix=env.prefix, model_id=EXAMPLE_MODEL, node_name="py-pub")
    before = time.monotonic_ns()
    for s, f in frames.items():
        pub.send_raw(s, f.header, f.payload, layer=layer_of(s))
    after = time.monotonic_ns()
    echo.wait_event("summary")
    assert echo.wait() == 0
    received = {f["signal"]: f for f in echo.frames()}
    assert set(received) == set(ipc.SIGNALS)
    for s, f in frames.items():
        r = received[s]
        assert r["valid"], (s, r.get("error"))
        got = bytearray.fromhex(r["header_hex"])
        want = bytearray(bytes(f.header))
        stamp = int.from_bytes(got[T_PUBLISH], "little")
        assert before <= stamp <= after, s  # the publisher stamps t_publish_ns at send
        got[T_PUBLISH] = want[T_PUBLISH] = bytes(8)
        assert got == want, s
        assert r["payload_hex"] == f.payload.hex(), s
    pub.close()


class DLPackOnly:
    """A tensor that offers nothing but the DLPack protocol (like a CPU torch tensor)."""

    def __init__(self, array):
        self._a = array

    def __dlpack__(self, **kw):
        return self._a.__dlpack__(**kw)

    def __dlpack_device__(self):
        return self._a.__dlpack_device__()


def test_typed_methods_publish_valid_exact_frames(env, vigil):
    rng = np.random.default_rng(0)
    h32 = rng.standard_normal((6, 16)).astype(np.float32)
    h16 = h32.astype(np.float16)
    hbf = h32.astype(ml_dtypes.bfloat16)
    k = rng.standard_normal((6, 2, 8)).astype(np.float16)
    kpos = np.arange(1, 7, dtype=np.int32)
    q = rng.standard_normal((3, 4, 8)).astype(np.float32)
    qpos = np.array([7, 8, 9], dtype=np.int32)
    lse = rng.standard_normal((3, 4)).astype(np.float32)
    chunk = rng.uniform(-1, 1, (5, 7)).astype(np.float32)
    entropy = rng.uniform(0, 2, (5, 7)).astype(np.float32)
    echo = vigil("ipc", "echo", "--signal", "hidden:8", "--signal", "k_vis:8", "--signal",
                 "q_act:8", "--signal", "action", "--model-id", f"{EXAMPLE_MODEL:x}")
    echo.wait_event("ready")
    pub = Publisher(prefix=env.prefix, model_id=EXAMPLE_MODEL, node_name="py-pub")
    pub.open("hidden", 8, max_payload=h32.nbytes)
    roles = dict(visual=(0, 4), text=(4, 5), action=(5, 6))
    cases = [
        ("hidden", lambda: pub.hidden(8, h32, episode=1, step=0, **roles), h32.tobytes()),
        ("hidden", lambda: pub.hidden(8, h16, episode=1, step=1, **roles), h16.tobytes()),
        ("hidden", lambda: pub.hidden(8, hbf, episode=1, step=2, **roles), hbf.tobytes()),
        ("hidden", lambda: pub.hidden(8, DLPackOnly(h32), episode=1, step=3), h32.tobytes()),
        ("hidden", lambda: pub.hidden_pooled(8, h32, episode=1, step=4, token_range=(0, 4)),
         h32[:4].mean(axis=0, dtype=np.float32).tobytes()),
        ("hidden", lambda: pub.hidden_pooled(8, hbf, episode=1, step=5),
         hbf.astype(np.float32).mean(axis=0, dtype=np.float32).tobytes()),
        ("k_vis", lambda: pub.k_vis(8, k, kpos, episode=1, step=0, cameras=[(0, 2, 2), (1, 1, 2)]),
         k.tobytes() + kpos.tobytes()),
        ("q_act", lambda: pub.q_act(8, q, qpos, episode=1, step=0, lse=lse),
         q.tobytes() + qpos.tobytes() + lse.tobytes()),
        ("action", lambda: pub.action(chunk, episode=1, step=0, exec_horizon=2,
                                      control_period_ns=50_000_000, entropy=entropy),
         chunk.tobytes() + entropy.tobytes()),
    ]
    for signal, publish, payload in cases:
        publish()
        f = echo.wait_event("frame")  # lock-step: one frame in flight at a time
        assert f["signal"] == signal
        assert f["valid"], f.get("error")
        assert f["payload_hex"] == payload.hex(), signal
    frames = echo.frames()
    hdr = ipc.HiddenHeader.from_buffer_copy(bytes.fromhex(frames[2]["header_hex"]))
    assert (hdr.dtype, hdr.n_tokens, hdr.dim) == (ipc.Dtype.BF16, 6, 16)
    assert (hdr.visual.start, hdr.visual.end, hdr.common.step) == (0, 4, 2)
    pooled = ipc.HiddenHeader.from_buffer_copy(bytes.fromhex(frames[4]["header_hex"]))
    assert (pooled.pooled, pooled.n_tokens, pooled.pooled_range.end) == (1, 1, 4)
    kh = ipc.KVisHeader.from_buffer_copy(bytes.fromhex(frames[6]["header_hex"]))
    assert (kh.n_vis, kh.cameras[1].first_vis, kh.pos_offset) == (6, 4, k.nbytes)
    qh = ipc.QActHeader.from_buffer_copy(bytes.fromhex(frames[7]["header_hex"]))
    assert qh.softmax_scale == pytest.approx(1 / np.sqrt(8))
    with pytest.raises(ValueError, match="exceeds"):
        pub.hidden(8, np.zeros((7, 16), np.float32), episode=1, step=9)
    with pytest.raises(TypeError):
        pub.hidden(8, np.zeros((2, 2), np.int64), episode=1, step=9)
    pub.close()


def broken_frames():
    """(description, header, payload, expected error kind) for one hidden frame each."""
    good = np.ones((2, 4), np.float32)

    def hidden(**kw):
        h = ipc.HiddenHeader(common=ipc.new_common(ipc.Source.BASE, 1, 0, model_id=EXAMPLE_MODEL),
                             layer=8, dtype=ipc.Dtype.F32, n_tokens=2, dim=4)
        for k, v in kw.items():
            setattr(h, k, v)
        return h

    wrong_version = hidden()
    wrong_version.common.schema_version = ipc.SCHEMA_VERSION + 1
    wrong_model = hidden()
    wrong_model.common.model_id = EXAMPLE_MODEL ^ 1
    nan, inf = good.copy(), good.copy()
    nan[1, 2], inf[0, 0] = np.nan, -np.inf
    return [
        ("short payload", hidden(), good.tobytes()[:-4], "payload_length"),
        ("zero dim", hidden(dim=0), b"", "zero_dim"),
        ("oversized dim", hidden(n_tokens=10**6), good.tobytes(), "above_limit"),
        ("unknown dtype", hidden(dtype=9), good.tobytes(), "unknown_code"),
        ("wrong version", wrong_version, good.tobytes(), "schema_version"),
        ("wrong model", wrong_model, good.tobytes(), "model_mismatch"),
        ("nan", hidden(), nan.tobytes(), "non_finite"),
        ("inf", hidden(), inf.tobytes(), "non_finite"),
        ("valid", hidden(), good.tobytes(), None),
    ]


def test_malformed_frames_from_python_are_rejected_and_rust_keeps_running(env, vigil):
    echo = vigil("ipc", "echo", "--signal", "hidden:8", "--model-id", f"{EXAMPLE_MODEL:x}")
    echo.wait_event("ready")
    pub = Publisher(prefix=env.prefix, node_name="py-pub")
    pub.open("hidden", 8, max_payload=1024)
    for what, header, payload, kind in broken_frames():
        pub.send_raw("hidden", header, payload, layer=8)
        f = echo.wait_event("frame")
        assert f["valid"] == (kind is None), what
        assert f.get("error_kind") == kind, (what, f.get("error"))
    pub.close()


def test_python_subscriber_sleeps_until_rust_sends(env, vigil):
    sub = Subscriber.monitor(prefix=env.prefix, node_name="py-sub")
    cmd = Subscriber.command(prefix=env.prefix, node_name="py-sub2")
    send = vigil("ipc", "send", "--signal", "monitor", "--signal", "command", "--count", "3",
                 "--interval-ms", "100", "--delay-ms", "300")
    monitors, commands = [], []
    end = time.monotonic() + 60
    while (len(monitors) < 3 or len(commands) < 3) and time.monotonic() < end:
        monitors += sub.wait(1.0)
        commands += cmd.drain()
    assert send.wait() == 0
    assert [m.header.common.step for m in monitors] == [1, 2, 3]
    assert all(m.header.d_t == float("inf") for m in monitors)  # +inf survives the trip
    assert commands[0].chunk().dtype == np.float32


def test_a_second_python_publisher_is_refused(env):
    a = Publisher(prefix=env.prefix, node_name="py-a")
    a.open("action")
    b = Publisher(prefix=env.prefix, node_name="py-b")
    with pytest.raises(Exception, match="(?i)publisher"):
        b.open("action")
    a.close()


def test_header_struct_is_copied_whole_so_no_field_is_left_uninitialised(env, vigil):
    echo = vigil("ipc", "echo", "--signal", "episode")
    echo.wait_event("ready")
    pub = Publisher(prefix=env.prefix, node_name="py-pub")
    pub.episode_start(12, instruction_id=3, instruction="pick up the cube", task_id=2)
    f = echo.wait_event("frame")
    assert f["valid"], f.get("error")
    h = ipc.EpisodeHeader.from_buffer_copy(bytes.fromhex(f["header_hex"]))
    assert (h.common.episode, h.task_id, h.instruction_hash) == (12, 2, ipc.text_hash("pick up the cube"))
    assert h.common.reserved0 == 0 and h.common.payload_len == 0 and h.common.model_id == 0
    assert ctypes.sizeof(h) == len(bytes.fromhex(f["header_hex"]))
    pub.close()


def test_padding_is_zeroed_in_recycled_samples_and_caller_headers_are_left_alone(env):
    # Samples are recycled: fill every one with 0xff bytes first, then publish frames whose
    # length is not a whole number of 64-byte blocks and read their last block raw.
    pub = Publisher(prefix=env.prefix, node_name="py-pub")
    pub.open("action", max_payload=256)
    node = create_node("py-raw")
    raw = open_pubsub(node, service_for(env.prefix, "robot0", "base", "action"), "action")
    sub = raw.subscriber_builder().create()
    pub.wait_for_subscribers(1)
    garbage = ipc.ActionHeader(common=ipc.new_common(ipc.Source.BASE, 1, 0))
    before = bytes(garbage)
    dirty = set()  # the samples that carried 0xff payloads
    for _ in range(64):
        pub.send_raw("action", garbage, b"\xff" * 256)
        while (sample := sub.receive()) is not None:
            dirty.add(sample.payload_ptr)
            del sample
    assert bytes(garbage) == before  # send_raw stamps a copy, not the caller's header
    with pytest.raises(TypeError, match="ActionHeader"):
        pub.send_raw("action", ipc.HiddenHeader(), b"")
    # Lengths that are no whole number of blocks, changing from frame to frame: a sample's
    # padding is zero whatever length it carried before (196 bytes: 4 blocks, 60 of padding).
    reused = 0
    for step in range(64):
        chunk = np.full((7 - step % 3 * 2, 7), 0.5, np.float32)
        pub.action(chunk, episode=1, step=step, exec_horizon=1, control_period_ns=20_000_000)
        sample = sub.receive()
        assert sample is not None
        head = ipc.ActionHeader.from_address(sample.user_header_ptr)
        assert (head.common.step, head.common.payload_len) == (step, chunk.nbytes)
        padded = -(-chunk.nbytes // ipc.PAYLOAD_ALIGNMENT) * ipc.PAYLOAD_ALIGNMENT
        block = ctypes.string_at(sample.payload_ptr, padded)
        assert block[:chunk.nbytes] == chunk.tobytes()
        assert block[chunk.nbytes:] == bytes(padded - chunk.nbytes), step
        reused += sample.payload_ptr in dirty
        del head, sample
    # Else the frames landed in fresh memory and the test proved nothing.
    assert reused > 0, "no frame landed in a sample that had carried 0xff"
    pub.close()
