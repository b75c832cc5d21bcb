"""iceoryx2 plumbing shared by the publisher and the subscriber.

Opens nodes where vigil's processes look for them (the same `VIGIL_IOX2_*` environment
variables as the Rust side), and opens a signal's publish-subscribe and event services with the
contract's QoS, so a Python VLA process and vigil always agree on what they open.
"""

import os

import ctypes

import iceoryx2 as iox2

import vigil_ipc as ipc

ENV_PREFIX = "VIGIL_IOX2_PREFIX"
ENV_ROOT = "VIGIL_IOX2_ROOT"
ENV_CONFIG = "VIGIL_IOX2_CONFIG"


def config():
    """The iceoryx2 config the `VIGIL_IOX2_*` variables describe."""
    path = os.environ.get(ENV_CONFIG)
    cfg = iox2.config.from_file(iox2.FilePath.new(path)) if path else iox2.config.default()
    prefix = os.environ.get(ENV_PREFIX)
    if prefix:
        cfg.global_cfg.prefix = iox2.FileName.new(prefix)
    root = os.environ.get(ENV_ROOT)
    if root:
        cfg.global_cfg.root_path = iox2.Path.new(root if root.endswith("/") else root + "/")
    return cfg


def create_node(name: str):
    """A node that turns SIGINT/SIGTERM into termination requests and, at start-up, removes the
    stale resources of dead nodes."""
    node = (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(config())
        .signal_handling_mode(iox2.SignalHandlingMode.HandleTerminationRequests)
        .create(iox2.ServiceType.Ipc)
    )
    node.try_cleanup_dead_nodes()
    return node


def open_pubsub(node, name: str, signal: str):
    """The publish-subscribe service of `signal` with the contract's QoS. The payload is a
    slice of 64-byte `PayloadBlock`s (ctypes cannot declare their 64-byte alignment, so it is
    requested with `payload_alignment`); its byte length is the header's `common.payload_len`."""
    spec = ipc.SIGNALS[signal]
    q = spec.qos
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .publish_subscribe(iox2.Slice[ipc.PayloadBlock])
        .user_header(spec.header)
        .payload_alignment(iox2.Alignment.new(ipc.PAYLOAD_ALIGNMENT))
        .enable_safe_overflow(True)
        .max_publishers(q.max_publishers)
        .max_subscribers(q.max_subscribers)
        .max_nodes(q.max_nodes)
        .history_size(q.history_size)
        .subscriber_max_buffer_size(q.subscriber_max_buffer_size)
        .subscriber_max_borrowed_samples(q.subscriber_max_borrowed_samples)
        .open_or_create()
    )


def open_event(node, name: str, signal: str):
    """The event service that accompanies `signal`."""
    q = ipc.SIGNALS[signal].qos
    return (
        node.service_builder(iox2.ServiceName.new(name))
        .event()
        .max_notifiers(q.max_publishers)
        .max_listeners(q.max_listeners)
        .max_nodes(q.max_nodes)
        .notifier_dead_event(iox2.EventId.new(ipc.EVENT_NOTIFIER_DEAD))
        .notifier_created_event(iox2.EventId.new(ipc.EVENT_NOTIFIER_CREATED))
        .notifier_dropped_event(iox2.EventId.new(ipc.EVENT_NOTIFIER_DROPPED))
        .open_or_create()
    )


def service_for(prefix: str, robot: str, source: str, signal: str, layer=None) -> str:
    """The service name of `signal`, taking the source only where the signal has one."""
    spec = ipc.SIGNALS[signal]
    return ipc.service_name(prefix, robot, None if spec.shared else source, signal, layer)


def blocks_for(nbytes: int) -> int:
    """Blocks that hold a payload of `nbytes` bytes."""
    return -(-int(nbytes) // ipc.PAYLOAD_ALIGNMENT)


def payload_view(sample, payload_len: int):
    """The payload bytes of a received sample: its first `payload_len` bytes when the slice has
    exactly the blocks that length needs, else every byte (validation then rejects the frame).

    iceoryx2 0.10's Python `Slice.len()` counts bytes, not elements (upstream issue 1533), so
    the element count comes from the sample header."""
    blocks = sample.header.number_of_elements
    n = blocks * ipc.PAYLOAD_ALIGNMENT
    if blocks_for(payload_len) == blocks:
        n = payload_len
    return ctypes.string_at(sample.payload_ptr, n) if n else b""
