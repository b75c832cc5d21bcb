//! `vigil sim --offline`: the simulator's episodes written straight into a vigil log at CPU
//! speed — a thin adapter from `vigil::sim::offline` (workers, virtual time, publishing order)
//! to the recorder pipeline of `vigil record` (frame clock, waiting instead of dropping).

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use ipc_schemas::validate::Limits;
use serde_json::json;
use vigil::clock::ManualClock;
use vigil::logfile::recorder::{RecordOptions, Recorder, TensorPolicy};
use vigil::logfile::writer::{LogWriter, WriterOptions};
use vigil::logfile::{meta, LOG_FORMAT};
use vigil::sim::offline::{generate, Event, Services, Timing, T0_NS};
use vigil::sim::signals::Generator;

use super::emit;
use super::sim::Args;
use crate::Failure;

/// Frames the recorder's queue holds, and the payload capacity its pool of buffers keeps:
/// enough to keep the writing thread busy, small enough to bound memory at full `k_vis`
/// sizes (4 MB a frame on `openvla`).
const QUEUE_FRAMES: usize = 64;
const POOL_BYTES: u64 = 256_000_000;

/// Run metadata: what made the file, and nothing that changes between two runs of the same
/// arguments (no pid, wall time or path), so the file is reproducible.
fn run_meta(a: &Args, gen: &Generator, policy: &(String, String)) -> BTreeMap<String, String> {
    let mut m = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("vigil_version", env!("CARGO_PKG_VERSION").into());
    put("schema_version", ipc_schemas::SCHEMA_VERSION.to_string());
    put(meta::LOG_FORMAT, LOG_FORMAT.into());
    put("prefix", a.at.prefix.clone());
    put("robot", a.at.robot.clone());
    put("tensors", a.tensors.as_str().into());
    put("compression", "none".into());
    put("generator", "vigil sim --offline".into());
    put("profile", gen.profile.name.into());
    put("seed", a.seed.to_string());
    put("episodes", a.episodes.to_string());
    put("hz", a.hz.to_string());
    put("hidden", format!("{:?}", a.hidden).to_lowercase());
    put("attention", (!a.without_attention).to_string());
    if a.hidden_noise_scale != 1.0 {
        put("hidden_noise_scale", a.hidden_noise_scale.to_string());
    }
    put("policy_file", policy.0.clone());
    put(
        "policy_xxh3",
        format!("{:016x}", xxhash_rust::xxh3::xxh3_64(policy.1.as_bytes())),
    );
    put(
        "clock",
        format!(
            "virtual ns: step k of episode e at {T0_NS} + ({} e + k) × period; log_time = t_publish = t_capture",
            gen.difficulty.max_steps + 2
        ),
    );
    m
}

pub fn run(a: &Args, gen: &Generator, policy: &(String, String)) -> Result<(), Failure> {
    if a.episodes == 0 {
        return Err(Failure::usage(anyhow::anyhow!(
            "--offline needs --episodes N (N > 0)"
        )));
    }
    if a.tensors == TensorPolicy::Window {
        return Err(Failure::usage(anyhow::anyhow!(
            "--tensors window keeps tensors around live triggers; offline use all, pooled or none"
        )));
    }
    if a.role != super::sim::Role::Vla {
        return Err(Failure::usage(anyhow::anyhow!(
            "--offline runs the base VLA only (the stronger model answers live re-runs)"
        )));
    }
    let services = Services::new(&a.at.prefix, &a.at.robot, gen).map_err(Failure::usage)?;
    let period_ns = (1e9 / a.hz).round() as u64;
    let timing = Timing::new(gen, period_ns).map_err(Failure::usage)?;
    let wopts = WriterOptions {
        out: a.out.clone(),
        compression: None,
        chunk_size: 1024 * 1024,
        rotate_bytes: a.rotate_mb.map(|m| m * 1_000_000),
        rotate_ns: None,
        sync: false,
    };
    let attachments = vec![(
        "policy.toml".to_string(),
        "application/toml".to_string(),
        policy.1.clone().into_bytes(),
    )];
    let writer = LogWriter::create(
        wopts,
        meta::RUN,
        run_meta(a, gen, policy),
        attachments,
        T0_NS,
    )?;
    let ropts = RecordOptions {
        tensors: a.tensors,
        window: 0,
        window_frames: 1,
        window_bytes: 1,
        queue: QUEUE_FRAMES,
        queue_bytes: POOL_BYTES,
        flush_ns: 1_000_000_000,
        limits: Limits::default(),
        frame_clock: true,
    };
    let recorder = Recorder::spawn(writer, ropts, Arc::new(ManualClock::new(0)))?;
    for (i, d) in services.descs.iter().enumerate() {
        recorder.register(i, d.clone());
    }
    let jobs = match a.jobs {
        0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
        n => n as usize,
    };
    let bar = indicatif::ProgressBar::new(a.episodes);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} episodes, {per_sec}, eta {eta}",
        )
        .map_err(anyhow::Error::from)?
        .progress_chars("=> "),
    );
    let started = Instant::now();
    let (mut steps, mut successes, mut frames) = (0u64, 0u64, 0u64);
    let result = generate(
        gen,
        &services,
        (a.seed, a.episodes),
        &timing,
        jobs,
        &mut |ev| {
            match ev {
                Event::Frames(batch) => {
                    for f in &batch {
                        recorder
                            .offer_wait(f.service, f.t_ns, &f.header, &f.payload)
                            .map_err(|e| e.to_string())?;
                    }
                    frames += batch.len() as u64;
                }
                Event::End(end) => {
                    steps += end.steps;
                    successes += u64::from(end.success);
                    bar.inc(1);
                }
            }
            Ok(())
        },
    );
    bar.finish_and_clear();
    // The file is finished whatever happened, so what was written stays readable.
    let summary = recorder.finish()?;
    result.map_err(anyhow::Error::from)?;
    let secs = started.elapsed().as_secs_f64();
    emit(&json!({
        "event": "summary",
        "offline": true,
        "episodes": a.episodes,
        "steps": steps,
        "successes": successes,
        "frames": frames,
        "jobs": jobs,
        "seconds": secs,
        "steps_per_s": steps as f64 / secs.max(1e-9),
        "record": summary,
    }));
    if summary.rejected + summary.write_errors + summary.encode_errors + summary.lost_to_errors > 0
    {
        return Err(anyhow::anyhow!(
            "the log is incomplete: {} rejected, {} write errors, {} encode errors, {} frames lost",
            summary.rejected,
            summary.write_errors,
            summary.encode_errors,
            summary.lost_to_errors
        )
        .into());
    }
    Ok(())
}
