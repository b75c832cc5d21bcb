//! Which attempt's features advance an episode's SAFE state (docs/MONITORS.md §3). The SAFE heads
//! keep history — the LSTM its (h, c), the MLP its running sum of p — and a step may be tried
//! several times (re-runs, the stronger model), so each attempt is scored from the state *before*
//! its step and only one attempt per step is committed into the history: the base-VLA attempt the
//! router approved; when the step's command came from another stage or source, the step's last
//! base-VLA attempt; with no router at all, attempt 0, and the result says so
//! (`features_fallback`).
//!
//! Data flow: [`History::begin`] gives the state to score an attempt from (settling the step
//! before it if no decision came), [`History::record`] keeps the state that attempt would lead
//! to, and [`History::decided`] — on the router's `decision` for the step — commits the chosen
//! one; [`History::awaits_decision`] tells the monitor to hold the next step's scores until
//! that decision comes (or their deadline). A new episode starts from the initial state. States are copied with `clone_from`, so a
//! state type that owns buffers reuses them: nothing allocates per step after warm-up.

/// Attempts per step whose next state is kept; later attempts are scored but cannot be
/// committed (the router's hierarchy uses a handful).
pub const MAX_ATTEMPTS: usize = 8;

/// Decisions kept for steps not begun yet (a sidecar this many steps behind the router).
const MAX_EARLY: usize = 16;

/// How the state before a step was settled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Settled {
    /// The router named the attempt (or the step is the episode's first).
    Decided,
    /// No decision came before the next step: attempt 0 (no router seen yet) or the step's
    /// last base attempt (a router was seen, its decision is missing).
    Fallback,
    /// No base attempt of the step was kept: the history skipped the step.
    Skipped,
}

/// What the router decided for a step, as far as the history needs it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Choice {
    /// The base VLA's attempt `n` was approved.
    Base(u32),
    /// The command came from another stage or source.
    Other,
}

/// How a step is settled: by the router's choice, or (a command from elsewhere) on the last
/// base attempt published by the decision's time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Pick {
    Decided(Choice),
    PublishedBy(u64),
}

/// One episode's SAFE history over states `S`.
pub struct History<S> {
    initial: S,
    committed: S,
    /// The state the newest step's attempts are scored from: `committed` until the step is
    /// settled, then still the state before it, for attempts that arrive after their step's
    /// decision (a re-run the router stopped waiting for).
    before: S,
    episode: Option<u64>,
    /// The newest step begun.
    newest: u64,
    /// Whether the newest step still waits for its decision.
    pending: bool,
    /// Kept next states of the pending step's base attempts, by slot; `None` = free.
    kept: [Option<u32>; MAX_ATTEMPTS],
    /// When each kept attempt's features were published (`t_publish_ns` of their frame).
    kept_at: [u64; MAX_ATTEMPTS],
    /// The pending step's decision, when it cannot be applied yet: a command from elsewhere
    /// (settled when the next step begins, on the last base attempt published before it), or
    /// an approved attempt whose features have not been read yet (settled when they are).
    decision: Option<Pick>,
    /// Decisions for steps not begun yet (the router may decide a step at its deadline, before
    /// the sidecar has read the step's features), applied when their step begins.
    early: [Option<(u64, u64, Pick)>; MAX_EARLY],
    states: Vec<S>,
    router_seen: bool,
    /// A router decides: attempts wait for the decision of the step before theirs.
    router_live: bool,
    settled: Settled,
}

impl<S: Clone> History<S> {
    pub fn new(initial: S) -> History<S> {
        History {
            committed: initial.clone(),
            before: initial.clone(),
            states: (0..MAX_ATTEMPTS).map(|_| initial.clone()).collect(),
            initial,
            episode: None,
            newest: 0,
            pending: false,
            kept: [None; MAX_ATTEMPTS],
            kept_at: [0; MAX_ATTEMPTS],
            decision: None,
            early: [None; MAX_EARLY],
            router_seen: false,
            router_live: false,
            settled: Settled::Decided,
        }
    }

    /// The state to score an attempt of (`episode`, `step`) from, and how the step before it
    /// was settled. An attempt of the newest step is scored from the state before that step,
    /// also after the step's decision (it then changes nothing); a step older than the newest
    /// (a stray frame) is scored from the history as it stands and changes nothing; one of an
    /// older episode, from the initial state (that episode's history is gone), flagged.
    pub fn begin(&mut self, episode: u64, step: u64) -> (&S, Settled) {
        if self.episode.is_some_and(|e| episode < e) {
            return (&self.initial, Settled::Skipped);
        }
        if self.episode != Some(episode) {
            self.committed.clone_from(&self.initial);
            self.before.clone_from(&self.initial);
            self.episode = Some(episode);
            self.kept = [None; MAX_ATTEMPTS];
            self.settled = Settled::Decided;
            self.open(episode, step);
        } else if step > self.newest {
            if self.pending {
                let choice = self.decision.take();
                self.settle(choice);
            }
            self.before.clone_from(&self.committed);
            self.open(episode, step);
        } else if step == self.newest {
            return (&self.before, self.settled);
        }
        (&self.committed, self.settled)
    }

    /// Whether scoring an attempt of (`episode`, `step`) now would settle the step before it
    /// without the router's decision: a router has been seen and has not yet decided the
    /// newest step, which `step` follows. The monitor then holds the attempt's score until the
    /// decision comes or the attempt's deadline passes, so which attempt the history advanced
    /// on depends on the frames, not on whether the decision was read before the next step's
    /// features (the router sends it before the command the next step follows, but the VLA may
    /// publish that step before the sidecar reads it, or without waiting for a command).
    pub fn awaits_decision(&self, episode: u64, step: u64) -> bool {
        self.router_live
            && self.pending
            && self.decision.is_none()
            && self.episode == Some(episode)
            && step > self.newest
    }

    /// The router's decisions stopped (its publisher left or died): steps are settled without
    /// waiting for them, on the step's last base attempt, flagged.
    pub fn forget_router(&mut self) {
        self.router_live = false;
    }

    fn is_pending(&self, episode: u64, step: u64) -> bool {
        self.pending && self.episode == Some(episode) && self.newest == step
    }

    /// (`episode`, `step`) becomes the newest step, waiting for its decision unless it came
    /// early.
    fn open(&mut self, episode: u64, step: u64) {
        self.newest = step;
        self.pending = true;
        self.decision = None;
        for e in &mut self.early {
            match *e {
                Some((ep, st, pick)) if (ep, st) == (episode, step) => {
                    self.decision = Some(pick);
                    *e = None;
                }
                // Decisions for steps the history has passed can no longer apply.
                Some((ep, st, _)) if (ep, st) < (episode, step) => *e = None,
                _ => {}
            }
        }
    }

    /// Whether (`episode`, `step`) is after every step the history has begun.
    fn is_ahead(&self, episode: u64, step: u64) -> bool {
        match self.episode {
            Some(e) => (episode, step) > (e, self.newest),
            None => true,
        }
    }

    /// Keeps the state base attempt `attempt` of the pending step leads to; its features were
    /// published at `published_ns`.
    pub fn record(&mut self, episode: u64, step: u64, attempt: u32, published_ns: u64, next: &S) {
        if !self.is_pending(episode, step) {
            return;
        }
        let slot = self
            .kept
            .iter()
            .position(|k| *k == Some(attempt))
            .or_else(|| self.kept.iter().position(Option::is_none));
        if let Some(i) = slot {
            self.kept[i] = Some(attempt);
            self.kept_at[i] = published_ns;
            self.states[i].clone_from(next);
        }
        if self.decision == Some(Pick::Decided(Choice::Base(attempt))) {
            let approved = self.decision.take();
            self.settle(approved);
            self.pending = false;
        }
    }

    /// The router's decision for (`episode`, `step`), sent at `decided_ns`: commits the
    /// attempt the rule names. An approval names its attempt and commits it at once; a command
    /// from elsewhere commits the step's last base attempt *published* before the decision,
    /// when the next step begins — by then every such attempt's features have arrived (one
    /// service delivers in order), so which attempt counts depends on the frames, not on
    /// whether a re-run's features were read before or after the decision. An approval of an
    /// attempt whose features have not been read yet commits it when they are (or, if they
    /// never come, as the next step begins); a decision for a step not begun yet waits for it;
    /// one for a step already passed or decided changes nothing.
    pub fn decided(&mut self, episode: u64, step: u64, choice: Choice, decided_ns: u64) {
        self.router_seen = true;
        self.router_live = true;
        let pick = match choice {
            Choice::Base(_) => Pick::Decided(choice),
            Choice::Other => Pick::PublishedBy(decided_ns),
        };
        if self.is_pending(episode, step) {
            match choice {
                Choice::Base(a) if self.kept.contains(&Some(a)) => {
                    self.settle(Some(pick));
                    self.pending = false;
                }
                _ => self.decision = Some(pick),
            }
        } else if self.is_ahead(episode, step) {
            let key = |e: &Option<(u64, u64, Pick)>| e.map(|(ep, st, _)| (ep, st));
            let at = self
                .early
                .iter()
                .position(|e| key(e) == Some((episode, step)))
                .or_else(|| self.early.iter().position(Option::is_none))
                .or_else(|| (0..MAX_EARLY).min_by_key(|&i| key(&self.early[i])));
            if let Some(i) = at {
                self.early[i] = Some((episode, step, pick));
            }
        }
    }

    fn settle(&mut self, choice: Option<Pick>) {
        let by_attempt =
            |want: u32, kept: &[Option<u32>]| kept.iter().position(|k| *k == Some(want));
        let last_base = self
            .kept
            .iter()
            .enumerate()
            .filter_map(|(i, k)| k.map(|a| (a, i)))
            .max()
            .map(|(_, i)| i);
        let (slot, how) = match choice {
            Some(Pick::Decided(Choice::Base(a))) => {
                (by_attempt(a, &self.kept).or(last_base), Settled::Decided)
            }
            Some(Pick::Decided(Choice::Other)) => (last_base, Settled::Decided),
            Some(Pick::PublishedBy(t)) => {
                let before = self
                    .kept
                    .iter()
                    .zip(&self.kept_at)
                    .enumerate()
                    .filter_map(|(i, (k, &at))| k.filter(|_| at <= t).map(|a| (a, i)))
                    .max()
                    .map(|(_, i)| i);
                (before, Settled::Decided)
            }
            None if self.router_seen => (last_base, Settled::Fallback),
            None => (by_attempt(0, &self.kept), Settled::Fallback),
        };
        match slot {
            Some(i) => {
                self.committed.clone_from(&self.states[i]);
                self.settled = how;
            }
            None => self.settled = Settled::Skipped,
        }
        self.kept = [None; MAX_ATTEMPTS];
    }
}

#[cfg(test)]
mod tests;
