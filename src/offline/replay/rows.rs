//! A replayed result beside the live one: the row of an attempt, how the two compare
//! ([`Comparison`]: bit for bit but for when they ran, at a deadline, or only in what the SAFE
//! history carries after such a row), and where finished rows go ([`RowSink`]).

use ipc_schemas::*;

/// The attempt a row is about: source code, episode, step, attempt.
pub type RowKey = (u32, u64, u64, u32);

/// What a replayed result is, beside the live one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Comparison {
    /// Bit for bit the live result (publish time and compute times aside).
    Equal,
    /// Differs, and neither side ran out of time: a verdict that is not a function of its
    /// frames, or other models or thresholds.
    Differ,
    /// Differs, and one side was judged at its deadline: without some input, or scoring its
    /// SAFE features before the router's decision for the step before had arrived
    /// (`features_fallback`): timing, not frames.
    Timing,
    /// Differs only in what the SAFE history and the lift window carry from step to step (the
    /// SAFE score, its latched alarm, the triggers and reasons those set), later in an
    /// episode of the source where a `timing` row came first: that row's timing, carried on
    /// (one side's history advanced on other features there).
    AfterTiming,
    /// The log holds a live result and the replay made none (its frames are not in the log).
    LiveOnly,
    /// The replay made a result and the log holds no live one (no sidecar ran, or its result
    /// was lost).
    ReplayOnly,
}

impl Comparison {
    /// The name summaries and CSV rows use.
    pub fn as_str(self) -> &'static str {
        match self {
            Comparison::Equal => "equal",
            Comparison::Differ => "differ",
            Comparison::Timing => "timing",
            Comparison::AfterTiming => "after_timing",
            Comparison::LiveOnly => "live_only",
            Comparison::ReplayOnly => "replay_only",
        }
    }
}

/// An episode's labels, from its `episode` end frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EpisodeLabel {
    pub outcome: Option<Outcome>,
    pub judged_by: Option<Judge>,
    pub task_id: u32,
}

/// One attempt: the replayed result, the live one, its labels.
#[derive(Clone, Copy, Debug, Default)]
pub struct Row {
    pub replayed: Option<MonitorHeader>,
    pub live: Option<MonitorHeader>,
    /// The simulator's ground truth for the attempt, when the log has it.
    pub truth: Option<TruthHeader>,
    pub episode: EpisodeLabel,
    /// A `timing` row of the same source came earlier in the episode.
    pub after_timing: bool,
}

/// The (episode, source) of the last `timing` row compared: rows are handed over in episode,
/// source, step order, so the later rows of that pair carry its timing in their history.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct TimingCarry(Option<(u64, u32)>);

impl TimingCarry {
    /// `row`'s comparison (of the attempt `key`), `after_timing` set from the rows before it.
    pub(super) fn compare(&mut self, key: RowKey, row: &mut Row) -> Option<Comparison> {
        let (source, episode, ..) = key;
        row.after_timing = self.0 == Some((episode, source));
        let cmp = row.comparison()?;
        if cmp == Comparison::Timing {
            self.0 = Some((episode, source));
        }
        Some(cmp)
    }
}

/// What differs between two runs of the same frames: when they ran.
pub fn masked(m: &MonitorHeader) -> MonitorHeader {
    let mut m = *m;
    m.common.t_publish_ns = 0;
    m.compute_ns = [0; 4];
    m
}

/// [`masked`] without what the history carries from step to step: the SAFE score and alarm
/// and the lift window's median (seen only through the triggers and reasons it sets).
fn without_history(m: &MonitorHeader) -> MonitorHeader {
    let mut m = masked(m);
    m.safe_score = 0.0;
    m.safe_alarm = 0;
    m.triggers &= !(Trigger::SAFE | Trigger::ATTENTION);
    m.reasons &= !(Reason::SAFE_ALARM | Reason::ATTENTION_LOW);
    m
}

impl Row {
    /// The row's comparison; None when it has neither result.
    pub fn comparison(&self) -> Option<Comparison> {
        Some(match (&self.replayed, &self.live) {
            (Some(r), Some(l)) => {
                if bytemuck::bytes_of(&masked(r)) == bytemuck::bytes_of(&masked(l)) {
                    Comparison::Equal
                } else if (r.reasons | l.reasons)
                    & (Reason::DEADLINE_MISSED | Reason::MISSING_INPUT | Reason::FEATURES_FALLBACK)
                    != 0
                {
                    Comparison::Timing
                } else if self.after_timing
                    && bytemuck::bytes_of(&without_history(r))
                        == bytemuck::bytes_of(&without_history(l))
                {
                    Comparison::AfterTiming
                } else {
                    Comparison::Differ
                }
            }
            (None, Some(_)) => Comparison::LiveOnly,
            (Some(_), None) => Comparison::ReplayOnly,
            (None, None) => return None,
        })
    }
}

/// Where finished rows go.
pub trait RowSink {
    fn row(&mut self, key: RowKey, row: &Row) -> Result<(), String>;
    /// An `episode` frame of the log, as it comes (start and end).
    fn episode(&mut self, _h: &EpisodeHeader) -> Result<(), String> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(safe_score: f32, reasons: u32) -> MonitorHeader {
        MonitorHeader {
            safe_score,
            reasons,
            ..bytemuck::Zeroable::zeroed()
        }
    }

    #[test]
    fn a_row_compares_by_its_bits_and_names_the_comparison() {
        let row = |r: Option<MonitorHeader>, l: Option<MonitorHeader>| Row {
            replayed: r,
            live: l,
            ..Row::default()
        };
        let mut late = result(0.5, 0);
        late.common.t_publish_ns = 99;
        late.compute_ns = [1, 2, 3, 4];
        let cases = [
            (row(Some(result(0.5, 0)), Some(late)), Some("equal")),
            (
                row(Some(result(0.5, 0)), Some(result(0.6, 0))),
                Some("differ"),
            ),
            (
                row(
                    Some(result(0.5, 0)),
                    Some(result(0.6, Reason::FEATURES_FALLBACK)),
                ),
                Some("timing"),
            ),
            (
                row(
                    Some(result(0.5, Reason::DEADLINE_MISSED)),
                    Some(result(0.6, 0)),
                ),
                Some("timing"),
            ),
            (row(None, Some(result(0.5, 0))), Some("live_only")),
            (row(Some(result(0.5, 0)), None), Some("replay_only")),
            (row(None, None), None),
        ];
        for (r, want) in cases {
            assert_eq!(r.comparison().map(Comparison::as_str), want, "{r:?}");
        }
        // -0.0 and 0.0 are equal numbers and different results.
        let z = row(Some(result(0.0, 0)), Some(result(-0.0, 0)));
        assert_eq!(z.comparison(), Some(Comparison::Differ));
        // After a timing row of its episode, a row that differs only in what the history
        // carries is that timing; one that differs in anything else still differs.
        let after = |r: MonitorHeader, l: MonitorHeader| Row {
            after_timing: true,
            ..row(Some(r), Some(l))
        };
        let mut alarmed = result(0.9, Reason::SAFE_ALARM);
        (alarmed.safe_alarm, alarmed.triggers) = (1, Trigger::SAFE);
        let carried = after(result(0.5, 0), alarmed);
        assert_eq!(carried.comparison(), Some(Comparison::AfterTiming));
        assert_eq!(
            Row {
                after_timing: false,
                ..carried
            }
            .comparison(),
            Some(Comparison::Differ)
        );
        let mut moved = result(0.9, 0);
        moved.d_t = 1.0;
        let r = after(result(0.5, 0), moved);
        assert_eq!(r.comparison(), Some(Comparison::Differ));
        let r = after(result(0.5, 0), result(0.5, Reason::DISTANCE_HIGH));
        assert_eq!(r.comparison(), Some(Comparison::Differ));
    }

    /// Rows in hand-over order (episode, source, step): a timing row makes the later rows of
    /// its episode and source that differ only in the history `after_timing`, not those
    /// before it, of the other source or of the next episode.
    #[test]
    fn a_timing_row_carries_to_the_later_rows_of_its_episode_and_source_only() {
        let carried = || Row {
            replayed: Some(result(0.5, 0)),
            live: Some(result(0.6, 0)),
            ..Row::default()
        };
        let timing = Row {
            live: Some(result(0.6, Reason::FEATURES_FALLBACK)),
            ..carried()
        };
        // (source, episode, step, attempt), the row, what it must compare as.
        let rows = [
            ((0, 1, 0, 0), carried(), Comparison::Differ),
            ((0, 1, 1, 0), timing, Comparison::Timing),
            ((0, 1, 2, 0), carried(), Comparison::AfterTiming),
            ((0, 1, 3, 1), carried(), Comparison::AfterTiming),
            ((1, 1, 4, 0), carried(), Comparison::Differ),
            ((0, 2, 0, 0), carried(), Comparison::Differ),
            ((0, 2, 1, 0), timing, Comparison::Timing),
            ((0, 2, 2, 0), carried(), Comparison::AfterTiming),
        ];
        let mut t = TimingCarry::default();
        for (key, mut row, want) in rows {
            assert_eq!(t.compare(key, &mut row), Some(want), "{key:?}");
        }
        let mut empty = Row::default();
        assert_eq!(t.compare((0, 2, 3, 0), &mut empty), None);
    }
}
