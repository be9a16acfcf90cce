//! The per-frame output path allocates nothing in steady state: encoding a
//! frame's poses (PoseStream), handing them to the serial sink, decoding a
//! stream, and reshaping a frame buffer. A counting global allocator counts
//! the allocations made by the test's own thread.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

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
