use std::collections::{HashMap as BTreeMap, HashSet as BTreeSet};

use proptest::prelude::*;

use super::*;

fn key(step: u64, attempt: u32) -> Key {
    Key {
        episode: 1,
        step,
        attempt,
        source: Source::Base,
    }
}

const ALL: u32 = 0b111;

/// Of attempts whose deadlines passed, the earliest deadline goes first, and of equal ones
/// the earliest step, whichever slot it holds.
#[test]
fn expired_attempts_come_earliest_deadline_then_earliest_step_first() {
    let mut j = Join::new(4, || 0u32);
    let opened = |f: Filed| match f {
        Filed::Opened(i) => i,
        other => panic!("{other:?}"),
    };
    let early = opened(j.file(key(9, 0), 0, ALL, 50, 0));
    let (s3, s2) = (key(3, 0), key(2, 0));
    let slot3 = opened(j.file(s3, 0, ALL, 100, 0));
    let slot2 = opened(j.file(s2, 0, ALL, 100, 0));
    assert!(slot3 < slot2, "the later step holds the lower slot");
    assert_eq!(j.expired(99), Some(early));
    j.close(early, Closed::Expired);
    assert_eq!(j.expired(99), None);
    assert_eq!(j.expired(100), Some(slot2));
    j.close(slot2, Closed::Expired);
    assert_eq!(j.expired(100), Some(slot3));
}

#[test]
fn an_attempt_completes_when_every_part_arrived_and_is_never_reopened() {
    let mut j = Join::new(4, || 0u32);
    let k = key(0, 0);
    let Filed::Opened(i) = j.file(k, 0, ALL, 100, 0) else {
        panic!("opens")
    };
    assert_eq!(j.missing(i), 0b110);
    assert_eq!(j.file(k, 1, ALL, 100, 1), Filed::Joined(i));
    assert_eq!(j.file(k, 1, ALL, 100, 2), Filed::Duplicate(i));
    assert!(!j.complete(i));
    assert_eq!(j.file(k, 2, ALL, 100, 3), Filed::Joined(i));
    assert!(j.complete(i));
    j.close(i, Closed::Complete);
    assert_eq!(j.file(k, 0, ALL, 100, 4), Filed::Late);
    // Another attempt of the same step is another key.
    assert!(matches!(
        j.file(key(0, 1), 0, ALL, 100, 5),
        Filed::Opened(_)
    ));
    assert_eq!(
        (j.counters.completed, j.counters.duplicates, j.counters.late),
        (1, 1, 1)
    );
}

#[test]
fn deadlines_expire_earliest_first_and_a_full_join_names_the_oldest() {
    let mut j = Join::new(2, || ());
    let Filed::Opened(a) = j.file(key(0, 0), 0, ALL, 50, 10) else {
        panic!()
    };
    let Filed::Opened(b) = j.file(key(1, 0), 0, ALL, 40, 20) else {
        panic!()
    };
    assert_eq!(j.next_deadline(), Some(40));
    assert_eq!(j.expired(39), None);
    assert_eq!(j.expired(45), Some(b));
    assert_eq!(j.file(key(2, 0), 0, ALL, 60, 30), Filed::Full(a));
    j.close(a, Closed::Evicted);
    assert!(matches!(
        j.file(key(2, 0), 0, ALL, 60, 30),
        Filed::Opened(_)
    ));
    assert_eq!(j.counters.evicted, 1);
}

#[test]
fn holes_count_steps_that_never_opened_and_a_late_step_takes_its_hole_back() {
    let mut j = Join::new(8, || ());
    for step in [0, 1, 4] {
        let Filed::Opened(i) = j.file(key(step, 0), 0, 1, 100, 0) else {
            panic!()
        };
        j.close(i, Closed::Complete);
    }
    assert_eq!(j.counters.holes, 2);
    let Filed::Opened(i) = j.file(key(3, 0), 0, 1, 100, 0) else {
        panic!()
    };
    j.close(i, Closed::Complete);
    assert_eq!(j.counters.holes, 1);
    // Re-runs are not steps: attempt 1 of step 4 fills nothing.
    assert!(matches!(j.file(key(4, 1), 0, 1, 100, 0), Filed::Opened(_)));
    assert_eq!(j.counters.holes, 1);
    // The stronger model answers only some steps.
    let strong = Key {
        source: Source::Strong,
        ..key(9, 1)
    };
    assert!(matches!(j.file(strong, 0, 1, 100, 0), Filed::Opened(_)));
    assert_eq!(j.counters.holes, 1);
    // Far behind the newest step is late, whatever the closed ring remembers.
    for step in 5..=80 {
        let Filed::Opened(i) = j.file(key(step, 0), 0, 1, 100, 0) else {
            panic!("{step}")
        };
        j.close(i, Closed::Complete);
    }
    assert_eq!(j.file(key(2, 0), 0, 1, 100, 0), Filed::Late);
    // Steps from outside are any u64: the largest opens, and the window arithmetic holds.
    assert!(matches!(
        j.file(key(u64::MAX, 0), 0, 1, 100, 0),
        Filed::Opened(_)
    ));
    assert_eq!(j.file(key(u64::MAX - 70, 0), 0, 1, 100, 0), Filed::Late);
}

#[derive(Clone, Debug)]
enum Event {
    Frame(Key, u8),
    Wait(u64),
}

fn event() -> impl Strategy<Value = Event> {
    prop_oneof![
        8 => (0u64..2, 0u64..8, 0u32..2, prop::bool::ANY, 0u8..3).prop_map(|(e, s, a, strong, p)| {
            Event::Frame(
                Key {
                    episode: e,
                    step: s,
                    attempt: a,
                    source: if strong { Source::Strong } else { Source::Base },
                },
                p,
            )
        }),
        1 => (1u64..30).prop_map(Event::Wait),
    ]
}

proptest! {
    /// Arbitrary arrival orders, duplicates and gaps, driven the way the sidecar drives the join:
    /// every attempt that any frame reached is closed exactly once; a complete close has every
    /// part, an expired one is past its deadline; duplicates are counted as such.
    #[test]
    fn every_attempt_is_closed_exactly_once(
        events in prop::collection::vec(event(), 0..300),
        capacity in 1usize..6,
    ) {
        const WAIT: u64 = 10;
        let mut j = Join::new(capacity, || ());
        let mut now = 0u64;
        let mut parts: BTreeMap<Key, BTreeSet<u8>> = BTreeMap::new();
        let mut closes: BTreeMap<Key, Closed> = BTreeMap::new();
        let mut deadline: BTreeMap<Key, u64> = BTreeMap::new();
        let mut duplicates = 0;
        let close = |j: &mut Join<()>, i: usize, how: Closed, now: u64,
                         closes: &mut BTreeMap<Key, Closed>, deadline: &BTreeMap<Key, u64>,
                         parts: &BTreeMap<Key, BTreeSet<u8>>| {
            let k = j.key(i).expect("an open slot");
            match how {
                Closed::Complete => prop_assert_eq!(parts[&k].len(), 3),
                Closed::Expired => prop_assert!(deadline[&k] <= now),
                Closed::Evicted => {}
            }
            prop_assert!(closes.insert(k, how).is_none(), "{:?} closed twice", k);
            j.close(i, how);
            Ok(())
        };
        for e in events {
            match e {
                Event::Wait(dt) => now += dt,
                Event::Frame(k, p) => {
                    let mut r = j.file(k, p, ALL, now + WAIT, now);
                    if let Filed::Full(i) = r {
                        close(&mut j, i, Closed::Evicted, now, &mut closes, &deadline, &parts)?;
                        r = j.file(k, p, ALL, now + WAIT, now);
                        prop_assert!(matches!(r, Filed::Opened(_)), "{:?}", r);
                    }
                    match r {
                        Filed::Opened(i) | Filed::Joined(i) => {
                            prop_assert!(!closes.contains_key(&k), "{:?} reopened", k);
                            if matches!(r, Filed::Opened(_)) {
                                deadline.insert(k, now + WAIT);
                            }
                            prop_assert!(parts.entry(k).or_default().insert(p));
                            if j.complete(i) {
                                close(&mut j, i, Closed::Complete, now, &mut closes, &deadline, &parts)?;
                            }
                        }
                        Filed::Duplicate(_) => {
                            duplicates += 1;
                            prop_assert!(parts[&k].contains(&p));
                        }
                        Filed::Late => prop_assert!(closes.contains_key(&k), "{:?} refused unseen", k),
                        Filed::Full(_) => prop_assert!(false, "full twice"),
                    }
                }
            }
            while let Some(i) = j.expired(now) {
                close(&mut j, i, Closed::Expired, now, &mut closes, &deadline, &parts)?;
            }
        }
        now += WAIT;
        while let Some(i) = j.expired(now) {
            close(&mut j, i, Closed::Expired, now, &mut closes, &deadline, &parts)?;
        }
        prop_assert_eq!(j.open(), 0);
        prop_assert_eq!(closes.len(), parts.len());
        prop_assert_eq!(j.counters.duplicates, duplicates);
        let c = j.counters;
        prop_assert_eq!(c.opened, c.completed + c.expired + c.evicted);
    }
}
