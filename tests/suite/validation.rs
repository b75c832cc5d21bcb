//! Validation in-process: every example frame is valid, and each kind of defect — in VLA
//! tensors and in the records from the robot side and from vigil — is caught with its reason.

use bytemuck::{bytes_of, pod_read_unaligned};
use ipc_schemas::validate::*;
use ipc_schemas::*;
use vigil::examples::{corrupt, example, example_model_id, Corruption, RawFrame};

fn expect(signal: Signal) -> Expect {
    Expect {
        source: (signal.scope() == Scope::PerSource).then_some(Source::Base),
        model_id: Some(example_model_id()),
    }
}

fn check(f: &RawFrame) -> Result<(), FrameError> {
    validate_raw(
        f.signal,
        &f.header,
        &f.payload,
        &Limits::default(),
        &expect(f.signal),
    )
}

#[test]
fn every_example_frame_is_valid_for_both_sources() {
    for &s in Signal::ALL {
        for src in [Source::Base, Source::Strong] {
            let f = example(s, src, 3);
            assert_eq!(f.header.len(), s.header_size());
            let e = Expect {
                source: (s.scope() == Scope::PerSource).then_some(src),
                model_id: Some(example_model_id()),
            };
            assert_eq!(
                validate_raw(s, &f.header, &f.payload, &Limits::default(), &e),
                Ok(()),
                "{s:?}"
            );
        }
    }
}

#[test]
fn each_corruption_of_each_vla_frame_is_caught_with_its_reason() {
    let all = Corruption::ALL;
    for s in [Signal::Hidden, Signal::KVis, Signal::QAct, Signal::Action] {
        for c in all {
            let bad = corrupt(&example(s, Source::Base, 1), c).expect("a VLA signal");
            let err = check(&bad).expect_err("corrupted frame accepted");
            assert_eq!(err.kind(), c.expected_kind(), "{s:?} {c:?}: {err}");
            let reason = if c == Corruption::WrongModel {
                Reason::MODEL_MISMATCH
            } else {
                Reason::REJECTED_INPUT
            };
            assert_eq!(err.reason(), reason);
        }
    }
    assert!(corrupt(&example(Signal::Monitor, Source::Base, 1), Corruption::Nan).is_none());
}

#[test]
fn a_frame_from_the_wrong_source_is_rejected() {
    let f = example(Signal::Action, Source::Strong, 1);
    let err = validate_raw(
        f.signal,
        &f.header,
        &f.payload,
        &Limits::default(),
        &expect(Signal::Action),
    )
    .expect_err("wrong source");
    assert_eq!(err.kind(), "wrong_source");
}

fn edit<H: bytemuck::Pod>(f: &RawFrame, change: impl FnOnce(&mut H)) -> RawFrame {
    let mut h: H = pod_read_unaligned(&f.header);
    change(&mut h);
    RawFrame {
        header: bytes_of(&h).to_vec(),
        ..f.clone()
    }
}

fn kind(f: &RawFrame) -> &'static str {
    check(f).expect_err("defect accepted").kind()
}

#[test]
fn record_defects_are_caught() {
    let ep = example(Signal::Episode, Source::Base, 1);
    assert_eq!(
        kind(&edit::<EpisodeHeader>(&ep, |h| h.outcome = Outcome::Success.into())),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<EpisodeHeader>(&ep, |h| h.event = 7)),
        "unknown_code"
    );
    let mut long = ep.clone();
    long.set_payload(vec![0]);
    assert_eq!(kind(&long), "payload_length");

    let m = example(Signal::Monitor, Source::Base, 1);
    assert_eq!(
        kind(&edit::<MonitorHeader>(&m, |h| h.d_t = f32::NAN)),
        "non_finite"
    );
    assert_eq!(
        kind(&edit::<MonitorHeader>(&m, |h| h.lift = f32::INFINITY)),
        "non_finite"
    );
    assert_eq!(
        kind(&edit::<MonitorHeader>(&m, |h| h.reasons = 1 << 31)),
        "invalid_field"
    );
    assert!(
        check(&edit::<MonitorHeader>(&m, |h| h.d_t = f32::INFINITY)).is_ok(),
        "+inf distance is allowed"
    );

    let rs = example(Signal::RobotState, Source::Base, 1);
    assert_eq!(
        kind(&edit::<RobotStateHeader>(&rs, |h| h.ee_pose.quat_xyzw = [0.0, 0.0, 0.0, 2.0])),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<RobotStateHeader>(&rs, |h| h.n_joints = 17)),
        "above_limit"
    );
    assert_eq!(
        kind(&edit::<RobotStateHeader>(&rs, |h| h.joint_velocities[3] = f32::NAN)),
        "non_finite"
    );

    let ctx = example(Signal::Context, Source::Base, 1);
    assert_eq!(
        kind(&edit::<ContextHeader>(&ctx, |h| h.decoding.rotation_repr = 0)),
        "unknown_code"
    );
    assert_eq!(
        kind(&edit::<ContextHeader>(&ctx, |h| h.decoding.low[2] = 5.0)),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<ContextHeader>(&ctx, |h| h.cameras[0].fx = -1.0)),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<ContextHeader>(&ctx, |h| h.mask_bytes = 5)),
        "invalid_field"
    );
    let mut bad_mask = ctx.clone();
    bad_mask.payload[0] = 2;
    assert_eq!(kind(&bad_mask), "invalid_field");

    let am = example(Signal::AttentionMap, Source::Base, 1);
    assert_eq!(
        kind(&edit::<AttentionMapHeader>(&am, |h| h.cameras[1].offset = 20)),
        "invalid_field"
    );
    let d = example(Signal::Decision, Source::Base, 1);
    assert_eq!(
        kind(&edit::<DecisionHeader>(&d, |h| h.stages[0].outcome = 0)),
        "unknown_code"
    );
    assert_eq!(
        kind(&edit::<DecisionHeader>(&d, |h| h.n_stages = 9)),
        "above_limit"
    );
    let st = example(Signal::Stats, Source::Base, 1);
    assert_eq!(
        kind(&edit::<StatsHeader>(&st, |h| h.n_histograms = 2)),
        "payload_length"
    );
    let rr = example(Signal::Rerun, Source::Base, 1);
    assert_eq!(
        kind(&edit::<RerunHeader>(&rr, |h| h.temperature = -1.0)),
        "invalid_field"
    );
    let cmd = example(Signal::Command, Source::Base, 1);
    assert_eq!(
        kind(&edit::<CommandHeader>(&cmd, |h| h.exec_horizon = 5)),
        "above_limit"
    );
    let tr = example(Signal::Trace, Source::Base, 1);
    assert_eq!(
        kind(&edit::<TraceHeader>(&tr, |h| h.length = 0)),
        "zero_dim"
    );
}

#[test]
fn vla_section_defects_are_caught() {
    let k = example(Signal::KVis, Source::Base, 1);
    assert_eq!(
        kind(&edit::<KVisHeader>(&k, |h| h.pos_offset += 2)),
        "misaligned"
    );
    assert_eq!(
        kind(&edit::<KVisHeader>(&k, |h| h.cameras[1].first_vis = 3)),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<KVisHeader>(&k, |h| h.n_cameras = 5)),
        "above_limit"
    );
    assert_eq!(
        kind(&edit::<KVisHeader>(&k, |h| h.rope_base = f32::NAN)),
        "invalid_field"
    );
    assert!(
        check(&edit::<KVisHeader>(&k, |h| {
            h.rope_applied = 1;
            h.rope_base = 0.0
        }))
        .is_ok(),
        "no base needed once rotated"
    );
    let q = example(Signal::QAct, Source::Base, 1);
    assert_eq!(
        kind(&edit::<QActHeader>(&q, |h| h.lse_offset = 0)),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<QActHeader>(&q, |h| h.head_dim = 3)),
        "invalid_field"
    );
    let mut neg = q.clone();
    let at = pod_read_unaligned::<QActHeader>(&q.header).pos_offset as usize;
    neg.payload[at..at + 4].copy_from_slice(&(-1i32).to_le_bytes());
    assert_eq!(kind(&neg), "invalid_field");
    let a = example(Signal::Action, Source::Base, 1);
    assert_eq!(
        kind(&edit::<ActionHeader>(&a, |h| h.dtype = Dtype::F16.into())),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<ActionHeader>(&a, |h| h.exec_horizon = 5)),
        "above_limit"
    );
    let hid = example(Signal::Hidden, Source::Base, 1);
    assert_eq!(
        kind(&edit::<HiddenHeader>(&hid, |h| h.visual = TokenRange { start: 3, end: 1 })),
        "invalid_field"
    );
    assert_eq!(
        kind(&edit::<HiddenHeader>(&hid, |h| h.pooled = 1)),
        "invalid_field"
    );
    // bf16 and f16 non-finite patterns are caught too.
    for (dtype, bits) in [(Dtype::F16, 0x7c00u16), (Dtype::Bf16, 0xff80u16)] {
        let mut f = edit::<HiddenHeader>(&hid, |h| {
            h.dtype = dtype.into();
            h.dim = 16
        });
        f.payload[6..8].copy_from_slice(&bits.to_le_bytes());
        assert_eq!(kind(&f), "non_finite", "{dtype:?}");
    }
    let short_header = RawFrame {
        header: hid.header[..100].to_vec(),
        ..hid.clone()
    };
    assert_eq!(kind(&short_header), "invalid_field");
}

#[test]
fn a_reader_of_one_head_checks_that_heads_finiteness_only() {
    let k = example(Signal::KVis, Source::Base, 1);
    let h: KVisHeader = pod_read_unaligned(&k.header);
    let (heads, hd) = (h.n_kv_heads as usize, h.head_dim as usize);
    assert!(heads >= 2, "the example has {heads} KV heads");
    // A NaN in key 1, KV head 1, element 2.
    let mut bad = k.clone();
    let at = (heads + 1) * hd + 2;
    let size = Dtype::try_from(h.dtype).expect("dtype").size();
    let byte = h.k_offset as usize + at * size;
    bad.payload[byte..byte + size].fill(0xff);
    let (limits, e) = (Limits::default(), expect(Signal::KVis));
    assert_eq!(kind(&bad), "non_finite", "the whole-frame check sees it");
    let (ks, _) = validate_k_vis_layout(&h, &bad.payload, &limits, &e).expect("layout is fine");
    assert!(finite_k_head(&h, ks, 0).is_ok());
    assert!(matches!(
        finite_k_head(&h, ks, 1),
        Err(FrameError::NonFinite { section: "k", index }) if index == at
    ));
    assert_eq!(
        finite_k_head(&h, ks, heads).map_err(|e| e.kind()),
        Err("invalid_field")
    );
    let q = example(Signal::QAct, Source::Base, 1);
    let qh: QActHeader = pod_read_unaligned(&q.header);
    let mut bad = q.clone();
    let size = Dtype::try_from(qh.dtype).expect("dtype").size();
    let byte = qh.q_offset as usize + (qh.head_dim as usize + 1) * size;
    bad.payload[byte..byte + size].fill(0xff);
    let secs =
        validate_q_act_layout(&qh, &bad.payload, &limits, &expect(Signal::QAct)).expect("layout");
    assert!(finite_q_head(&qh, secs[0], 0).is_ok());
    assert!(finite_q_head(&qh, secs[0], 1).is_err());
}
