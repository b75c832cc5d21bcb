//! The SAFE history through the monitor: a re-run is scored from the state before its step and
//! only the approved attempt advances it; the step after an undecided one waits for the
//! router's decision (or its deadline, or the router leaving) before its score.

use super::*;

/// The pooled features of the drawn frames' SAFE layer (pooled on the VLA side).
fn safe_features(b: &Bench, layer: u32) -> Vec<f32> {
    let (_, p) = b
        .frames
        .hidden
        .iter()
        .find(|(h, _)| h.layer == layer)
        .expect("the SAFE layer");
    p.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

#[test]
fn a_rerun_is_scored_from_the_state_before_its_step_and_only_the_approved_attempt_counts() {
    let mut b = Bench::new(SafeHead::Lstm);
    // A reference LSTM that follows the approved attempts only.
    let mut head = models(SafeHead::Lstm).safe.expect("lstm").0.head;
    let layer = head.manifest().layer;
    let mut before = vec![0f32; head.state_len()];
    let ep = Episode::draw(11, 0, false, &FROZEN, &b.gen.violations);
    b.start(&ep);
    let mut w = World::start(&ep);
    let rerun = |attempt| Draw {
        attempt,
        fresh_observation: true,
        sampling: true,
        sampling_seed: 5,
    };
    // As the router decides a step its re-run resolved: one `repeat` naming that attempt.
    let decide = |b: &mut Bench, step: u64, attempt: u32| {
        let d = DecisionHeader {
            common: Common::new(Source::Base, 0, step, attempt),
            decision: Decision::Repeat as u32,
            would_have: Decision::Repeat as u32,
            verdict: Verdict::Safe as u32,
            ..Default::default()
        };
        b.monitor.frame(Frame::Decision(&d, &[]), &mut b.sink);
    };
    // Both attempts of a step score from the state before it; the next step continues from
    // attempt 1's (reference: run attempt 0, restore, run attempt 1, keep).
    let mut both = |b: &mut Bench, w: &World| {
        head.state_into(&mut before);
        b.draw(&ep, w, Draw::FIRST);
        let q0 = head.run(&safe_features(b, layer)).expect("q0")[0];
        b.file(&|_| false);
        let moves = b.frames.moves.clone();
        head.set_state(&before).expect("state");
        b.draw(&ep, w, rerun(1));
        let q1 = head.run(&safe_features(b, layer)).expect("q1")[0];
        b.file(&|_| false);
        (q0, q1, moves)
    };
    let mut told_apart = 0;
    for step in 0..12 {
        let (q0, q1, moves) = both(&mut b, &w);
        decide(&mut b, step, 1);
        let n = b.sink.results.len();
        let (m0, m1) = (b.sink.results[n - 2].0, b.sink.results[n - 1].0);
        assert_eq!((m0.common.attempt, m1.common.attempt), (0, 1));
        assert_eq!(m0.safe_score, q0, "step {step}: attempt 0");
        assert_eq!(
            m1.safe_score, q1,
            "step {step}: attempt 1, from the same state"
        );
        assert_ne!(m0.p_hat, m1.p_hat, "the re-run is judged on its own frames");
        assert_eq!(
            m1.reasons & Reason::FEATURES_FALLBACK,
            0,
            "a router decides"
        );
        told_apart += usize::from(q0 != q1);
        advance(&ep, &mut w, &moves, &b.gen.difficulty);
    }
    assert!(
        told_apart >= 6,
        "only {told_apart} steps where the attempts' scores differ"
    );
    // Step 12's two attempts, and no decision for it yet.
    let mut after = [vec![0f32; head.state_len()], vec![0f32; head.state_len()]];
    head.state_into(&mut before);
    for (a, draw) in [(0, Draw::FIRST), (1, rerun(1))] {
        head.set_state(&before).expect("state");
        b.draw(&ep, &w, draw);
        head.run(&safe_features(&b, layer)).expect("run");
        head.state_into(&mut after[a]);
        b.file(&|_| false);
    }
    let moves = b.frames.moves.clone();
    let open_step = w.step;
    advance(&ep, &mut w, &moves, &b.gen.difficulty);
    // Step 13 waits for the decision on step 12 (which state it continues from) instead of
    // being scored on whichever of the two was read first ...
    let next = |b: &mut Bench, w: &World| {
        b.draw(&ep, w, Draw::FIRST);
        let features = safe_features(b, layer);
        let n = b.sink.results.len();
        b.file(&|_| false);
        assert_eq!(
            b.sink.results.len(),
            n,
            "judged before the decision it needs"
        );
        assert_eq!(b.monitor.waiting(), 1);
        (features, b.frames.moves.clone())
    };
    let (features, moves) = next(&mut b, &w);
    // ... which approves attempt 0: the step continues from attempt 0's state, not the last.
    let approve = DecisionHeader {
        common: Common::new(Source::Base, 0, open_step, 0),
        decision: Decision::Approve as u32,
        would_have: Decision::Approve as u32,
        verdict: Verdict::Safe as u32,
        ..Default::default()
    };
    b.monitor.frame(Frame::Decision(&approve, &[]), &mut b.sink);
    head.set_state(&after[0]).expect("state");
    let q = head.run(&features).expect("q")[0];
    let (m, _, _) = *b.sink.results.last().expect("result");
    assert_eq!(m.common.step, open_step + 1);
    assert_eq!(
        m.safe_score, q,
        "continued from the approved attempt 0's state"
    );
    assert_eq!(m.reasons & Reason::FEATURES_FALLBACK, 0);
    advance(&ep, &mut w, &moves, &b.gen.difficulty);
    // No decision at all on step 13: step 14 waits until its deadline, then continues from
    // step 13's last base attempt and says the features fell back.
    let (features, moves) = next(&mut b, &w);
    let q = head.run(&features).expect("q")[0];
    b.clock.advance(10_000_000_000);
    b.monitor.poll(&mut b.sink);
    let (m, _, _) = *b.sink.results.last().expect("result");
    assert_eq!(m.common.step, open_step + 2);
    assert_eq!(m.safe_score, q, "continued from step 13's state");
    assert_ne!(m.reasons & Reason::FEATURES_FALLBACK, 0);
    assert_eq!(b.monitor.waiting(), 0);
    // The router's publisher leaves while step 15 waits: it is judged at once, flagged.
    advance(&ep, &mut w, &moves, &b.gen.difficulty);
    let (features, _) = next(&mut b, &w);
    let q = head.run(&features).expect("q")[0];
    b.monitor.router_gone(&mut b.sink);
    let (m, _, _) = *b.sink.results.last().expect("result");
    assert_eq!(m.common.step, open_step + 3);
    assert_eq!(m.safe_score, q, "continued from step 14's state");
    assert_ne!(m.reasons & Reason::FEATURES_FALLBACK, 0);
    assert_eq!(m.reasons & Reason::DEADLINE_MISSED, 0, "{m:?}");
}
