//! The `context` frames an attempt is judged with: the episode's decoding block, cameras and
//! target masks. A context belongs to an episode, and the one that applies to a step is **the
//! latest context of the step's episode stamped at or before the step's `t_capture_ns`** —
//! a rule over the frames, not over their arrival, so the next episode's context arriving just
//! before an episode's last step is judged changes nothing, and a context sent on change
//! applies from the capture it was stamped for. A few contexts are kept (the episode under way,
//! the one before it, changes), each with its masks, in buffers sized at start-up.

use ipc_schemas::ContextHeader;

/// Contexts kept: the current episode's, the previous one's, and room for changes.
pub const KEPT: usize = 4;

struct Entry {
    header: Option<ContextHeader>,
    masks: Vec<u8>,
    /// Arrival order, so equal stamps resolve to the later frame.
    seq: u64,
}

/// The latest contexts, by episode.
pub struct Contexts {
    entries: Vec<Entry>,
    next_seq: u64,
}

/// Why a context was not kept.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MasksTooLarge;

impl Contexts {
    /// Room for [`KEPT`] contexts with masks of up to `max_masks` bytes each.
    pub fn new(max_masks: usize) -> Contexts {
        Contexts {
            entries: (0..KEPT)
                .map(|_| Entry {
                    header: None,
                    masks: Vec::with_capacity(max_masks),
                    seq: 0,
                })
                .collect(),
            next_seq: 1,
        }
    }

    /// Keeps `h` with its target masks, in place of the oldest context kept.
    pub fn put(&mut self, h: &ContextHeader, masks: &[u8]) -> Result<(), MasksTooLarge> {
        let Some(e) = self.entries.iter_mut().min_by_key(|e| e.seq) else {
            return Err(MasksTooLarge);
        };
        if masks.len() > e.masks.capacity() {
            return Err(MasksTooLarge);
        }
        e.masks.clear();
        e.masks.extend_from_slice(masks);
        e.header = Some(*h);
        e.seq = self.next_seq;
        self.next_seq += 1;
        Ok(())
    }

    /// The context that applies to a capture at `t_capture_ns` of `episode`, with its masks
    /// (empty: none).
    pub fn at(&self, episode: u64, t_capture_ns: u64) -> Option<(&ContextHeader, &[u8])> {
        self.entries
            .iter()
            .filter_map(|e| e.header.as_ref().map(|h| (h, e)))
            .filter(|(h, _)| h.common.episode == episode && h.common.t_capture_ns <= t_capture_ns)
            .max_by_key(|(h, e)| (h.common.t_capture_ns, e.seq))
            .map(|(h, e)| (h, e.masks.as_slice()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ctx(episode: u64, t: u64, tag: u32) -> ContextHeader {
        let mut h = ContextHeader::default();
        h.common.episode = episode;
        h.common.t_capture_ns = t;
        h.n_cameras = tag;
        h
    }

    #[test]
    fn the_latest_of_the_episode_stamped_at_or_before_the_capture() {
        let mut c = Contexts::new(4);
        assert!(c.at(1, 100).is_none());
        c.put(&ctx(1, 10, 1), &[1]).unwrap();
        c.put(&ctx(1, 50, 2), &[]).unwrap();
        assert_eq!(
            c.at(1, 49).map(|(h, m)| (h.n_cameras, m.len())),
            Some((1, 1))
        );
        assert_eq!(c.at(1, 50).map(|(h, _)| h.n_cameras), Some(2));
        assert!(c.at(1, 9).is_none(), "stamped after the capture");
        // The next episode's context changes nothing for this one.
        c.put(&ctx(2, 60, 3), &[]).unwrap();
        assert_eq!(c.at(1, 70).map(|(h, _)| h.n_cameras), Some(2));
        assert_eq!(c.at(2, 70).map(|(h, _)| h.n_cameras), Some(3));
        // Equal stamps: the later frame.
        c.put(&ctx(2, 60, 4), &[]).unwrap();
        assert_eq!(c.at(2, 70).map(|(h, _)| h.n_cameras), Some(4));
        // The oldest goes first.
        c.put(&ctx(3, 80, 5), &[]).unwrap();
        assert!(
            c.at(1, 49).is_none(),
            "episode 1's first context was the oldest"
        );
        assert_eq!(c.put(&ctx(3, 90, 6), &[0; 5]), Err(MasksTooLarge));
    }
}
