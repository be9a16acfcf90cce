//! Hot-unplug: the simulator made to fail and return, behind
//! `Reconnecting`, directly and on the capture thread. The loss is
//! reported, calls keep returning while the device is away, the source is
//! reopened when it comes back, and numbering and clock continue across
//! the gap, which is counted.

use std::sync::atomic::{AtomicBool, AtomicU32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::capture::{Capture, Event};
use istnet_edge::camera::{Rate, Reconnecting, RetryPolicy, SimSource, Source, SourceError};
use istnet_edge::frame::{Frame, Intrinsics};
use istnet_edge::sim::SimConfig;

/// A "camera": the simulator, which fails while `plugged` is false.
struct Flaky {
    sim: SimSource,
    plugged: Arc<AtomicBool>,
}

impl Source for Flaky {
    fn describe(&self) -> String {
        "flaky-sim".into()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.sim.intrinsics()
    }

    fn frame_rate(&self) -> f64 {
        self.sim.frame_rate()
    }

    fn next_frame(&mut self, frame: &mut Frame, ann: &mut Annotation) -> Result<bool, SourceError> {
        if !self.plugged.load(Ordering::SeqCst) {
            return Err(SourceError::Device("USB device gone".into()));
        }
        self.sim.next_frame(frame, ann)
    }
}

/// Opens a fresh simulated camera (frame numbers restart at 0, as a real
/// device's do) when plugged; counts attempts.
fn opener(
    plugged: Arc<AtomicBool>,
    attempts: Arc<AtomicU32>,
) -> impl FnMut() -> Result<Flaky, SourceError> {
    move || {
        attempts.fetch_add(1, Ordering::SeqCst);
        if !plugged.load(Ordering::SeqCst) {
            return Err(SourceError::Device("no device".into()));
        }
        Ok(Flaky {
            sim: SimSource::new(SimConfig::default(), 3, None, 30.0, Rate::Unlimited),
            plugged: plugged.clone(),
        })
    }
}

fn fast_retry() -> RetryPolicy {
    RetryPolicy {
        initial: Duration::from_millis(2),
        max: Duration::from_millis(10),
        poll: Duration::from_millis(5),
    }
}

#[test]
fn unplugged_source_is_reported_retried_and_continued() {
    let plugged = Arc::new(AtomicBool::new(true));
    let attempts = Arc::new(AtomicU32::new(0));
    let mut src =
        Reconnecting::new(opener(plugged.clone(), attempts.clone()), fast_retry()).expect("opens");
    let mut frame = Frame::new(src.intrinsics());
    let mut ann = Annotation::default();
    let mut last = (0, 0);
    for i in 0..3 {
        assert!(src.next_frame(&mut frame, &mut ann).expect("frame"));
        assert_eq!(frame.sequence, i);
        last = (frame.sequence, frame.timestamp_us);
    }

    plugged.store(false, Ordering::SeqCst);
    let err = src.next_frame(&mut frame, &mut ann).expect_err("lost");
    assert!(matches!(err, SourceError::Lost { .. }), "{err}");
    assert!(err.is_transient());
    assert!(err.to_string().contains("USB device gone"), "{err}");
    assert!(!src.is_connected());
    // While away, every call comes back (transient), and reopening is
    // retried.
    let before = attempts.load(Ordering::SeqCst);
    for _ in 0..20 {
        let err = src
            .next_frame(&mut frame, &mut ann)
            .expect_err("still away");
        assert!(matches!(err, SourceError::Unavailable { .. }), "{err}");
        assert!(err.is_transient());
    }
    assert!(
        attempts.load(Ordering::SeqCst) > before,
        "no reopen attempts"
    );
    std::thread::sleep(Duration::from_millis(60));

    plugged.store(true, Ordering::SeqCst);
    let mut got = None;
    for _ in 0..200 {
        match src.next_frame(&mut frame, &mut ann) {
            Ok(true) => {
                got = Some((frame.sequence, frame.timestamp_us));
                break;
            }
            Ok(false) => panic!("stream ended"),
            Err(e) => assert!(e.is_transient(), "{e}"),
        }
    }
    let (seq, ts) = got.expect("reconnected");
    // The reopened simulator restarted at frame 0; the output continues
    // after the last frame, skipping what the outage cost (≥ 60 ms at
    // 30 fps ≥ 1 frame).
    assert!(seq > last.0 + 1, "sequence {seq} after {}", last.0);
    assert!(ts >= last.1 + 60_000, "timestamp {ts} after {}", last.1);
    assert!(
        !ann.instances.is_empty(),
        "frames carry their annotation again"
    );
    let stats = &src.stats;
    assert_eq!((stats.disconnects, stats.reconnects), (1, 1));
    assert!(
        stats.gap_frames >= 1 && stats.failed_attempts >= 1,
        "{stats:?}"
    );
    // And it keeps going, one frame at a time.
    assert!(src.next_frame(&mut frame, &mut ann).expect("frame"));
    assert_eq!(frame.sequence, seq + 1);
}

#[test]
fn capture_thread_keeps_reporting_while_the_camera_is_away() {
    let plugged = Arc::new(AtomicBool::new(true));
    let attempts = Arc::new(AtomicU32::new(0));
    let open = {
        let (p, a) = (plugged.clone(), attempts.clone());
        move || Reconnecting::new(opener(p, a), fast_retry())
    };
    let (capture, info) = Capture::spawn(open, 3).expect("starts");
    assert_eq!(info.name, "flaky-sim");
    let next = || capture.next(Duration::from_secs(10)).expect("an event");
    let mut sequences = Vec::new();
    while sequences.len() < 3 {
        match next() {
            Event::Frame(b) => {
                sequences.push(b.frame.sequence);
                capture.recycle(b);
            }
            other => panic!("{other:?}"),
        }
    }
    plugged.store(false, Ordering::SeqCst);
    // Frames already in flight may arrive first; then the loss, then
    // waiting reports: the consumer is never left blocked.
    let mut waiting = 0;
    while waiting < 5 {
        match next() {
            Event::Frame(b) => capture.recycle(b),
            Event::Waiting(b, e) => {
                assert!(e.is_transient(), "{e}");
                waiting += 1;
                capture.recycle(b);
            }
            Event::End(e) => panic!("ended: {e:?}"),
        }
    }
    plugged.store(true, Ordering::SeqCst);
    let resumed = loop {
        match next() {
            Event::Frame(b) => break b,
            Event::Waiting(b, _) => capture.recycle(b),
            Event::End(e) => panic!("ended: {e:?}"),
        }
    };
    assert!(resumed.frame.sequence > *sequences.last().unwrap());
    capture.recycle(resumed);
}

#[test]
fn a_source_that_cannot_open_is_an_error_at_start() {
    let plugged = Arc::new(AtomicBool::new(false));
    let attempts = Arc::new(AtomicU32::new(0));
    let open = {
        let (p, a) = (plugged.clone(), attempts.clone());
        move || Reconnecting::new(opener(p, a), fast_retry())
    };
    let err = Capture::spawn(open, 2).err().expect("no device");
    assert_eq!(err.to_string(), "no device");
}
