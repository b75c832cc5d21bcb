//! Samples of a stream that does not know the VLA's steps — the robot controller's
//! `robot_state` — and the one rule that matches them to a step (docs/ARCHITECTURE.md): **the
//! latest sample captured at or before the step's `t_capture_ns`, if it is at most the tolerance
//! older**. The rule is the same live (sidecar, router), offline (`vigil attn-select`) and in
//! training (`vigil_tools.dataset`, a cross-language test holds them together), and its answer
//! depends only on the stream, never on when the samples happened to arrive: a match is final
//! only once the stream has passed the capture time (a sample at or after it has been filed);
//! before that, [`Timeline::at`] says [`Match::Pending`], and the caller waits for the next
//! sample or for its deadline. That waiting is what keeps a busy machine's verdicts equal to an
//! idle one's.
//!
//! Data flow: [`Timeline::push`] files samples in stream order into a fixed ring (every sample:
//! thinning would make the answer depend on which ones were kept); [`Timeline::at`] scans back
//! from the newest. Nothing allocates after [`Timeline::new`].

/// A sample with a time, CLOCK_MONOTONIC ns.
pub trait Timed: Copy {
    fn t_ns(&self) -> u64;
}

impl Timed for ipc_schemas::RobotStateHeader {
    fn t_ns(&self) -> u64 {
        self.common.t_capture_ns
    }
}

/// The default tolerance: a step whose latest robot state is older than this has none.
pub const TOLERANCE_NS: u64 = ipc_schemas::ROBOT_STATE_TOLERANCE_NS;

/// Most samples a timeline keeps (configuration checks keep real spans well below).
pub const MAX_SAMPLES: usize = 1 << 16;

/// Why no sample matches a capture time (both final).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoMatch {
    /// No sample at or before the capture time within the tolerance.
    Stale,
    /// The ring no longer reaches back to the capture time: more samples arrived since than
    /// it holds.
    Overrun,
    /// The stream had not passed the capture time when the answer was needed (a deadline):
    /// the sample that would match may not have been sent yet.
    Late,
}

impl NoMatch {
    /// The reject kind counters and logs use.
    pub fn kind(self) -> &'static str {
        match self {
            NoMatch::Stale => "no_robot_state",
            NoMatch::Overrun => "robot_state_overrun",
            NoMatch::Late => "robot_state_late",
        }
    }
}

/// What the stream says about one capture time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Match<T> {
    /// The sample the rule picks; final.
    Found(T),
    /// No sample can match; final.
    None(NoMatch),
    /// The stream has not passed the capture time yet: a later sample may still be the match.
    Pending,
}

/// Why a sample was not filed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refused {
    /// It claims a time more than the tolerance after now: it would be the match for ever.
    FromTheFuture,
    /// It is older than the newest sample filed: a stream is filed in its own order.
    OutOfOrder,
}

impl Refused {
    pub fn kind(self) -> &'static str {
        match self {
            Refused::FromTheFuture => "robot_state_from_the_future",
            Refused::OutOfOrder => "robot_state_out_of_order",
        }
    }
}

/// The latest samples of one stream, in its order.
#[derive(Clone, Debug)]
pub struct Timeline<T> {
    samples: Vec<T>,
    /// Where the next sample goes.
    head: usize,
    len: usize,
    /// Whether a sample was ever overwritten (the ring no longer starts at the stream's start).
    wrapped: bool,
    tolerance_ns: u64,
}

impl<T: Timed> Timeline<T> {
    /// A timeline of `capacity` samples (at least 1, at most [`MAX_SAMPLES`]) matching within
    /// `tolerance_ns`; `blank` fills the preallocated slots.
    pub fn new(capacity: usize, tolerance_ns: u64, blank: T) -> Timeline<T> {
        Timeline {
            samples: vec![blank; capacity.clamp(1, MAX_SAMPLES)],
            head: 0,
            len: 0,
            wrapped: false,
            tolerance_ns,
        }
    }

    pub fn capacity(&self) -> usize {
        self.samples.len()
    }

    pub fn tolerance_ns(&self) -> u64 {
        self.tolerance_ns
    }

    /// The k-th newest sample (0 = the newest).
    fn back(&self, k: usize) -> Option<&T> {
        let cap = self.samples.len();
        (k < self.len)
            .then(|| self.samples.get((self.head + cap - 1 - k) % cap))
            .flatten()
    }

    /// The newest sample filed.
    pub fn newest(&self) -> Option<T> {
        self.back(0).copied()
    }

    /// Files a sample that arrived at `now`.
    pub fn push(&mut self, s: T, now: u64) -> Result<(), Refused> {
        if s.t_ns() > now.saturating_add(self.tolerance_ns) {
            return Err(Refused::FromTheFuture);
        }
        if self.newest().is_some_and(|n| s.t_ns() < n.t_ns()) {
            return Err(Refused::OutOfOrder);
        }
        let cap = self.samples.len();
        if let Some(slot) = self.samples.get_mut(self.head) {
            *slot = s;
        }
        self.head = (self.head + 1) % cap;
        if self.len == cap {
            self.wrapped = true;
        }
        self.len = (self.len + 1).min(cap);
        Ok(())
    }

    /// The sample for capture time `t_ns`: the latest at or before it, at most the tolerance
    /// older; [`Match::Pending`] while no sample at or after `t_ns` has been filed.
    pub fn at(&self, t_ns: u64) -> Match<T> {
        match self.newest() {
            Some(n) if n.t_ns() >= t_ns => {}
            _ => return Match::Pending,
        }
        for k in 0..self.len {
            let Some(s) = self.back(k) else { break };
            if s.t_ns() <= t_ns {
                return if t_ns - s.t_ns() <= self.tolerance_ns {
                    Match::Found(*s)
                } else {
                    Match::None(NoMatch::Stale)
                };
            }
        }
        Match::None(if self.wrapped {
            NoMatch::Overrun
        } else {
            NoMatch::Stale
        })
    }

    /// [`Timeline::at`] once no more samples will come (a deadline passed): pending is stale.
    pub fn at_final(&self, t_ns: u64) -> Result<T, NoMatch> {
        match self.at(t_ns) {
            Match::Found(s) => Ok(s),
            Match::None(why) => Err(why),
            // A sample before t_ns may be the newest, but a later one (still at or before
            // t_ns) could have been on its way: using it would make the answer depend on time.
            Match::Pending => Err(NoMatch::Late),
        }
    }

    /// The newest sample, when it is within the tolerance of `now`; None when the stream's
    /// last report is stale (where a process needs the robot as it is now, not at a capture).
    pub fn current(&self, now: u64) -> Option<T> {
        self.newest()
            .filter(|r| r.t_ns().abs_diff(now) <= self.tolerance_ns)
    }

    /// Forgets every sample (a new run of the stream).
    pub fn clear(&mut self) {
        (self.head, self.len, self.wrapped) = (0, 0, false);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Copy, Debug, Default, PartialEq)]
    struct At(u64);

    impl Timed for At {
        fn t_ns(&self) -> u64 {
            self.0
        }
    }

    const MS: u64 = 1_000_000;

    #[test]
    fn the_latest_at_or_before_within_the_tolerance_and_only_once_the_stream_passed() {
        let mut tl = Timeline::new(16, 10 * MS, At::default());
        assert_eq!(tl.at(100 * MS), Match::Pending, "empty");
        tl.push(At(95 * MS), 95 * MS).unwrap();
        // Not final: a sample at 99 ms may still come and would be the match.
        assert_eq!(tl.at(100 * MS), Match::Pending);
        tl.push(At(99 * MS), 99 * MS).unwrap();
        assert_eq!(tl.at(100 * MS), Match::Pending);
        tl.push(At(100 * MS), 100 * MS).unwrap();
        assert_eq!(tl.at(100 * MS), Match::Found(At(100 * MS)), "equal counts");
        tl.push(At(103 * MS), 103 * MS).unwrap();
        assert_eq!(
            tl.at(102 * MS),
            Match::Found(At(100 * MS)),
            "never the nearer later one"
        );
        assert_eq!(tl.at(99 * MS + 1), Match::Found(At(99 * MS)));
        assert_eq!(
            tl.at(94 * MS),
            Match::None(NoMatch::Stale),
            "nothing before"
        );
        // 95 ms is the latest at or before 98 ms.
        assert_eq!(tl.at(98 * MS), Match::Found(At(95 * MS)));
        assert_eq!(
            tl.at_final(104 * MS),
            Err(NoMatch::Late),
            "pending at the end"
        );
        assert_eq!(tl.current(110 * MS), Some(At(103 * MS)));
        assert_eq!(tl.current(114 * MS), None, "stale now");
    }

    #[test]
    fn too_old_is_stale_and_a_ring_that_wrapped_says_so() {
        let mut tl = Timeline::new(4, 10 * MS, At::default());
        tl.push(At(0), 0).unwrap();
        tl.push(At(50 * MS), 50 * MS).unwrap();
        assert_eq!(tl.at(30 * MS), Match::None(NoMatch::Stale), "30 ms old");
        for k in 0..4 {
            tl.push(At((60 + k) * MS), (60 + k) * MS).unwrap();
        }
        assert_eq!(tl.at(55 * MS), Match::None(NoMatch::Overrun));
        assert_eq!(tl.at(61 * MS + 5), Match::Found(At(61 * MS)));
    }

    #[test]
    fn future_and_out_of_order_samples_are_refused() {
        let mut tl = Timeline::new(4, 10 * MS, At::default());
        assert_eq!(tl.push(At(30 * MS), 10 * MS), Err(Refused::FromTheFuture));
        tl.push(At(20 * MS), 20 * MS).unwrap();
        assert_eq!(tl.push(At(19 * MS), 21 * MS), Err(Refused::OutOfOrder));
        tl.push(At(20 * MS), 21 * MS).unwrap();
        assert_eq!(tl.newest(), Some(At(20 * MS)));
        tl.clear();
        assert_eq!(tl.at(20 * MS), Match::Pending);
    }

    /// The contract's golden cases, which the Python twin (`vigil_ipc.robot_state_match`, used
    /// for training labels) checks too.
    #[test]
    fn the_golden_cases_of_the_contract() {
        let g: serde_json::Value =
            serde_json::from_str(include_str!("../ipc-schemas/golden/robot_match.json"))
                .expect("golden json");
        let cases = g["cases"].as_array().expect("cases");
        assert!(cases.len() >= 3);
        for case in cases {
            let tol = case["tolerance_ns"].as_u64().expect("tolerance");
            let stream: Vec<u64> = case["stream"]
                .as_array()
                .expect("stream")
                .iter()
                .map(|v| v.as_u64().expect("u64"))
                .collect();
            let mut tl = Timeline::new(64, tol, At::default());
            for &t in &stream {
                tl.push(At(t), t).expect("in order");
            }
            for q in case["queries"].as_array().expect("queries") {
                let t = q["t"].as_u64().expect("t");
                let got = match tl.at_final(t) {
                    Ok(s) => Ok(stream.iter().rposition(|&x| x == s.0).expect("a sample")),
                    Err(NoMatch::Stale) => Err("stale"),
                    Err(NoMatch::Late) => Err("late"),
                    Err(NoMatch::Overrun) => Err("overrun"),
                };
                let want = match (q["match"].as_u64(), q["none"].as_str()) {
                    (Some(i), None) => Ok(i as usize),
                    (None, Some(why)) => Err(why),
                    _ => panic!("a query names a match or why none: {q}"),
                };
                assert_eq!(got, want, "{}: {q}", case["name"]);
            }
        }
    }

    /// The answer for a capture time, once final, is the same whatever else arrived before it
    /// was asked: the property the live sidecar's determinism rests on.
    #[test]
    fn a_final_answer_does_not_depend_on_how_far_the_stream_got() {
        let times: Vec<u64> = (0..200).map(|k| k * 3 * MS + (k % 7) * 100_000).collect();
        for q in (0..600 * MS).step_by(1_700_000) {
            let mut answers = Vec::new();
            let mut tl = Timeline::new(512, 10 * MS, At::default());
            for &t in &times {
                tl.push(At(t), t).unwrap();
                match tl.at(q) {
                    Match::Pending => {}
                    m => answers.push(m),
                }
            }
            assert!(answers.windows(2).all(|w| w[0] == w[1]), "{q}: {answers:?}");
        }
    }
}
