"""Python mirror of vigil's shared-memory contract (the `ipc-schemas` crate).

`_contract` is rendered from the Rust definitions (ctypes structures with the same iceoryx2
type names, codes, bit sets, QoS); this module adds the contract's hashes and the service-name
builder, written independently of the Rust code and checked against the same golden vectors.
"""

import bisect
import re
import struct

import xxhash

from ._contract import *  # noqa: F401,F403
from ._contract import ROBOT_STATE_TOLERANCE_NS, SHARED_SEGMENT, SIGNALS, Common, SCHEMA_VERSION, Source

__all__ = [name for name in dir() if not name.startswith("_")]
__all__ += ["model_id", "chunk_digest", "text_hash", "service_name", "new_common",
            "robot_state_match"]

_SEGMENT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def model_id(checkpoint: str, layer: int, pooling: str) -> int:
    """xxh3-64 of the UTF-8 string `<checkpoint>|<layer>|<pooling>`."""
    return xxhash.xxh3_64_intdigest(f"{checkpoint}|{int(layer)}|{pooling}".encode("utf-8"))


def chunk_digest(episode: int, step: int, attempt: int, source: int, payload) -> int:
    """xxh3-64 of (episode, step, attempt, source) as little-endian u64s, then the payload bytes."""
    h = xxhash.xxh3_64()
    h.update(struct.pack("<QQQQ", episode, step, attempt, int(source)))
    h.update(memoryview(payload).cast("B"))
    return h.intdigest()


def text_hash(text: str) -> int:
    """xxh3-64 of a UTF-8 string (e.g. an instruction's text)."""
    return xxhash.xxh3_64_intdigest(text.encode("utf-8"))


def robot_state_match(times, t, tolerance_ns=ROBOT_STATE_TOLERANCE_NS):
    """The robot state a step captured at `t` is judged with (the contract's one rule).

    `times` are a `robot_state` stream's `t_capture_ns` in stream order (non-decreasing).
    Returns `(index, None)` for the latest state captured at or before `t` when it is at most
    `tolerance_ns` older, else `(None, why)`: "stale" (none that recent) or "late" (the stream
    never reached `t`, so a state that would match may not have been sent).
    """
    if not times or times[-1] < t:
        return None, "late"
    i = bisect.bisect_right(times, t) - 1
    if i < 0 or t - times[i] > tolerance_ns:
        return None, "stale"
    return i, None


def service_name(prefix: str, robot: str, source, signal: str, layer=None) -> str:
    """`<prefix>/<robot>/<source>/<signal>[/<layer>]`; robot-wide signals take source None."""
    spec = SIGNALS.get(signal)
    if spec is None:
        raise ValueError(f"unknown signal {signal!r}")
    for what, value in (("prefix", prefix), ("robot", robot)):
        if not _SEGMENT.match(value):
            raise ValueError(f"{what} segment {value!r} must be 1-64 characters of [A-Za-z0-9_.-]")
    if spec.shared:
        if source is not None:
            raise ValueError(f"signal {signal} is robot-wide and takes no source")
        segment = SHARED_SEGMENT
    else:
        src = Source[source.upper()] if isinstance(source, str) else Source(source)
        if src not in (Source.BASE, Source.STRONG):
            raise ValueError(f"signal {signal} needs a model source (base or strong)")
        segment = src.name.lower()
    if spec.layered != (layer is not None):
        raise ValueError(f"signal {signal} {'needs' if spec.layered else 'takes no'} layer")
    tail = f"/{int(layer)}" if spec.layered else ""
    return f"{prefix}/{robot}/{segment}/{signal}{tail}"


def new_common(source, episode: int, step: int, attempt: int = 0, model_id: int = 0,
               t_capture_ns: int = 0) -> Common:
    """A common block stamped with this contract's schema version."""
    c = Common()
    c.schema_version = SCHEMA_VERSION
    c.source = int(source)
    c.episode, c.step, c.attempt = episode, step, attempt
    c.model_id, c.t_capture_ns = model_id, t_capture_ns
    return c
