//! The log contract in-process: frames round-trip bit-exact through their protobuf messages,
//! garbage never panics the decoder, role means recombine, and the reader refuses foreign
//! contract versions, names garbage files, reads truncated ones linearly and recovers them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use ipc_schemas::validate::Limits;
use ipc_schemas::*;
use proptest::prelude::*;
use prost::Message;
use vigil::examples::{corrupt, example, Corruption};
use vigil::kernels::pool::mean_pool;
use vigil::logfile::codec::{frame_tensors, Codec, Tensors};
use vigil::logfile::encoders::encode_pooled;
use vigil::logfile::reader::{recover, ChannelInfo, LogReader, MessageMeta, ReadError, Visitor};
use vigil::logfile::writer::{LogWriter, WriterOptions};
use vigil::logfile::{meta, pb, topic, ChannelKind, ChannelSpec};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vigil-logfile-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    dir.join(name)
}

fn sources(signal: Signal) -> Option<Source> {
    (signal.scope() == Scope::PerSource).then_some(Source::Base)
}

/// Where the header itself says section `name` lies, read from the header's own fields (not
/// from the codec's section table, which is what is under test).
fn header_section(signal: Signal, header: &[u8], name: &str, len: usize) -> Option<(usize, usize)> {
    let at = |o: u64, n: u64| Some((o as usize, n as usize));
    match (signal, name) {
        (Signal::Hidden, "hidden") | (Signal::Command, "chunk") | (Signal::Trace, "trace") => {
            Some((0, len))
        }
        (Signal::Stats, "histograms") => Some((0, len)),
        (Signal::KVis, _) => {
            let h: KVisHeader = bytemuck::pod_read_unaligned(header);
            match name {
                "k" => at(h.k_offset, h.k_bytes),
                "positions" => at(h.pos_offset, h.pos_bytes),
                _ => None,
            }
        }
        (Signal::QAct, _) => {
            let h: QActHeader = bytemuck::pod_read_unaligned(header);
            match name {
                "q" => at(h.q_offset, h.q_bytes),
                "positions" => at(h.pos_offset, h.pos_bytes),
                "lse" => at(h.lse_offset, h.lse_bytes),
                _ => None,
            }
        }
        (Signal::Action, _) => {
            let h: ActionHeader = bytemuck::pod_read_unaligned(header);
            match name {
                "actions" => at(h.actions_offset, h.actions_bytes),
                "entropy" => at(h.entropy_offset, h.entropy_bytes),
                _ => None,
            }
        }
        (Signal::Context, "masks") => {
            let h: ContextHeader = bytemuck::pod_read_unaligned(header);
            at(h.mask_offset, h.mask_bytes)
        }
        (Signal::AttentionMap, _) => {
            let h: AttentionMapHeader = bytemuck::pod_read_unaligned(header);
            let i: usize = name.strip_prefix("camera")?.parse().ok()?;
            let c = h.cameras.get(i)?;
            at(c.offset, c.bytes)
        }
        _ => None,
    }
}

#[test]
fn every_example_frame_round_trips_bit_exact() {
    let codec = Codec::new().expect("codec");
    for &signal in Signal::ALL {
        for seed in [1, 2, 3] {
            let f = example(signal, Source::Base, seed);
            let src = sources(signal);
            let tensors = frame_tensors(signal, &f.header, &f.payload, &Limits::default(), src)
                .unwrap_or_else(|e| panic!("{signal:?} example rejected: {e}"));
            let mut msg = Vec::new();
            codec
                .encode_frame(signal, &f.header, &tensors, &mut msg)
                .expect("encoded");
            let back = codec.decode_frame(signal, &msg).expect("decodes");
            assert_eq!(back.header, f.header, "{signal:?} header");
            let total: usize = back.tensors.iter().map(|t| t.data.len()).sum();
            assert!(
                total <= f.payload.len(),
                "{signal:?} tensors exceed the payload"
            );
            for t in &back.tensors {
                let (at, len) = header_section(signal, &f.header, &t.name, f.payload.len())
                    .unwrap_or_else(|| panic!("{signal:?} has no section {}", t.name));
                assert_eq!(
                    t.data.as_slice(),
                    &f.payload[at..at + len],
                    "{signal:?} tensor {} is not the payload at offset {at}",
                    t.name
                );
                let elems: u64 = t.shape.iter().product();
                let width = match t.dtype.as_str() {
                    "f32" | "i32" => 4,
                    "f16" | "bf16" => 2,
                    _ => 1,
                };
                assert_eq!(
                    elems * width,
                    t.data.len() as u64,
                    "{signal:?} {} shape",
                    t.name
                );
            }
            if !f.payload.is_empty() {
                assert!(!back.tensors.is_empty(), "{signal:?} payload has no tensor");
            }
        }
    }
}

#[test]
fn corrupted_frames_are_refused_by_the_recorder_path() {
    for &signal in Signal::ALL {
        let f = example(signal, Source::Base, 5);
        for c in Corruption::ALL {
            let Some(bad) = corrupt(&f, c) else { continue };
            let r = frame_tensors(
                signal,
                &bad.header,
                &bad.payload,
                &Limits::default(),
                sources(signal),
            );
            // `model_id` is not checked by the recorder: it records every model.
            if c != Corruption::WrongModel {
                assert!(r.is_err(), "{signal:?} {c:?} accepted");
            }
        }
    }
}

proptest! {
    #[test]
    fn decoding_garbage_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..512), s in 0usize..16) {
        let codec = Codec::new().expect("codec");
        let signal = Signal::ALL[s % Signal::ALL.len()];
        let _ = codec.decode_frame(signal, &bytes);
        let _ = codec.decode_header(signal, &bytes);
    }
}

#[test]
fn role_means_recombine_to_the_mean_over_all_tokens() {
    let (n, d) = (10usize, 16usize);
    let data: Vec<f32> = (0..n * d)
        .map(|i| ((i * 37 % 101) as f32) / 7.0 - 5.0)
        .collect();
    let h = HiddenHeader {
        common: Common::new(Source::Base, 1, 2, 0),
        layer: 3,
        dtype: Dtype::F32.into(),
        n_tokens: n as u32,
        dim: d as u32,
        visual: TokenRange { start: 1, end: 5 },
        text: TokenRange { start: 5, end: 8 },
        action: TokenRange { start: 8, end: 10 },
        ..Default::default()
    };
    let codec = Codec::new().expect("codec");
    let (mut means, mut out) = (Vec::new(), Vec::new());
    let payload: &[u8] = bytemuck::cast_slice(&data);
    encode_pooled(
        &codec,
        &h,
        bytemuck::bytes_of(&h),
        payload,
        &mut means,
        &mut out,
    )
    .expect("pooled");
    let p = pb::PooledHidden::decode(out.as_slice()).expect("prost decodes");
    let roles: Vec<_> = p
        .roles
        .iter()
        .map(|r| (r.role.as_str(), r.start, r.end, r.count))
        .collect();
    assert_eq!(
        roles,
        [
            ("other", 0, 1, 1),
            ("visual", 1, 5, 4),
            ("text", 5, 8, 3),
            ("action", 8, 10, 2)
        ]
    );
    let mut all = vec![0f32; d];
    mean_pool(payload, Dtype::F32, n, d, 0..n, &mut all).expect("pool");
    let mut recombined = vec![0f64; d];
    for r in &p.roles {
        let m: &[f32] = bytemuck::cast_slice(&r.mean.as_ref().expect("mean").data);
        for (acc, v) in recombined.iter_mut().zip(m) {
            *acc += f64::from(r.count) * f64::from(*v) / n as f64;
        }
    }
    for (a, b) in all.iter().zip(&recombined) {
        assert!((f64::from(*a) - b).abs() < 1e-5, "{a} vs {b}");
    }
    let header = p.header.expect("header");
    assert_eq!(header.n_tokens, n as u32);
}

fn options(out: &Path) -> WriterOptions {
    WriterOptions {
        out: out.to_path_buf(),
        compression: None,
        chunk_size: 4096,
        rotate_bytes: None,
        rotate_ns: None,
        sync: false,
    }
}

/// Encodes example action frame `i` into `buf`.
fn action_message(codec: &Codec, i: u64, buf: &mut Vec<u8>) {
    let f = example(Signal::Action, Source::Base, i + 1);
    let src = Some(Source::Base);
    let t = frame_tensors(
        Signal::Action,
        &f.header,
        &f.payload,
        &Limits::default(),
        src,
    )
    .expect("valid");
    buf.clear();
    codec
        .encode_frame(Signal::Action, &f.header, &t, buf)
        .expect("encoded");
}

/// Writes `n` action frames (flushing every 10) and returns the file's bytes.
fn write_actions(path: &Path, n: u64, tweak: impl Fn(&mut ChannelSpec)) -> Vec<u8> {
    let codec = Codec::new().expect("codec");
    let mut w =
        LogWriter::create(options(path), meta::RUN, BTreeMap::new(), vec![], 1).expect("create");
    let mut spec = ChannelSpec::new(
        topic(Signal::Action, Some(Source::Base), None),
        ChannelKind::Frame(Signal::Action),
        Some(Signal::Action),
        "x/robot0/base/action",
    );
    tweak(&mut spec);
    let h = w.channel(spec, false);
    let mut buf = Vec::new();
    for i in 0..n {
        action_message(&codec, i, &mut buf);
        w.write(h, 10 + i, 10 + i, &buf).expect("write");
        if i % 10 == 9 {
            w.flush().expect("flush");
        }
    }
    w.finish().expect("finish");
    std::fs::read(path).expect("read back")
}

#[derive(Default)]
struct Count {
    messages: u64,
    topics: Vec<String>,
    decoded: u64,
}

impl Visitor for Count {
    fn channel(&mut self, c: &ChannelInfo) -> Result<(), String> {
        self.topics.push(c.topic.clone());
        Ok(())
    }
    fn message(&mut self, c: &ChannelInfo, _m: MessageMeta, data: &[u8]) -> Result<(), String> {
        self.messages += 1;
        if let Some(s) = c.signal {
            Codec::new()
                .map_err(|e| e.to_string())?
                .decode_frame(s, data)
                .map_err(|e| e.to_string())?;
            self.decoded += 1;
        }
        Ok(())
    }
}

#[test]
fn reader_refuses_a_foreign_contract_version() {
    for (key, value) in [
        (meta::SCHEMA_VERSION, "99"),
        (meta::TYPE_NAME, "vigil::ActionHeader/v99"),
        (meta::LOG_FORMAT, "vigil.log/0"),
    ] {
        let path = tmp(&format!("foreign-{}.mcap", key.replace('.', "_")));
        write_actions(&path, 3, |s| {
            s.metadata.insert(key.to_string(), value.to_string());
        });
        let err = LogReader::open(&path)
            .expect("opens")
            .read(&mut Count::default())
            .expect_err("a foreign contract must be refused");
        assert!(
            matches!(&err, ReadError::Contract { key: k, .. } if *k == key),
            "{err}"
        );
        assert!(err.to_string().contains(value), "{err}");
    }
}

#[test]
fn garbage_empty_and_truncated_files() {
    let garbage = tmp("garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").expect("write");
    let e = LogReader::open(&garbage).err().expect("garbage refused");
    assert!(matches!(e, ReadError::NotMcap { .. }), "{e}");
    let empty = tmp("empty.mcap");
    std::fs::write(&empty, b"").expect("write");
    assert!(matches!(
        LogReader::open(&empty),
        Err(ReadError::NotMcap { .. })
    ));

    let full = tmp("full.mcap");
    let bytes = write_actions(&full, 50, |_| {});
    let mut all = Count::default();
    let report = LogReader::open(&full)
        .expect("open")
        .read(&mut all)
        .expect("read");
    assert!(report.indexed);
    assert_eq!((all.messages, all.decoded), (50, 50));

    let cut = tmp("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let mut reader = LogReader::open(&cut).expect("a truncated file still opens");
    assert!(!reader.complete());
    let mut part = Count::default();
    let report = reader.read(&mut part).expect("linear read");
    assert!(!report.indexed);
    assert!(report.stopped.is_some(), "the tail is reported");
    assert!(
        part.messages >= 10 && part.messages < 50,
        "{}",
        part.messages
    );
    assert_eq!(part.decoded, part.messages);

    let fixed = tmp("fixed.mcap");
    let r = recover(&cut, &fixed).expect("recover");
    assert_eq!(r.read.messages, part.messages);
    let mut again = Count::default();
    let mut reader = LogReader::open(&fixed).expect("open");
    assert!(reader.complete(), "the recovered file has a summary");
    reader.read(&mut again).expect("read");
    assert_eq!(again.messages, part.messages);

    // Flipping bytes anywhere never panics the reader.
    for at in (0..bytes.len()).step_by(97) {
        let mut b = bytes.clone();
        b[at] ^= 0x5A;
        let p = tmp("flipped.mcap");
        std::fs::write(&p, &b).expect("write");
        if let Ok(mut r) = LogReader::open(&p) {
            let _ = r.read(&mut Count::default());
        }
    }
}

#[test]
fn rotated_files_each_explain_themselves() {
    let out = tmp("rot.mcap");
    let mut opts = options(&out);
    opts.rotate_bytes = Some(3000);
    let mut run = BTreeMap::new();
    run.insert("profile".to_string(), "tiny".to_string());
    let mut w = LogWriter::create(
        opts,
        meta::RUN,
        run,
        vec![(
            "policy.toml".into(),
            "application/toml".into(),
            b"x = 1".to_vec(),
        )],
        1,
    )
    .expect("create");
    let codec = Codec::new().expect("codec");
    let ctx_spec = ChannelSpec::new(
        topic(Signal::Context, Some(Source::Base), None),
        ChannelKind::Frame(Signal::Context),
        Some(Signal::Context),
        "",
    );
    let act_spec = ChannelSpec::new(
        topic(Signal::Action, Some(Source::Base), None),
        ChannelKind::Frame(Signal::Action),
        Some(Signal::Action),
        "",
    );
    let ctx = w.channel(ctx_spec, true);
    let act = w.channel(act_spec, false);
    let mut buf = Vec::new();
    let c = example(Signal::Context, Source::Base, 1);
    codec
        .encode_frame(Signal::Context, &c.header, &Tensors::default(), &mut buf)
        .expect("encoded");
    w.write(ctx, 5, 5, &buf).expect("context");
    for i in 0..40 {
        action_message(&codec, i, &mut buf);
        w.write(act, 10 + i, 10 + i, &buf).expect("write");
    }
    let files = w.finish().expect("finish");
    assert!(files.len() >= 3, "{files:?}");
    for f in &files {
        struct Has {
            run: bool,
            context: u64,
        }
        impl Visitor for Has {
            fn metadata(&mut self, name: &str, m: &BTreeMap<String, String>) -> Result<(), String> {
                self.run |= name == meta::RUN && m.get("profile").is_some_and(|p| p == "tiny");
                Ok(())
            }
            fn message(&mut self, c: &ChannelInfo, _: MessageMeta, _: &[u8]) -> Result<(), String> {
                self.context += u64::from(c.signal == Some(Signal::Context));
                Ok(())
            }
        }
        let mut has = Has {
            run: false,
            context: 0,
        };
        LogReader::open(f)
            .expect("open")
            .read(&mut has)
            .expect("read");
        assert!(has.run, "{} lacks the run record", f.display());
        assert_eq!(has.context, 1, "{} lacks the latched context", f.display());
    }
}

#[test]
fn a_header_of_the_wrong_size_is_an_encode_error_not_an_empty_message() {
    let codec = Codec::new().expect("codec");
    let f = example(Signal::Action, Source::Base, 1);
    for len in [0, f.header.len() - 1, f.header.len() + 8] {
        let mut header = f.header.clone();
        header.resize(len, 0);
        let mut out = vec![7u8];
        let r = codec.encode_frame(Signal::Action, &header, &Tensors::default(), &mut out);
        assert!(
            matches!(r, Err(vigil::logfile::codec::CodecError::HeaderSize { .. })),
            "{len}: {r:?}"
        );
        assert_eq!(out, [7], "nothing appended for a {len}-byte header");
    }
}
