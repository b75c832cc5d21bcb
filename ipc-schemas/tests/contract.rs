//! The contract's own tests: golden hash vectors, rendered mirrors up to date, codes, names.

use ipc_schemas::hash::{chunk_digest_parts, model_id, text_hash};
use ipc_schemas::layout::{BitSet, CodeEnum};
use ipc_schemas::mirror;
use ipc_schemas::*;
use serde_json::Value;

const CRATE: &str = env!("CARGO_MANIFEST_DIR");

fn golden() -> Value {
    let text = std::fs::read_to_string(format!("{CRATE}/golden/hashes.json")).expect("golden file");
    serde_json::from_str(&text).expect("golden json")
}

fn hex64(v: &Value) -> u64 {
    u64::from_str_radix(v.as_str().expect("hex string"), 16).expect("hex")
}

#[test]
fn model_id_matches_golden_vectors() {
    let g = golden();
    let cases = g["model_id"].as_array().expect("array");
    assert!(cases.len() >= 3);
    for c in cases {
        let layer = c["layer"].as_u64().expect("layer") as u32;
        let got = model_id(
            c["checkpoint"].as_str().expect("s"),
            layer,
            c["pooling"].as_str().expect("s"),
        );
        assert_eq!(got, hex64(&c["digest"]), "{c}");
    }
}

#[test]
fn chunk_digest_matches_golden_vectors() {
    let g = golden();
    for c in g["chunk_digest"].as_array().expect("array") {
        let payload = hex::decode(c["payload_hex"].as_str().expect("s")).expect("hex");
        let got = chunk_digest_parts(
            c["episode"].as_u64().expect("u64"),
            c["step"].as_u64().expect("u64"),
            c["attempt"].as_u64().expect("u64") as u32,
            c["source"].as_u64().expect("u64") as u32,
            &payload,
        );
        assert_eq!(got, hex64(&c["digest"]), "{c}");
    }
}

#[test]
fn chunk_digest_reads_the_common_block() {
    let mut c = Common::new(Source::Strong, 3, 4, 5);
    c.model_id = 99; // not part of the digest
    let payload = [1u8, 2, 3];
    assert_eq!(
        hash::chunk_digest(&c, &payload),
        chunk_digest_parts(3, 4, 5, 2, &payload)
    );
    c.attempt = 6;
    assert_ne!(
        hash::chunk_digest(&c, &payload),
        chunk_digest_parts(3, 4, 5, 2, &payload)
    );
}

#[test]
fn text_hash_matches_golden_vectors() {
    for c in golden()["text_hash"].as_array().expect("array") {
        assert_eq!(
            text_hash(c["text"].as_str().expect("s")),
            hex64(&c["digest"]),
            "{c}"
        );
    }
}

#[test]
fn python_mirror_is_current() {
    let path = format!("{CRATE}/python/vigil_ipc/_contract.py");
    let fresh = mirror::python();
    if std::env::var_os("VIGIL_UPDATE_MIRRORS").is_some() {
        std::fs::write(&path, &fresh).expect("write mirror");
    }
    let committed = std::fs::read_to_string(&path).expect("mirror file");
    assert!(
        committed == fresh,
        "{path} is stale: run `VIGIL_UPDATE_MIRRORS=1 cargo test -p ipc-schemas`"
    );
}

#[test]
fn proto_mirror_is_current() {
    let path = format!("{CRATE}/proto/{}", ipc_schemas::proto::FILE);
    let fresh = ipc_schemas::proto::render().expect("every field maps to protobuf");
    if std::env::var_os("VIGIL_UPDATE_MIRRORS").is_some() {
        std::fs::create_dir_all(std::path::Path::new(&path).parent().expect("dir")).expect("mkdir");
        std::fs::write(&path, &fresh).expect("write proto");
    }
    let committed = std::fs::read_to_string(&path).expect("proto file");
    assert!(
        committed == fresh,
        "{path} is stale: run `VIGIL_UPDATE_MIRRORS=1 cargo test -p ipc-schemas`"
    );
}

const BEGIN: &str = "<!-- BEGIN GENERATED LAYOUT -->\n";
const END: &str = "<!-- END GENERATED LAYOUT -->";

#[test]
fn readme_layout_is_current() {
    let path = format!("{CRATE}/README.md");
    let readme = std::fs::read_to_string(&path).expect("README");
    let (start, end) = match (readme.find(BEGIN), readme.find(END)) {
        (Some(s), Some(e)) if s < e => (s + BEGIN.len(), e),
        _ => panic!("README.md lacks the generated-layout markers"),
    };
    let fresh = mirror::markdown();
    if std::env::var_os("VIGIL_UPDATE_MIRRORS").is_some() {
        let updated = format!("{}{}{}", &readme[..start], fresh, &readme[end..]);
        std::fs::write(&path, updated).expect("write README");
        return;
    }
    assert!(
        readme[start..end] == fresh,
        "{path} layout is stale: run `VIGIL_UPDATE_MIRRORS=1 cargo test -p ipc-schemas`"
    );
}

#[test]
fn every_header_starts_with_the_common_block_and_has_a_versioned_type_name() {
    for s in mirror::structs() {
        assert!(s.type_name.starts_with("vigil::"), "{}", s.type_name);
        assert!(
            s.type_name.ends_with(&format!("/v{SCHEMA_VERSION}")),
            "{}",
            s.type_name
        );
        let last = s.fields.last().expect("fields");
        assert_eq!(
            last.offset + last.size,
            s.size,
            "{} has tail padding",
            s.name
        );
        let mut end = 0;
        for f in &s.fields {
            assert_eq!(f.offset, end, "{}.{} is not packed", s.name, f.name);
            end = f.offset + f.size;
        }
        if s.name.ends_with("Header") {
            assert_eq!(s.fields[0].name, "common", "{}", s.name);
            assert_eq!(s.fields[0].offset, 0);
        }
    }
    for &sig in Signal::ALL {
        assert!(mirror::structs()
            .iter()
            .any(|s| s.type_name == sig.header_type_name()));
    }
}

fn check_codes<T: CodeEnum + core::fmt::Debug + PartialEq>() {
    let mut seen = std::collections::HashSet::new();
    for v in T::variants() {
        assert!(seen.insert(v.code), "{} repeats code {}", T::NAME, v.code);
        let parsed = T::try_from(v.code).expect("known code");
        assert_eq!(parsed.into(), v.code);
    }
    let unknown = (0..1000).find(|c| !seen.contains(c)).expect("a free code");
    let err = T::try_from(unknown).expect_err("unknown code");
    assert_eq!(err.code, unknown);
    assert_eq!(err.kind, T::NAME);
}

#[test]
fn codes_round_trip_and_reject_unknown_values() {
    check_codes::<Source>();
    check_codes::<Dtype>();
    check_codes::<RopeStyle>();
    check_codes::<ActionSpace>();
    check_codes::<RotationRepr>();
    check_codes::<DeltaFrame>();
    check_codes::<CameraMount>();
    check_codes::<CameraConvention>();
    check_codes::<ObjectKind>();
    check_codes::<EpisodeEvent>();
    check_codes::<Outcome>();
    check_codes::<Judge>();
    check_codes::<OperatorCommand>();
    check_codes::<Phase>();
    check_codes::<Decision>();
    check_codes::<Verdict>();
    check_codes::<Stage>();
    check_codes::<StageOutcome>();
    check_codes::<ObservationMode>();
    check_codes::<Sampling>();
    check_codes::<ProcessKind>();
    check_codes::<FailureMode>();
    check_codes::<Counter>();
    assert!((Counter::variants().len()) <= N_COUNTERS);
}

#[test]
fn bit_sets_are_distinct_bits() {
    fn check<B: BitSet>() {
        let mut all = 0u32;
        for b in B::bits() {
            assert!(b.code < 32);
            assert_eq!(all & (1 << b.code), 0, "{} repeats bit {}", B::NAME, b.code);
            all |= 1 << b.code;
        }
    }
    check::<Validity>();
    check::<Trigger>();
    check::<Reason>();
    check::<Violation>();
    check::<Purified>();
    assert_eq!(
        Reason::names(Reason::MISSING_INPUT | Reason::SAFE_ALARM).collect::<Vec<_>>(),
        ["missing_input", "safe_alarm"]
    );
}

#[test]
fn service_names_follow_the_contract() {
    assert_eq!(
        service_name(
            "vigil",
            "robot0",
            Some(Source::Base),
            Signal::Hidden,
            Some(8)
        )
        .expect("name"),
        "vigil/robot0/base/hidden/8"
    );
    assert_eq!(
        service_name(
            "vigil",
            "arm-2",
            Some(Source::Strong),
            Signal::Monitor,
            None
        )
        .expect("name"),
        "vigil/arm-2/strong/monitor"
    );
    assert_eq!(
        service_name("v", "r", None, Signal::Command, None).expect("name"),
        "v/r/shared/command"
    );
    use service::NameError;
    assert!(matches!(
        service_name("vigil", "r", Some(Source::Base), Signal::Hidden, None),
        Err(NameError::MissingLayer(_))
    ));
    assert!(matches!(
        service_name("vigil", "r", Some(Source::Base), Signal::Action, Some(1)),
        Err(NameError::UnexpectedLayer(_))
    ));
    assert!(matches!(
        service_name("vigil", "r", Some(Source::Base), Signal::Episode, None),
        Err(NameError::SharedHasNoSource(_))
    ));
    assert!(matches!(
        service_name("vigil", "r", Some(Source::None), Signal::Action, None),
        Err(NameError::MissingSource(_))
    ));
    assert!(matches!(
        service_name("vi/gil", "r", Some(Source::Base), Signal::Action, None),
        Err(NameError::BadSegment { .. })
    ));
    assert!(matches!(
        service_name("vigil", "", Some(Source::Base), Signal::Action, None),
        Err(NameError::BadSegment { .. })
    ));
}

#[test]
fn signal_qos_is_one_publisher_except_stats_and_history_only_where_latched() {
    for &s in Signal::ALL {
        let q = s.qos();
        assert_eq!(
            q.max_publishers,
            if s == Signal::Stats { 8 } else { 1 },
            "{s:?}"
        );
        assert_eq!(
            q.history_size,
            usize::from(matches!(s, Signal::Context | Signal::Episode)),
            "{s:?}"
        );
        assert_eq!(Signal::from_name(s.as_str()), Some(s));
    }
}

#[test]
fn headers_render_as_json_field_by_field() {
    let mut h = MonitorHeader {
        common: Common::new(Source::Base, 3, 9, 1),
        d_t: f32::INFINITY,
        p_hat: [0.5, -0.25, 1.0],
        phase: Phase::Grasp.into(),
        ..Default::default()
    };
    h.compute_ns[3] = 7000;
    let text = mirror::header_json(MonitorHeader::TYPE_NAME, bytemuck::bytes_of(&h)).expect("json");
    let v: Value = serde_json::from_str(&text).expect("valid json");
    assert_eq!(v["common"]["step"], 9);
    assert_eq!(v["common"]["schema_version"], SCHEMA_VERSION);
    assert_eq!(v["d_t"], "inf");
    assert_eq!(v["p_hat"][1], -0.25);
    assert_eq!(v["compute_ns"][3], 7000);
    let ctx = ContextHeader::default();
    let text =
        mirror::header_json(ContextHeader::TYPE_NAME, bytemuck::bytes_of(&ctx)).expect("json");
    let v: Value = serde_json::from_str(&text).expect("valid json");
    assert_eq!(v["cameras"].as_array().expect("cameras").len(), 4);
    assert_eq!(
        v["cameras"][2]["pose"]["quat_xyzw"]
            .as_array()
            .expect("quat")
            .len(),
        4
    );
    assert!(mirror::header_json("vigil::Nope/v1", &[0; 8]).is_none());
    assert!(mirror::header_json(MonitorHeader::TYPE_NAME, &[0; 8]).is_none());
}

#[test]
fn service_names_parse_back() {
    use service::parse_service_name;
    for &sig in Signal::ALL {
        let source = (sig.scope() == Scope::PerSource).then_some(Source::Strong);
        let layer = sig.layered().then_some(12);
        let name = service_name("vigil", "arm", source, sig, layer).expect("name");
        let p = parse_service_name(&name).expect("parses");
        assert_eq!(
            (p.prefix, p.robot, p.source, p.signal, p.layer),
            ("vigil", "arm", source, sig, layer)
        );
    }
    for bad in [
        "vigil/arm/base/hidden",
        "vigil/arm/base/action/3",
        "vigil/arm/shared/action",
        "vigil/arm/none/action",
        "a/b/base/hidden/x",
        "a/b/base/nope",
        "a/b/c/d/e/f",
        "vigil/arm/base/hidden/08",
    ] {
        assert!(parse_service_name(bad).is_none(), "{bad}");
    }
}
