//! The contract's hashes: xxHash3-64 (seed 0) over exactly the bytes named here.
//!
//! - `model_id` = xxh3-64 of the UTF-8 string `<checkpoint>|<layer>|<pooling>`, the layer in
//!   decimal without padding. It ties a model, its thresholds and a log to the VLA's signal.
//! - chunk digest = xxh3-64 of `episode`, `step`, `attempt`, `source` of the common block, each
//!   as a little-endian u64 (32 bytes), followed by the raw action payload bytes. The router
//!   approves only a chunk whose digest matches the monitor result that judged it.
//!
//! Both are streamed, so neither allocates. `golden/hashes.json` holds test vectors that the
//! Python twin (`vigil_ipc.hashes`) checks too.

use xxhash_rust::xxh3::{xxh3_64, Xxh3};

use crate::vla::Common;

/// xxh3-64 of `<checkpoint>|<layer>|<pooling>`.
pub fn model_id(checkpoint: &str, layer: u32, pooling: &str) -> u64 {
    let mut h = Xxh3::new();
    h.update(checkpoint.as_bytes());
    h.update(b"|");
    let mut digits = [0u8; 10];
    h.update(decimal(layer, &mut digits));
    h.update(b"|");
    h.update(pooling.as_bytes());
    h.digest()
}

/// xxh3-64 of (episode, step, attempt, source) as LE u64s, then `payload`.
pub fn chunk_digest(common: &Common, payload: &[u8]) -> u64 {
    chunk_digest_parts(
        common.episode,
        common.step,
        common.attempt,
        common.source,
        payload,
    )
}

/// [`chunk_digest`] from the identity fields directly.
pub fn chunk_digest_parts(
    episode: u64,
    step: u64,
    attempt: u32,
    source: u32,
    payload: &[u8],
) -> u64 {
    let mut h = Xxh3::new();
    h.update(&episode.to_le_bytes());
    h.update(&step.to_le_bytes());
    h.update(&u64::from(attempt).to_le_bytes());
    h.update(&u64::from(source).to_le_bytes());
    h.update(payload);
    h.digest()
}

/// xxh3-64 of a UTF-8 string, e.g. an instruction's text for `episode.instruction_hash`.
pub fn text_hash(text: &str) -> u64 {
    xxh3_64(text.as_bytes())
}

/// `model_id`s as people read them (16 hex digits each, comma-separated), for messages about
/// logs or directories that mix several models.
pub fn ids_text<'a>(ids: impl IntoIterator<Item = &'a u64>) -> String {
    ids.into_iter()
        .map(|i| format!("{i:016x}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn decimal(mut v: u32, buf: &mut [u8; 10]) -> &[u8] {
    let mut i = buf.len();
    loop {
        i -= 1;
        buf[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            return &buf[i..];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_matches_format() {
        for v in [0u32, 7, 10, 99, 100, 4096, u32::MAX] {
            let mut buf = [0u8; 10];
            assert_eq!(decimal(v, &mut buf), v.to_string().as_bytes());
        }
    }

    #[test]
    fn model_id_is_hash_of_joined_string() {
        assert_eq!(
            model_id("openvla-7b", 8, "mean"),
            xxh3_64(b"openvla-7b|8|mean")
        );
    }
}
