//! The MCAP file writer behind `vigil record`: chunked, flushed on demand, rotated by size or
//! duration, finished cleanly.
//!
//! Channels are declared once as [`ChannelSpec`]s and get a stable [`ChannelHandle`]; each file
//! registers a channel when its first message arrives. Every file of a rotated set starts the
//! same way — the run's metadata record and attachments (written before any chunk, because they
//! close the current one), then the latest message of each latched channel (`context`,
//! `episode`) — so every file explains itself. Bytes are counted as they reach the file, which
//! drives size rotation and the recorder's MB/s.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use mcap::records::MessageHeader;
use mcap::{Attachment, Compression, McapError, WriteOptions};

use super::{ChannelSpec, DESCRIPTOR_SET, PROFILE};

/// How files are written.
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// The file, or with rotation the name that `_0000`, `_0001`… are inserted into.
    pub out: PathBuf,
    pub compression: Option<Compression>,
    /// Uncompressed bytes per chunk before it is closed.
    pub chunk_size: u64,
    /// Start a new file after this many bytes.
    pub rotate_bytes: Option<u64>,
    /// Start a new file after this much log time, ns.
    pub rotate_ns: Option<u64>,
    /// `fdatasync` after every flush, so a power loss keeps what was flushed.
    pub sync: bool,
}

/// Why writing failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    #[error("cannot create {path}: {source}")]
    Create { path: PathBuf, source: io::Error },
    #[error("writing {path}: {source}")]
    Mcap { path: PathBuf, source: McapError },
    #[error("syncing {path}: {source}")]
    Sync { path: PathBuf, source: io::Error },
    #[error("no file is open (the writer was finished)")]
    Finished,
}

/// A channel of a [`LogWriter`], valid across rotations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct ChannelHandle(pub usize);

/// A file handle that counts the bytes written through it.
struct Counting {
    file: File,
    bytes: Arc<AtomicU64>,
}

impl Write for Counting {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let n = self.file.write(buf)?;
        self.bytes.fetch_add(n as u64, Ordering::Relaxed);
        Ok(n)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl Seek for Counting {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.file.seek(pos)
    }
}

struct Open {
    mcap: mcap::Writer<BufWriter<Counting>>,
    sync: File,
    path: PathBuf,
    opened_log_ns: u64,
    bytes_at_open: u64,
    ids: Vec<Option<u16>>,
    schema_ids: BTreeMap<String, u16>,
}

struct Channel {
    spec: ChannelSpec,
    latched: bool,
    last: Option<(u64, u64, Vec<u8>)>,
    sequence: u32,
}

/// Writes one run as one MCAP file, or a rotated set.
pub struct LogWriter {
    opts: WriterOptions,
    open: Option<Open>,
    channels: Vec<Channel>,
    run: Vec<mcap::records::Metadata>,
    attachments: Vec<(String, String, Vec<u8>)>,
    bytes: Arc<AtomicU64>,
    paths: Vec<PathBuf>,
    /// A write error made it start a new file: later files are numbered.
    restarted: bool,
}

fn rotated_path(out: &Path, index: usize) -> PathBuf {
    let stem = out
        .file_stem()
        .map_or_else(|| "vigil".to_string(), |s| s.to_string_lossy().into_owned());
    let ext = out
        .extension()
        .map_or_else(|| "mcap".to_string(), |e| e.to_string_lossy().into_owned());
    out.with_file_name(format!("{stem}_{index:04}.{ext}"))
}

impl LogWriter {
    /// Opens the first file and writes the run metadata record `run_name` and `attachments`.
    pub fn create(
        opts: WriterOptions,
        run_name: &str,
        run: BTreeMap<String, String>,
        attachments: Vec<(String, String, Vec<u8>)>,
        log_ns: u64,
    ) -> Result<LogWriter, WriteError> {
        let mut w = LogWriter {
            opts,
            open: None,
            channels: Vec::new(),
            run: vec![mcap::records::Metadata {
                name: run_name.to_string(),
                metadata: run,
            }],
            attachments,
            bytes: Arc::new(AtomicU64::new(0)),
            paths: Vec::new(),
            restarted: false,
        };
        w.open_file(log_ns)?;
        Ok(w)
    }

    fn rotating(&self) -> bool {
        self.opts.rotate_bytes.is_some() || self.opts.rotate_ns.is_some() || self.restarted
    }

    /// Abandons the open file (after a write error; it stays readable up to its last flush)
    /// and starts the next one, `<stem>_<n>.mcap`.
    pub fn restart(&mut self, log_ns: u64) -> Result<(), WriteError> {
        if let Some(open) = self.open.take() {
            // Its summary may not fit; what was flushed is readable and recoverable.
            drop(open);
        }
        self.restarted = true;
        self.open_file(log_ns)
    }

    /// Whether the output's file system has room for a few chunks (statvfs).
    pub fn has_room(&self) -> bool {
        let dir = self
            .opts
            .out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let Ok(c) = std::ffi::CString::new(dir.as_os_str().as_encoded_bytes()) else {
            return false;
        };
        // SAFETY: statvfs only writes into the zeroed struct we own and reads the NUL-terminated
        // path we pass; both outlive the call.
        let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
        // SAFETY: as above.
        if unsafe { libc::statvfs(c.as_ptr(), &mut st) } != 0 {
            return false;
        }
        let free = st.f_bavail.saturating_mul(st.f_frsize);
        free >= 2 * self.opts.chunk_size + (1 << 20)
    }

    fn open_file(&mut self, log_ns: u64) -> Result<(), WriteError> {
        let path = if self.rotating() {
            rotated_path(&self.opts.out, self.paths.len())
        } else {
            self.opts.out.clone()
        };
        let create = |source| WriteError::Create {
            path: path.clone(),
            source,
        };
        let file = File::create(&path).map_err(create)?;
        let sync = file.try_clone().map_err(create)?;
        let counting = Counting {
            file,
            bytes: Arc::clone(&self.bytes),
        };
        let mcap_err = |source| WriteError::Mcap {
            path: path.clone(),
            source,
        };
        let mut mcap = WriteOptions::new()
            .profile(PROFILE)
            .library(concat!("vigil ", env!("CARGO_PKG_VERSION")))
            .compression(self.opts.compression)
            .chunk_size(Some(self.opts.chunk_size))
            .create(BufWriter::with_capacity(1 << 20, counting))
            .map_err(mcap_err)?;
        for m in &self.run {
            mcap.write_metadata(m).map_err(mcap_err)?;
        }
        for (name, media_type, data) in &self.attachments {
            mcap.attach(&Attachment {
                log_time: log_ns,
                create_time: log_ns,
                name: name.clone(),
                media_type: media_type.clone(),
                data: std::borrow::Cow::Borrowed(data),
            })
            .map_err(mcap_err)?;
        }
        self.paths.push(path.clone());
        self.open = Some(Open {
            mcap,
            sync,
            path,
            opened_log_ns: log_ns,
            bytes_at_open: self.bytes.load(Ordering::Relaxed),
            ids: vec![None; self.channels.len()],
            schema_ids: BTreeMap::new(),
        });
        for h in 0..self.channels.len() {
            if let Some((log_time, publish_time, data)) = self.channels[h].last.take() {
                let r = self.write(ChannelHandle(h), log_time, publish_time, &data);
                self.channels[h].last = Some((log_time, publish_time, data));
                r?;
            }
        }
        Ok(())
    }

    /// Declares a channel (once per topic); `latched` channels are repeated at the start of
    /// every rotated file.
    pub fn channel(&mut self, spec: ChannelSpec, latched: bool) -> ChannelHandle {
        if let Some(i) = self
            .channels
            .iter()
            .position(|c| c.spec.topic == spec.topic)
        {
            return ChannelHandle(i);
        }
        self.channels.push(Channel {
            spec,
            latched,
            last: None,
            sequence: 0,
        });
        if let Some(open) = &mut self.open {
            open.ids.push(None);
        }
        ChannelHandle(self.channels.len() - 1)
    }

    fn channel_id(&mut self, h: ChannelHandle) -> Result<u16, WriteError> {
        let open = self.open.as_mut().ok_or(WriteError::Finished)?;
        if let Some(id) = open.ids.get(h.0).copied().flatten() {
            return Ok(id);
        }
        let spec = &self.channels[h.0].spec;
        let mcap_err = |source| WriteError::Mcap {
            path: open.path.clone(),
            source,
        };
        let schema_id = match open.schema_ids.get(&spec.schema) {
            Some(&id) => id,
            None => {
                let id = open
                    .mcap
                    .add_schema(&spec.schema, "protobuf", DESCRIPTOR_SET)
                    .map_err(mcap_err)?;
                open.schema_ids.insert(spec.schema.clone(), id);
                id
            }
        };
        let id = open
            .mcap
            .add_channel(schema_id, &spec.topic, "protobuf", &spec.metadata)
            .map_err(mcap_err)?;
        if open.ids.len() <= h.0 {
            open.ids.resize(h.0 + 1, None);
        }
        open.ids[h.0] = Some(id);
        Ok(id)
    }

    /// Whether the open file is due for rotation at `log_ns`.
    fn due(&self, log_ns: u64) -> bool {
        let Some(open) = &self.open else { return false };
        let bytes = self.bytes.load(Ordering::Relaxed) - open.bytes_at_open;
        self.opts.rotate_bytes.is_some_and(|b| bytes >= b)
            || self
                .opts
                .rotate_ns
                .is_some_and(|d| log_ns.saturating_sub(open.opened_log_ns) >= d)
    }

    /// Writes one message, rotating first when the open file is due.
    pub fn write(
        &mut self,
        h: ChannelHandle,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        if self.due(log_time) {
            self.finish_file()?;
            self.open_file(log_time)?;
        }
        let channel_id = self.channel_id(h)?;
        let c = &mut self.channels[h.0];
        let header = MessageHeader {
            channel_id,
            sequence: c.sequence,
            log_time,
            publish_time,
        };
        c.sequence = c.sequence.wrapping_add(1);
        if c.latched {
            let last = c.last.get_or_insert_with(|| (0, 0, Vec::new()));
            last.0 = log_time;
            last.1 = publish_time;
            last.2.clear();
            last.2.extend_from_slice(data);
        }
        let open = self.open.as_mut().ok_or(WriteError::Finished)?;
        open.mcap
            .write_to_known_channel(&header, data)
            .map_err(|source| WriteError::Mcap {
                path: open.path.clone(),
                source,
            })
    }

    /// Writes a metadata record now and again at the start of every later file.
    pub fn metadata(
        &mut self,
        name: &str,
        map: BTreeMap<String, String>,
    ) -> Result<(), WriteError> {
        let m = mcap::records::Metadata {
            name: name.to_string(),
            metadata: map,
        };
        let open = self.open.as_mut().ok_or(WriteError::Finished)?;
        open.mcap
            .write_metadata(&m)
            .map_err(|source| WriteError::Mcap {
                path: open.path.clone(),
                source,
            })?;
        self.run.push(m);
        Ok(())
    }

    /// Closes the current chunk and hands every byte to the kernel (and to the disk with
    /// `sync`): a reader of a killed file gets everything up to here.
    pub fn flush(&mut self) -> Result<(), WriteError> {
        let sync = self.opts.sync;
        let open = self.open.as_mut().ok_or(WriteError::Finished)?;
        open.mcap.flush().map_err(|source| WriteError::Mcap {
            path: open.path.clone(),
            source,
        })?;
        if sync {
            open.sync.sync_data().map_err(|source| WriteError::Sync {
                path: open.path.clone(),
                source,
            })?;
        }
        Ok(())
    }

    fn finish_file(&mut self) -> Result<(), WriteError> {
        let Some(mut open) = self.open.take() else {
            return Ok(());
        };
        let mcap_err = |source| WriteError::Mcap {
            path: open.path.clone(),
            source,
        };
        open.mcap.finish().map_err(mcap_err)?;
        let mut inner = open.mcap.into_inner();
        inner.flush().map_err(|source| WriteError::Sync {
            path: open.path.clone(),
            source,
        })?;
        if self.opts.sync {
            open.sync.sync_data().map_err(|source| WriteError::Sync {
                path: open.path.clone(),
                source,
            })?;
        }
        Ok(())
    }

    /// Writes the summary and closes the file; returns every file written.
    pub fn finish(&mut self) -> Result<Vec<PathBuf>, WriteError> {
        self.finish_file()?;
        Ok(self.paths.clone())
    }

    /// Bytes that reached the file system so far, over all files.
    pub fn bytes_written(&self) -> u64 {
        self.bytes.load(Ordering::Relaxed)
    }

    /// Files opened so far.
    pub fn paths(&self) -> &[PathBuf] {
        &self.paths
    }
}

impl Drop for LogWriter {
    fn drop(&mut self) {
        if self.open.is_some() {
            let _ = self.finish_file();
        }
    }
}
