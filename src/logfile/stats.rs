//! Latency histograms of `stats` frames, decoded into per-stage percentiles.
//!
//! A `stats` payload is `n_histograms` records of (u32 stage id, u32 length, a serialized
//! HdrHistogram V2). The recorder keeps the raw bytes in the frame's channel (they are the
//! lossless record) and also writes one `vigil.v1.StageLatency` per record to
//! `<stats topic>/latency`, so Foxglove can plot p50…max by field. Stats arrive about once a
//! second per process; decoding allocates, which is fine at that rate.

use hdrhistogram::serialization::Deserializer;
use hdrhistogram::Histogram;
use ipc_schemas::StatsHeader;

use super::pb::StageLatency;

/// Why a histogram record could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum StatsError {
    #[error("stats record {index} runs past the payload")]
    Truncated { index: u32 },
    #[error("stats record {index} (stage {stage}) is not an HdrHistogram: {why}")]
    Histogram { index: u32, stage: u32, why: String },
}

/// Every histogram record of a validated `stats` frame, as percentiles.
pub fn stage_latencies(h: &StatsHeader, payload: &[u8]) -> Vec<Result<StageLatency, StatsError>> {
    let mut out = Vec::new();
    let mut rest = payload;
    let mut de = Deserializer::new();
    for index in 0..h.n_histograms {
        let Some((head, tail)) = rest.split_at_checked(8) else {
            out.push(Err(StatsError::Truncated { index }));
            break;
        };
        let stage = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
        let len = u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as usize;
        let Some((bytes, tail)) = tail.split_at_checked(len) else {
            out.push(Err(StatsError::Truncated { index }));
            break;
        };
        rest = tail;
        let decoded: Result<Histogram<u64>, _> = de.deserialize(&mut &bytes[..]);
        out.push(
            decoded
                .map(|hist| StageLatency {
                    process: h.process,
                    stage,
                    interval_start_ns: h.interval_start_ns,
                    interval_end_ns: h.interval_end_ns,
                    count: hist.len(),
                    min_ns: hist.min(),
                    p50_ns: hist.value_at_quantile(0.5),
                    p90_ns: hist.value_at_quantile(0.9),
                    p99_ns: hist.value_at_quantile(0.99),
                    p999_ns: hist.value_at_quantile(0.999),
                    max_ns: hist.max(),
                    mean_ns: hist.mean(),
                })
                .map_err(|e| StatsError::Histogram {
                    index,
                    stage,
                    why: format!("{e:?}"),
                }),
        );
    }
    out
}
