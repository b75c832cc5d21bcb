//! Every fault kind the sidecar counts, with the text a log line and the documentation give
//! for it: the contract's validation reasons (`ipc_schemas::FrameError::kind`) and the
//! monitor's own. A kind is a stable snake-case name (counters, the summary's `faults`); its
//! text says what happened and what to check. [`text`] finds it; counting a kind that has no
//! text fails debug builds, so no fault reaches a log without its reason.

/// (kind, `Reason` it gives the step, text).
pub const FAULTS: &[(&str, &str, &str)] = &[
    // The contract's validation (ipc-schemas/README.md, "Validation").
    ("schema_version", "rejected_input", "the frame's common.schema_version is not this vigil's contract version"),
    ("payload_length", "rejected_input", "the header's payload_len disagrees with the slice, or the payload with the dims"),
    ("wrong_source", "—", "the frame names another source than its service's: it is attributed to no attempt"),
    ("model_mismatch", "model_mismatch", "a VLA frame's model_id is not the one the loaded heads, attention.toml or manifests name (another checkpoint, layer or pooling)"),
    ("unknown_code", "rejected_input", "an enum code no variant has (dtype, RoPE style, action space, …)"),
    ("zero_dim", "rejected_input", "a dim that must be positive is 0"),
    ("above_limit", "rejected_input", "a dim, the payload or a context's masks exceed the sidecar's limits (--max-vis, --max-head-dim, --max-act, --max-chunk, --max-dim)"),
    ("invalid_field", "rejected_input", "a field out of its domain (the validation message names it)"),
    ("misaligned", "rejected_input", "a section's offset is not a multiple of its element size"),
    ("non_finite", "rejected_input", "NaN or ±Inf in a float header field or in what the monitors read of a VLA tensor (of k_vis and q_act: the chosen head)"),
    // Inputs from outside the VLA.
    ("no_context", "missing_input", "no context of the attempt's episode stamped at or before its capture arrived before its deadline"),
    ("no_robot_state", "missing_input", "no robot_state captured at or before the attempt's capture within the tolerance (--robot-tolerance-ms)"),
    ("robot_state_late", "missing_input", "the robot_state stream had not passed the attempt's capture time by its deadline: the matching state may not have been sent yet"),
    ("robot_state_overrun", "missing_input", "more robot states arrived since the attempt's capture than the sidecar keeps (4096): its state is gone"),
    ("robot_state_from_the_future", "—", "a robot_state stamped more than the tolerance after now (a clock that is not CLOCK_MONOTONIC?): not kept"),
    ("robot_state_out_of_order", "—", "a robot_state older than one already received: a stream is kept in its own order"),
    ("no_wrist_pose", "missing_input", "the attempt's robot_state has no pose for a wrist camera of the K block"),
    ("untrusted_publisher", "—", "a frame from a publisher --trust (or the Unix user) does not admit: dropped"),
    // The hidden-state monitors.
    ("pooled_range", "rejected_input", "a hidden frame pooled on the VLA side over another token range than the heads were trained on (the manifest's tokens; null = every token: pooled_range must start at 0 and cover every role)"),
    ("pool", "rejected_input", "the hidden frame could not be pooled (dtype or token range does not fit its shape)"),
    ("probe", "rejected_input", "the probe head failed on the pooled features"),
    ("probe_not_finite", "rejected_input", "the probe head returned NaN or ±Inf"),
    ("safe", "rejected_input", "the SAFE head failed or returned a non-finite p(fail)"),
    ("decode", "rejected_input", "the action chunk could not be decoded with the context's decoding block"),
    // The attention monitor.
    ("keys", "rejected_input", "the attention head's keys could not be prepared from k_vis (limits, head count, RoPE positions)"),
    ("queries", "rejected_input", "the attention head's queries could not be prepared from q_act (head count, head_dim, RoPE positions)"),
    ("attention", "rejected_input", "M_t could not be built from the attempt's keys and queries"),
    ("camera_table", "rejected_input", "k_vis's camera table does not fit its visual tokens"),
    ("camera_mismatch", "rejected_input", "a camera of k_vis is not in the context (index, patch grid, or convention other than OpenCV), or its mask is missing"),
    ("target_not_visible", "target_not_visible", "p̂ projects into no camera's view (or every context mask is empty): c_t is undefined"),
    ("region", "rejected_input", "c_t could not be computed on the region"),
    ("vision_share_above_one", "rejected_input", "the vision share exceeds 1: q_act's log-sum-exp was not taken over the scores vigil computes from the same keys and queries, so M_t is not the model's attention either — most likely the declared RoPE style, rope_base, positions or softmax scale differ from the model's"),
];

/// The text of fault `kind`.
pub fn text(kind: &str) -> Option<&'static str> {
    FAULTS.iter().find(|f| f.0 == kind).map(|f| f.2)
}

/// The table as Markdown rows (`| kind | reason | text |`), for the documentation.
pub fn markdown() -> String {
    let mut out = String::from("| fault | the step's reason | what happened |\n|---|---|---|\n");
    for (kind, reason, text) in FAULTS {
        let reason = if *reason == "—" {
            "— (no attempt)".to_string()
        } else {
            format!("`{reason}`")
        };
        out.push_str(&format!("| `{kind}` | {reason} | {text} |\n"));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_is_unique_and_every_validation_reason_has_a_text() {
        for (i, f) in FAULTS.iter().enumerate() {
            assert!(FAULTS[..i].iter().all(|g| g.0 != f.0), "{} twice", f.0);
            assert!(!f.2.is_empty());
        }
        use ipc_schemas::FrameError as E;
        let every = [
            E::SchemaVersion {
                expected: 3,
                got: 2,
            },
            E::WrongSource {
                expected: 1,
                got: 2,
            },
            E::ModelMismatch {
                expected: 1,
                got: 2,
            },
            E::UnknownCode(ipc_schemas::UnknownCode { kind: "x", code: 9 }),
            E::ZeroDim { field: "x" },
            E::AboveLimit {
                field: "x",
                value: 2,
                limit: 1,
            },
            E::Invalid {
                field: "x",
                value: 0,
                why: "y",
            },
            E::PayloadLength {
                expected: 1,
                got: 2,
            },
            E::Misaligned {
                section: "x",
                offset: 1,
                align: 4,
            },
            E::NonFinite {
                section: "x",
                index: 0,
            },
        ];
        for e in every {
            assert!(text(e.kind()).is_some(), "{} has no text", e.kind());
        }
        for kind in [
            crate::timeline::NoMatch::Stale.kind(),
            crate::timeline::NoMatch::Overrun.kind(),
            crate::timeline::NoMatch::Late.kind(),
            crate::timeline::Refused::FromTheFuture.kind(),
            crate::timeline::Refused::OutOfOrder.kind(),
        ] {
            assert!(text(kind).is_some(), "{kind} has no text");
        }
    }
}
