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


def _set_roles(h, visual, text, action):
    """Token-role ranges of a hidden header; the (0, 0) default is already there."""
    if visual != (0, 0):
        h.visual = ipc.TokenRange(*visual)
    if text != (0, 0):
        h.text = ipc.TokenRange(*text)
    if action != (0, 0):
        h.action = ipc.TokenRange(*action)


_SLOTS = {}


def _slot_for(header_type):
    """A structure of one `header_type` field: assigning a header to the field of one made
    `from_address(p)` copies the header's bytes to `p` in one C call."""
    slot = _SLOTS.get(header_type)
    if slot is None:
        slot = type(f"{header_type.__name__}Slot", (ctypes.Structure,),
                    {"_fields_": [("header", header_type)]})
        _SLOTS[header_type] = slot
    return slot


class _Port:
    def __init__(self, node, name, signal, max_payload):
        self.name = name
        self.signal = signal
        self.header_type = ipc.SIGNALS[signal].header
        self.slot = _slot_for(self.header_type)
        self.zero = self.header_type()
        self.max_payload = max(1, int(max_payload))
        self.capacity = blocks_for(self.max_payload) * ipc.PAYLOAD_ALIGNMENT
        self._views = {}
        # Sample address -> the frame length its padding was last zeroed for.
        self.zero_padding = {}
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

    def payload_view(self, ptr):
        """A numpy u8 view of `capacity` bytes of the sample at `ptr`, made the first time the
        pool hands out that sample (a few: the static segment's samples are reused in place and
        never move, and a subscriber that takes frames promptly gets the same one back)."""
        view = self._views.get(ptr)
        if view is None:
            view = np.frombuffer((ctypes.c_uint8 * self.capacity).from_address(ptr),
                                 dtype=np.uint8)
            self._views[ptr] = view
        return view


class _Loan:
    """A loaned sample: its header seen in place (zeroed), to fill before `send`."""

    __slots__ = ("port", "sample", "slot", "header", "nbytes")

    def __init__(self, port, sample, slot, nbytes):
        self.port, self.sample, self.slot, self.nbytes = port, sample, slot, nbytes
        self.header = slot.header

    def send(self, parts=(), fill=None):
        """Writes `parts` (C-contiguous arrays) one after the other into the payload, or lets
        `fill(view)` compute into its numpy u8 view; zeroes the last block's padding; stamps
        `t_publish_ns`; sends and notifies.

        Header fields set in place and numpy views of the sample rather than a header built
        then copied with `ctypes.memmove`, `memset` and `ndarray.ctypes`: a ctypes foreign
        call or an array's `.ctypes` costs 1-2 µs each here, more than the copy of a small
        frame (perf/python_publisher.py)."""
        nbytes = self.nbytes
        if nbytes:
            port, ptr = self.port, self.sample.payload_ptr
            view = port.payload_view(ptr)
            if fill is not None:
                fill(view[:nbytes])
            else:
                offset = 0
                for p in parts:
                    end = offset + p.nbytes
                    view[offset:end] = np.frombuffer(p, dtype=np.uint8)
                    offset = end
            # Only this publisher writes its samples (subscribers map them read-only), so a
            # sample whose last frame had this length still has zero padding.
            if port.zero_padding.get(ptr) != nbytes:
                view[nbytes:blocks_for(nbytes) * ipc.PAYLOAD_ALIGNMENT] = 0
                port.zero_padding[ptr] = nbytes
        # Stamped last: the time the frame is sent, after its payload is written.
        self.header.common.t_publish_ns = time.monotonic_ns()
        reached = self.sample.assume_init().send()
        self.port.notifier.notify()
        return reached


_ACTION_SPACES = {space.name.lower(): space for space in ipc.ActionSpace}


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
            port._views.clear()  # they look into the publisher's segment, about to go
            port.zero_padding.clear()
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

    def _loan(self, signal, layer, nbytes):
        """Loans the blocks of `nbytes` bytes and zeroes their header; the caller fills the
        header in place (`_Loan.header`) and sends with `_Loan.send`. Validate before: a loan
        dropped unsent goes back to the pool, but costs one."""
        port = self._ports.get((signal, layer)) or self.open(signal, layer, max(nbytes, 1))
        if nbytes > port.max_payload:
            raise ValueError(
                f"{signal} frame of {nbytes} bytes exceeds the publisher's {port.max_payload}; "
                "open() it with a larger max_payload"
            )
        sample = port.publisher.loan_slice_uninit(-(-nbytes // ipc.PAYLOAD_ALIGNMENT))
        slot = port.slot.from_address(sample.user_header_ptr)
        slot.header = port.zero
        return _Loan(port, sample, slot, nbytes)

    def _vla_common(self, c, episode, step, attempt, t_capture_ns, model_id, nbytes):
        """Fills a loaned header's common block for a VLA frame of this publisher's source."""
        c.schema_version, c.source = ipc.SCHEMA_VERSION, self.source_code
        c.episode, c.step, c.attempt = episode, step, attempt
        c.model_id = self.model_id if model_id is None else int(model_id)
        c.t_capture_ns = time.monotonic_ns() if t_capture_ns is None else int(t_capture_ns)
        c.payload_len = nbytes

    def send_raw(self, signal: str, header, payload=b"", layer=None, stamp_len=True):
        """Sends a prebuilt header (every field set by the caller; `payload_len` too when
        `stamp_len` is False, to send a frame whose length lies) and payload bytes as they are.
        For custom frames and tests; the signal methods below build headers themselves. The
        caller's header is not modified (the loaned copy is stamped)."""
        header_type = ipc.SIGNALS[signal].header
        if not isinstance(header, header_type):
            raise TypeError(f"a {signal} frame takes a {header_type.__name__}, "
                            f"got {type(header).__name__}")
        data = np.frombuffer(memoryview(payload).cast("B"), dtype=np.uint8)
        loan = self._loan(signal, layer, data.size)
        loan.slot.header = header
        if stamp_len:
            loan.header.common.payload_len = data.size
        return loan.send((data,))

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
        loan = self._loan("hidden", layer, arr.nbytes)
        h = loan.header
        self._vla_common(h.common, episode, step, attempt, t_capture_ns, model_id, arr.nbytes)
        h.layer, h.dtype, h.n_tokens, h.dim = layer, code, arr.shape[0], arr.shape[1]
        if pooled_range is not None:
            h.pooled, h.pooled_range = 1, ipc.TokenRange(*pooled_range)
        _set_roles(h, visual, text, action)
        return loan.send((arr,))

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
        nbytes = arr.shape[1] * 4
        loan = self._loan("hidden", layer, nbytes)
        h = loan.header
        self._vla_common(h.common, episode, step, attempt, t_capture_ns, model_id, nbytes)
        h.layer, h.dtype, h.n_tokens, h.dim = layer, ipc.Dtype.F32, 1, arr.shape[1]
        h.pooled, h.pooled_range = 1, ipc.TokenRange(start, end)
        _set_roles(h, visual, text, action)
        return loan.send(fill=lambda v: np.mean(rows, axis=0, dtype=np.float32,
                                                out=v.view(np.float32)))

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
        style = ipc.RopeStyle[rope_style.upper()]
        nbytes = arr.nbytes + pos.nbytes
        loan = self._loan("k_vis", layer, nbytes)
        h = loan.header
        self._vla_common(h.common, episode, step, attempt, t_capture_ns, model_id, nbytes)
        h.layer, h.dtype, h.n_kv_heads, h.head_dim = layer, code, arr.shape[1], arr.shape[2]
        h.n_vis, h.n_cameras = arr.shape[0], len(cameras)
        h.rope_applied, h.rope_style, h.rope_base = int(bool(rope_applied)), style, rope_base
        h.k_bytes, h.pos_offset, h.pos_bytes = arr.nbytes, arr.nbytes, pos.nbytes
        first = 0
        for i, (index, rows, cols) in enumerate(cameras):
            h.cameras[i] = ipc.CameraTokens(index, first, rows, cols)
            first += rows * cols
        return loan.send((arr, pos))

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
        style = ipc.RopeStyle[rope_style.upper()]
        scale = 1.0 / math.sqrt(arr.shape[2]) if softmax_scale is None else softmax_scale
        nbytes = sum(p.nbytes for p in parts)
        loan = self._loan("q_act", layer, nbytes)
        h = loan.header
        self._vla_common(h.common, episode, step, attempt, t_capture_ns, model_id, nbytes)
        h.layer, h.dtype, h.n_heads, h.head_dim = layer, code, arr.shape[1], arr.shape[2]
        h.n_act, h.rope_applied, h.rope_style = arr.shape[0], int(bool(rope_applied)), style
        h.rope_base, h.softmax_scale = rope_base, scale
        h.q_bytes, h.pos_offset, h.pos_bytes = arr.nbytes, arr.nbytes, pos.nbytes
        if lse is not None:
            h.lse_present, h.lse_offset, h.lse_bytes = 1, arr.nbytes + pos.nbytes, lse.nbytes
        return loan.send(parts)

    def action(self, chunk, *, episode, step, exec_horizon, control_period_ns, attempt=0,
               t_capture_ns=None, action_space="delta_ee", entropy=None, model_id=None):
        """An action chunk [H, d_a] of raw (normalised) model outputs, optionally with the
        per-dim token entropy [H, d_a]."""
        arr = np.ascontiguousarray(as_array(chunk, np.float32)[0])
        if arr.ndim != 2:
            raise ValueError(f"chunk must be [H, d_a], got {arr.shape}")
        parts = (arr,)
        nbytes = arr.nbytes
        if entropy is not None:
            entropy = np.ascontiguousarray(entropy, dtype=np.float32)
            if entropy.shape != arr.shape:
                raise ValueError(f"entropy must be {arr.shape}, got {entropy.shape}")
            parts = (arr, entropy)
            nbytes += entropy.nbytes
        space = _ACTION_SPACES.get(action_space)
        if space is None:
            space = ipc.ActionSpace[action_space.upper()]
        loan = self._loan("action", None, nbytes)
        h = loan.header
        self._vla_common(h.common, episode, step, attempt, t_capture_ns, model_id, nbytes)
        h.chunk_len, h.exec_horizon, h.action_dim = arr.shape[0], exec_horizon, arr.shape[1]
        h.action_space, h.dtype = space, ipc.Dtype.F32
        h.control_period_ns, h.actions_bytes = int(control_period_ns), arr.nbytes
        if entropy is not None:
            h.entropy_present, h.entropy_offset, h.entropy_bytes = 1, arr.nbytes, entropy.nbytes
        return loan.send(parts)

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
