"""The Python mirror agrees with the Rust contract: layouts, type names, hashes, names."""

import ctypes
import json

import pytest

import vigil_ipc as ipc
from conftest import REPO, run_vigil


def rust_contract():
    return json.loads(run_vigil("schema", "--format", "json"))


def rust_layouts():
    return rust_contract()["layouts"]


def test_every_struct_has_the_rust_layout_and_type_name():
    layouts = rust_layouts()
    assert len(layouts) >= 25
    for name, rust in layouts.items():
        cls = getattr(ipc, name)
        assert cls.type_name() == rust["type_name"], name
        # ctypes computes C layouts on its own: agreement here means #[repr(C)] and the mirror
        # describe the same bytes.
        assert ctypes.sizeof(cls) == rust["size"], name
        assert ctypes.alignment(cls) == rust["align"], name
        names = [f[0] for f in cls._fields_]
        assert names == [f["name"] for f in rust["fields"]], name
        for f in rust["fields"]:
            descr = getattr(cls, f["name"])
            assert (descr.offset, descr.size) == (f["offset"], f["size"]), f"{name}.{f['name']}"


def test_codes_services_and_the_payload_block_match_the_rust_contract():
    c = rust_contract()
    assert c["schema_version"] == ipc.SCHEMA_VERSION
    block = c["payload_block"]
    assert ipc.PayloadBlock.type_name() == block["type_name"]
    assert ctypes.sizeof(ipc.PayloadBlock) == block["size"] == ipc.PAYLOAD_ALIGNMENT
    for name, code in c["codes"].items():
        cls = getattr(ipc, name)
        for v in code["variants"]:
            value = 1 << v["code"] if code["kind"] == "bits" else v["code"]
            assert cls[v["name"].upper()] == value, (name, v["name"])
    assert set(c["services"]) == set(ipc.SIGNALS)
    for signal, svc in c["services"].items():
        spec = ipc.SIGNALS[signal]
        assert spec.header.type_name() == svc["header"], signal
        assert (spec.shared, spec.layered) == (svc["shared"], svc["layered"]), signal
        for field, value in svc["qos"].items():
            if field != "samples_per_publisher":
                assert getattr(spec.qos, field) == value, (signal, field)


def test_every_signal_names_a_mirrored_header():
    layouts = rust_layouts()
    for spec in ipc.SIGNALS.values():
        assert spec.header.__name__ in layouts
    assert ipc.SIGNALS["stats"].qos.max_publishers == 8
    assert {s for s, spec in ipc.SIGNALS.items() if spec.qos.history_size} == {"context", "episode"}


def golden():
    return json.loads((REPO / "ipc-schemas" / "golden" / "hashes.json").read_text())


def test_hashes_match_the_golden_vectors():
    g = golden()
    for c in g["model_id"]:
        assert ipc.model_id(c["checkpoint"], c["layer"], c["pooling"]) == int(c["digest"], 16)
    for c in g["chunk_digest"]:
        payload = bytes.fromhex(c["payload_hex"])
        d = ipc.chunk_digest(c["episode"], c["step"], c["attempt"], c["source"], payload)
        assert d == int(c["digest"], 16)
    for c in g["text_hash"]:
        assert ipc.text_hash(c["text"]) == int(c["digest"], 16)


def test_service_names_follow_the_contract():
    assert ipc.service_name("vigil", "robot0", "base", "hidden", 8) == "vigil/robot0/base/hidden/8"
    assert ipc.service_name("vigil", "r", None, "command") == "vigil/r/shared/command"
    assert ipc.service_name("vigil", "r", ipc.Source.STRONG, "monitor") == "vigil/r/strong/monitor"
    for bad in [("vigil", "r", "base", "hidden", None), ("vigil", "r", "base", "action", 3),
                ("vigil", "r", "base", "episode", None), ("vi/gil", "r", "base", "action", None),
                ("vigil", "r", "none", "action", None), ("vigil", "r", "base", "nope", None)]:
        with pytest.raises(ValueError):
            ipc.service_name(*bad)


def test_codes_are_integer_enums_matching_rust():
    assert ipc.Dtype.BF16 == 3 and ipc.Source.BASE == 1 and ipc.RopeStyle.INTERLEAVED == 2
    assert ipc.Reason.MISSING_INPUT | ipc.Reason.SAFE_ALARM == (1 << 0) | (1 << 7)


def test_robot_state_matching_follows_the_golden_cases():
    """The contract's one rule for a step's robot state, checked on the cases the Rust
    timeline checks too (`src/timeline.rs`)."""
    g = json.loads((REPO / "ipc-schemas" / "golden" / "robot_match.json").read_text())
    assert len(g["cases"]) >= 3
    for case in g["cases"]:
        for q in case["queries"]:
            i, why = ipc.robot_state_match(case["stream"], q["t"], case["tolerance_ns"])
            assert (i, why) == (q.get("match"), q.get("none")), (case["name"], q)
    assert ipc.robot_state_match([], 5, 10) == (None, "late")
    assert ipc.ROBOT_STATE_TOLERANCE_NS == 50_000_000
