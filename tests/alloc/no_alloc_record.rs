//! Recording a frame allocates nothing of vigil's own once buffers exist: validation and
//! sectioning, the protobuf encoding of every signal's frame, per-role means and attention-map
//! images — counted with a counting global allocator over many frames. What the `mcap` crate
//! allocates when it writes and closes chunks is measured separately and pinned.

use std::collections::BTreeMap;

use ipc_schemas::validate::Limits;
use ipc_schemas::*;
use vigil::examples::example;
use vigil::logfile::codec::{frame_tensors, Codec};
use vigil::logfile::encoders::{encode_image, encode_pooled};
use vigil::logfile::writer::{LogWriter, WriterOptions};
use vigil::logfile::{meta, topic, ChannelKind, ChannelSpec};

use crate::counting;

#[test]
fn encoding_frames_does_not_allocate() {
    let _serial = counting::serial();
    assert!(
        counting::counts_allocations(),
        "the counting allocator counts"
    );
    let codec = Codec::new().expect("codec");
    let limits = Limits::default();
    let frames: Vec<_> = Signal::ALL
        .iter()
        .map(|&s| example(s, Source::Base, 3))
        .collect();
    let src = |s: Signal| (s.scope() == Scope::PerSource).then_some(Source::Base);
    let (mut out, mut means) = (Vec::with_capacity(1 << 20), Vec::new());
    let run = |out: &mut Vec<u8>, means: &mut Vec<f32>| {
        for f in &frames {
            out.clear();
            let t = frame_tensors(f.signal, &f.header, &f.payload, &limits, src(f.signal))
                .expect("valid");
            codec
                .encode_frame(f.signal, &f.header, &t, out)
                .expect("encoded");
            if f.signal == Signal::Hidden {
                let h: HiddenHeader = bytemuck::pod_read_unaligned(&f.header);
                out.clear();
                encode_pooled(&codec, &h, &f.header, &f.payload, means, out).expect("pooled");
            }
            if f.signal == Signal::AttentionMap {
                let h: AttentionMapHeader = bytemuck::pod_read_unaligned(&f.header);
                let c = h.cameras[0];
                let grid = &f.payload[c.offset as usize..(c.offset + c.bytes) as usize];
                out.clear();
                encode_image(7, c.camera_index, c.rows, c.cols, grid, out);
            }
        }
    };
    run(&mut out, &mut means);
    counting::count(true);
    for _ in 0..200 {
        run(&mut out, &mut means);
    }
    counting::count(false);
    assert_eq!(counting::allocs(), 0, "encoding allocated");

    // The mcap writer (0.26) starts every chunk with fresh buffers and grows them as messages
    // arrive, so its allocations are logarithmic in a chunk's size, never one per message;
    // closing a chunk (a flush) allocates a bounded number of times. Both are pinned here.
    let dir = std::env::temp_dir().join(format!("vigil-noalloc-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("dir");
    let opts = WriterOptions {
        out: dir.join("a.mcap"),
        compression: None,
        chunk_size: 64 << 20,
        rotate_bytes: None,
        rotate_ns: None,
        sync: false,
    };
    let mut w = LogWriter::create(opts, meta::RUN, BTreeMap::new(), vec![], 0).expect("create");
    let spec = ChannelSpec::new(
        topic(Signal::Action, Some(Source::Base), None),
        ChannelKind::Frame(Signal::Action),
        Some(Signal::Action),
        "",
    );
    let h = w.channel(spec, false);
    let f = &frames[Signal::ALL
        .iter()
        .position(|&s| s == Signal::Action)
        .expect("action")];
    out.clear();
    let t =
        frame_tensors(f.signal, &f.header, &f.payload, &limits, Some(Source::Base)).expect("valid");
    codec
        .encode_frame(f.signal, &f.header, &t, &mut out)
        .expect("encoded");
    for i in 0..2000 {
        w.write(h, i, i, &out).expect("write");
    }
    w.flush().expect("flush");
    for i in 0..2000 {
        w.write(h, i, i, &out).expect("write");
    }
    w.flush().expect("flush");
    let before = counting::allocs();
    counting::count(true);
    for i in 0..1000 {
        w.write(h, 10_000 + i, 10_000 + i, &out).expect("write");
    }
    let in_chunk = counting::allocs() - before;
    w.flush().expect("flush");
    let per_flush = counting::allocs() - before - in_chunk;
    counting::count(false);
    w.finish().expect("finish");
    eprintln!("mcap: {in_chunk} allocations for 1000 messages in a chunk, {per_flush} per flush");
    assert!(
        in_chunk <= 64,
        "1000 messages into a chunk allocated {in_chunk} times"
    );
    assert!(per_flush <= 32, "a flush allocated {per_flush} times");
}
