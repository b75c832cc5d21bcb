//! The steady-state IPC path, counted with a counting global allocator: waking, receiving in
//! place and validating allocate nothing; publishing allocates exactly once per sample, inside
//! iceoryx2 0.10 (`loan_slice` creates a reference-counted sample state on the heap). vigil's
//! own code on that path adds nothing; the test pins both figures so a regression shows.

use ipc_schemas::validate::validate_hidden;
use ipc_schemas::*;
use vigil::ipc::{create_node, IpcEnv, SignalPublisher, SignalSubscriber};

use crate::counting;

#[test]
fn send_receive_and_validate_do_not_allocate_in_steady_state() {
    let _serial = counting::serial();
    assert!(
        counting::counts_allocations(),
        "the counting allocator counts"
    );
    let id = std::process::id();
    let env = IpcEnv {
        config_file: None,
        prefix: Some(format!("vna{id}_")),
        root: Some(format!("/tmp/vigil-test-noalloc-{id}")),
    };
    let node = create_node("noalloc", &env).expect("node").node;
    let name = service_name("t", "r", Some(Source::Base), Signal::Hidden, Some(8)).expect("name");
    let dim = 4096u32;
    let publisher =
        SignalPublisher::<HiddenHeader>::open(&node, &name, dim as usize * 4).expect("publisher");
    let subscriber = SignalSubscriber::<HiddenHeader>::open(&node, &name).expect("subscriber");
    let model = hash::model_id("openvla-7b", 8, "mean");
    let limits = Limits::default();
    let expect = Expect {
        source: Some(Source::Base),
        model_id: Some(model),
    };
    let mut header = HiddenHeader {
        common: Common::new(Source::Base, 1, 0, 0),
        layer: 8,
        dtype: Dtype::F32.into(),
        n_tokens: 1,
        dim,
        pooled: 1,
        pooled_range: TokenRange { start: 1, end: 257 },
        ..Default::default()
    };
    header.common.model_id = model;

    let mut step = |i: u64| -> (u64, u64) {
        header.common.step = i;
        let a0 = counting::allocs();
        publisher
            .send_with(&header, dim as usize * 4, |p| {
                for (j, b) in p.chunks_exact_mut(4).enumerate() {
                    b.copy_from_slice(&((i as f32) + j as f32 * 1e-3).to_le_bytes());
                }
            })
            .expect("send");
        let a1 = counting::allocs();
        let w = subscriber.drain_events();
        assert!(w.sent >= 1);
        let sample = subscriber.receive().expect("receive").expect("a sample");
        assert_eq!(sample.header().common.step, i);
        validate_hidden(sample.header(), sample.payload(), &limits, &expect).expect("valid");
        drop(sample);
        (a1 - a0, counting::allocs() - a1)
    };
    for i in 0..20 {
        step(i);
    }
    counting::count(true);
    let steps = 2000u64;
    let (mut send_allocs, mut receive_allocs) = (0, 0);
    for i in 20..20 + steps {
        let (s, r) = step(i);
        send_allocs += s;
        receive_allocs += r;
    }
    counting::count(false);
    assert_eq!(
        receive_allocs, 0,
        "{receive_allocs} allocations receiving {steps} frames"
    );
    assert_eq!(
        send_allocs, steps,
        "expected one iceoryx2 allocation per loaned sample"
    );
    drop(subscriber);
    drop(publisher);
    drop(node);
    let _ = std::fs::remove_dir_all(format!("/tmp/vigil-test-noalloc-{id}"));
}
