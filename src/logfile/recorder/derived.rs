//! Records the writing thread derives from frames: per-role hidden means, attention-map
//! images, decoded latency percentiles, rejects, and the recorder's log lines and counters.

use super::state::State;
use super::*;

impl State {
    pub(super) fn pooled(&mut self, buf: &FrameBuf) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            return Ok(());
        };
        let Some(pooled) = ch.pooled else {
            return Ok(());
        };
        let h: ipc_schemas::HiddenHeader = match bytemuck::try_pod_read_unaligned(&buf.header) {
            Ok(h) => h,
            Err(_) => return Ok(()),
        };
        self.out.scratch.clear();
        let r = encode_pooled(
            &self.out.codec,
            &h,
            &buf.header,
            &buf.payload,
            &mut self.means,
            &mut self.out.scratch,
        );
        match r {
            Ok(()) => self.out.put(pooled, buf.recv_ns, h.common.t_publish_ns),
            Err(e) => {
                let name = ch.desc.name.clone();
                self.reject(buf, &name, "pooling", &e.to_string())
            }
        }
    }

    pub(super) fn latencies(&mut self, buf: &FrameBuf) -> Result<(), RecordError> {
        let Some(ch) = self.services.get(buf.service).and_then(Option::as_ref) else {
            return Ok(());
        };
        let (Some(handle), Ok(h)) = (
            ch.latency,
            bytemuck::try_pod_read_unaligned::<ipc_schemas::StatsHeader>(&buf.header),
        ) else {
            return Ok(());
        };
        let name = ch.desc.name.clone();
        for r in crate::logfile::stats::stage_latencies(&h, &buf.payload) {
            match r {
                Ok(l) => {
                    self.out.scratch.clear();
                    l.encode(&mut self.out.scratch)
                        .map_err(|e| CodecError::Malformed {
                            message: "StageLatency",
                            why: e.to_string(),
                        })?;
                    self.out.put(handle, buf.recv_ns, h.common.t_publish_ns)?;
                }
                Err(e) => self
                    .out
                    .log_line(LogLevel::Warning, &format!("{name}: {e}"))?,
            }
        }
        Ok(())
    }

    pub(super) fn images(&mut self, buf: &FrameBuf) -> Result<(), RecordError> {
        let Ok(h) =
            bytemuck::try_pod_read_unaligned::<ipc_schemas::AttentionMapHeader>(&buf.header)
        else {
            return Ok(());
        };
        for (slot, cam) in h
            .cameras
            .iter()
            .take((h.n_cameras as usize).min(4))
            .enumerate()
        {
            let Some(ch) = self.services.get_mut(buf.service).and_then(Option::as_mut) else {
                return Ok(());
            };
            let handle = match ch.images[slot] {
                Some(handle) => handle,
                None => {
                    let spec = ChannelSpec::new(
                        image_topic(ch.desc.source, cam.camera_index),
                        ChannelKind::Image,
                        None,
                        &ch.desc.name,
                    );
                    let handle = self.out.w.channel(spec, false);
                    ch.images[slot] = Some(handle);
                    handle
                }
            };
            let (o, n) = (cam.offset as usize, cam.bytes as usize);
            let Some(grid) = buf.payload.get(o..o.saturating_add(n)) else {
                continue;
            };
            self.out.scratch.clear();
            encode_image(
                h.common.t_capture_ns,
                cam.camera_index,
                cam.rows,
                cam.cols,
                grid,
                &mut self.out.scratch,
            );
            self.out.put(handle, buf.recv_ns, h.common.t_publish_ns)?;
        }
        Ok(())
    }

    pub(super) fn reject(
        &mut self,
        buf: &FrameBuf,
        service: &str,
        kind: &str,
        reason: &str,
    ) -> Result<(), RecordError> {
        self.losses.rejected += 1;
        let n = self.losses.rejected;
        self.out.scratch.clear();
        encode_rejected(
            service,
            kind,
            reason,
            &buf.header,
            &buf.payload,
            &mut self.out.scratch,
        );
        self.out.put(
            self.out.rejects,
            buf.recv_ns,
            super::state::common(&buf.header).t_publish_ns,
        )?;
        // Every reject is in /vigil/rejects; the lines say so once they thin out.
        if n <= REJECTS_PRINTED || n.is_power_of_two() {
            let mut line = format!("rejected a frame of {service} ({n} so far): {reason}");
            if n == REJECTS_PRINTED {
                let next = (REJECTS_PRINTED + 1).next_power_of_two();
                line.push_str(&format!(
                    "; further rejections are reported only at counts {next}, {}, … (every \
                     rejected frame is kept in {})",
                    next * 2,
                    crate::logfile::REJECTS_TOPIC
                ));
            }
            self.out.warn(&line);
        }
        Ok(())
    }
}

/// Rejections reported one by one before the lines thin out to powers of two.
pub(super) const REJECTS_PRINTED: u64 = 20;
