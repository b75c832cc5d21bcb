use super::*;

/// A state that is the list of (step, attempt) pairs it has consumed: what was committed is
/// then visible in the state itself.
type Trail = Vec<(u64, u32)>;

fn run(h: &mut History<Trail>, episode: u64, step: u64, attempt: u32) -> (Trail, Settled) {
    let (before, settled) = h.begin(episode, step);
    let before = before.clone();
    let mut next = before.clone();
    next.push((step, attempt));
    h.record(episode, step, attempt, &next);
    (before, settled)
}

#[test]
fn the_approved_attempt_is_committed_and_a_rerun_does_not_advance_the_state_twice() {
    let mut h = History::new(Trail::new());
    run(&mut h, 1, 0, 0);
    h.decided(1, 0, Choice::Base(0));
    // Step 1 is tried three times; each attempt starts from the same state.
    for a in 0..3 {
        let (before, settled) = run(&mut h, 1, 1, a);
        assert_eq!(before, [(0, 0)]);
        assert_eq!(settled, Settled::Decided);
    }
    h.decided(1, 1, Choice::Base(1));
    let (before, settled) = run(&mut h, 1, 2, 0);
    assert_eq!(before, [(0, 0), (1, 1)]);
    assert_eq!(settled, Settled::Decided);
    // The command came from the stronger model: the step's last base attempt counts.
    run(&mut h, 1, 2, 1);
    h.decided(1, 2, Choice::Other);
    assert_eq!(run(&mut h, 1, 3, 0).0, [(0, 0), (1, 1), (2, 1)]);
    // A decision for a step already settled, or a stray old frame, changes nothing.
    h.decided(1, 1, Choice::Base(0));
    run(&mut h, 1, 1, 5);
    assert_eq!(h.begin(1, 3).0, &[(0, 0), (1, 1), (2, 1)]);
}

#[test]
fn without_a_router_attempt_zero_counts_and_the_result_is_flagged() {
    let mut h = History::new(Trail::new());
    run(&mut h, 7, 0, 0);
    run(&mut h, 7, 0, 1);
    let (before, settled) = run(&mut h, 7, 1, 0);
    assert_eq!((before, settled), (vec![(0, 0)], Settled::Fallback));
    // Once a router has been seen, a missing decision falls back to the last base attempt.
    h.decided(7, 1, Choice::Base(0));
    run(&mut h, 7, 2, 0);
    run(&mut h, 7, 2, 2);
    let (before, settled) = run(&mut h, 7, 3, 0);
    assert_eq!(before, [(0, 0), (1, 0), (2, 2)]);
    assert_eq!(settled, Settled::Fallback);
}

#[test]
fn a_step_without_features_is_skipped_and_a_new_episode_starts_afresh() {
    let mut h = History::new(Trail::new());
    run(&mut h, 1, 0, 0);
    h.decided(1, 0, Choice::Base(0));
    // Step 1's frames never gave features: begin, no record.
    h.begin(1, 1);
    h.decided(1, 1, Choice::Base(0));
    let (before, settled) = run(&mut h, 1, 2, 0);
    assert_eq!((before, settled), (vec![(0, 0)], Settled::Skipped));
    let (before, settled) = run(&mut h, 2, 0, 0);
    assert_eq!((before, settled), (vec![], Settled::Decided));
    // More attempts than slots: the later ones are scored but never committed.
    for a in 0..(MAX_ATTEMPTS as u32 + 2) {
        run(&mut h, 2, 1, a);
    }
    h.decided(2, 1, Choice::Base(MAX_ATTEMPTS as u32 + 1));
    assert_eq!(
        run(&mut h, 2, 2, 0).0,
        [(0, 0), (1, MAX_ATTEMPTS as u32 - 1)],
        "the last kept base attempt"
    );
}
