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

#[test]
fn tabletop_regions_and_their_inputs_allocate_nothing_after_the_first_frames() {
    use istnet_edge::classify::RegionPrep;
    use istnet_edge::recording::Recording;
    use istnet_edge::segment::tabletop::{Tabletop, TabletopConfig};
    use istnet_edge::sim::rng::Rng;
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    let mut rec = Recording::open(&dir).expect("fixture");
    let frames: Vec<Frame> = (0..rec.len())
        .map(|i| {
            let mut frame = Frame::new(rec.info.intrinsics);
            rec.read_frame(i, &mut frame, &mut Annotation::default())
                .expect("frame");
            frame
        })
        .collect();
    let mut tabletop = Tabletop::new(TabletopConfig::default());
    let mut prep = RegionPrep::new();
    let mut mask = Vec::new();
    let mut rng = Rng::new(5);
    let mut pass = |tabletop: &mut Tabletop, mask: &mut Vec<u8>| {
        let mut prepared = 0;
        for frame in &frames {
            let Ok(count) = tabletop.find(frame, mask).map(|r| r.len()) else {
                continue;
            };
            let plane = tabletop.plane().expect("a plane with the regions");
            for i in 0..count {
                let region = tabletop.regions()[i];
                prepared += prep.prepare(frame, mask, &region, &plane, &mut rng).is_ok() as usize;
            }
        }
        prepared
    };
    // The first pass over all frames sizes every buffer.
    let first = pass(&mut tabletop, &mut mask);
    assert!(first > 30, "{first} regions prepared");
    let before = allocations();
    for _ in 0..3 {
        assert_eq!(pass(&mut tabletop, &mut mask), first);
    }
    assert_eq!(allocations() - before, 0, "allocations in steady state");
}

/// Frames held in memory, played round and round; records how often its
/// thread allocated outside `next_frame` (the pipeline's own code on the
/// source thread), from frame `from` on.
struct Looping {
    frames: istnet_edge::camera::MemorySource,
    delivered: usize,
    from: usize,
    left_at: u64,
    outside: Arc<AtomicU64>,
}

impl Source for Looping {
    fn describe(&self) -> String {
        self.frames.describe()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.frames.intrinsics()
    }

    fn frame_rate(&self) -> f64 {
        30.0
    }

    fn next_frame(&mut self, frame: &mut Frame, ann: &mut Annotation) -> Result<bool, SourceError> {
        if self.delivered > self.from {
            self.outside
                .fetch_add(allocations() - self.left_at, Ordering::SeqCst);
        }
        let more = self.frames.next_frame(frame, ann)?;
        self.delivered += 1;
        self.left_at = allocations();
        Ok(more)
    }
}

/// Recorded masks that note the inference thread's allocation count at the
/// start of each frame.
struct CountingSegmenter {
    at_frame: Arc<Vec<AtomicU64>>,
    frame: usize,
}

impl istnet_edge::segment::Segmenter for CountingSegmenter {
    fn describe(&self) -> String {
        "counting recorded masks".into()
    }

    fn segment(
        &mut self,
        frame: &Frame,
        truth: &Annotation,
        out: &mut istnet_edge::segment::Segmentation,
    ) -> Result<(), istnet_edge::segment::SegmentError> {
        if let Some(slot) = self.at_frame.get(self.frame) {
            slot.store(allocations(), Ordering::SeqCst);
        }
        self.frame += 1;
        istnet_edge::segment::RecordedMasks.segment(frame, truth, out)
    }
}

/// The real outputs (the protocol to a discarding writer, the results
/// file), counting the output thread's allocations from frame `from` on.
struct CountingOutputs {
    inner: istnet_edge::output::Outputs,
    seen: usize,
    from: usize,
    counted: Arc<AtomicU64>,
    last: u64,
}

impl istnet_edge::pipeline::Output for CountingOutputs {
    fn frame(
        &mut self,
        r: &istnet_edge::pipeline::FrameResult,
        c: &istnet_edge::pipeline::Counters,
    ) -> anyhow::Result<()> {
        let result = self.inner.frame(r, c);
        let now = allocations();
        if self.seen > self.from {
            self.counted.fetch_add(now - self.last, Ordering::SeqCst);
        }
        self.seen += 1;
        self.last = allocations();
        result
    }

    fn idle(&mut self, e: Duration, c: &istnet_edge::pipeline::Counters) -> anyhow::Result<()> {
        self.inner.idle(e, c)
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        self.inner.finish()
    }
}

#[test]
fn pipeline_allocates_only_inside_tracts_runs_in_steady_state() {
    use istnet_edge::camera::{MemorySource, ReplayRate, ReplaySource};
    use istnet_edge::estimator::{Estimator, EstimatorOptions};
    use istnet_edge::output::{Outputs, ProtocolOutput, ResultsFile};
    use istnet_edge::pipeline::{self, Delivery, PipelineConfig};
    use istnet_edge::prep::Prep;
    use istnet_edge::sim::rng::Rng;
    use istnet_edge::sink::Wire;

    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let model = root.join("models/istnet-edge.onnx");
    let mut replay = ReplaySource::open(
        &root.join("tests/fixtures/sim_test_8"),
        ReplayRate::Unlimited,
        false,
    )
    .expect("fixture");
    let memory = MemorySource::read(&mut replay, usize::MAX).expect("frames");
    let frames = memory.frames();
    let objects: Vec<usize> = frames
        .iter()
        .map(|(_, a)| a.instances.iter().filter(|l| l.category.is_some()).count())
        .collect();

    // tract's own allocations in one run of each batch size.
    let mut estimator = Estimator::load(&model, EstimatorOptions::default()).expect("model");
    let mut prep = Prep::new(estimator.info().prep.clone());
    let (frame, ann) = &frames[0];
    let label = ann
        .instances
        .iter()
        .find(|l| l.category.is_some())
        .expect("object");
    prep.prepare(frame, &ann.mask, label.id, &mut Rng::new(1))
        .expect("prepared");
    let category = label.category.expect("category");
    let mut per_run = [0u64; 5];
    for b in [1, 2, 4] {
        let mut counts = Vec::new();
        for _ in 0..6 {
            estimator.clear();
            for _ in 0..b {
                estimator.push(&prep, category);
            }
            let before = allocations();
            estimator.run().expect("run");
            counts.push(allocations() - before);
        }
        // The first runs of a plan allocate what later runs reuse.
        assert!(
            counts[3..].iter().all(|&c| c == counts[3]),
            "batch {b}: runs allocated {counts:?}"
        );
        per_run[b] = counts[3];
        eprintln!("tract, batch of {b}: {counts:?} allocations in its first runs");
    }
    let runs = |n: usize| -> u64 {
        let (mut left, mut total) = (n, 0);
        for b in [4, 2, 1] {
            while left >= b {
                total += per_run[b];
                left -= b;
            }
        }
        total
    };

    let (warm, measured) = (16usize, 100usize);
    let limit = warm + measured + 1;
    let source_outside = Arc::new(AtomicU64::new(0));
    let at_frame: Arc<Vec<AtomicU64>> = Arc::new((0..limit).map(|_| AtomicU64::new(0)).collect());
    let output_counted = Arc::new(AtomicU64::new(0));
    let tmp = tempfile::tempdir().expect("tempdir");
    let outputs = CountingOutputs {
        inner: Outputs(vec![
            Box::new(ProtocolOutput::new(Wire::Writer(Box::new(std::io::sink())))),
            Box::new(ResultsFile::create(tmp.path().join("results.jsonl")).expect("results")),
        ]),
        seen: 0,
        from: warm,
        counted: output_counted.clone(),
        last: 0,
    };
    let source = Looping {
        frames: memory.clone().playing(limit),
        delivered: 0,
        from: warm,
        left_at: 0,
        outside: source_outside.clone(),
    };
    let summary = pipeline::run(
        move || Ok(source),
        Box::new(CountingSegmenter {
            at_frame: at_frame.clone(),
            frame: 0,
        }),
        Estimator::load(&model, EstimatorOptions::default()).expect("model"),
        Box::new(outputs),
        PipelineConfig {
            delivery: Delivery::Every,
            ..PipelineConfig::default()
        },
        Arc::new(std::sync::atomic::AtomicBool::new(false)),
    )
    .expect("run");
    assert_eq!(summary.counters.frames_out, limit as u64);

    let mut extra = Vec::new();
    for i in warm..warm + measured {
        let used = at_frame[i + 1].load(Ordering::SeqCst) - at_frame[i].load(Ordering::SeqCst);
        let tract = runs(objects[i % objects.len()]);
        if used != tract {
            extra.push((i, used, tract));
        }
    }
    assert!(
        extra.is_empty(),
        "inference thread (frame, allocations, tract's): {extra:?}"
    );
    let source = source_outside.load(Ordering::SeqCst);
    assert_eq!(
        source, 0,
        "source thread: {source} allocations in {measured} frames"
    );
    let output = output_counted.load(Ordering::SeqCst);
    assert_eq!(
        output, 0,
        "output thread: {output} allocations in {measured} frames"
    );
}
