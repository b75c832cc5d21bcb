//! Which steps may begin: only steps of the episode the operator started (and has not ended),
//! and only a step after the last one that began in that episode. So a step begins at most
//! once — an episode revisited after another, or a VLA whose step counter went back, cannot
//! get a second decision for a step — and no step runs without a known, operator-given
//! instruction.
//!
//! Data flow: `episode` start/end frames update the book; the state machine asks
//! [`Episodes::admits`] before a base attempt-0 chunk opens a step and records it with
//! [`Episodes::begin`]. The book is a fixed array of recent episodes (no allocation); an
//! episode id reused after [`BOOK`] other episodes have started is treated as new.

/// The episode the operator started.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeInfo {
    pub episode: u64,
    pub instruction_id: u64,
}

/// Recent episodes whose last step is remembered.
pub const BOOK: usize = 64;

/// The current episode and the last step begun in each recent episode.
#[derive(Clone, Debug)]
pub struct Episodes {
    current: Option<EpisodeInfo>,
    /// (episode, last step begun in it).
    last_steps: [Option<(u64, Option<u64>)>; BOOK],
    next: usize,
}

impl Default for Episodes {
    fn default() -> Self {
        Episodes {
            current: None,
            last_steps: [None; BOOK],
            next: 0,
        }
    }
}

impl Episodes {
    /// The operator started `info` (a restart of a known episode keeps its last step).
    pub fn start(&mut self, info: EpisodeInfo) {
        self.current = Some(info);
        if self.entry(info.episode).is_none() {
            self.last_steps[self.next] = Some((info.episode, None));
            self.next = (self.next + 1) % BOOK;
        }
    }

    /// The operator ended `episode`; true when it was the current one.
    pub fn end(&mut self, episode: u64) -> bool {
        let was = self.current.is_some_and(|c| c.episode == episode);
        if was {
            self.current = None;
        }
        was
    }

    pub fn current(&self) -> Option<EpisodeInfo> {
        self.current
    }

    /// The instruction of `episode` while it is the current one.
    pub fn instruction(&self, episode: u64) -> Option<u64> {
        self.current
            .filter(|c| c.episode == episode)
            .map(|c| c.instruction_id)
    }

    /// Whether step `step` of `episode` may begin now.
    pub fn admits(&self, episode: u64, step: u64) -> bool {
        self.current.is_some_and(|c| c.episode == episode)
            && self
                .entry(episode)
                .and_then(|(_, last)| last)
                .is_none_or(|last| step > last)
    }

    /// Step `step` of `episode` began.
    pub fn begin(&mut self, episode: u64, step: u64) {
        match self
            .last_steps
            .iter_mut()
            .flatten()
            .find(|(e, _)| *e == episode)
        {
            Some(entry) => entry.1 = Some(step),
            None => {
                self.last_steps[self.next] = Some((episode, Some(step)));
                self.next = (self.next + 1) % BOOK;
            }
        }
    }

    fn entry(&self, episode: u64) -> Option<(u64, Option<u64>)> {
        self.last_steps
            .iter()
            .flatten()
            .find(|(e, _)| *e == episode)
            .copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steps_begin_once_and_only_in_the_current_episode() {
        let mut e = Episodes::default();
        assert!(!e.admits(1, 0), "no episode started");
        e.start(EpisodeInfo {
            episode: 1,
            instruction_id: 4,
        });
        assert!(e.admits(1, 0) && !e.admits(2, 0));
        e.begin(1, 5);
        assert!(!e.admits(1, 5) && !e.admits(1, 3) && e.admits(1, 6));
        e.start(EpisodeInfo {
            episode: 2,
            instruction_id: 4,
        });
        assert!(!e.admits(1, 6), "episode 1 is no longer current");
        e.start(EpisodeInfo {
            episode: 1,
            instruction_id: 4,
        });
        assert!(
            !e.admits(1, 5) && e.admits(1, 6),
            "its last step is remembered"
        );
        assert!(e.end(1) && !e.admits(1, 6) && e.instruction(1).is_none());
    }
}
