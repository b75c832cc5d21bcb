//! Reading logs back: streamed, in log-time order through the index when the file is complete,
//! record by record in file order when a killed writer left no summary.
//!
//! [`LogReader::read`] calls a [`Visitor`] with metadata, attachments and channels before the
//! messages that use them, then with every message. A file without a summary (or with a
//! damaged one) is read linearly up to the first unreadable record, and the report says where
//! and why it stopped. Every channel that names an ipc-schemas type is checked against this
//! build's contract, and a mismatch is an error, never a silent misread. [`recover`] rewrites
//! whatever is readable into a complete, indexed file.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ipc_schemas::{Signal, SCHEMA_VERSION};
use mcap::sans_io::indexed_reader::{IndexedReadEvent, IndexedReader, IndexedReaderOptions};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::sans_io::summary_reader::{SummaryReadEvent, SummaryReader, SummaryReaderOptions};
use mcap::{McapError, Summary};

use super::{chunks, meta, LOG_FORMAT};

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// Largest record the reader accepts (a garbage length must not allocate gigabytes).
const RECORD_LIMIT: usize = 1 << 30;
/// LZ4 expands at most ~255×: no record, compressed or not, decodes to more than this many
/// times the file's size.
const MAX_EXPANSION: u64 = 256;

/// The record length limit for a file of `size` bytes: lengths are read from the file itself,
/// so a garbage length in a small file must not make the reader allocate (and zero) up to
/// [`RECORD_LIMIT`], which a robot computer without overcommit cannot give.
fn length_limit(size: u64) -> usize {
    usize::try_from(size.saturating_mul(MAX_EXPANSION))
        .map_or(RECORD_LIMIT, |l| l.min(RECORD_LIMIT))
}

/// Why a log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("{path} is not an MCAP file (bad magic)")]
    NotMcap { path: PathBuf },
    #[error("{path}: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("{path}: channel {topic} carries {key} = {found:?}; this vigil reads {expected:?}")]
    Contract {
        path: PathBuf,
        topic: String,
        key: &'static str,
        found: String,
        expected: String,
    },
    #[error("{path}: message on unknown channel id {id}")]
    UnknownChannel { path: PathBuf, id: u16 },
    #[error("{0}")]
    Visitor(String),
}

/// A channel of a log, with its schema.
#[derive(Debug, Clone)]
pub struct ChannelInfo {
    pub id: u16,
    pub topic: String,
    pub message_encoding: String,
    pub schema_name: String,
    pub schema_encoding: String,
    pub schema_data: Arc<[u8]>,
    pub metadata: BTreeMap<String, String>,
    /// The signal, for frame-derived channels of vigil's own logs.
    pub signal: Option<Signal>,
}

/// A message's record fields.
#[derive(Debug, Clone, Copy)]
pub struct MessageMeta {
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
}

/// What a reader calls, in file-dependency order.
pub trait Visitor {
    fn metadata(&mut self, _name: &str, _map: &BTreeMap<String, String>) -> Result<(), String> {
        Ok(())
    }
    fn attachment(&mut self, _a: &mcap::Attachment<'_>) -> Result<(), String> {
        Ok(())
    }
    fn channel(&mut self, _c: &ChannelInfo) -> Result<(), String> {
        Ok(())
    }
    fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String>;
}

/// How a read went.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct ReadReport {
    /// Read through the summary's index, in log-time order.
    pub indexed: bool,
    pub messages: u64,
    /// Why a linear read stopped before the end of a complete file (a killed writer's tail).
    pub stopped: Option<String>,
}

/// An open log.
pub struct LogReader {
    path: PathBuf,
    file: File,
    /// The file's size when opened.
    size: u64,
    summary: Option<Summary>,
    /// Why the summary was not usable, when it was not.
    pub summary_problem: Option<String>,
    /// Whether a file whose chunks allow it is read without the `mcap` reader's chunk copy
    /// (`chunks`); off only in the tests that compare both paths.
    copy_free: bool,
}

fn check_contract(path: &Path, c: &ChannelInfo) -> Result<(), ReadError> {
    let mismatch = |key: &'static str, found: &str, expected: String| ReadError::Contract {
        path: path.to_path_buf(),
        topic: c.topic.clone(),
        key,
        found: found.to_string(),
        expected,
    };
    if let Some(v) = c.metadata.get(meta::LOG_FORMAT) {
        if v != LOG_FORMAT {
            return Err(mismatch(meta::LOG_FORMAT, v, LOG_FORMAT.to_string()));
        }
    }
    if let Some(v) = c.metadata.get(meta::SCHEMA_VERSION) {
        if *v != SCHEMA_VERSION.to_string() {
            return Err(mismatch(
                meta::SCHEMA_VERSION,
                v,
                SCHEMA_VERSION.to_string(),
            ));
        }
    }
    if let Some(v) = c.metadata.get(meta::TYPE_NAME) {
        let expected = c
            .signal
            .map(Signal::header_type_name)
            .unwrap_or("a known signal's header");
        if c.signal.is_none_or(|s| s.header_type_name() != v) {
            return Err(mismatch(meta::TYPE_NAME, v, expected.to_string()));
        }
    }
    Ok(())
}

fn channel_info(c: &mcap::Channel<'_>) -> ChannelInfo {
    let (schema_name, schema_encoding, schema_data) = c.schema.as_ref().map_or_else(
        || (String::new(), String::new(), Arc::from(&[][..])),
        |s| (s.name.clone(), s.encoding.clone(), Arc::from(&s.data[..])),
    );
    ChannelInfo {
        id: c.id,
        topic: c.topic.clone(),
        message_encoding: c.message_encoding.clone(),
        schema_name,
        schema_encoding,
        schema_data,
        signal: c
            .metadata
            .get(meta::SIGNAL)
            .and_then(|s| Signal::from_name(s)),
        metadata: c.metadata.clone(),
    }
}

impl LogReader {
    /// Opens `path`, checks the magic and reads the summary when there is one.
    pub fn open(path: &Path) -> Result<LogReader, ReadError> {
        let io_err = |source| ReadError::Io {
            path: path.to_path_buf(),
            source,
        };
        let mut file = File::open(path).map_err(io_err)?;
        let mut magic = [0u8; 8];
        if file.read_exact(&mut magic).is_err() || &magic != MAGIC {
            return Err(ReadError::NotMcap {
                path: path.to_path_buf(),
            });
        }
        let size = file.metadata().map_err(io_err)?.len();
        let read = match summary_holds_a_chunk(&mut file, size) {
            Ok(true) => Err(CHUNK_IN_SUMMARY.to_string()),
            _ => {
                read_summary(&mut file, size).map_err(|e| format!("the summary is unreadable: {e}"))
            }
        };
        let (summary, summary_problem) = match read {
            Ok(Some(s)) if !s.chunk_indexes.is_empty() || s.channels.is_empty() => (Some(s), None),
            Ok(Some(_)) => (None, Some("the summary has no chunk index".to_string())),
            Ok(None) => (None, Some("the file has no summary".to_string())),
            Err(e) => (None, Some(e)),
        };
        Ok(LogReader {
            path: path.to_path_buf(),
            file,
            size,
            summary,
            summary_problem,
            copy_free: true,
        })
    }

    /// This reader, reading through the `mcap` crate's indexed reader whatever the chunks.
    #[cfg(test)]
    pub(super) fn through_mcap_reader(mut self) -> LogReader {
        self.copy_free = false;
        self
    }

    /// Whether [`LogReader::read`] takes the copy-free path for this file.
    #[cfg(test)]
    pub(super) fn copy_free_path(&self) -> bool {
        self.summary
            .as_ref()
            .is_some_and(|s| chunks::plain_order(&s.chunk_indexes).is_some())
    }

    /// Whether the file has a usable summary (it was finished).
    pub fn complete(&self) -> bool {
        self.summary.is_some()
    }

    /// The summary's statistics record, when the file is complete.
    pub fn statistics(&self) -> Option<&mcap::records::Statistics> {
        self.summary.as_ref().and_then(|s| s.stats.as_ref())
    }

    /// Streams the whole file to `v` (see the module docs).
    pub fn read(&mut self, v: &mut dyn Visitor) -> Result<ReadReport, ReadError> {
        if self.summary.is_some() {
            self.read_indexed(v)
        } else {
            self.read_linear(v)
        }
    }

    fn mcap_err(&self, source: McapError) -> ReadError {
        ReadError::Mcap {
            path: self.path.clone(),
            source,
        }
    }

    fn io_err(&self, source: io::Error) -> ReadError {
        ReadError::Io {
            path: self.path.clone(),
            source,
        }
    }

    fn record_at(&mut self, offset: u64, length: u64) -> Result<(u8, Vec<u8>), ReadError> {
        let len = usize::try_from(length)
            .ok()
            .filter(|&l| (9..=RECORD_LIMIT).contains(&l))
            .filter(|&l| {
                offset
                    .checked_add(l as u64)
                    .is_some_and(|end| end <= self.size)
            })
            .ok_or_else(|| {
                self.mcap_err(McapError::RecordTooLarge {
                    opcode: 0,
                    len: length,
                })
            })?;
        self.file
            .seek(SeekFrom::Start(offset))
            .map_err(|e| self.io_err(e))?;
        let mut buf = vec![0u8; len];
        self.file.read_exact(&mut buf).map_err(|e| self.io_err(e))?;
        Ok((buf[0], buf[9..].to_vec()))
    }

    fn read_indexed(&mut self, v: &mut dyn Visitor) -> Result<ReadReport, ReadError> {
        let Some(summary) = self.summary.take() else {
            return self.read_linear(v);
        };
        let r = self.read_indexed_with(&summary, v);
        self.summary = Some(summary);
        r
    }

    fn read_indexed_with(
        &mut self,
        summary: &Summary,
        v: &mut dyn Visitor,
    ) -> Result<ReadReport, ReadError> {
        let visit = |e: String| ReadError::Visitor(e);
        for idx in &summary.metadata_indexes {
            let (op, body) = self.record_at(idx.offset, idx.length)?;
            if let mcap::records::Record::Metadata(m) =
                mcap::parse_record(op, &body).map_err(|e| self.mcap_err(e))?
            {
                v.metadata(&m.name, &m.metadata).map_err(visit)?;
            }
        }
        for idx in &summary.attachment_indexes {
            let (op, body) = self.record_at(idx.offset, idx.length)?;
            if let mcap::records::Record::Attachment { header, data, .. } =
                mcap::parse_record(op, &body).map_err(|e| self.mcap_err(e))?
            {
                v.attachment(&attachment(header, data)).map_err(visit)?;
            }
        }
        let mut ids: Vec<u16> = summary.channels.keys().copied().collect();
        ids.sort_unstable();
        let mut channels = HashMap::new();
        for id in ids {
            let info = channel_info(&summary.channels[&id]);
            check_contract(&self.path, &info)?;
            v.channel(&info).map_err(visit)?;
            channels.insert(id, info);
        }
        if let Some(order) = chunks::plain_order(&summary.chunk_indexes).filter(|_| self.copy_free)
        {
            return self.read_plain(&order, &channels, v);
        }
        let opts =
            IndexedReaderOptions::default().with_record_length_limit(length_limit(self.size));
        let mut reader =
            IndexedReader::new_with_options(summary, opts).map_err(|e| self.mcap_err(e))?;
        let mut report = ReadReport {
            indexed: true,
            ..Default::default()
        };
        let mut buf = Vec::new();
        while let Some(event) = reader.next_event() {
            match event.map_err(|e| self.mcap_err(e))? {
                IndexedReadEvent::ReadChunkRequest { offset, length } => {
                    if length as u64 > self.size {
                        return Err(self.mcap_err(McapError::ChunkTooLarge(length as u64)));
                    }
                    self.file
                        .seek(SeekFrom::Start(offset))
                        .map_err(|e| self.io_err(e))?;
                    buf.resize(length, 0);
                    self.file.read_exact(&mut buf).map_err(|e| self.io_err(e))?;
                    reader
                        .insert_chunk_record_data(offset, &buf)
                        .map_err(|e| self.mcap_err(e))?;
                }
                IndexedReadEvent::Message { header, data } => {
                    self.deliver(&channels, &header, data, v)?;
                    report.messages += 1;
                }
            }
        }
        Ok(report)
    }

    /// The indexed read of a file whose chunks all take the copy-free path (`chunks`): each
    /// chunk's records read once into `buf`, its messages delivered from there.
    fn read_plain(
        &mut self,
        order: &[&mcap::records::ChunkIndex],
        channels: &HashMap<u16, ChannelInfo>,
        v: &mut dyn Visitor,
    ) -> Result<ReadReport, ReadError> {
        let limit = length_limit(self.size);
        let mut report = ReadReport {
            indexed: true,
            ..Default::default()
        };
        let (mut buf, mut slots) = (Vec::new(), Vec::new());
        for c in order {
            let offset = c.compressed_data_offset().map_err(|e| self.mcap_err(e))?;
            if c.compressed_size > self.size {
                return Err(self.mcap_err(McapError::ChunkTooLarge(c.compressed_size)));
            }
            if c.compressed_size != c.uncompressed_size {
                return Err(self.mcap_err(McapError::DecompressionError(format!(
                    "uncompressed chunk size mismatch: expected {}, got {}",
                    c.uncompressed_size, c.compressed_size
                ))));
            }
            let length = c.compressed_size as usize;
            // Grown, never shrunk: a resize would zero again what the read overwrites.
            if buf.len() < length {
                buf.resize(length, 0);
            }
            let records = &mut buf[..length];
            self.file
                .seek(SeekFrom::Start(offset))
                .map_err(|e| self.io_err(e))?;
            self.file.read_exact(records).map_err(|e| self.io_err(e))?;
            chunks::index(records, limit, &mut slots).map_err(|e| self.mcap_err(e))?;
            for s in &slots {
                let body = &records[s.at..s.at + s.len];
                let mcap::records::Record::Message { header, data } =
                    mcap::parse_record(mcap::records::op::MESSAGE, body)
                        .map_err(|e| self.mcap_err(e))?
                else {
                    return Err(self.mcap_err(McapError::UnexpectedEoc));
                };
                self.deliver(channels, &header, &data, v)?;
                report.messages += 1;
            }
        }
        Ok(report)
    }

    /// Hands a message of a known channel to the visitor, whichever path read it.
    fn deliver(
        &self,
        channels: &HashMap<u16, ChannelInfo>,
        header: &mcap::records::MessageHeader,
        data: &[u8],
        v: &mut dyn Visitor,
    ) -> Result<(), ReadError> {
        let c = channels
            .get(&header.channel_id)
            .ok_or(ReadError::UnknownChannel {
                path: self.path.clone(),
                id: header.channel_id,
            })?;
        let m = MessageMeta {
            sequence: header.sequence,
            log_time: header.log_time,
            publish_time: header.publish_time,
        };
        v.message(c, m, data).map_err(ReadError::Visitor)
    }

    fn read_linear(&mut self, v: &mut dyn Visitor) -> Result<ReadReport, ReadError> {
        self.file
            .seek(SeekFrom::Start(0))
            .map_err(|e| self.io_err(e))?;
        // Chunks are handed over whole and their records read by a reader of their own (see
        // `linear_chunk`): the mcap crate's in-chunk loop underflows when a record claims more
        // bytes than its uncompressed chunk has left (a panic in debug builds, a misread
        // after a wrap in release ones).
        let opts = LinearReaderOptions::default()
            .with_record_length_limit(length_limit(self.size))
            .with_emit_chunks(true);
        let mut reader = LinearReader::new_with_options(opts);
        let mut st = Linear::default();
        while let Some(event) = reader.next_event() {
            let event = match event {
                Ok(e) => e,
                Err(e) => {
                    st.report.stopped = Some(e.to_string());
                    break;
                }
            };
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    let got = self
                        .file
                        .read(reader.insert(n))
                        .map_err(|e| self.io_err(e))?;
                    reader.notify_read(got);
                }
                LinearReadEvent::Record { data, opcode } => {
                    if !self.linear_record(&mut st, v, opcode, data, true)? {
                        break;
                    }
                }
            }
        }
        Ok(st.report)
    }

    /// Reads the records of a chunk from memory: an uncompressed chunk's records as a stream
    /// of records; a compressed chunk as itself, which mcap decompresses. Returns false where
    /// reading stops.
    fn linear_chunk(
        &self,
        st: &mut Linear,
        v: &mut dyn Visitor,
        body: &[u8],
        compressed: bool,
    ) -> Result<bool, ReadError> {
        let whole;
        let mut rest = if compressed {
            whole = [&[0x06], &(body.len() as u64).to_le_bytes()[..], body].concat();
            &whole[..]
        } else {
            body
        };
        let opts = LinearReaderOptions::default()
            .with_record_length_limit(length_limit(self.size))
            .with_skip_start_magic(true)
            .with_skip_end_magic(true);
        let mut reader = LinearReader::new_with_options(opts);
        while let Some(event) = reader.next_event() {
            match event {
                Err(e) => {
                    st.report.stopped = Some(e.to_string());
                    return Ok(false);
                }
                Ok(LinearReadEvent::ReadRequest(n)) => {
                    let n = n.min(rest.len());
                    reader.insert(n)[..n].copy_from_slice(&rest[..n]);
                    rest = &rest[n..];
                    reader.notify_read(n);
                }
                Ok(LinearReadEvent::Record { data, opcode }) => {
                    if !self.linear_record(st, v, opcode, data, false)? {
                        return Ok(false);
                    }
                }
            }
        }
        Ok(true)
    }

    /// Handles one record of a linear read; returns false where reading stops (the end of
    /// the data section, or a record that does not parse).
    fn linear_record(
        &self,
        st: &mut Linear,
        v: &mut dyn Visitor,
        opcode: u8,
        data: &[u8],
        top: bool,
    ) -> Result<bool, ReadError> {
        use mcap::records::Record;
        let visit = |e: String| ReadError::Visitor(e);
        let record = match mcap::parse_record(opcode, data) {
            Ok(r) => r,
            Err(e) => {
                st.report.stopped = Some(e.to_string());
                return Ok(false);
            }
        };
        match record {
            Record::Chunk { header, data } if top => {
                return self.linear_chunk(st, v, &data, !header.compression.is_empty());
            }
            Record::Chunk { .. } => {
                st.report.stopped = Some("a chunk inside a chunk".to_string());
                return Ok(false);
            }
            Record::Schema { header, data } => {
                let s = mcap::Schema {
                    id: header.id,
                    name: header.name,
                    encoding: header.encoding,
                    data: std::borrow::Cow::Owned(data.into_owned()),
                };
                st.schemas.insert(header.id, Arc::new(s));
            }
            Record::Channel(c) => {
                let ch = mcap::Channel {
                    id: c.id,
                    topic: c.topic,
                    schema: st.schemas.get(&c.schema_id).cloned(),
                    message_encoding: c.message_encoding,
                    metadata: c.metadata,
                };
                let info = channel_info(&ch);
                check_contract(&self.path, &info)?;
                if let std::collections::hash_map::Entry::Vacant(slot) = st.channels.entry(info.id)
                {
                    v.channel(&info).map_err(visit)?;
                    slot.insert(info);
                }
            }
            Record::Message { header, data } => {
                self.deliver(&st.channels, &header, &data, v)?;
                st.report.messages += 1;
            }
            Record::Metadata(m) => v.metadata(&m.name, &m.metadata).map_err(visit)?,
            Record::Attachment { header, data, .. } => {
                v.attachment(&attachment(header, data)).map_err(visit)?;
            }
            Record::DataEnd(_) => return Ok(false),
            _ => {}
        }
        Ok(true)
    }
}

/// What a linear read has seen so far.
#[derive(Default)]
struct Linear {
    report: ReadReport,
    schemas: HashMap<u16, Arc<mcap::Schema<'static>>>,
    channels: HashMap<u16, ChannelInfo>,
}

fn attachment<'a>(
    header: mcap::records::AttachmentHeader,
    data: std::borrow::Cow<'a, [u8]>,
) -> mcap::Attachment<'a> {
    mcap::Attachment {
        log_time: header.log_time,
        create_time: header.create_time,
        name: header.name,
        media_type: header.media_type,
        data,
    }
}

const CHUNK_IN_SUMMARY: &str =
    "the summary section holds a chunk (it holds only schemas, channels, indexes and statistics)";

/// Whether the summary section the footer points to holds a chunk record, or records that run
/// past it. MCAP's summary holds none, and the `mcap` crate's summary reader, given a chunk whose
/// records overrun it, subtracts past zero (a panic where overflow is checked: a fuzzed log found
/// it). Anything the footer itself gets wrong is left to that reader, which reports it.
fn summary_holds_a_chunk(file: &mut File, size: u64) -> io::Result<bool> {
    // Footer: opcode, length, summary_start, summary_offset_start, summary_crc; then the magic.
    const FOOTER: u64 = 1 + 8 + 8 + 8 + 4;
    let Some(footer_at) = size.checked_sub(MAGIC.len() as u64 + FOOTER) else {
        return Ok(false);
    };
    file.seek(SeekFrom::Start(footer_at))?;
    let mut footer = [0u8; FOOTER as usize];
    file.read_exact(&mut footer)?;
    let start = u64::from_le_bytes(footer[9..17].try_into().unwrap_or_default());
    if footer[0] != mcap::records::op::FOOTER || start == 0 || start >= footer_at {
        return Ok(false);
    }
    let mut r = io::BufReader::new(&mut *file);
    r.seek(SeekFrom::Start(start))?;
    let mut at = start;
    while at < footer_at {
        let mut head = [0u8; 9];
        if footer_at - at < 9 || r.read_exact(&mut head).is_err() {
            return Ok(true);
        }
        let len = u64::from_le_bytes(head[1..].try_into().unwrap_or_default());
        match at.checked_add(9).and_then(|a| a.checked_add(len)) {
            Some(next) if next <= footer_at && head[0] != mcap::records::op::CHUNK => {
                r.seek_relative(i64::try_from(len).unwrap_or(i64::MAX))?;
                at = next;
            }
            _ => return Ok(true),
        }
    }
    Ok(false)
}

fn read_summary(file: &mut File, size: u64) -> Result<Option<Summary>, McapError> {
    let opts = SummaryReaderOptions::default()
        .with_file_size(size)
        .with_record_length_limit(length_limit(size));
    let mut reader = SummaryReader::new_with_options(opts);
    while let Some(event) = reader.next_event() {
        match event? {
            SummaryReadEvent::ReadRequest(n) => {
                let got = file.read(reader.insert(n))?;
                reader.notify_read(got);
            }
            SummaryReadEvent::SeekRequest(to) => {
                let pos = file.seek(to)?;
                reader.notify_seeked(pos);
            }
        }
    }
    Ok(reader.finish())
}
/// The `vigil.run` record of the log at `path` (how and by what it was recorded), read without
/// reading its messages; empty when the file has none.
pub fn run_metadata(path: &Path) -> Result<BTreeMap<String, String>, ReadError> {
    struct Run(BTreeMap<String, String>);
    impl Visitor for Run {
        fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
            if name == meta::RUN {
                self.0 = map.clone();
            }
            Ok(())
        }
        // The run record comes before every channel: stop at the first.
        fn channel(&mut self, _: &ChannelInfo) -> Result<(), String> {
            Err(String::new())
        }
        fn message(&mut self, _: &ChannelInfo, _: MessageMeta, _: &[u8]) -> Result<(), String> {
            Err(String::new())
        }
    }
    let mut run = Run(BTreeMap::new());
    match LogReader::open(path)?.read(&mut run) {
        Ok(_) | Err(ReadError::Visitor(_)) => Ok(run.0),
        Err(e) => Err(e),
    }
}

/// Counts of a rewrite.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Recovered {
    pub read: ReadReport,
    pub channels: usize,
    pub metadata: usize,
    pub attachments: usize,
}

struct Rewriter {
    w: mcap::Writer<io::BufWriter<File>>,
    schemas: HashMap<String, u16>,
    ids: HashMap<u16, u16>,
    metadata: usize,
    attachments: usize,
}

impl Visitor for Rewriter {
    fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
        self.metadata += 1;
        let m = mcap::records::Metadata {
            name: name.to_string(),
            metadata: map.clone(),
        };
        self.w.write_metadata(&m).map_err(|e| e.to_string())
    }
    fn attachment(&mut self, a: &mcap::Attachment<'_>) -> Result<(), String> {
        self.attachments += 1;
        self.w.attach(a).map_err(|e| e.to_string())
    }
    fn channel(&mut self, c: &ChannelInfo) -> Result<(), String> {
        let schema = match self.schemas.get(&c.schema_name) {
            Some(&id) => id,
            None if c.schema_name.is_empty() => 0,
            None => {
                let id = self
                    .w
                    .add_schema(&c.schema_name, &c.schema_encoding, &c.schema_data)
                    .map_err(|e| e.to_string())?;
                self.schemas.insert(c.schema_name.clone(), id);
                id
            }
        };
        let id = self
            .w
            .add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)
            .map_err(|e| e.to_string())?;
        self.ids.insert(c.id, id);
        Ok(())
    }
    fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String> {
        let Some(&channel_id) = self.ids.get(&c.id) else {
            return Err(format!("message on undeclared channel {}", c.topic));
        };
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        self.w
            .write_to_known_channel(&header, data)
            .map_err(|e| e.to_string())
    }
}

/// Rewrites what is readable of `input` as a complete, indexed file at `output`.
/// It reads linearly even when the summary looks sound, so a damaged index cannot stop it;
/// messages keep their file order.
pub fn recover(input: &Path, output: &Path) -> Result<Recovered, ReadError> {
    let mut reader = LogReader::open(input)?;
    reader.summary = None;
    let file = File::create(output).map_err(|source| ReadError::Io {
        path: output.to_path_buf(),
        source,
    })?;
    let w = mcap::WriteOptions::new()
        .profile(super::PROFILE)
        .library(concat!("vigil ", env!("CARGO_PKG_VERSION"), " (recovered)"))
        .compression(None)
        .create(io::BufWriter::new(file))
        .map_err(|source| ReadError::Mcap {
            path: output.to_path_buf(),
            source,
        })?;
    let mut rw = Rewriter {
        w,
        schemas: HashMap::new(),
        ids: HashMap::new(),
        metadata: 0,
        attachments: 0,
    };
    let read = reader.read(&mut rw)?;
    rw.w.finish().map_err(|source| ReadError::Mcap {
        path: output.to_path_buf(),
        source,
    })?;
    Ok(Recovered {
        read,
        channels: rw.ids.len(),
        metadata: rw.metadata,
        attachments: rw.attachments,
    })
}
