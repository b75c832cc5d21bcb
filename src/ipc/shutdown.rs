//! Ending a process on SIGINT or SIGTERM whatever it is waiting on.
//!
//! iceoryx2 keeps only the *last* signal a process received, and reading it clears it. A
//! stopped process that is sent SIGTERM and then SIGCONT (how a supervisor ends a paused
//! process) receives both when it continues, and the SIGCONT overwrites the SIGTERM: the
//! request is lost and the process sleeps on (seen: `vigil record` never finishing its file).
//! vigil therefore latches the request itself. [`install`] lets iceoryx2 register its
//! handlers first, then replaces the two for SIGINT and SIGTERM with one that sets a flag
//! that is never cleared and writes a byte into a self-pipe. [`requested`] reads the flag;
//! [`wake`] is the pipe's read end, which a `WaitSet` watches beside the frames' listeners so
//! a sleeping process wakes at once; [`sleep`] waits in bounded slices for loops without a
//! `WaitSet`.

use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use iceoryx2::prelude::{FileDescriptor, FileDescriptorBased, SynchronousMultiplexing};

static REQUESTED: AtomicBool = AtomicBool::new(false);
/// The self-pipe's write end; -1 until [`install`] made it.
static PIPE_WRITE: AtomicI32 = AtomicI32::new(-1);
static WAKE: OnceLock<Wake> = OnceLock::new();

/// The longest slice [`sleep`] sleeps before it looks at the request again.
pub const SLICE: Duration = Duration::from_millis(20);

/// Why the handlers could not be installed.
#[derive(Debug, thiserror::Error)]
pub enum ShutdownError {
    #[error("cannot create the shutdown pipe: {0}")]
    Pipe(std::io::Error),
    #[error("cannot install the {signal} handler: {source}")]
    Handler {
        signal: &'static str,
        source: std::io::Error,
    },
}

/// The self-pipe's read end: readable once termination was requested.
#[derive(Debug)]
pub struct Wake {
    fd: FileDescriptor,
}

impl FileDescriptorBased for Wake {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Wake {}

extern "C" fn on_terminate(_signal: libc::c_int) {
    REQUESTED.store(true, Ordering::SeqCst);
    let fd = PIPE_WRITE.load(Ordering::SeqCst);
    if fd >= 0 {
        let byte = 1u8;
        // SAFETY: write(2) is async-signal-safe; `fd` is the pipe's write end, open for the
        // life of the process, and the buffer is one byte on this stack frame. A full pipe
        // (non-blocking) just fails: one byte is already enough to wake a reader.
        unsafe {
            libc::write(fd, (&byte as *const u8).cast(), 1);
        }
    }
}

/// Installs vigil's SIGINT and SIGTERM handlers (once per process; later calls do nothing).
pub fn install() -> Result<(), ShutdownError> {
    if WAKE.get().is_some() {
        return Ok(());
    }
    // iceoryx2 registers its handlers the first time anything asks it for a signal; ask now,
    // so it cannot replace ours later.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: pipe2 writes two descriptors into the two-element array it is given.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_NONBLOCK | libc::O_CLOEXEC) } != 0 {
        return Err(ShutdownError::Pipe(std::io::Error::last_os_error()));
    }
    let read = FileDescriptor::new(fds[0]).ok_or_else(|| {
        ShutdownError::Pipe(std::io::Error::other("pipe2 gave an invalid descriptor"))
    })?;
    PIPE_WRITE.store(fds[1], Ordering::SeqCst);
    let _ = WAKE.set(Wake { fd: read });
    for (signal, name) in [(libc::SIGINT, "SIGINT"), (libc::SIGTERM, "SIGTERM")] {
        // SAFETY: a zeroed sigaction is a valid value to fill in; the handler is an
        // `extern "C" fn(c_int)` that only touches atomics and write(2); SA_RESTART keeps
        // other blocking calls from failing with EINTR (waits wake through the pipe).
        let rc = unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_terminate as *const () as libc::sighandler_t;
            action.sa_flags = libc::SA_RESTART;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut())
        };
        if rc != 0 {
            return Err(ShutdownError::Handler {
                signal: name,
                source: std::io::Error::last_os_error(),
            });
        }
    }
    Ok(())
}

/// Whether SIGINT or SIGTERM arrived since [`install`] (never cleared).
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// Asks this process to end, as a signal would (tests, and a command that ends itself).
pub fn request() {
    on_terminate(0);
}

/// The pipe a `WaitSet` attaches to wake on a termination request; None before [`install`].
pub fn wake() -> Option<&'static Wake> {
    WAKE.get()
}

/// Termination was requested: the caller should finish and exit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("termination requested (SIGINT or SIGTERM)")]
pub struct Terminated;

/// `Err(Terminated)` once termination was requested.
pub fn check() -> Result<(), Terminated> {
    if requested() {
        Err(Terminated)
    } else {
        Ok(())
    }
}

/// Sleeps for `d`, or less when termination is requested (then `Err(Terminated)`).
pub fn sleep(d: Duration) -> Result<(), Terminated> {
    let until = Instant::now() + d;
    loop {
        check()?;
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(());
        }
        std::thread::sleep(left.min(SLICE));
    }
}

/// Attaches [`wake`] to `waitset`, so a termination request ends its wait at once (the guard
/// must live as long as the waits; check [`requested`] after each one).
pub fn attach(
    waitset: &iceoryx2::prelude::WaitSet<iceoryx2::prelude::ipc::Service>,
) -> Result<
    Option<iceoryx2::prelude::WaitSetGuard<'_, 'static, iceoryx2::prelude::ipc::Service>>,
    iceoryx2::waitset::WaitSetAttachmentError,
> {
    match wake() {
        Some(w) => waitset.attach_notification(w).map(Some),
        None => Ok(None),
    }
}
