"""Load vigil's MCAP logs into numpy.

Every channel of a vigil log is protobuf with its descriptor set in the file, so the Python
`mcap` reader with `mcap-protobuf-support` decodes it without vigil installed. This module adds
what a user wants next: frame headers as numpy structured arrays laid out exactly like the
shared-memory structs (built through the `vigil_ipc` ctypes mirror, so `bytes(header)` is the
frame's original header), tensors as numpy arrays in their native dtype (bf16 via ml_dtypes),
and per-role hidden means. A file a killed recorder left without a summary is read with the
non-seeking reader, in file order, up to its last complete chunk.

    log = load("run.mcap")
    hidden = log.channels["/base/hidden_pooled/16"]
    means = hidden.role_means("pooled")      # [steps, dim] float32
    steps = hidden.headers["common"]["step"]  # numpy structured array field

`python -m vigil_tools.log FILE` prints one JSON line per message (topic, header hash,
tensor hashes) for tests and quick looks.
"""

import ctypes
import json
import sys
from dataclasses import dataclass, field

import ml_dtypes
import numpy as np
import xxhash
from mcap.reader import NonSeekingReader, make_reader
from mcap_protobuf.decoder import DecoderFactory

import vigil_ipc as ipc

SCHEMA_VERSION_KEY = "vigil.schema_version"
TYPE_NAME_KEY = "vigil.type_name"
SIGNAL_KEY = "vigil.signal"
KIND_KEY = "vigil.kind"
LOG_FORMAT_KEY = "vigil.log_format"
LOG_FORMAT = "vigil.log/1"

DTYPES = {
    "f32": np.dtype("<f4"),
    "f16": np.dtype("<f2"),
    "bf16": np.dtype(ml_dtypes.bfloat16),
    "i32": np.dtype("<i4"),
    "u8": np.dtype("u1"),
}


class ContractMismatch(ValueError):
    """A channel was written against another contract version than this mirror's."""


def tensor(msg) -> np.ndarray:
    """A `vigil.v1.Tensor` as a numpy array of its dtype and shape."""
    dt = DTYPES.get(msg.dtype)
    if dt is None:
        raise ValueError(f"tensor {msg.name!r} has unknown dtype {msg.dtype!r}")
    return np.frombuffer(msg.data, dtype=dt).reshape(tuple(msg.shape))


def to_ctypes(msg, cls):
    """Builds the ctypes struct `cls` from its protobuf mirror `msg`, field by field."""
    obj = cls()
    for name, ctype in cls._fields_:
        value = getattr(msg, name)
        if issubclass(ctype, ctypes.Array):
            arr = getattr(obj, name)
            if ctype._type_ is ctypes.c_uint8:
                ctypes.memmove(arr, bytes(value), min(len(value), len(arr)))
            elif issubclass(ctype._type_, ctypes.Structure):
                for i, m in enumerate(value):
                    arr[i] = to_ctypes(m, ctype._type_)
            else:
                for i, v in enumerate(value):
                    arr[i] = v
        elif issubclass(ctype, ctypes.Structure):
            setattr(obj, name, to_ctypes(value, ctype))
        else:
            setattr(obj, name, value)
    return obj


def check_channel(topic: str, metadata: dict):
    """Refuses channels written against another log format or contract version."""
    fmt = metadata.get(LOG_FORMAT_KEY)
    if fmt is not None and fmt != LOG_FORMAT:
        raise ContractMismatch(f"channel {topic}: log format {fmt!r}, this reader reads {LOG_FORMAT!r}")
    version = metadata.get(SCHEMA_VERSION_KEY)
    if version is not None and int(version) != ipc.SCHEMA_VERSION:
        raise ContractMismatch(
            f"channel {topic}: contract schema version {version}, this mirror is {ipc.SCHEMA_VERSION}"
        )
    signal = metadata.get(SIGNAL_KEY)
    type_name = metadata.get(TYPE_NAME_KEY)
    if type_name is not None:
        spec = ipc.SIGNALS.get(signal)
        if spec is None or spec.header.type_name() != type_name:
            raise ContractMismatch(f"channel {topic}: header type {type_name!r} is not this contract's")


@dataclass
class Channel:
    topic: str
    schema: str
    metadata: dict
    log_time: list = field(default_factory=list)
    publish_time: list = field(default_factory=list)
    messages: list = field(default_factory=list)

    @property
    def signal(self):
        return self.metadata.get(SIGNAL_KEY)

    @property
    def header_type(self):
        spec = ipc.SIGNALS.get(self.signal)
        return spec.header if spec else None

    def header_structs(self):
        """Each message's header as the ctypes struct of the shared-memory contract."""
        cls = self.header_type
        return [to_ctypes(m.header, cls) for m in self.messages]

    @property
    def headers(self) -> np.ndarray:
        """Headers as a numpy structured array with the contract's exact layout."""
        cls = self.header_type
        raw = b"".join(bytes(h) for h in self.header_structs())
        return np.frombuffer(raw, dtype=np.dtype(cls))

    def tensors(self, name: str) -> list:
        """The tensor `name` of every message that has one (frames are not all the same shape)."""
        return [tensor(t) for m in self.messages for t in m.tensors if t.name == name]

    def stacked(self, name: str) -> np.ndarray:
        """The tensor `name` of every message, stacked along a new first axis."""
        return np.stack(self.tensors(name))

    def role_means(self, role: str) -> np.ndarray:
        """Per-step means of one token role from a `hidden_pooled` channel, [steps, dim]."""
        return np.stack([tensor(r.mean) for m in self.messages for r in m.roles if r.role == role])

    def role_counts(self, role: str) -> np.ndarray:
        return np.array([r.count for m in self.messages for r in m.roles if r.role == role])

    def all_means(self) -> np.ndarray:
        """Per-step means over every token from a `hidden_pooled` channel, [steps, dim]: the
        sidecar's own pooling for a head over every token. Frames of several rows only (a
        pooled frame's row is `role_means("pooled")`)."""
        return np.stack([tensor(m.all) for m in self.messages if m.HasField("all")])


@dataclass
class Log:
    path: str
    complete: bool
    #: Metadata records in file order, as (name, dict) pairs (`vigil.run` first).
    metadata: list
    attachments: dict
    channels: dict

    @property
    def run(self) -> dict:
        """The `vigil.run` record: how the run was recorded, plus `--meta` values."""
        return next((m for name, m in self.metadata if name == "vigil.run"), {})


def _records(f, topics):
    """(complete, iterator of (schema, channel, message, decoded)); indexed when possible."""
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    try:
        summary = reader.get_summary()
    except Exception:  # a killed writer's file: no summary, or a damaged one
        summary = None
    if summary is not None and summary.chunk_indexes:
        return True, reader, reader.iter_decoded_messages(topics=topics, log_time_order=True)
    f.seek(0)
    reader = NonSeekingReader(f, decoder_factories=[DecoderFactory()])
    return False, reader, reader.iter_decoded_messages(topics=topics, log_time_order=False)


def load(path, topics=None) -> Log:
    """Reads a vigil log (see the module docs); `topics` limits what is decoded."""
    with open(path, "rb") as f:
        complete, reader, it = _records(f, topics)
        channels = {}
        try:
            for schema, channel, message, decoded in it:
                c = channels.get(channel.topic)
                if c is None:
                    check_channel(channel.topic, channel.metadata)
                    c = channels[channel.topic] = Channel(channel.topic, schema.name, dict(channel.metadata))
                c.log_time.append(message.log_time)
                c.publish_time.append(message.publish_time)
                c.messages.append(decoded)
        except ContractMismatch:
            raise
        except Exception:
            if complete:
                raise
            # A killed writer's unreadable tail: keep every complete chunk before it.
        metadata, attachments = [], {}
        if complete:
            f.seek(0)
            indexed = make_reader(f)
            metadata = [(m.name, dict(m.metadata)) for m in indexed.iter_metadata()]
            attachments = {a.name: a.data for a in indexed.iter_attachments()}
    for c in channels.values():
        c.log_time = np.array(c.log_time, dtype=np.uint64)
        c.publish_time = np.array(c.publish_time, dtype=np.uint64)
    return Log(str(path), complete, metadata, attachments, channels)


def _foxglove(schema, decoded):
    """Re-decodes a Foxglove channel's message with Foxglove's own generated classes, which is
    what Foxglove's panels rely on."""
    from foxglove_schemas_protobuf.Log_pb2 import Log as FoxLog
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    raw = decoded.SerializeToString()
    if schema == "foxglove.RawImage":
        img = RawImage.FromString(raw)
        return {"width": img.width, "height": img.height, "encoding": img.encoding, "step": img.step,
                "frame_id": img.frame_id, "data_xxh3": xxhash.xxh3_64_hexdigest(img.data)}
    if schema == "foxglove.Log":
        line = FoxLog.FromString(raw)
        return {"level": int(line.level), "message": line.message, "name": line.name}
    return {}


def _dump(path):
    log = load(path)
    out = sys.stdout
    for c in log.channels.values():
        header_type = c.header_type if c.metadata.get(KIND_KEY) in ("frame", "pooled") else None
        for i, m in enumerate(c.messages):
            row = {"topic": c.topic, "schema": c.schema, "log_time": int(c.log_time[i])}
            if header_type is not None:
                raw = bytes(to_ctypes(m.header, header_type))
                row["header_xxh3"] = xxhash.xxh3_64_hexdigest(raw)
                row["header_hex"] = raw.hex()
            if hasattr(m, "tensors"):
                row["tensors"] = {t.name: xxhash.xxh3_64_hexdigest(t.data) for t in m.tensors}
            if c.schema in ("vigil.v1.StageLatency", "vigil.v1.RecorderStats"):
                from google.protobuf.json_format import MessageToDict

                row["fields"] = MessageToDict(m, preserving_proto_field_name=True)
            if c.schema.startswith("foxglove."):
                row["foxglove"] = _foxglove(c.schema, m)
            if hasattr(m, "roles"):
                row["roles"] = [
                    {"role": r.role, "start": r.start, "end": r.end, "count": r.count,
                     "mean_xxh3": xxhash.xxh3_64_hexdigest(r.mean.data)}
                    for r in m.roles
                ]
            out.write(json.dumps(row) + "\n")
    out.write(json.dumps({"complete": log.complete, "metadata": log.metadata, "run": log.run,
                          "attachments": sorted(log.attachments)}) + "\n")


if __name__ == "__main__":
    _dump(sys.argv[1])
