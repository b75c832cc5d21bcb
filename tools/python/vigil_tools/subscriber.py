"""Subscribers for a Python VLA loop: wait for vigil's `monitor` result or `command`.

A subscriber sleeps on the signal's event service (no polling) and copies each received frame
out of shared memory — these frames are small — so the caller may keep it as long as it likes.
"""

import ctypes
import math
from dataclasses import dataclass

import iceoryx2 as iox2
import numpy as np

import vigil_ipc as ipc

from .ipc import create_node, open_event, open_pubsub, payload_view, service_for


@dataclass
class Frame:
    """A received frame: a copy of its header (ctypes) and payload (bytes)."""

    signal: str
    header: object
    payload: bytes

    def array(self, dtype=np.float32, shape=None):
        """The payload as a numpy array (a copy) of `dtype`, reshaped to `shape`."""
        a = np.frombuffer(self.payload, dtype=dtype)
        return a.reshape(shape) if shape is not None else a

    def chunk(self):
        """For `command` frames: the approved chunk as [chunk_len, action_dim] f32."""
        return self.array(np.float32, (self.header.chunk_len, self.header.action_dim))


class Subscriber:
    """Receives one signal of one robot (and source, for per-source signals)."""

    def __init__(self, signal, robot="robot0", prefix="vigil", source="base", layer=None, *,
                 node=None, node_name="vigil-py-subscriber", port_name="vigil-py"):
        self.signal = signal
        self.header_type = ipc.SIGNALS[signal].header
        self.name = service_for(prefix, robot, source, signal, layer)
        self.node = node if node is not None else create_node(node_name)
        self._pubsub = open_pubsub(self.node, self.name, signal)
        self._event = open_event(self.node, self.name, signal)
        self.subscriber = (self._pubsub.subscriber_builder()
                           .name(iox2.PortName.new(port_name)).create())
        self.listener = self._event.listener_builder().create()
        self.dead_publishers = 0

    @classmethod
    def monitor(cls, robot="robot0", prefix="vigil", source="base", **kw):
        """The sidecar's monitor results for `source`."""
        return cls("monitor", robot, prefix, source, **kw)

    @classmethod
    def command(cls, robot="robot0", prefix="vigil", **kw):
        """The router's approved commands."""
        return cls("command", robot, prefix, **kw)

    def receive(self):
        """The next pending frame, or None. The payload is the header's `payload_len` bytes."""
        sample = self.subscriber.receive()
        if sample is None:
            return None
        try:
            size = ctypes.sizeof(self.header_type)
            header = self.header_type.from_buffer_copy(ctypes.string_at(sample.user_header_ptr, size))
            payload = payload_view(sample, header.common.payload_len)
        finally:
            sample.delete()
        return Frame(self.signal, header, payload)

    def drain(self):
        """Every pending frame."""
        frames = []
        while (f := self.receive()) is not None:
            frames.append(f)
        return frames

    def wait(self, timeout_s: float):
        """Sleeps until a publisher notifies (or `timeout_s` passes), then drains.

        Returns for every value: iceoryx2's timed wait truncates its timeout to whole
        microseconds and waits for ever on zero, so a timeout of zero or less (or NaN) only
        polls and any other is rounded up to the next whole microsecond (`math.inf` waits for a
        notification however long it takes).
        """
        frames = self.drain()
        if frames:
            return frames
        micros = math.ceil(timeout_s * 1e6) if math.isfinite(timeout_s) else 0
        if timeout_s == math.inf:
            activations = self.listener.blocking_wait()
        elif micros >= 1:
            activations = self.listener.timed_wait(iox2.Duration.from_micros(micros))
        else:
            activations = self.listener.try_wait()
        for activation in activations:
            if activation.id.as_value == ipc.EVENT_NOTIFIER_DEAD:
                self.dead_publishers += activation.count
        return self.drain()

    def close(self):
        self.listener.delete()
        self.subscriber.delete()

