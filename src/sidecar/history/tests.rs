use super::*;

/// A state that is the list of (step, attempt) pairs it has consumed: what was committed is
/// then visible in the state itself.
type Trail = Vec<(u64, u32)>;

fn run(h: &mut History<Trail>, episode: u64, step: u64, attempt: u32) -> (Trail, Settled) {
    run_at(h, (episode, step, attempt), 100 * step + u64::from(attempt))
}

/// `run` with the attempt's features published at `t`.
fn run_at(
    h: &mut History<Trail>,
    (episode, step, attempt): (u64, u64, u32),
    t: u64,
) -> (Trail, Settled) {
    let (before, settled) = h.begin(episode, step);
    let before = before.clone();
    let mut next = before.clone();
    next.push((step, attempt));
    h.record(episode, step, attempt, t, &next);
    (before, settled)
}

/// A decision sent after every attempt `run` made of `step`.
fn decide(h: &mut History<Trail>, episode: u64, step: u64, choice: Choice) {
    h.decided(episode, step, choice, 100 * step + 99);
}

#[test]
fn the_approved_attempt_is_committed_and_a_rerun_does_not_advance_the_state_twice() {
    let mut h = History::new(Trail::new());
    run(&mut h, 1, 0, 0);
    decide(&mut h, 1, 0, Choice::Base(0));
    // Step 1 is tried three times; each attempt starts from the same state.
    for a in 0..3 {
        let (before, settled) = run(&mut h, 1, 1, a);
        assert_eq!(before, [(0, 0)]);
        assert_eq!(settled, Settled::Decided);
    }
    decide(&mut h, 1, 1, Choice::Base(1));
    let (before, settled) = run(&mut h, 1, 2, 0);
    assert_eq!(before, [(0, 0), (1, 1)]);
    assert_eq!(settled, Settled::Decided);
    // The command came from the stronger model: the step's last base attempt counts.
    run(&mut h, 1, 2, 1);
    decide(&mut h, 1, 2, Choice::Other);
    assert_eq!(run(&mut h, 1, 3, 0).0, [(0, 0), (1, 1), (2, 1)]);
    // A decision for a step already settled, or a stray old frame, changes nothing.
    decide(&mut h, 1, 1, Choice::Base(0));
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
    decide(&mut h, 7, 1, Choice::Base(0));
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
    decide(&mut h, 1, 0, Choice::Base(0));
    // Step 1's frames never gave features: begin, no record.
    h.begin(1, 1);
    decide(&mut h, 1, 1, Choice::Base(0));
    let (before, settled) = run(&mut h, 1, 2, 0);
    assert_eq!((before, settled), (vec![(0, 0)], Settled::Skipped));
    let (before, settled) = run(&mut h, 2, 0, 0);
    assert_eq!((before, settled), (vec![], Settled::Decided));
    // More attempts than slots: the later ones are scored but never committed.
    for a in 0..(MAX_ATTEMPTS as u32 + 2) {
        run(&mut h, 2, 1, a);
    }
    decide(&mut h, 2, 1, Choice::Base(MAX_ATTEMPTS as u32 + 1));
    assert_eq!(
        run(&mut h, 2, 2, 0).0,
        [(0, 0), (1, MAX_ATTEMPTS as u32 - 1)],
        "the last kept base attempt"
    );
}

#[test]
fn an_attempt_after_its_steps_decision_is_scored_from_the_state_before_the_step() {
    let mut h = History::new(Trail::new());
    run(&mut h, 1, 0, 0);
    decide(&mut h, 1, 0, Choice::Base(0));
    run(&mut h, 1, 1, 0);
    // The router stopped waiting for the re-run and took the command from elsewhere.
    decide(&mut h, 1, 1, Choice::Other);
    let (before, _) = run_at(&mut h, (1, 1, 1), 250);
    assert_eq!(before, [(0, 0)], "from before step 1, not after it");
    // The late attempt changed nothing: step 1 advanced on the attempt it had when decided.
    assert_eq!(run(&mut h, 1, 2, 0).0, [(0, 0), (1, 0)]);
}

#[test]
fn a_command_from_elsewhere_counts_the_last_base_attempt_published_before_the_decision() {
    // Whether a re-run's features are read before or after the decision, the same attempt
    // counts: the one published before the decision, once the next step begins.
    for read_after in [false, true] {
        let mut h = History::new(Trail::new());
        run(&mut h, 1, 0, 0);
        decide(&mut h, 1, 0, Choice::Base(0));
        run_at(&mut h, (1, 1, 0), 100);
        if read_after {
            h.decided(1, 1, Choice::Other, 150);
            run_at(&mut h, (1, 1, 1), 120);
        } else {
            run_at(&mut h, (1, 1, 1), 120);
            h.decided(1, 1, Choice::Other, 150);
        }
        // A re-run published after the decision does not count.
        run_at(&mut h, (1, 1, 2), 160);
        let (before, settled) = run(&mut h, 1, 2, 0);
        assert_eq!(before, [(0, 0), (1, 1)], "read after: {read_after}");
        assert_eq!(settled, Settled::Decided);
    }
}

#[test]
fn the_next_step_awaits_the_decision_only_while_a_router_decides() {
    let mut h = History::new(Trail::new());
    run(&mut h, 3, 0, 0);
    // No router seen yet: nothing to wait for (attempt 0 counts, flagged).
    assert!(!h.awaits_decision(3, 1));
    decide(&mut h, 3, 0, Choice::Base(0));
    run(&mut h, 3, 1, 0);
    assert!(h.awaits_decision(3, 2), "step 1 is undecided");
    assert!(
        !h.awaits_decision(3, 1),
        "a re-run of step 1 is scored from before it"
    );
    assert!(!h.awaits_decision(4, 0), "a new episode starts afresh");
    // A command from elsewhere settles on what was published before it: no wait.
    decide(&mut h, 3, 1, Choice::Other);
    assert!(!h.awaits_decision(3, 2));
    run(&mut h, 3, 2, 0);
    assert!(h.awaits_decision(3, 3));
    decide(&mut h, 3, 2, Choice::Base(0));
    assert!(!h.awaits_decision(3, 3));
    run(&mut h, 3, 3, 0);
    // The router left: the next step is settled without its decision, on the last base
    // attempt (a router was seen), flagged; a decision from a new router makes steps wait again.
    h.forget_router();
    assert!(!h.awaits_decision(3, 4));
    run(&mut h, 3, 3, 1);
    let (before, settled) = run(&mut h, 3, 4, 0);
    assert_eq!(before, [(0, 0), (1, 0), (2, 0), (3, 1)]);
    assert_eq!(settled, Settled::Fallback);
    decide(&mut h, 3, 4, Choice::Base(0));
    run(&mut h, 3, 5, 0);
    assert!(h.awaits_decision(3, 6));
}

#[test]
fn a_decision_before_its_features_is_applied_when_they_come() {
    let mut h = History::new(Trail::new());
    // The router decided step 0 (at its deadline) before its features were read.
    decide(&mut h, 2, 0, Choice::Base(0));
    run(&mut h, 2, 0, 0);
    assert!(!h.awaits_decision(2, 1), "step 0 was decided early");
    // The approval of a re-run whose features have not been read: committed when they are.
    run(&mut h, 2, 1, 0);
    decide(&mut h, 2, 1, Choice::Base(1));
    assert!(!h.awaits_decision(2, 2), "step 1 is decided");
    run(&mut h, 2, 1, 1);
    let (before, settled) = run(&mut h, 2, 2, 0);
    assert_eq!(before, [(0, 0), (1, 1)]);
    assert_eq!(settled, Settled::Decided);
    // A stray attempt of an older episode is scored afresh and changes nothing.
    let (before, settled) = run(&mut h, 1, 9, 0);
    assert_eq!((before, settled), (vec![], Settled::Skipped));
    assert_eq!(h.begin(2, 2).0, &[(0, 0), (1, 1)]);
}
