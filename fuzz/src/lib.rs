//! Bodies of vigil's fuzz targets, and the encoders that build their seed inputs.
//!
//! The libFuzzer binaries in `fuzz/fuzz_targets/` call these functions, and the main
//! workspace's `tests/fuzz_regressions.rs` includes this file by path, so a crash input kept
//! under `fuzz/regressions/<target>/` is replayed by exactly the code that found it, on every
//! `cargo test`. Each function takes arbitrary bytes and must not panic; where a panic means a
//! broken promise of the library (a recorded file that does not read back, a recovered file
//! that is not complete), it asserts that promise, so the fuzzer reports it as a crash.
//!
//! Only stable public entry points are used (`validate_raw`, the recorder's and the reader's
//! public API, the kernels, the example frames), so the targets survive internal moves.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use ipc_schemas::validate::{validate_raw, Expect, Limits};
use ipc_schemas::{ActionDecoding, CameraInfo, Dtype, Pose, RopeStyle, Scope, Signal, Source};
use vigil::clock::ManualClock;
use vigil::examples::{example, example_model_id, EXAMPLE_LAYER};
use vigil::kernels::{attention, camera, convert, decode, pool, rope, scores};
use vigil::logfile::codec::Codec;
use vigil::logfile::meta;
use vigil::logfile::payload::assemble;
use vigil::logfile::reader::{recover, ChannelInfo, LogReader, MessageMeta, Visitor};
use vigil::logfile::recorder::{RecordOptions, Recorder, ServiceDesc, Summary, TensorPolicy};
use vigil::logfile::writer::{LogWriter, WriterOptions};

/// A cursor over fuzz input: every read past the end yields zeros, so any input parses.
pub struct Input<'a>(&'a [u8]);

impl<'a> Input<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Input(data)
    }
    fn array<const N: usize>(&mut self) -> [u8; N] {
        let mut a = [0u8; N];
        let n = N.min(self.0.len());
        a[..n].copy_from_slice(&self.0[..n]);
        self.0 = &self.0[n..];
        a
    }
    pub fn u8(&mut self) -> u8 {
        self.array::<1>()[0]
    }
    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.array())
    }
    pub fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.array())
    }
    pub fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.array())
    }
    pub fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.array())
    }
    /// Up to `n` bytes.
    pub fn take(&mut self, n: usize) -> &'a [u8] {
        let (a, b) = self.0.split_at(n.min(self.0.len()));
        self.0 = b;
        a
    }
    pub fn rest(&mut self) -> &'a [u8] {
        self.take(usize::MAX)
    }
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
    /// A length: usually small (0..=127), or any `usize` when the flag byte's top bit is set,
    /// so that size arithmetic on untrusted shapes is exercised as well as the happy path.
    pub fn len(&mut self) -> usize {
        match self.u8() {
            b if b & 0x80 != 0 => self.u64() as usize,
            b => usize::from(b),
        }
    }
    /// A plain-old-data value; zero-padded when the input runs out.
    pub fn pod<T: bytemuck::Pod>(&mut self) -> T {
        let mut v = T::zeroed();
        let b = self.take(core::mem::size_of::<T>());
        bytemuck::bytes_of_mut(&mut v)[..b.len()].copy_from_slice(b);
        v
    }
    /// `n` f32 values (zeros once the input runs out); `n` is capped by the caller.
    pub fn floats(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f32()).collect()
    }
}

/// A copy of `bytes` at a 64-byte aligned address, as iceoryx2 hands out payloads.
pub struct Aligned {
    blocks: Vec<Block>,
    len: usize,
}

#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C, align(64))]
struct Block([u8; 64]);

impl Aligned {
    pub fn new(bytes: &[u8]) -> Self {
        let mut blocks = vec![Block([0; 64]); bytes.len().div_ceil(64)];
        bytemuck::cast_slice_mut::<Block, u8>(&mut blocks)[..bytes.len()].copy_from_slice(bytes);
        Aligned {
            blocks,
            len: bytes.len(),
        }
    }
    pub fn bytes(&self) -> &[u8] {
        &bytemuck::cast_slice::<Block, u8>(&self.blocks)[..self.len]
    }
}

fn codec() -> &'static Codec {
    static CODEC: OnceLock<Codec> = OnceLock::new();
    CODEC.get_or_init(|| Codec::new().expect("the contract's field plans build"))
}

/// A fresh path in this process's scratch directory (unique across threads: the regression
/// test replays inputs in parallel).
fn scratch(name: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!("vigil-fuzz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir.join(format!("{name}-{}", N.fetch_add(1, Ordering::Relaxed)))
}

fn source_of(signal: Signal, second: bool) -> Option<Source> {
    match (signal.scope(), second) {
        (Scope::Shared, _) => None,
        (Scope::PerSource, false) => Some(Source::Base),
        (Scope::PerSource, true) => Some(Source::Strong),
    }
}

// ---------------------------------------------------------------------------------------------
// validate_frame

/// What the receiver expects, chosen by the selector's upper bits.
fn expect_of(selector: u8) -> Expect {
    match (selector >> 4) % 4 {
        0 => Expect {
            source: Some(Source::Base),
            model_id: Some(example_model_id()),
        },
        1 => Expect {
            source: None,
            model_id: None,
        },
        2 => Expect {
            source: Some(Source::Strong),
            model_id: None,
        },
        _ => Expect {
            source: Some(Source::Base),
            model_id: Some(0),
        },
    }
}

/// Input: `[selector][header bytes][payload]`. The selector picks the signal (low four bits,
/// over `Signal::ALL`) and the expectation; the header is the signal's header size (fewer when
/// the input is short), the payload the rest, copied to a 64-byte aligned address.
///
/// Validation must never panic. A frame it accepts must also round-trip bit-exact through the
/// log codec (the recorder writes exactly such frames).
pub fn validate_frame(data: &[u8]) {
    let mut input = Input::new(data);
    let selector = input.u8();
    let signal = Signal::ALL[usize::from(selector) % Signal::ALL.len()];
    let header = input.take(signal.header_size());
    let payload = Aligned::new(input.rest());
    let expect = expect_of(selector);
    let limits = Limits::default();
    if validate_raw(signal, header, payload.bytes(), &limits, &expect).is_err() {
        return;
    }
    let tensors = vigil::logfile::codec::frame_tensors(
        signal,
        header,
        payload.bytes(),
        &limits,
        expect.source,
    )
    .expect("the recorder accepts what validation accepts");
    let mut msg = Vec::new();
    codec()
        .encode_frame(signal, header, &tensors, &mut msg)
        .expect("a valid frame encodes");
    let back = codec()
        .decode_frame(signal, &msg)
        .expect("an encoded frame decodes");
    assert_eq!(back.header, header, "{signal:?} header round-trips");
}

/// A `validate_frame` input for `signal` (its index in `Signal::ALL`, expectation 0).
pub fn validate_input(signal: Signal, header: &[u8], payload: &[u8]) -> Vec<u8> {
    let index = Signal::ALL.iter().position(|&s| s == signal).unwrap_or(0);
    let mut v = vec![index as u8];
    v.extend_from_slice(header);
    v.extend_from_slice(payload);
    v
}

// ---------------------------------------------------------------------------------------------
// record_frames

/// Services registered with every recorder: two per signal (base and strong for per-source
/// signals; shared ones twice, which share a topic). One more index is never registered.
const SERVICES: usize = 2 * 16;

fn service(index: usize) -> ServiceDesc {
    let signal = Signal::ALL[(index / 2) % Signal::ALL.len()];
    let source = source_of(signal, index % 2 == 1);
    let layer = signal.layered().then_some(EXAMPLE_LAYER);
    ServiceDesc {
        name: ipc_schemas::service_name("vigil", "robot0", source, signal, layer)
            .expect("contract service name"),
        signal,
        source,
        layer,
    }
}

/// One frame of a `record_frames` input.
pub struct Offer<'a> {
    pub service: usize,
    pub recv_ns: u64,
    pub header: &'a [u8],
    pub payload: &'a [u8],
}

/// Recorder configuration, from the first input byte: bits 0–1 the tensor policy (window, all,
/// pooled, none), bit 2 LZ4 chunks, bit 3 rotation every 50 ms of log time, bits 4–5 K − 1.
pub const ROTATE: u8 = 8;

/// Parses a `record_frames` input: `[config]` then frames `[service][flags][delta_ms: i16]
/// [payload_len: u16][header][payload]`. The service byte picks one of [`SERVICES`] + 1
/// services (the last unregistered); the header is the service's header size, shortened by
/// `flags >> 1` bytes when bit 0 of `flags` is set; the receive time moves by `delta_ms`
/// (forwards or back, wrapping).
fn parse_run(data: &[u8]) -> (u8, Vec<Offer<'_>>) {
    let mut input = Input::new(data);
    let config = input.u8();
    let mut offers = Vec::new();
    let mut recv_ns: u64 = 1_000_000_000;
    while !input.is_empty() {
        let index = usize::from(input.u8()) % (SERVICES + 1);
        let flags = input.u8();
        let delta_ms = input.u16() as i16;
        let payload_len = usize::from(input.u16());
        let size = Signal::ALL[(index / 2) % Signal::ALL.len()].header_size();
        let short = if flags & 1 != 0 {
            usize::from(flags >> 1)
        } else {
            0
        };
        let header = input.take(size.saturating_sub(short));
        let payload = input.take(payload_len);
        recv_ns = recv_ns.wrapping_add_signed(i64::from(delta_ms) * 1_000_000);
        offers.push(Offer {
            service: index,
            recv_ns,
            header,
            payload,
        });
    }
    (config, offers)
}

/// Records `offers` into `out` with one fresh recorder configured by `config`: the writing
/// thread is started, every service registered, the frames offered through `Recorder::offer`
/// exactly as `vigil record`'s subscriber loop does, and the file finished. The clock is a
/// manual one that never moves, so the writing thread's behaviour depends on the input alone
/// (no timed flushes); the queue holds every frame.
fn record(config: u8, offers: &[Offer<'_>], out: &Path) -> Summary {
    let tensors = [
        TensorPolicy::Window,
        TensorPolicy::All,
        TensorPolicy::Pooled,
        TensorPolicy::None,
    ][usize::from(config & 3)];
    let wopts = WriterOptions {
        out: out.to_path_buf(),
        compression: (config & 4 != 0).then_some(mcap::Compression::Lz4),
        chunk_size: 4096,
        rotate_bytes: None,
        rotate_ns: (config & ROTATE != 0).then_some(50_000_000),
        sync: false,
    };
    let start = offers.first().map_or(0, |o| o.recv_ns);
    let writer = LogWriter::create(wopts, meta::RUN, BTreeMap::new(), vec![], start)
        .expect("create the log");
    let ropts = RecordOptions {
        tensors,
        window: 1 + u64::from((config >> 4) & 3),
        // A small ring, so eviction is exercised too.
        window_frames: 1 + usize::from(config >> 6) * 8,
        window_bytes: 1 << 20,
        queue: offers.len() + 1,
        queue_bytes: u64::MAX / 2,
        flush_ns: 1_000_000_000,
        limits: Limits::default(),
        frame_clock: false,
    };
    let clock = Arc::new(ManualClock::new(1_000_000_000));
    let recorder = Recorder::spawn(writer, ropts, clock).expect("start the recorder");
    for i in 0..SERVICES {
        recorder.register(i, service(i));
    }
    for o in offers {
        recorder.offer(o.service, o.recv_ns, o.header, o.payload);
    }
    recorder.finish().expect("the recording finishes")
}

/// Input: see [`parse_run`]; recorded by [`record`]. Every file written must then read back
/// complete, every frame must be counted and none dropped, and without rotation the messages
/// read must be the messages written.
pub fn record_frames(data: &[u8]) {
    let (config, offers) = parse_run(data);
    let summary = record(config, &offers, &scratch("record").with_extension("mcap"));
    assert_eq!(summary.received, offers.len() as u64, "every frame counted");
    assert_eq!(summary.dropped_queue, 0, "the queue holds every frame");
    let mut messages = 0;
    for path in &summary.files {
        let mut reader = LogReader::open(path).expect("a recorded file opens");
        assert!(reader.complete(), "a finished file has its summary");
        let mut v = Decode::default();
        let report = reader.read(&mut v).expect("a recorded file reads back");
        messages += report.messages;
        let _ = std::fs::remove_file(path);
    }
    if config & ROTATE == 0 {
        assert_eq!(
            messages, summary.written,
            "messages read = messages written"
        );
    }
}

/// Appends one frame to a `record_frames` input (the inverse of [`parse_run`]).
pub fn record_offer(
    out: &mut Vec<u8>,
    service: usize,
    delta_ms: i16,
    header: &[u8],
    payload: &[u8],
) {
    out.push(service as u8);
    out.push(0);
    out.extend_from_slice(&delta_ms.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u16).to_le_bytes());
    out.extend_from_slice(header);
    out.extend_from_slice(payload);
}

/// The service index of `signal` (from the strong model when `strong`) in a `record_frames`
/// input.
pub fn record_service(signal: Signal, strong: bool) -> usize {
    let i = Signal::ALL.iter().position(|&s| s == signal).unwrap_or(0);
    2 * i + usize::from(strong && signal.scope() == Scope::PerSource)
}

/// Records a `record_frames` input (without rotation) and returns the file's bytes: real logs
/// written by the recorder itself, to seed `read_log`.
pub fn record_to_bytes(data: &[u8]) -> Vec<u8> {
    let (config, offers) = parse_run(data);
    let out = scratch("seed").with_extension("mcap");
    record(config & !ROTATE, &offers, &out);
    let bytes = std::fs::read(&out).expect("read the log back");
    let _ = std::fs::remove_file(&out);
    bytes
}

/// Rewrites a log written by the recorder with every schema's data (the whole protobuf
/// descriptor set, tens of KB, which the reader never parses) cut to a placeholder, so a seed
/// of `read_log` is a few KB of real structure: vigil's channels and metadata, frame messages,
/// chunks of `chunk_size` bytes, their indexes and the summary.
pub fn small_log(log: &[u8], chunk_size: u64, compression: Option<mcap::Compression>) -> Vec<u8> {
    struct Shrink {
        w: mcap::Writer<std::io::Cursor<Vec<u8>>>,
        channels: BTreeMap<u16, Arc<mcap::Channel<'static>>>,
        schemas: Vec<String>,
    }
    impl Visitor for Shrink {
        fn metadata(&mut self, name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
            let m = mcap::records::Metadata {
                name: name.to_string(),
                metadata: map.clone(),
            };
            self.w.write_metadata(&m).map_err(|e| e.to_string())
        }
        fn message(&mut self, c: &ChannelInfo, m: MessageMeta, data: &[u8]) -> Result<(), String> {
            // Channels (and their schemas) are written with their first message.
            let schemas = &mut self.schemas;
            let channel = self.channels.entry(c.id).or_insert_with(|| {
                let at = schemas.iter().position(|n| *n == c.schema_name);
                let schema_id = 1 + at.unwrap_or_else(|| {
                    schemas.push(c.schema_name.clone());
                    schemas.len() - 1
                }) as u16;
                Arc::new(mcap::Channel {
                    id: c.id,
                    topic: c.topic.clone(),
                    schema: Some(Arc::new(mcap::Schema {
                        id: schema_id,
                        name: c.schema_name.clone(),
                        encoding: c.schema_encoding.clone(),
                        data: std::borrow::Cow::Borrowed(b"elided"),
                    })),
                    message_encoding: c.message_encoding.clone(),
                    metadata: c.metadata.clone(),
                })
            });
            let message = mcap::Message {
                channel: Arc::clone(channel),
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
                data: std::borrow::Cow::Borrowed(data),
            };
            self.w.write(&message).map_err(|e| e.to_string())
        }
    }
    let input = scratch("shrink");
    std::fs::write(&input, log).expect("write the log");
    let mut reader = LogReader::open(&input).expect("open the log");
    let w = mcap::WriteOptions::new()
        .profile(vigil::logfile::PROFILE)
        .compression(compression)
        .chunk_size(Some(chunk_size))
        .create(std::io::Cursor::new(Vec::new()))
        .expect("an in-memory writer");
    let mut v = Shrink {
        w,
        channels: BTreeMap::new(),
        schemas: Vec::new(),
    };
    reader.read(&mut v).expect("rewrite the log");
    let _ = std::fs::remove_file(&input);
    v.w.finish().expect("finish the log");
    v.w.into_inner().into_inner()
}

/// Example frames of every signal (both sources), `steps` steps, as a `record_frames` input.
/// Step `trigger_at` carries a monitor trigger, so the window policy writes tensors.
pub fn example_run(config: u8, steps: u64, trigger_at: u64) -> Vec<u8> {
    let mut v = vec![config];
    for step in 0..steps {
        for &signal in Signal::ALL {
            for strong in [false, true] {
                if strong && signal.scope() == Scope::Shared {
                    continue;
                }
                let source = if strong { Source::Strong } else { Source::Base };
                let mut f = example(signal, source, step + 1);
                if signal == Signal::Monitor && step == trigger_at {
                    let mut h: ipc_schemas::MonitorHeader = bytemuck::pod_read_unaligned(&f.header);
                    h.triggers = 1;
                    f.header = bytemuck::bytes_of(&h).to_vec();
                }
                record_offer(
                    &mut v,
                    record_service(signal, strong),
                    1,
                    &f.header,
                    &f.payload,
                );
            }
        }
    }
    v
}

// ---------------------------------------------------------------------------------------------
// read_log

/// Touches everything a log tool reads: decodes every frame message with the codec and
/// rebuilds its payload as replay does (a header naming a huge offset once had the reader
/// reserve it).
#[derive(Default)]
struct Decode {
    messages: u64,
    payload: Vec<u8>,
}

impl Visitor for Decode {
    fn metadata(&mut self, _name: &str, map: &BTreeMap<String, String>) -> Result<(), String> {
        let _ = map.len();
        Ok(())
    }
    fn channel(&mut self, c: &ChannelInfo) -> Result<(), String> {
        let _ = (c.topic.len(), c.schema_data.len());
        Ok(())
    }
    fn message(&mut self, c: &ChannelInfo, _m: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages += 1;
        if let Some(signal) = c.signal {
            if let Ok(f) = codec().decode_frame_view(signal, data) {
                let _ = assemble(signal, &f.header, &f.tensors, &mut self.payload);
            }
        }
        Ok(())
    }
}

/// Input: a whole file. It is opened and read with `LogReader` (through the index when the
/// summary is usable, linearly otherwise), then rewritten with `recover` (always linear). The
/// reader must never panic; a recovered file must open complete and read back with as many
/// messages as were recovered.
pub fn read_log(data: &[u8]) {
    let input = scratch("log");
    std::fs::write(&input, data).expect("write the input file");
    if let Ok(mut r) = LogReader::open(&input) {
        let _ = (r.complete(), r.statistics().map(|s| s.message_count));
        let mut v = Decode::default();
        if let Ok(report) = r.read(&mut v) {
            assert_eq!(
                report.messages, v.messages,
                "every message reported is visited"
            );
        }
    }
    let output = scratch("recovered");
    if let Ok(rec) = recover(&input, &output) {
        let mut r = LogReader::open(&output).expect("a recovered file opens");
        assert!(r.complete(), "a recovered file has its summary");
        let mut v = Decode::default();
        let report = r.read(&mut v).expect("a recovered file reads");
        assert_eq!(
            report.messages, rec.read.messages,
            "recovered messages read back"
        );
    }
    let _ = std::fs::remove_file(&input);
    let _ = std::fs::remove_file(&output);
}

// ---------------------------------------------------------------------------------------------
// kernels

/// Buffers allocated from input-chosen shapes stay below this many elements.
const MAX_ELEMS: usize = 1 << 16;

fn dtype_of(b: u8) -> Dtype {
    [Dtype::F32, Dtype::F16, Dtype::Bf16][usize::from(b) % 3]
}

fn style_of(b: u8) -> RopeStyle {
    if b & 1 == 0 {
        RopeStyle::HalfSplit
    } else {
        RopeStyle::Interleaved
    }
}

/// A buffer of `want` elements when `consistent` and the size is sane, else of a length read
/// from the input: the kernels must check every length they are given.
fn sized(input: &mut Input<'_>, consistent: bool, want: Option<usize>) -> usize {
    match want.filter(|&n| consistent && n <= MAX_ELEMS) {
        Some(n) => n,
        None => input.len() % MAX_ELEMS,
    }
}

/// f32 operands from the input, as many as [`sized`] says.
fn floats(input: &mut Input<'_>, consistent: bool, want: Option<usize>) -> Vec<f32> {
    let n = sized(input, consistent, want);
    input.floats(n)
}

fn product(dims: &[usize]) -> Option<usize> {
    dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d))
}

fn shape(input: &mut Input<'_>) -> attention::Shape {
    attention::Shape {
        n_act: input.len(),
        n_heads: input.len(),
        n_kv_heads: input.len(),
        head_dim: input.len(),
        n_vis: input.len(),
    }
}

fn heads(input: &mut Input<'_>) -> attention::Heads {
    match input.len() {
        0 => attention::Heads::Mean,
        h => attention::Heads::One(h - 1),
    }
}

/// Input: `[op][consistent][operands…]`. Calls one public kernel entry point with shapes and
/// lengths from the input: with `consistent` odd, buffers are sized to the shape (when it is
/// small) so the arithmetic runs; otherwise lengths are arbitrary and must be refused with a
/// typed error. Nothing may panic (overflow checks are on in the fuzz build).
pub fn kernels(data: &[u8]) {
    let mut input = Input::new(data);
    let op = input.u8();
    let consistent = input.u8() & 1 == 1;
    let i = &mut input;
    match op % 12 {
        0 => {
            let (dtype, n_tokens, dim) = (dtype_of(i.u8()), i.len(), i.len());
            let range = i.len()..i.len();
            let out = sized(i, consistent, Some(dim));
            let bytes = sized(i, consistent, product(&[n_tokens, dim, dtype.size()]));
            let data = vec![0x3c; bytes];
            let _ = pool::mean_pool(&data, dtype, n_tokens, dim, range, &mut vec![0.0; out]);
        }
        1 | 2 => {
            let dtype = dtype_of(i.u8());
            let n = i.len() % MAX_ELEMS;
            let bytes = i.rest();
            let mut out = vec![0f32; n];
            if op % 12 == 1 {
                let _ = convert::to_f32(bytes, dtype, &mut out);
            } else {
                let _ = convert::accumulate_rows(bytes, dtype, &mut out);
            }
        }
        3 => {
            // Small tables: building one costs max_positions × head_dim / 2 sin/cos pairs.
            let head_dim = i.len() % 130;
            let base = i.f32();
            let max_positions = i.len() % 32;
            let style = style_of(i.u8());
            let Ok(table) = rope::RopeTable::new(head_dim, base, max_positions) else {
                return;
            };
            let n_heads = i.len();
            let rows = i.len() % 64;
            let positions: Vec<i32> = (0..rows).map(|_| i.u32() as i32).collect();
            let n = sized(i, consistent, product(&[rows, n_heads, head_dim]));
            let mut x = i.floats(n);
            let _ = table.rotate(&mut x, n_heads, &positions, style);
            let mut head = floats(i, consistent, Some(head_dim));
            let pos = i.u32() as i32;
            let _ = table.rotate_head(&mut head, pos, style);
            let _ = table.unrotate_head(&mut head, pos, style);
        }
        4 => {
            let s = shape(i);
            let want = product(&[s.n_vis, s.n_kv_heads, s.head_dim]);
            let k = floats(i, consistent, want);
            let mut kt = vec![0f32; sized(i, consistent, want)];
            let _ = attention::transpose_keys(s, &k, &mut kt);
        }
        5 => {
            let s = shape(i);
            let h = heads(i);
            let dtype = dtype_of(i.u8());
            let elems = product(&[s.n_vis, s.n_kv_heads, s.head_dim]);
            let k = vec![
                0x11u8;
                sized(
                    i,
                    consistent,
                    elems.and_then(|e| e.checked_mul(dtype.size()))
                )
            ];
            let positions: Vec<i32> = (0..sized(i, consistent, Some(s.n_vis)))
                .map(|_| i.u8().into())
                .collect();
            let mut kt = vec![0f32; sized(i, consistent, elems)];
            let table = rope::RopeTable::new(s.head_dim.clamp(2, 512) & !1, 10_000.0, 256).ok();
            let rope = table
                .as_ref()
                .filter(|_| i.u8() & 1 == 1)
                .map(|t| (t, style_of(i.u8())));
            let _ = attention::prepare_keys(s, h, &k, dtype, &positions, rope, &mut kt);
        }
        6 => {
            let s = shape(i);
            let h = heads(i);
            let scale = i.f32();
            let q = floats(i, consistent, product(&[s.n_act, s.n_heads, s.head_dim]));
            let kt = floats(i, consistent, product(&[s.n_vis, s.n_kv_heads, s.head_dim]));
            let lse =
                (i.u8() & 1 == 1).then(|| floats(i, consistent, product(&[s.n_act, s.n_heads])));
            let mut map = vec![0f32; sized(i, consistent, Some(s.n_vis))];
            let (max_act, max_vis) = (i.len() % 256, i.len() % 256);
            let max_act = if consistent {
                s.n_act.min(256)
            } else {
                max_act
            };
            let max_vis = if consistent {
                s.n_vis.min(256)
            } else {
                max_vis
            };
            let mut scratch = attention::Scratch::new(max_act, max_vis);
            let inputs = attention::Inputs {
                shape: s,
                q: &q,
                kt: &kt,
                scale,
                heads: h,
                lse: lse.as_deref(),
            };
            let _ = attention::targeted_attention(&inputs, &mut scratch, &mut map);
        }
        7 => {
            let (n_act, d, n_vis, q_row) = (i.len(), i.len(), i.len(), i.len());
            let scale = i.f32();
            let q_len = n_act
                .checked_sub(1)
                .and_then(|a| a.checked_mul(q_row))
                .and_then(|a| a.checked_add(d));
            let q = floats(i, consistent, q_len.or(Some(0)));
            let kt = floats(i, consistent, product(&[d, n_vis]));
            let mut out = vec![0f32; sized(i, consistent, product(&[n_act, n_vis]))];
            let _ = scores::scale_q_kt(&q, q_row, &kt, n_act, d, n_vis, scale, &mut out);
        }
        8 => {
            let n = i.len() % MAX_ELEMS;
            let mut row = i.floats(n);
            let weight = i.f32();
            let lse = (i.u8() & 1 == 1).then(|| i.f32());
            let mut map = vec![0f32; sized(i, consistent, Some(n))];
            let _ = scores::softmax_accumulate(&mut row, weight, lse, &mut map);
        }
        9 => {
            let dec: ActionDecoding = i.pod();
            let rows = i.len();
            let d = dec.action_dim as usize;
            let raw = floats(i, consistent, product(&[rows, d]));
            let mut out = vec![0f32; sized(i, consistent, Some(raw.len()))];
            if decode::decode_chunk(&raw, rows, &dec, &mut out).is_ok() {
                let exec = i.len();
                let quat = [i.f32(), i.f32(), i.f32(), i.f32()];
                if let Ok(m) = decode::chunk_motion(&out, exec, &dec, quat) {
                    let _ = decode::probe_distance([i.f32(), i.f32(), i.f32()], [0.0; 3], &m);
                }
            }
            let n = i.len() % 64;
            let row = i.floats(n);
            let _ = decode::gripper_closes(&row, &dec);
        }
        10 => {
            let cam: CameraInfo = i.pod();
            let pose: Pose = i.pod();
            let point = [i.f32(), i.f32(), i.f32()];
            if let Ok(p) = camera::project(point, &cam, &pose) {
                let cells = product(&[cam.grid_rows as usize, cam.grid_cols as usize]);
                let mut mask = vec![0u8; sized(i, consistent, cells)];
                let _ = camera::region_by_radius(&p, i.f32(), &cam, &mut mask);
            }
        }
        _ => {
            let n = usize::from(i.u8() % 5);
            type Camera = (u32, usize, Vec<f32>, Option<Vec<u8>>);
            let maps: Vec<Camera> = (0..n)
                .map(|_| {
                    let cols = i.len();
                    let n = i.len() % 256;
                    let map = i.floats(n);
                    let region = (i.u8() & 1 == 1).then(|| {
                        let len = sized(i, consistent, Some(map.len()));
                        i.take(len).to_vec()
                    });
                    (i.u32(), cols, map, region)
                })
                .collect();
            let cameras: Vec<camera::CameraMap<'_>> = maps
                .iter()
                .map(|(index, cols, map, region)| camera::CameraMap {
                    camera_index: *index,
                    cols: *cols,
                    map,
                    region: region.as_deref(),
                })
                .collect();
            let _ = camera::consistency(&cameras);
        }
    }
}

/// The kernels input that drives `op` with small, consistent operands and the given bytes.
pub fn kernels_input(op: u8, operands: &[u8]) -> Vec<u8> {
    let mut v = vec![op, 1];
    v.extend_from_slice(operands);
    v
}

/// Runs `target` on every file of `dir` (sorted); returns how many ran.
pub fn replay(dir: &Path, target: fn(&[u8])) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
    paths.sort();
    let mut n = 0;
    for p in paths.iter().filter(|p| p.is_file()) {
        let data = std::fs::read(p).expect("read a kept input");
        eprintln!("replaying {}", p.display());
        target(&data);
        n += 1;
    }
    n
}
