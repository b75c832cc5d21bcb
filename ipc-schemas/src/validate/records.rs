//! Validation of the frames from the robot side and from vigil's processes.

use super::*;

/// `robot_state`: no payload.
pub fn validate_robot_state(h: &RobotStateHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    pose("ee_pose", &h.ee_pose)?;
    finite("gripper", &[h.gripper])?;
    flag("gripper_closed", h.gripper_closed)?;
    at_most("n_joints", h.n_joints, MAX_JOINTS as u32)?;
    finite("joint_positions", &h.joint_positions[..h.n_joints as usize])?;
    finite(
        "joint_velocities",
        &h.joint_velocities[..h.n_joints as usize],
    )?;
    at_most("n_wrist", h.n_wrist, MAX_CAMERAS as u32)?;
    for p in h.wrist_poses.iter().take(h.n_wrist as usize) {
        pose("wrist_poses", p)?;
    }
    Ok(())
}

/// `episode`: no payload; start carries no outcome, end carries one.
pub fn validate_episode(h: &EpisodeHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    let event = EpisodeEvent::try_from(h.event)?;
    let outcome = Outcome::try_from(h.outcome)?;
    let judge = Judge::try_from(h.judged_by)?;
    let start = event == EpisodeEvent::Start;
    if start != (outcome == Outcome::NotApplicable) || start != (judge == Judge::NotApplicable) {
        return Err(FrameError::Invalid {
            field: "outcome",
            value: h.outcome.into(),
            why: "start frames carry no outcome; end frames must",
        });
    }
    Ok(())
}

/// `operator`: no payload.
pub fn validate_operator(h: &OperatorHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    OperatorCommand::try_from(h.command)?;
    Ok(())
}

/// `monitor`: no payload.
///
/// The `Validity` bits say which scores are there: a valid score must be a number (finite;
/// `d_t` ≥ 0, possibly +∞, with `phase` a `Phase` code), an absent one is not read — vigil
/// writes NaN (and `phase` 0) there, but a receiver must not rely on it. A result that could
/// not be judged is still a valid frame: its reasons say why.
pub fn validate_monitor(h: &MonitorHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    if h.valid & Validity::DISTANCE != 0 {
        Phase::try_from(h.phase)?;
        if h.d_t.is_nan() {
            return Err(FrameError::NonFinite {
                section: "d_t",
                index: 0,
            });
        }
        if h.d_t < 0.0 {
            return Err(FrameError::Invalid {
                field: "d_t",
                value: h.d_t.to_bits().into(),
                why: "a distance is never negative",
            });
        }
        finite("p_hat", &h.p_hat)?;
    }
    for (bit, section, values) in [
        (
            Validity::ATTENTION,
            "c_t, lift, attn_entropy",
            &[h.c_t, h.lift, h.attn_entropy][..],
        ),
        (Validity::VISION_SHARE, "vision_share", &[h.vision_share]),
        (Validity::SAFE, "safe_score", &[h.safe_score]),
    ] {
        if h.valid & bit != 0 {
            finite(section, values)?;
        }
    }
    flag("safe_alarm", h.safe_alarm)?;
    for (field, bits, all) in [
        ("valid", h.valid, Validity::ALL),
        ("triggers", h.triggers, Trigger::ALL),
        ("reasons", h.reasons, Reason::ALL),
    ] {
        if bits & !all != 0 {
            return Err(FrameError::Invalid {
                field,
                value: bits.into(),
                why: "unknown bits",
            });
        }
    }
    Ok(())
}

/// `attention_map`: f32 grids per camera.
pub fn validate_attention_map(
    h: &AttentionMapHeader,
    payload: &[u8],
    limits: &Limits,
    expect: &Expect,
) -> R {
    identity(&h.common, payload, expect, false)?;
    payload_limit(payload, limits)?;
    dim("n_cameras", h.n_cameras, MAX_CAMERAS as u32)?;
    let mut end = 0u64;
    for c in h.cameras.iter().take(h.n_cameras as usize) {
        let cells = dim("rows", c.rows, limits.max_grid)? * dim("cols", c.cols, limits.max_grid)?;
        if c.offset != end || c.bytes != cells * 4 {
            return Err(FrameError::Invalid {
                field: "cameras.offset",
                value: c.offset,
                why: "grids must be contiguous f32 rows × cols, in table order",
            });
        }
        end += c.bytes;
    }
    exact_len(payload, end)?;
    finite_bytes("attention_map", Dtype::F32, payload)
}

/// `command`: H × d_a f32 decoded chunk.
pub fn validate_command(h: &CommandHeader, payload: &[u8], limits: &Limits, expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    let rows = dim("chunk_len", h.chunk_len, limits.max_chunk)?;
    dim("exec_horizon", h.exec_horizon, h.chunk_len)?;
    let d = dim("action_dim", h.action_dim, MAX_ACTION_DIM as u32)?;
    Stage::try_from(h.stage)?;
    Source::try_from(h.produced_by)?;
    for (field, bits, all) in [
        ("purified", h.purified, Purified::ALL),
        ("flags", h.flags, CommandFlags::ALL),
    ] {
        if bits & !all != 0 {
            return Err(FrameError::Invalid {
                field,
                value: bits.into(),
                why: "unknown bits",
            });
        }
    }
    exact_len(payload, rows * d * 4)?;
    finite_bytes("command", Dtype::F32, payload)
}

/// `decision`: no payload.
pub fn validate_decision(h: &DecisionHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    Decision::try_from(h.decision)?;
    Decision::try_from(h.would_have)?;
    Verdict::try_from(h.verdict)?;
    flag("triggered", h.triggered)?;
    flag("shadow", h.shadow)?;
    at_most("n_stages", h.n_stages, MAX_STAGES as u32)?;
    for s in h.stages.iter().take(h.n_stages as usize) {
        Stage::try_from(s.stage)?;
        StageOutcome::try_from(s.outcome)?;
    }
    LatchCode::try_from(h.latched)?;
    AlertCode::try_from(h.alert)?;
    let costs = [
        h.cost_model,
        h.cumulative_cost_model,
        h.expected_cost,
        h.always_on_cost,
    ];
    if !costs.iter().all(|c| c.is_finite()) {
        return Err(FrameError::NonFinite {
            section: "cost_model",
            index: 0,
        });
    }
    Ok(())
}

/// `rerun`: no payload.
pub fn validate_rerun(h: &RerunHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    ObservationMode::try_from(h.observation)?;
    Sampling::try_from(h.sampling)?;
    if !(h.temperature.is_finite() && h.temperature >= 0.0) {
        return Err(FrameError::Invalid {
            field: "temperature",
            value: h.temperature.to_bits().into(),
            why: "must be finite and >= 0 (value is f32 bits)",
        });
    }
    Ok(())
}

/// `stats`: histogram records that exactly fill the payload.
pub fn validate_stats(h: &StatsHeader, payload: &[u8], limits: &Limits, expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    payload_limit(payload, limits)?;
    ProcessKind::try_from(h.process)?;
    let mut rest = payload;
    for _ in 0..h.n_histograms {
        let Some((head, tail)) = rest.split_at_checked(8) else {
            return Err(FrameError::PayloadLength {
                expected: (payload.len() - rest.len() + 8) as u64,
                got: payload.len() as u64,
            });
        };
        let len = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        let Some((_, tail)) = tail.split_at_checked(len) else {
            return Err(FrameError::PayloadLength {
                expected: (payload.len() - tail.len() + len) as u64,
                got: payload.len() as u64,
            });
        };
        rest = tail;
    }
    exact_len(rest, 0)
}

/// `truth`: no payload.
pub fn validate_truth(h: &TruthHeader, payload: &[u8], expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    exact_len(payload, 0)?;
    FailureMode::try_from(h.failure_mode)?;
    Phase::try_from(h.phase)?;
    Cause::try_from(h.cause)?;
    finite("target", &h.target)?;
    finite("intent", &h.intent)
}

/// `trace`: L × 2 f32.
pub fn validate_trace(h: &TraceHeader, payload: &[u8], limits: &Limits, expect: &Expect) -> R {
    identity(&h.common, payload, expect, false)?;
    let l = dim("length", h.length, limits.max_trace)?;
    dim("image_width", h.image_width, 1 << 16)?;
    dim("image_height", h.image_height, 1 << 16)?;
    exact_len(payload, l * 8)?;
    finite_bytes("trace", Dtype::F32, payload)
}
