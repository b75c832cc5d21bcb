"""The VLA side's publisher: one method per signal, writing straight into loaned shared memory.

Each method takes numpy arrays (float32, float16, bfloat16 — as `ml_dtypes.bfloat16` or as
uint16 bits with `dtype="bf16"`) or any CPU tensor that speaks DLPack (PyTorch, JAX), loans a
sample of exactly the frame's size, writes the header and copies the tensor into the loaned
memory once (no intermediate buffer), sends, and notifies the signal's listeners.
`hidden_pooled` goes further and lets numpy write the mean straight into the sample.

The first frame on a signal sizes its publisher (iceoryx2's static allocation: a growing
publisher can drop samples); pass `max_payload` to `open()` to reserve more up front.
"""

import ctypes
import math
import time

import iceoryx2 as iox2
import numpy as np

import vigil_ipc as ipc

from .ipc import blocks_for, create_node, open_event, open_pubsub, service_for

_DTYPES = {np.dtype(np.float32): ipc.Dtype.F32, np.dtype(np.float16): ipc.Dtype.F16}


def as_array(x, dtype=None):
    """A C-contiguous numpy array and its contract dtype code. Accepts DLPack tensors."""
    if type(x) is np.ndarray and x.flags.c_contiguous:
        # The common case first: a contiguous f32/f16 array already of the asked dtype.
        code = _DTYPES.get(x.dtype)
        if code is not None and (dtype is None or x.dtype == dtype):
            return x, code
    if not isinstance(x, np.ndarray):
        if hasattr(x, "__dlpack__"):
            try:
                x = np.from_dlpack(x)
            except (RuntimeError, TypeError, BufferError) as e:
                raise TypeError(
                    "only CPU tensors can be published directly; pool or copy GPU tensors "
                    f"to host memory first ({e})"
                ) from e
        else:
            x = np.asarray(x)
    if dtype == "bf16" or x.dtype.name == "bfloat16":
        if x.dtype.itemsize != 2:
            raise TypeError(f"bf16 data must be 2-byte elements, got {x.dtype}")
        return np.ascontiguousarray(x).view(np.uint16), ipc.Dtype.BF16
    if dtype is not None:
        x = x.astype(dtype, copy=False)
    code = _DTYPES.get(x.dtype)
    if code is None:
        raise TypeError(f"unsupported dtype {x.dtype}: use float32, float16 or bfloat16")
    return np.ascontiguousarray(x), code


def _bf16_to_f32(bits: np.ndarray) -> np.ndarray:
    return (bits.astype(np.uint32) << 16).view(np.float32)


class _Port:
    def __init__(self, node, name, signal, max_payload):
        self.name = name
        self.signal = signal
        self.header_type = ipc.SIGNALS[signal].header
        self.header_size = ctypes.sizeof(self.header_type)
        self.max_payload = max(1, int(max_payload))
        self._pubsub = open_pubsub(node, name, signal)
        self._event = open_event(node, name, signal)
        self.publisher = (
            self._pubsub.publisher_builder()
            .initial_max_slice_len(blocks_for(self.max_payload))
            .max_loaned_samples(ipc.SIGNALS[signal].qos.max_loaned_samples)
            .allocation_strategy(iox2.AllocationStrategy.Static)
            .create()
        )
        self.notifier = (
            self._event.notifier_builder()
            .default_event_id(iox2.EventId.new(ipc.EVENT_SENT))
            .create()
        )


class Publisher:
    """Publishes one source's signals for one robot."""

    def __init__(self, robot="robot0", prefix="vigil", source="base", *, model_id=0,
                 node=None, node_name="vigil-vla"):
        self.robot, self.prefix, self.source = robot, prefix, source
        self.source_code = ipc.Source[source.upper()]
        self.model_id = int(model_id)
        self.node = node if node is not None else create_node(node_name)
        self._ports = {}

    # -- ports ---------------------------------------------------------------------------

    def open(self, signal: str, layer=None, max_payload: int = 1 << 16) -> _Port:
        """Opens the publisher of `signal` (and `layer`) with a static payload capacity."""
        key = (signal, layer)
        port = self._ports.get(key)
        if port is None:
            name = service_for(self.prefix, self.robot, self.source, signal, layer)
            port = _Port(self.node, name, signal, max_payload)
            self._ports[key] = port
        return port

    def wait_for_subscribers(self, count=1, timeout=10.0):
        """Blocks until the service of every port opened so far has at least `count`
        subscribers (for instance `vigil record` and the sidecar), then connects to them.

        iceoryx2 connects lazily: a frame sent before a subscriber exists never reaches it, so
        open() the ports first and call this before the first send of a run. Raises
        `TimeoutError` naming the service still waiting after `timeout` seconds."""
        deadline = time.monotonic() + timeout
        for port in self._ports.values():
            while port._pubsub.dynamic_config.number_of_subscribers < count:
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f"{port.name} has {port._pubsub.dynamic_config.number_of_subscribers} "
                        f"subscribers after {timeout} s, {count} awaited")
                time.sleep(0.001)
            port.publisher.update_connections()

    def close(self):
        """Drops every port (their shared memory goes with the last user)."""
        for port in self._ports.values():
            port.notifier.delete()
            port.publisher.delete()
        self._ports.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def common(self, episode, step, attempt=0, t_capture_ns=None, vla=False, model_id=None):
        """A common block for this publisher's source (`model_id` only on VLA frames: the
        publisher's own unless `model_id` names the frame's, e.g. for a layer of its own)."""
        mid = (self.model_id if model_id is None else int(model_id)) if vla else 0
        return ipc.new_common(
            self.source_code, episode, step, attempt, mid,
            time.monotonic_ns() if t_capture_ns is None else int(t_capture_ns),
        )

    # -- the one send path -----------------------------------------------------------------

    def _send(self, signal, layer, header, nbytes, write=None, stamp_len=True):
        """Loans the blocks of `nbytes` bytes, copies `header` in (stamping `payload_len` and
        `t_publish_ns`), lets `write(loaned)` fill the payload (a `_Loaned`: memmove into it, or
        its numpy view), zeroes the padding, sends."""
        port = self._ports.get((signal, layer)) or self.open(signal, layer, max(nbytes, 1))
        if nbytes > port.max_payload:
            raise ValueError(
                f"{signal} frame of {nbytes} bytes exceeds the publisher's {port.max_payload}; "
                "open() it with a larger max_payload"
            )
        blocks = -(-nbytes // ipc.PAYLOAD_ALIGNMENT)
        sample = port.publisher.loan_slice_uninit(blocks)
        head = sample.user_header_ptr
        ctypes.memmove(head, ctypes.addressof(header), port.header_size)
        if stamp_len:
            ctypes.c_uint64.from_address(head + _PAYLOAD_LEN).value = nbytes
        padded = blocks * ipc.PAYLOAD_ALIGNMENT
        if padded:
            ptr = sample.payload_ptr
            ctypes.memset(ptr + nbytes, 0, padded - nbytes)
            if nbytes and write is not None:
                write(_Loaned(ptr, nbytes))
        # Stamped last: the time the frame is sent, after its payload is written.
        ctypes.c_uint64.from_address(head + _T_PUBLISH).value = time.monotonic_ns()
        reached = sample.assume_init().send()
        port.notifier.notify()
        return reached

    def send_raw(self, signal: str, header, payload=b"", layer=None, stamp_len=True):
        """Sends a prebuilt header (every field set by the caller; `payload_len` too when
        `stamp_len` is False, to send a frame whose length lies) and payload bytes as they are.
        For custom frames and tests; the signal methods below build headers themselves."""
        data = np.frombuffer(memoryview(payload).cast("B"), dtype=np.uint8)
        return self._send(signal, layer, header, data.size, lambda v: _write_sections(v, (data,)),
                          stamp_len=stamp_len)

    # -- VLA signals -------------------------------------------------------------------------

    def hidden(self, layer, states, *, episode, step, attempt=0, t_capture_ns=None,
               visual=(0, 0), text=(0, 0), action=(0, 0), dtype=None, pooled_range=None,
               model_id=None):
        """Hidden states [N, D] of `layer`; token-role ranges index the full sequence. With
        `pooled_range` (start, end), `states` is one row already mean-pooled over those tokens
        (for instance on the GPU) and is sent as a pooled frame."""
        arr, code = as_array(states, dtype)
        if arr.ndim == 1:
            arr = arr[None, :]
        if arr.ndim != 2:
            raise ValueError(f"hidden states must be [N, D], got shape {arr.shape}")
        if pooled_range is not None and arr.shape[0] != 1:
            raise ValueError(f"a pooled frame is one row, got {arr.shape[0]}")
        h = ipc.HiddenHeader(common=self.common(episode, step, attempt, t_capture_ns, vla=True,
                                                model_id=model_id),
                             layer=layer, dtype=code, n_tokens=arr.shape[0], dim=arr.shape[1])
        if pooled_range is not None:
            h.pooled, h.pooled_range = 1, ipc.TokenRange(*pooled_range)
        h.visual, h.text, h.action = (ipc.TokenRange(*r) for r in (visual, text, action))
        return self._send("hidden", layer, h, arr.nbytes,
                          lambda v: _write_sections(v, (arr,)))

    def hidden_pooled(self, layer, states, *, episode, step, token_range=None, attempt=0,
                      t_capture_ns=None, visual=(0, 0), text=(0, 0), action=(0, 0), dtype=None,
                      model_id=None):
        """Mean-pools states[start:end] in f32 straight into the loaned sample (N = 1)."""
        arr, code = as_array(states, dtype)
        if arr.ndim != 2:
            raise ValueError(f"hidden states must be [N, D], got shape {arr.shape}")
        start, end = token_range if token_range is not None else (0, arr.shape[0])
        if not 0 <= start < end <= arr.shape[0]:
            raise ValueError(f"token range {token_range} outside [0, {arr.shape[0]}]")
        rows = _bf16_to_f32(arr[start:end]) if code == ipc.Dtype.BF16 else arr[start:end]
        h = ipc.HiddenHeader(common=self.common(episode, step, attempt, t_capture_ns, vla=True,
                                                model_id=model_id),
                             layer=layer, dtype=ipc.Dtype.F32, n_tokens=1, dim=arr.shape[1],
                             pooled=1, pooled_range=ipc.TokenRange(start, end))
        h.visual, h.text, h.action = (ipc.TokenRange(*r) for r in (visual, text, action))
        return self._send("hidden", layer, h, arr.shape[1] * 4,
                          lambda v: np.mean(rows, axis=0, dtype=np.float32,
                                            out=v.array().view(np.float32)))

    def k_vis(self, layer, k, positions, *, episode, step, cameras, attempt=0, t_capture_ns=None,
              rope_applied=False, rope_style="half_split", rope_base=10000.0, dtype=None,
              model_id=None):
        """Visual keys [n_vis, n_kv_heads, head_dim] and their i32 position ids. `cameras` is a
        list of (camera_index, grid_rows, grid_cols) in the order of K's rows."""
        arr, code = as_array(k, dtype)
        pos = np.ascontiguousarray(positions, dtype=np.int32)
        if arr.ndim != 3 or pos.shape != (arr.shape[0],):
            raise ValueError(f"K must be [n_vis, heads, head_dim] with n_vis positions, "
                             f"got {arr.shape} and {pos.shape}")
        if not 1 <= len(cameras) <= 4:
            raise ValueError("one to four cameras")
        h = ipc.KVisHeader(common=self.common(episode, step, attempt, t_capture_ns, vla=True,
                                              model_id=model_id),
                           layer=layer, dtype=code, n_kv_heads=arr.shape[1], head_dim=arr.shape[2],
                           n_vis=arr.shape[0], n_cameras=len(cameras),
                           rope_applied=int(bool(rope_applied)),
                           rope_style=ipc.RopeStyle[rope_style.upper()], rope_base=rope_base,
                           k_offset=0, k_bytes=arr.nbytes, pos_offset=arr.nbytes,
                           pos_bytes=pos.nbytes)
        first = 0
        for i, (index, rows, cols) in enumerate(cameras):
            h.cameras[i] = ipc.CameraTokens(index, first, rows, cols)
            first += rows * cols
        return self._send("k_vis", layer, h, arr.nbytes + pos.nbytes,
                          lambda v: _write_sections(v, (arr, pos)))

    def q_act(self, layer, q, positions, *, episode, step, attempt=0, t_capture_ns=None, lse=None,
              rope_applied=False, rope_style="half_split", rope_base=10000.0,
              softmax_scale=None, dtype=None, model_id=None):
        """Emitting queries [n_act, n_heads, head_dim], their i32 position ids and optionally
        the f32 log-sum-exp [n_act, n_heads] over the full key set."""
        arr, code = as_array(q, dtype)
        pos = np.ascontiguousarray(positions, dtype=np.int32)
        if arr.ndim != 3 or pos.shape != (arr.shape[0],):
            raise ValueError(f"Q must be [n_act, heads, head_dim] with n_act positions, "
                             f"got {arr.shape} and {pos.shape}")
        parts = [arr, pos]
        if lse is not None:
            lse = np.ascontiguousarray(lse, dtype=np.float32)
            if lse.shape != arr.shape[:2]:
                raise ValueError(f"lse must be [n_act, n_heads], got {lse.shape}")
            parts.append(lse)
        scale = 1.0 / math.sqrt(arr.shape[2]) if softmax_scale is None else softmax_scale
        h = ipc.QActHeader(common=self.common(episode, step, attempt, t_capture_ns, vla=True,
                                              model_id=model_id),
                           layer=layer, dtype=code, n_heads=arr.shape[1], head_dim=arr.shape[2],
                           n_act=arr.shape[0], rope_applied=int(bool(rope_applied)),
                           rope_style=ipc.RopeStyle[rope_style.upper()], rope_base=rope_base,
                           softmax_scale=scale, lse_present=int(lse is not None),
                           q_offset=0, q_bytes=arr.nbytes, pos_offset=arr.nbytes,
                           pos_bytes=pos.nbytes,
                           lse_offset=arr.nbytes + pos.nbytes if lse is not None else 0,
                           lse_bytes=lse.nbytes if lse is not None else 0)
        return self._send("q_act", layer, h, sum(p.nbytes for p in parts),
                          lambda v: _write_sections(v, parts))

    def action(self, chunk, *, episode, step, exec_horizon, control_period_ns, attempt=0,
               t_capture_ns=None, action_space="delta_ee", entropy=None, model_id=None):
        """An action chunk [H, d_a] of raw (normalised) model outputs, optionally with the
        per-dim token entropy [H, d_a]."""
        arr = np.ascontiguousarray(as_array(chunk, np.float32)[0])
        if arr.ndim != 2:
            raise ValueError(f"chunk must be [H, d_a], got {arr.shape}")
        parts = [arr]
        if entropy is not None:
            entropy = np.ascontiguousarray(entropy, dtype=np.float32)
            if entropy.shape != arr.shape:
                raise ValueError(f"entropy must be {arr.shape}, got {entropy.shape}")
            parts.append(entropy)
        h = ipc.ActionHeader(common=self.common(episode, step, attempt, t_capture_ns, vla=True,
                                                model_id=model_id),
                             chunk_len=arr.shape[0], exec_horizon=exec_horizon,
                             action_dim=arr.shape[1],
                             action_space=ipc.ActionSpace[action_space.upper()],
                             dtype=ipc.Dtype.F32, entropy_present=int(entropy is not None),
                             control_period_ns=int(control_period_ns), actions_offset=0,
                             actions_bytes=arr.nbytes,
                             entropy_offset=arr.nbytes if entropy is not None else 0,
                             entropy_bytes=entropy.nbytes if entropy is not None else 0)
        return self._send("action", None, h, sum(p.nbytes for p in parts),
                          lambda v: _write_sections(v, parts))

    def context(self, header, masks=None):
        """A `ContextHeader` (decoding block, cameras, objects: every field set by the caller)
        and optional per-camera target masks (u8 0/1 arrays on each camera's patch grid)."""
        payload = b""
        if masks is not None:
            payload = np.concatenate([np.ascontiguousarray(m, dtype=np.uint8).ravel()
                                      for m in masks]).tobytes()
        header.mask_offset, header.mask_bytes = 0, len(payload)
        return self.send_raw("context", header, payload)

    # -- frames from outside the VLA -------------------------------------------------------

    def episode_start(self, episode, *, instruction_id, instruction, task_id=0):
        """Starts an episode with its authorised instruction."""
        h = ipc.EpisodeHeader(common=ipc.new_common(ipc.Source.NONE, episode, 0),
                              event=ipc.EpisodeEvent.START, task_id=task_id,
                              instruction_id=instruction_id,
                              instruction_hash=ipc.text_hash(instruction))
        return self.send_raw("episode", h)

    def episode_end(self, episode, *, outcome, judged_by="operator", task_id=0):
        """Ends an episode with its outcome: success, failure or unknown."""
        h = ipc.EpisodeHeader(common=ipc.new_common(ipc.Source.NONE, episode, 0),
                              event=ipc.EpisodeEvent.END, outcome=ipc.Outcome[outcome.upper()],
                              judged_by=ipc.Judge[judged_by.upper()], task_id=task_id)
        return self.send_raw("episode", h)


# Where the loaned header's stamps go (the contract is little-endian, as x86-64 and arm64 are).
_T_PUBLISH = ipc.Common.t_publish_ns.offset
_PAYLOAD_LEN = ipc.Common.payload_len.offset


class _Loaned:
    """A loaned payload of `nbytes` at `ptr`: copied into with `memmove` (the cheapest path for
    small frames, and memcpy's speed for large ones), or seen as a numpy u8 view (`array()`)
    by writers that compute into it."""

    __slots__ = ("ptr", "nbytes")

    def __init__(self, ptr, nbytes):
        self.ptr, self.nbytes = ptr, nbytes

    def array(self):
        return np.frombuffer((ctypes.c_uint8 * self.nbytes).from_address(self.ptr), dtype=np.uint8)


def _write_sections(loaned, parts):
    """Copies each C-contiguous array into consecutive sections of the loaned payload."""
    offset = 0
    for p in parts:
        ctypes.memmove(loaned.ptr + offset, p.ctypes.data, p.nbytes)
        offset += p.nbytes
