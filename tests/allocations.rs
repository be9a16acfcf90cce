//! The per-frame paths allocate nothing in steady state: on the output side
//! encoding a frame's poses (PoseStream), handing them to the serial sink,
//! decoding a stream, and reshaping a frame buffer; on the input side a
//! camera source converting device buffers (YUYV colour, Z16 depth) into
//! frames on the capture thread and the consumer taking and returning
//! them. A counting global allocator counts allocations per thread.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::capture::{Capture, Event};
use istnet_edge::camera::convert::{fill_frame, ColorBuffer, ColorFormat, DepthBuffer};
use istnet_edge::camera::{Source, SourceError};
use istnet_edge::frame::{Frame, Intrinsics};
use istnet_edge::math::{Mat3, Vec3};
use istnet_edge::pose::{Category, Pose};
use istnet_edge::protocol::Decoder;
use istnet_edge::sink::serial::{SerialConfig, SerialSink};
use istnet_edge::sink::{Counters, PoseStream, ReportedPose};

thread_local! {
    static ALLOCATIONS: Cell<u64> = const { Cell::new(0) };
}

struct Counting;

// SAFETY: forwards to the system allocator; only adds a thread-local count.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations() -> u64 {
    ALLOCATIONS.with(|c| c.get())
}

#[test]
fn output_path_allocates_nothing_in_steady_state() {
    let pose = Pose {
        category: Category::Bowl,
        rotation: Mat3::rot_y(1.0),
        translation: Vec3::new(0.05, 0.02, 0.9),
        size: Vec3::new(0.15, 0.06, 0.15),
    };
    let objects: Vec<ReportedPose> = (0..6)
        .map(|i| ReportedPose {
            object_id: i,
            pose,
            confidence: 0.9,
            flags: 0,
        })
        .collect();
    let mut stream = PoseStream::new();
    let mut decoder = Decoder::new();
    let mut config = SerialConfig::new("/nonexistent/ttyUSB9", 921_600);
    config.backoff_min = std::time::Duration::from_millis(1);
    let sink = SerialSink::start(config);
    let mut frame = Frame::new(Intrinsics::REAL275);
    let counters = Counters::default();

    let mut run = |i: u64| {
        // A status message every 10th frame (stream time steps of 0.1 s).
        let bytes = stream.frame(i, i * 100_000, &objects, &counters);
        for &b in bytes {
            let _ = decoder.push(b);
        }
        sink.send(bytes);
        frame.reshape(Intrinsics::CAMERA25);
    };
    for i in 0..20 {
        run(i); // warm-up: buffers reach their working size
    }
    let before = allocations();
    for i in 20..520 {
        run(i);
    }
    let during = allocations() - before;
    sink.close();
    assert_eq!(during, 0, "{during} allocations in 500 steady-state frames");
}

/// A camera stand-in: device-layout buffers converted by the real
/// conversion code; publishes its thread's allocation count each frame.
struct DeviceBuffers {
    yuyv: Vec<u8>,
    z16: Vec<u8>,
    sequence: u64,
    thread_allocations: Arc<AtomicU64>,
}

impl Source for DeviceBuffers {
    fn describe(&self) -> String {
        "device-buffers".into()
    }

    fn intrinsics(&self) -> Intrinsics {
        Intrinsics::REAL275
    }

    fn frame_rate(&self) -> f64 {
        30.0
    }

    fn next_frame(&mut self, frame: &mut Frame, ann: &mut Annotation) -> Result<bool, SourceError> {
        self.thread_allocations
            .store(allocations(), Ordering::SeqCst);
        let k = Intrinsics::REAL275;
        let color = ColorBuffer {
            data: &self.yuyv,
            width: k.width,
            height: k.height,
            stride: 2 * k.width as usize,
            format: ColorFormat::Yuyv,
        };
        let depth = DepthBuffer {
            data: &self.z16,
            width: k.width,
            height: k.height,
            stride: 2 * k.width as usize,
            metres_per_unit: 0.0001,
        };
        fill_frame(frame, k, &color, &depth).map_err(|error| SourceError::Convert {
            device: "device-buffers".into(),
            error,
        })?;
        frame.sequence = self.sequence;
        self.sequence += 1;
        ann.clear();
        Ok(true)
    }
}

#[test]
fn camera_input_path_allocates_nothing_in_steady_state() {
    let n = Intrinsics::REAL275.pixel_count();
    let thread_allocations = Arc::new(AtomicU64::new(0));
    let published = thread_allocations.clone();
    let open = move || {
        Ok(DeviceBuffers {
            yuyv: (0..2 * n).map(|i| (i * 7 % 251) as u8).collect(),
            z16: (0..n)
                .flat_map(|i| ((i % 9000) as u16).to_le_bytes())
                .collect(),
            sequence: 0,
            thread_allocations: published,
        })
    };
    let (capture, _) = Capture::spawn(open, 3).expect("starts");
    let take = |count: usize, pause: Duration| {
        let mut last = 0;
        for _ in 0..count {
            std::thread::sleep(pause);
            match capture.next(Duration::from_secs(30)) {
                Some(Event::Frame(b)) => {
                    last = b.frame.sequence;
                    capture.recycle(b);
                }
                other => panic!("{other:?}"),
            }
        }
        last
    };
    // Warm-up. The first time a thread waits on a channel, std's channel
    // allocates its waiter slot once: let the capture thread wait for free
    // buffers (slow consumer), then the consumer wait for frames (fast).
    take(6, Duration::from_millis(20));
    take(10, Duration::ZERO);
    let consumer_before = allocations();
    let capture_before = thread_allocations.load(Ordering::SeqCst);
    let last = take(50, Duration::ZERO);
    let consumer = allocations() - consumer_before;
    let capture_thread = thread_allocations.load(Ordering::SeqCst) - capture_before;
    assert!(last >= 65, "frames flowed: {last}");
    assert_eq!(
        capture_thread, 0,
        "capture thread allocated {capture_thread} times in 50 frames"
    );
    assert_eq!(
        consumer, 0,
        "consumer allocated {consumer} times in 50 frames"
    );
}

#[test]
fn preparing_objects_allocates_nothing_after_the_first() {
    use istnet_edge::prep::{Prep, PrepConfig};
    use istnet_edge::recording::Recording;
    use istnet_edge::sim::rng::Rng;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    let mut rec = Recording::open(&dir).expect("fixture");
    let mut frame = Frame::new(rec.info.intrinsics);
    let mut ann = Annotation::default();
    rec.read_frame(0, &mut frame, &mut ann).expect("frame");
    let ids: Vec<u8> = ann
        .instances
        .iter()
        .filter(|l| l.category.is_some())
        .map(|l| l.id)
        .collect();
    let mut prep = Prep::new(PrepConfig::edge());
    let mut rng = Rng::new(3);
    for &id in &ids {
        prep.prepare(&frame, &ann.mask, id, &mut rng)
            .expect("object");
    }
    let before = allocations();
    for round in 0..20 {
        for &id in &ids {
            prep.prepare(&frame, &ann.mask, id, &mut rng)
                .unwrap_or_else(|e| panic!("round {round}, object {id}: {e}"));
        }
    }
    assert_eq!(allocations() - before, 0, "allocations while preparing");
}
