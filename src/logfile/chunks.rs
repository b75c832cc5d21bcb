//! The indexed read's copy-free path. A complete log whose chunks are all uncompressed and
//! whose log-time ranges do not overlap — what vigil's recorder writes with `--compression none`,
//! the default for tensors — is read chunk by chunk in log-time order: each chunk's records are
//! read from the file once, into one reused buffer, and its messages are handed to the visitor
//! where they lie, in log-time order (sorted within the chunk when they are not, by log time then
//! file position, as the `mcap` crate's indexed reader orders them). That reader copies every
//! chunk a second time into a slot of its own — 28 % of an openvla attention replay's time
//! (measured, perf/README.md) — and still reads every other file: compressed or overlapping
//! chunks.

use mcap::records::{op, ChunkIndex};
use mcap::{McapError, McapResult};

/// The chunks in reading order when every one can take the copy-free path: uncompressed, and
/// each chunk's messages all at or after the previous chunk's (at the same time only when it
/// also lies after it in the file, so that the order is the indexed reader's).
pub(super) fn plain_order(chunks: &[ChunkIndex]) -> Option<Vec<&ChunkIndex>> {
    if chunks.iter().any(|c| !c.compression.is_empty()) {
        return None;
    }
    let mut order: Vec<&ChunkIndex> = chunks.iter().collect();
    order.sort_by_key(|c| (c.message_start_time, c.chunk_start_offset));
    let apart = |a: &ChunkIndex, b: &ChunkIndex| {
        a.message_end_time < b.message_start_time
            || (a.message_end_time == b.message_start_time
                && a.chunk_start_offset < b.chunk_start_offset)
    };
    order.windows(2).all(|w| apart(w[0], w[1])).then_some(order)
}

/// A message record of a chunk: its log time and where its body lies in the chunk's records.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Slot {
    log_time: u64,
    pub at: usize,
    pub len: usize,
}

/// Bytes of a message record's header before its data: channel id, sequence, log and publish
/// time.
const MESSAGE_HEADER: usize = 2 + 4 + 8 + 8;

/// Finds the message records of an uncompressed chunk's `records` into `slots` (cleared first),
/// in log-time order, file order among equal times. A record longer than `limit` or than what
/// is left of the chunk is an error, as in the `mcap` crate's reader.
pub(super) fn index(records: &[u8], limit: usize, slots: &mut Vec<Slot>) -> McapResult<()> {
    slots.clear();
    let (mut at, mut sorted, mut latest) = (0usize, true, 0u64);
    while at < records.len() {
        let rest = &records[at..];
        let Some((&[opcode], rest)) = rest.split_first_chunk::<1>() else {
            return Err(McapError::UnexpectedEoc);
        };
        let Some((&len, rest)) = rest.split_first_chunk::<8>() else {
            return Err(McapError::UnexpectedEoc);
        };
        let len = u64::from_le_bytes(len);
        let body_len = usize::try_from(len)
            .ok()
            .filter(|&l| l <= limit)
            .ok_or(McapError::RecordTooLarge { opcode, len })?;
        let body = rest.get(..body_len).ok_or(McapError::UnexpectedEoc)?;
        if opcode == op::MESSAGE {
            let log_time = body
                .get(6..14)
                .and_then(|b| <[u8; 8]>::try_from(b).ok())
                .filter(|_| body.len() >= MESSAGE_HEADER)
                .map(u64::from_le_bytes)
                .ok_or(McapError::UnexpectedEoc)?;
            sorted &= log_time >= latest;
            latest = latest.max(log_time);
            slots.push(Slot {
                log_time,
                at: at + 9,
                len: body_len,
            });
        }
        at += 9 + body_len;
    }
    if !sorted {
        slots.sort_by_key(|s| (s.log_time, s.at));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(opcode: u8, body: &[u8]) -> Vec<u8> {
        [&[opcode], &(body.len() as u64).to_le_bytes()[..], body].concat()
    }

    fn message(log_time: u64, data: &[u8]) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&1u16.to_le_bytes());
        b.extend_from_slice(&7u32.to_le_bytes());
        b.extend_from_slice(&log_time.to_le_bytes());
        b.extend_from_slice(&0u64.to_le_bytes());
        b.extend_from_slice(data);
        record(op::MESSAGE, &b)
    }

    fn times(records: &[u8]) -> Vec<(u64, usize)> {
        let mut slots = Vec::new();
        index(records, 1 << 20, &mut slots).expect("index");
        slots.iter().map(|s| (s.log_time, s.at)).collect()
    }

    #[test]
    fn messages_come_in_log_time_order_then_file_order_and_other_records_are_skipped() {
        let (a, b, c, d) = (
            message(5, b"a"),
            message(3, b"bb"),
            message(5, b"c"),
            message(9, b""),
        );
        let other = record(op::MESSAGE_INDEX, &[0; 10]);
        let records = [a.clone(), other.clone(), b.clone(), c.clone(), d].concat();
        let at = |n: usize| n + 9;
        let (pa, pb) = (at(0), at(a.len() + other.len()));
        let pc = at(a.len() + other.len() + b.len());
        let pd = pc + c.len();
        assert_eq!(times(&records), [(3, pb), (5, pa), (5, pc), (9, pd)]);
        // The slot is the body: header and data, as `mcap::parse_record` takes it.
        let mut slots = Vec::new();
        index(&records, 1 << 20, &mut slots).expect("index");
        assert_eq!(slots[0].len, MESSAGE_HEADER + 2);
        assert_eq!(&records[pb + MESSAGE_HEADER..pb + slots[0].len], b"bb");
    }

    #[test]
    fn a_record_past_the_chunk_or_the_limit_or_a_short_message_is_an_error() {
        let m = message(1, b"abc");
        assert!(matches!(
            index(&m[..m.len() - 1], 1 << 20, &mut Vec::new()),
            Err(McapError::UnexpectedEoc)
        ));
        assert!(matches!(
            index(&m, 8, &mut Vec::new()),
            Err(McapError::RecordTooLarge { .. })
        ));
        let short = record(op::MESSAGE, &[0; 13]);
        assert!(matches!(
            index(&short, 1 << 20, &mut Vec::new()),
            Err(McapError::UnexpectedEoc)
        ));
        assert!(matches!(
            index(&[op::MESSAGE, 1, 0], 1 << 20, &mut Vec::new()),
            Err(McapError::UnexpectedEoc)
        ));
    }

    fn chunk(start: u64, end: u64, offset: u64, compression: &str) -> ChunkIndex {
        ChunkIndex {
            message_start_time: start,
            message_end_time: end,
            chunk_start_offset: offset,
            chunk_length: 0,
            message_index_offsets: Default::default(),
            message_index_length: 0,
            compression: compression.into(),
            compressed_size: 0,
            uncompressed_size: 0,
        }
    }

    #[test]
    fn only_uncompressed_chunks_that_do_not_overlap_take_the_copy_free_path() {
        let offsets = |v: Option<Vec<&ChunkIndex>>| {
            v.map(|v| v.iter().map(|c| c.chunk_start_offset).collect::<Vec<_>>())
        };
        let apart = [
            chunk(20, 29, 200, ""),
            chunk(0, 9, 100, ""),
            chunk(10, 20, 150, ""),
        ];
        assert_eq!(offsets(plain_order(&apart)), Some(vec![100, 150, 200]));
        let overlap = [chunk(0, 10, 100, ""), chunk(5, 20, 200, "")];
        assert_eq!(offsets(plain_order(&overlap)), None);
        // Sharing a time, the later chunk in the file must come later.
        let tie_back = [chunk(0, 10, 200, ""), chunk(10, 20, 100, "")];
        assert_eq!(offsets(plain_order(&tie_back)), None);
        let lz4 = [chunk(0, 9, 100, "lz4")];
        assert_eq!(offsets(plain_order(&lz4)), None);
        assert_eq!(offsets(plain_order(&[])), Some(vec![]));
    }

    /// A message as a read hands it over: topic, sequence, log and publish time, data.
    type Row = (String, u32, u64, u64, Vec<u8>);

    #[derive(Default)]
    struct Seen(Vec<Row>);

    /// A file's log times per chunk, its compression, and whether it takes the copy-free path.
    type Case<'a> = (&'a str, &'a [&'a [u64]], Option<mcap::Compression>, bool);

    impl crate::logfile::reader::Visitor for Seen {
        fn message(
            &mut self,
            c: &crate::logfile::reader::ChannelInfo,
            m: crate::logfile::reader::MessageMeta,
            data: &[u8],
        ) -> Result<(), String> {
            let row = (
                c.topic.clone(),
                m.sequence,
                m.log_time,
                m.publish_time,
                data.to_vec(),
            );
            self.0.push(row);
            Ok(())
        }
    }

    /// An uncompressed MCAP of `chunks` (each a list of log times), one chunk each, messages
    /// alternating between two channels.
    fn write(path: &std::path::Path, chunks: &[&[u64]], compression: Option<mcap::Compression>) {
        let file = std::io::BufWriter::new(std::fs::File::create(path).expect("create"));
        let mut w = mcap::WriteOptions::new()
            .compression(compression)
            .chunk_size(None)
            .create(file)
            .expect("writer");
        let ids: Vec<u16> = ["/a", "/b"]
            .iter()
            .map(|t| {
                w.add_channel(0, t, "raw", &Default::default())
                    .expect("channel")
            })
            .collect();
        let mut n = 0u32;
        for times in chunks {
            for &t in *times {
                let header = mcap::records::MessageHeader {
                    channel_id: ids[n as usize % 2],
                    sequence: n,
                    log_time: t,
                    publish_time: t + 1,
                };
                let data: Vec<u8> = (0..(n % 5) * 3).map(|i| (i + n) as u8).collect();
                w.write_to_known_channel(&header, &data).expect("message");
                n += 1;
            }
            w.flush().expect("end the chunk");
        }
        w.finish().expect("finish");
    }

    fn read(path: &std::path::Path, copy_free: bool) -> (bool, Vec<Row>) {
        let mut r = crate::logfile::reader::LogReader::open(path).expect("open");
        if !copy_free {
            r = r.through_mcap_reader();
        }
        let took = r.copy_free_path();
        let mut seen = Seen::default();
        let report = r.read(&mut seen).expect("read");
        assert!(report.indexed && report.messages == seen.0.len() as u64);
        (took, seen.0)
    }

    #[test]
    fn the_copy_free_read_hands_over_what_the_mcap_reader_does_in_its_order() {
        let dir = std::env::temp_dir().join(format!("vigil-chunks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        // Apart, out of order inside a chunk, ties inside and across chunks, an empty chunk;
        // then overlapping chunks and compressed ones, which the mcap reader reads.
        let cases: [Case; 3] = [
            (
                "apart",
                &[&[1, 4, 2, 2, 4], &[], &[4, 9, 7, 7], &[12, 11, 30]],
                None,
                true,
            ),
            ("overlap", &[&[1, 8, 3], &[2, 9, 5]], None, false),
            (
                "lz4",
                &[&[1, 3, 2], &[5, 4]],
                Some(mcap::Compression::Lz4),
                false,
            ),
        ];
        for (name, chunks, compression, plain) in cases {
            let path = dir.join(format!("{name}.mcap"));
            write(&path, chunks, compression);
            let (took, fast) = read(&path, true);
            let (_, reference) = read(&path, false);
            assert_eq!(took, plain, "{name}: the path taken");
            let total: usize = chunks.iter().map(|c| c.len()).sum();
            assert_eq!(reference.len(), total, "{name}");
            assert_eq!(fast, reference, "{name}");
            let times: Vec<u64> = fast.iter().map(|m| m.2).collect();
            assert!(times.windows(2).all(|w| w[0] <= w[1]), "{name}: {times:?}");
        }
        std::fs::remove_dir_all(&dir).ok();
    }
}
