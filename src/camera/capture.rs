//! The source thread: a [`Capture`] opens a [`Source`] on its own thread
//! (camera SDK handles are not `Send`: they never leave it) and fills
//! frames from a fixed pool, handing them to the consumer over a bounded
//! channel; the consumer gives each frame back when done. Nothing is
//! allocated per frame (the pool's buffers circulate; bounded channels do
//! not allocate per message).
//!
//! When the consumer is slow, every buffer is in its hands and the thread
//! waits: the device's own queue then drops frames, which its frame
//! counter reveals as gaps in [`Frame::sequence`].

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use super::{Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

/// What the opened source said about itself.
#[derive(Clone, Debug, PartialEq)]
pub struct StreamInfo {
    pub name: String,
    pub intrinsics: Intrinsics,
    pub frame_rate: f64,
}

/// One pooled buffer: a frame and its annotation.
#[derive(Debug)]
pub struct Captured {
    pub frame: Frame,
    pub annotation: Annotation,
}

/// What the source thread reports.
#[derive(Debug)]
pub enum Event {
    /// A filled buffer; give it back with [`Capture::recycle`].
    Frame(Captured),
    /// The source could not deliver now but may again (device lost or
    /// away); the buffer comes back with the event.
    Waiting(Captured, SourceError),
    /// The stream ended, or failed for good; the thread has stopped.
    End(Option<SourceError>),
}

/// A source running on its own thread with a pool of `pool` buffers.
pub struct Capture {
    events: Receiver<Event>,
    free: SyncSender<Captured>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Capture {
    /// Opens a source with `open` on a new thread and streams it into a
    /// pool of `pool` buffers (at least 2) sized for its intrinsics.
    /// Returns once the source is open, or with its opening error.
    pub fn spawn<S, F>(open: F, pool: usize) -> Result<(Capture, StreamInfo), SourceError>
    where
        S: Source,
        F: FnOnce() -> Result<S, SourceError> + Send + 'static,
    {
        let pool = pool.max(2);
        let (events_tx, events) = sync_channel(pool + 1);
        let (free, free_rx) = sync_channel(pool);
        let (started_tx, started) = sync_channel(1);
        let seed = free.clone();
        let stop = Arc::new(AtomicBool::new(false));
        let thread_stop = stop.clone();
        let thread = std::thread::Builder::new()
            .name("istnet-capture".into())
            .spawn(move || {
                let source = match open() {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = started_tx.send(Err(e));
                        return;
                    }
                };
                let info = StreamInfo {
                    name: source.describe(),
                    intrinsics: source.intrinsics(),
                    frame_rate: source.frame_rate(),
                };
                for _ in 0..pool {
                    // Cannot fail: the channel holds `pool` buffers.
                    let _ = seed.try_send(Captured {
                        frame: Frame::new(info.intrinsics),
                        annotation: Annotation::default(),
                    });
                }
                drop(seed);
                if started_tx.send(Ok(info)).is_ok() {
                    run(source, free_rx, events_tx, thread_stop);
                }
            })
            .map_err(|e| SourceError::Device(format!("cannot start the capture thread: {e}")))?;
        let info = match started.recv() {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => return Err(e),
            Err(_) => {
                return Err(SourceError::Device(
                    "the capture thread stopped while opening the source".into(),
                ))
            }
        };
        Ok((
            Capture {
                events,
                free,
                stop,
                thread: Some(thread),
            },
            info,
        ))
    }

    /// The next event, waiting at most `timeout`; `None` on timeout.
    pub fn next(&self, timeout: Duration) -> Option<Event> {
        match self.events.recv_timeout(timeout) {
            Ok(e) => Some(e),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => Some(Event::End(Some(SourceError::Device(
                "capture thread stopped".into(),
            )))),
        }
    }

    /// Gives a buffer back to the pool.
    pub fn recycle(&self, buffer: Captured) {
        // Full only if a buffer is recycled twice; the extra one is dropped.
        let _ = self.free.try_send(buffer);
    }
}

impl Drop for Capture {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblock a thread waiting to send.
        while self.events.try_recv().is_ok() {}
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn run<S: Source>(
    mut source: S,
    free: Receiver<Captured>,
    events: SyncSender<Event>,
    stop: Arc<AtomicBool>,
) {
    while !stop.load(Ordering::Relaxed) {
        let mut buf = match free.recv_timeout(Duration::from_millis(50)) {
            Ok(b) => b,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let event = match source.next_frame(&mut buf.frame, &mut buf.annotation) {
            Ok(true) => Event::Frame(buf),
            Ok(false) => Event::End(None),
            Err(e) if e.is_transient() => Event::Waiting(buf, e),
            Err(e) => Event::End(Some(e)),
        };
        let end = matches!(event, Event::End(_));
        if events.send(event).is_err() || end {
            return;
        }
    }
}
