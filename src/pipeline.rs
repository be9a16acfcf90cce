//! The running product: frames from a [`Source`] to poses at an
//! [`Output`], on three threads joined by two [`Handoff`]s.
//!
//! ```text
//!  source thread ──Handoff<Captured>──▶ inference thread ──Handoff<FrameResult>──▶ output thread
//!  (Source::next_frame)                 (Inference::process:                     (Output::frame,
//!                                        segment, Prep, Estimator,                Output::idle at
//!                                        post, Tracker)                           1 Hz, Output::finish)
//! ```
//!
//! - **Hand-offs**: three buffers circulate in each; nothing is allocated
//!   per frame. [`Delivery::Latest`] (live sources): the newest item
//!   replaces one not yet taken, so a slow stage never stalls the camera,
//!   and every replaced item is counted. [`Delivery::Every`] (a recording
//!   scored offline): the producer waits instead, nothing is dropped.
//! - **Heartbeat**: the output thread calls [`Output::idle`] whenever a
//!   status period passes without a frame, so the controller hears from
//!   the pipeline while the camera is away.
//! - **Faults**: a source that is lost and reconnecting
//!   ([`SourceError::is_transient`]) is counted and waited for; a frame the
//!   segmenter cannot read, an object with an empty mask, too few points or
//!   an estimate that is not a pose is a counted skip ([`Skips`]); an output
//!   that fails ends the run with its error, after the frames in flight.
//! - **The end**: the source's end, [`PipelineConfig::max_frames`], or the
//!   stop flag (Ctrl-C): every thread drains and joins, and [`run`]
//!   returns a [`Summary`]: frames, objects, skips by reason, replaced
//!   items, per-stage latency.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use crate::annotation::Annotation;
use crate::camera::{Source, SourceError};
use crate::estimator::Estimator;
use crate::frame::{Frame, Intrinsics};
use crate::post::{to_pose, ObjectPose, Rejection};
use crate::prep::{Prep, Skip};
use crate::segment::{Instance, Segmentation, Segmenter};
use crate::sim::rng::{derive, Rng};
use crate::tracker::{TrackedPose, Tracker, TrackerConfig};

/// What happens when a stage is slower than the one before it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Delivery {
    /// The newest item replaces one not yet taken (counted): live sources.
    Latest,
    /// The producer waits: every frame is processed (recordings).
    Every,
}

impl Delivery {
    /// What suits a source: every frame of a recording played as fast as
    /// it runs, the newest frame of a live one (or of a recording played
    /// at its recorded rate, `realtime`).
    pub fn for_source(spec: &crate::spec::SourceSpec, realtime: bool) -> Delivery {
        match spec {
            crate::spec::SourceSpec::Replay { .. } if !realtime => Delivery::Every,
            _ => Delivery::Latest,
        }
    }
}

/// Items a [`Handoff`] circulates.
pub const HANDOFF_BUFFERS: usize = 3;

/// What [`Handoff::next`] found.
#[derive(Debug)]
pub enum Next<T> {
    Item(T),
    Timeout,
    /// Closed by the producer and drained.
    Closed,
}

struct HandoffState<T> {
    free: Vec<T>,
    pending: Option<T>,
    closed: bool,
    replaced: u64,
}

/// A bounded slot between two threads over a fixed set of buffers: the
/// producer takes a free buffer, fills it and publishes it; the consumer
/// takes the published one and recycles it when done.
pub struct Handoff<T> {
    state: Mutex<HandoffState<T>>,
    changed: Condvar,
    delivery: Delivery,
}

impl<T> Handoff<T> {
    /// A hand-off over `buffers` (at least [`HANDOFF_BUFFERS`] for
    /// [`Delivery::Latest`] never to wait: one being filled, one published,
    /// one being consumed).
    pub fn new(buffers: Vec<T>, delivery: Delivery) -> Handoff<T> {
        let mut free = Vec::with_capacity(buffers.len() + 1);
        free.extend(buffers);
        Handoff {
            state: Mutex::new(HandoffState {
                free,
                pending: None,
                closed: false,
                replaced: 0,
            }),
            changed: Condvar::new(),
            delivery,
        }
    }

    fn lock(&self) -> MutexGuard<'_, HandoffState<T>> {
        // A panicked peer leaves plain buffers and counters behind.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn wait<'a>(
        &self,
        guard: MutexGuard<'a, HandoffState<T>>,
        timeout: Duration,
    ) -> MutexGuard<'a, HandoffState<T>> {
        self.changed
            .wait_timeout(guard, timeout)
            .map(|(g, _)| g)
            .unwrap_or_else(|e| e.into_inner().0)
    }

    /// A buffer to fill: a free one; with [`Delivery::Latest`] and none
    /// free, the published one not yet taken (counted as replaced). `None`
    /// once closed, or when `stop` is set while waiting.
    pub fn take_free(&self, stop: &AtomicBool) -> Option<T> {
        let mut s = self.lock();
        loop {
            if s.closed || stop.load(Ordering::Relaxed) {
                return None;
            }
            if let Some(b) = s.free.pop() {
                return Some(b);
            }
            if self.delivery == Delivery::Latest {
                if let Some(b) = s.pending.take() {
                    s.replaced += 1;
                    return Some(b);
                }
            }
            s = self.wait(s, Duration::from_millis(50));
        }
    }

    /// Publishes a filled buffer. [`Delivery::Latest`]: replaces one not
    /// yet taken; [`Delivery::Every`]: waits until the consumer took the
    /// last (or `stop` is set: the buffer is then recycled).
    pub fn publish(&self, item: T, stop: &AtomicBool) {
        let mut s = self.lock();
        if self.delivery == Delivery::Every {
            while s.pending.is_some() && !stop.load(Ordering::Relaxed) {
                s = self.wait(s, Duration::from_millis(50));
            }
        }
        if let Some(old) = s.pending.replace(item) {
            s.replaced += 1;
            s.free.push(old);
        }
        drop(s);
        self.changed.notify_all();
    }

    /// The published buffer, waiting at most `timeout`.
    pub fn next(&self, timeout: Duration) -> Next<T> {
        let deadline = Instant::now() + timeout;
        let mut s = self.lock();
        loop {
            if let Some(item) = s.pending.take() {
                drop(s);
                self.changed.notify_all();
                return Next::Item(item);
            }
            if s.closed {
                return Next::Closed;
            }
            let now = Instant::now();
            if now >= deadline {
                return Next::Timeout;
            }
            s = self.wait(s, deadline - now);
        }
    }

    /// Gives a consumed (or unused) buffer back.
    pub fn recycle(&self, item: T) {
        self.lock().free.push(item);
        self.changed.notify_all();
    }

    /// No more items: the consumer sees [`Next::Closed`] after the last.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    /// Items replaced before they were taken.
    pub fn replaced(&self) -> u64 {
        self.lock().replaced
    }
}

/// One frame buffer of the source side.
#[derive(Debug)]
pub struct Captured {
    pub frame: Frame,
    pub truth: Annotation,
    /// When the source delivered it: the start of the pipeline's latency.
    pub arrived: Instant,
}

/// Objects left out, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Skips {
    /// Frames the segmenter could not read (their objects are unknown).
    pub unsegmented_frames: u64,
    pub empty_mask: u64,
    pub too_few_pixels: u64,
    pub mask_size: u64,
    pub rotation_not_finite: u64,
    pub translation_or_size_not_finite: u64,
    pub not_a_rotation: u64,
    /// Objects of a frame whose model run failed.
    pub failed_runs: u64,
}

impl Skips {
    /// Objects skipped (frames the segmenter could not read not included).
    pub fn objects(&self) -> u64 {
        self.empty_mask
            + self.too_few_pixels
            + self.mask_size
            + self.rotation_not_finite
            + self.translation_or_size_not_finite
            + self.not_a_rotation
            + self.failed_runs
    }

    fn add(&mut self, o: &Skips) {
        self.unsegmented_frames += o.unsegmented_frames;
        self.empty_mask += o.empty_mask;
        self.too_few_pixels += o.too_few_pixels;
        self.mask_size += o.mask_size;
        self.rotation_not_finite += o.rotation_not_finite;
        self.translation_or_size_not_finite += o.translation_or_size_not_finite;
        self.not_a_rotation += o.not_a_rotation;
        self.failed_runs += o.failed_runs;
    }

    fn prep(&mut self, skip: Skip) {
        match skip {
            Skip::EmptyMask => self.empty_mask += 1,
            Skip::TooFewPixels { .. } => self.too_few_pixels += 1,
            Skip::MaskSize { .. } => self.mask_size += 1,
        }
    }

    fn post(&mut self, r: Rejection) {
        match r {
            Rejection::NonFiniteRotation => self.rotation_not_finite += 1,
            Rejection::NonFiniteTranslationOrSize => self.translation_or_size_not_finite += 1,
            Rejection::NotARotation => self.not_a_rotation += 1,
        }
    }

    /// `reason: count` for each reason with a count.
    pub fn describe(&self) -> String {
        let all = [
            ("frames not segmented", self.unsegmented_frames),
            ("empty mask", self.empty_mask),
            ("too few pixels with depth", self.too_few_pixels),
            ("mask of the wrong size", self.mask_size),
            (
                Rejection::NonFiniteRotation.describe(),
                self.rotation_not_finite,
            ),
            (
                Rejection::NonFiniteTranslationOrSize.describe(),
                self.translation_or_size_not_finite,
            ),
            (Rejection::NotARotation.describe(), self.not_a_rotation),
            ("model run failed", self.failed_runs),
        ];
        let parts: Vec<String> = all
            .iter()
            .filter(|(_, n)| *n > 0)
            .map(|(what, n)| format!("{what}: {n}"))
            .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }
}

/// Time spent in each inference stage on one frame, microseconds.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StageTimes {
    pub segment_us: u64,
    pub prep_us: u64,
    pub estimate_us: u64,
    /// Post-processing and tracking.
    pub post_us: u64,
}

/// One frame's result, as the output thread gets it.
#[derive(Clone, Debug)]
pub struct FrameResult {
    pub sequence: u64,
    pub timestamp_us: u64,
    pub intrinsics: Intrinsics,
    pub poses: Vec<TrackedPose>,
    pub skips: Skips,
    /// The segmenter's or the model's error on this frame, if any.
    pub error: Option<String>,
    pub times: StageTimes,
    /// The frame's colour image, where [`PipelineConfig::keep_images_every`]
    /// asks for it on this frame (else empty).
    pub rgb: Vec<u8>,
    pub arrived: Instant,
}

impl FrameResult {
    /// An empty result with room for 64 poses.
    pub fn new() -> FrameResult {
        FrameResult {
            sequence: 0,
            timestamp_us: 0,
            intrinsics: Intrinsics::REAL275,
            poses: Vec::with_capacity(64),
            skips: Skips::default(),
            error: None,
            times: StageTimes::default(),
            rgb: Vec::new(),
            arrived: Instant::now(),
        }
    }
}

impl Default for FrameResult {
    fn default() -> Self {
        FrameResult::new()
    }
}

/// The inference stage: segmenter, Prep, Estimator, post-processing and
/// Tracker, with the buffers it reuses frame after frame.
pub struct Inference {
    segmenter: Box<dyn Segmenter>,
    prep: Prep,
    estimator: Estimator,
    tracker: Tracker,
    segmentation: Segmentation,
    staged: Vec<Instance>,
    objects: Vec<ObjectPose>,
}

impl Inference {
    pub fn new(
        segmenter: Box<dyn Segmenter>,
        estimator: Estimator,
        tracker: TrackerConfig,
    ) -> Inference {
        Inference {
            segmenter,
            prep: Prep::new(estimator.info().prep.clone()),
            estimator,
            tracker: Tracker::new(tracker),
            segmentation: Segmentation::default(),
            staged: Vec::with_capacity(64),
            objects: Vec::with_capacity(64),
        }
    }

    pub fn estimator(&self) -> &Estimator {
        &self.estimator
    }

    /// One frame to `out`'s poses, skips, error and stage times (the
    /// frame's numbers are the caller's to set).
    ///
    /// Each object's points are drawn with the seed `derive(derive(0,
    /// sequence), instance)`, as training/predict.py draws them, so a
    /// recording gives PyTorch's poses.
    pub fn process(&mut self, frame: &Frame, truth: &Annotation, out: &mut FrameResult) {
        out.poses.clear();
        out.skips = Skips::default();
        out.error = None;
        let t0 = Instant::now();
        let segmented = self.segmenter.segment(frame, truth, &mut self.segmentation);
        let t1 = Instant::now();
        self.objects.clear();
        if let Err(e) = segmented {
            out.skips.unsegmented_frames += 1;
            out.error = Some(e.to_string());
        }
        self.estimator.clear();
        self.staged.clear();
        for inst in &self.segmentation.instances {
            let mut rng = Rng::new(derive(derive(0, frame.sequence), inst.id as u64));
            match self
                .prep
                .prepare(frame, &self.segmentation.mask, inst.id, &mut rng)
            {
                Ok(_) => {
                    self.estimator.push(&self.prep, inst.category);
                    self.staged.push(*inst);
                }
                Err(skip) => out.skips.prep(skip),
            }
        }
        let t2 = Instant::now();
        let estimates = self.estimator.run();
        let t3 = Instant::now();
        match estimates {
            Ok(estimates) => {
                for (inst, e) in self.staged.iter().zip(estimates) {
                    match to_pose(e, inst.category) {
                        Ok(pose) => self.objects.push(ObjectPose {
                            pose,
                            score: inst.score,
                            symmetric: inst
                                .category
                                .is_symmetric(inst.handle_visible.unwrap_or(true)),
                            instance: inst.id,
                            frame_sequence: frame.sequence,
                            timestamp_us: frame.timestamp_us,
                        }),
                        Err(r) => out.skips.post(r),
                    }
                }
            }
            Err(e) => {
                out.skips.failed_runs += self.staged.len() as u64;
                out.error = Some(e.to_string());
            }
        }
        self.tracker.update(&self.objects, &mut out.poses);
        let t4 = Instant::now();
        let us = |a: Instant, b: Instant| (b - a).as_micros() as u64;
        out.times = StageTimes {
            segment_us: us(t0, t1),
            prep_us: us(t1, t2),
            estimate_us: us(t2, t3),
            post_us: us(t3, t4),
        };
    }
}

/// Where results go; runs on the output thread.
pub trait Output: Send {
    /// One frame's poses. `counters` are the pipeline's so far.
    fn frame(&mut self, result: &FrameResult, counters: &Counters) -> anyhow::Result<()>;

    /// A status period passed without a frame; `elapsed` since the run
    /// started.
    fn idle(&mut self, elapsed: Duration, counters: &Counters) -> anyhow::Result<()>;

    /// The run ended: flush and close.
    fn finish(&mut self) -> anyhow::Result<()>;

    /// What it did, for the run's summary (after [`finish`](Self::finish)).
    fn report(&self) -> Option<String> {
        None
    }
}

/// The pipeline's counters, as outputs and the summary see them.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Counters {
    /// Frames the source delivered.
    pub frames_in: u64,
    /// Frames that reached the output.
    pub frames_out: u64,
    /// Frames replaced before inference took them (latest wins).
    pub replaced_before_inference: u64,
    /// Results replaced before the output took them.
    pub replaced_before_output: u64,
    /// Source errors (lost, away, unreadable frames).
    pub source_errors: u64,
    /// Frames with a segmenter or model error.
    pub frame_errors: u64,
}

impl Counters {
    /// Frames that never reached the output.
    pub fn dropped_frames(&self) -> u64 {
        self.replaced_before_inference + self.replaced_before_output
    }
}

/// Latencies in geometric bins (each [`LATENCY_BIN_RATIO`] times the one
/// before, from 1 µs): quantiles to within one bin's width, fixed memory,
/// no allocation per sample.
#[derive(Clone, Debug)]
pub struct Latency {
    bins: Box<[u32; LATENCY_BINS]>,
    count: u64,
    max_us: u64,
}

const LATENCY_BINS: usize = 2048;
/// The ratio of a latency bin's upper edge to its lower.
const LATENCY_BIN_RATIO: f64 = 1.01;

impl Default for Latency {
    fn default() -> Self {
        Latency {
            bins: Box::new([0; LATENCY_BINS]),
            count: 0,
            max_us: 0,
        }
    }
}

impl Latency {
    fn bin(us: u64) -> usize {
        ((us.max(1) as f64).ln() / LATENCY_BIN_RATIO.ln()) as usize
    }

    pub fn record(&mut self, us: u64) {
        let b = Self::bin(us).min(LATENCY_BINS - 1);
        self.bins[b] += 1;
        self.count += 1;
        self.max_us = self.max_us.max(us);
    }

    pub fn count(&self) -> u64 {
        self.count
    }

    /// The `q` quantile (0 to 1), microseconds: the upper edge of its bin.
    pub fn quantile(&self, q: f64) -> u64 {
        if self.count == 0 {
            return 0;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (b, &n) in self.bins.iter().enumerate() {
            seen += n as u64;
            if seen >= rank {
                return (LATENCY_BIN_RATIO.powi(b as i32 + 1) as u64).min(self.max_us);
            }
        }
        self.max_us
    }

    pub fn max_us(&self) -> u64 {
        self.max_us
    }

    /// `p50 / p95 / max` in milliseconds.
    pub fn describe(&self) -> String {
        let ms = |us: u64| us as f64 / 1000.0;
        format!(
            "p50 {:.1} ms, p95 {:.1} ms, max {:.1} ms",
            ms(self.quantile(0.5)),
            ms(self.quantile(0.95)),
            ms(self.max_us)
        )
    }
}

/// What a run did.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub source: String,
    pub counters: Counters,
    /// Poses sent.
    pub objects: u64,
    pub skips: Skips,
    /// The last segmenter or model error, if any.
    pub last_frame_error: Option<String>,
    /// The source's error that ended the run, if it ended on one.
    pub source_error: Option<String>,
    pub segment: Latency,
    pub prep: Latency,
    pub estimate: Latency,
    pub post: Latency,
    /// Frame in (the source delivered it) to poses out (the output wrote them).
    pub total: Latency,
    pub wall: Duration,
    /// The outputs' own reports ([`Output::report`]).
    pub output_report: Option<String>,
}

impl Summary {
    /// Frames out per second of wall time.
    pub fn frames_per_second(&self) -> f64 {
        self.counters.frames_out as f64 / self.wall.as_secs_f64().max(1e-9)
    }

    /// The summary for people, a line per item.
    pub fn describe(&self) -> String {
        let c = &self.counters;
        let mut s = format!(
            "{}: {} frames in, {} out ({:.1} per second), {} poses\n\
             skipped: {}\n\
             dropped (latest wins): {} before inference, {} before output\n\
             source errors: {}, frames with errors: {}\n\
             latency per frame: segment {}; prep {}; estimate {}; post {}\n\
             frame in to poses out: {}",
            self.source,
            c.frames_in,
            c.frames_out,
            self.frames_per_second(),
            self.objects,
            self.skips.describe(),
            c.replaced_before_inference,
            c.replaced_before_output,
            c.source_errors,
            c.frame_errors,
            self.segment.describe(),
            self.prep.describe(),
            self.estimate.describe(),
            self.post.describe(),
            self.total.describe(),
        );
        if let Some(e) = &self.last_frame_error {
            s += &format!("\nlast frame error: {e}");
        }
        if let Some(e) = &self.source_error {
            s += &format!("\nsource ended on: {e}");
        }
        if let Some(r) = &self.output_report {
            s += &format!("\n{r}");
        }
        s
    }
}

/// How a run goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PipelineConfig {
    pub delivery: Delivery,
    /// Stop after this many frames from the source.
    pub max_frames: Option<u64>,
    /// How often the output hears from an idle pipeline.
    pub status_period: Duration,
    /// Copy every Nth frame's colour image into its result (overlays).
    pub keep_images_every: Option<u64>,
    pub tracker: TrackerConfig,
}

impl Default for PipelineConfig {
    fn default() -> Self {
        PipelineConfig {
            delivery: Delivery::Latest,
            max_frames: None,
            status_period: Duration::from_secs(1),
            keep_images_every: None,
            tracker: TrackerConfig::default(),
        }
    }
}

#[derive(Default)]
struct Shared {
    frames_in: AtomicU64,
    source_errors: AtomicU64,
    source_error: Mutex<Option<String>>,
}

/// Runs a source through the pipeline to `output` until the source ends,
/// `config.max_frames` frames, or `stop` is set.
///
/// `open` opens the source on the source thread (camera SDK handles stay
/// on the thread that made them); its error ends the run before any frame.
pub fn run<S, F>(
    open: F,
    segmenter: Box<dyn Segmenter>,
    estimator: Estimator,
    mut output: Box<dyn Output>,
    config: PipelineConfig,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<Summary>
where
    S: Source,
    F: FnOnce() -> Result<S, SourceError> + Send + 'static,
{
    let start = Instant::now();
    let (opened_tx, opened) = std::sync::mpsc::sync_channel(1);
    let shared = Arc::new(Shared::default());
    let frames: Arc<Handoff<Captured>> = Arc::new(Handoff::new(Vec::new(), config.delivery));
    let results: Arc<Handoff<FrameResult>> = Arc::new(Handoff::new(
        (0..HANDOFF_BUFFERS).map(|_| FrameResult::new()).collect(),
        config.delivery,
    ));

    let source_thread = {
        let (frames, shared, stop) = (frames.clone(), shared.clone(), stop.clone());
        std::thread::Builder::new()
            .name("istnet-source".into())
            .spawn(move || source_loop(open, opened_tx, &frames, &shared, config, &stop))?
    };
    let name = match opened.recv() {
        Ok(Ok(name)) => name,
        Ok(Err(e)) => {
            let _ = source_thread.join();
            return Err(e.into());
        }
        Err(_) => {
            let _ = source_thread.join();
            anyhow::bail!("the source thread stopped while opening the source");
        }
    };

    let inference_thread = {
        let (frames, results, stop) = (frames.clone(), results.clone(), stop.clone());
        let mut inference = Inference::new(segmenter, estimator, config.tracker);
        std::thread::Builder::new()
            .name("istnet-inference".into())
            .spawn(move || {
                inference_loop(&mut inference, &frames, &results, config, &stop);
            })?
    };

    // The output stage runs here.
    let mut summary = Summary {
        source: name,
        ..Summary::default()
    };
    let mut output_error = None;
    let counters = |frames_out, frame_errors| Counters {
        frames_in: shared.frames_in.load(Ordering::Relaxed),
        frames_out,
        replaced_before_inference: frames.replaced(),
        replaced_before_output: results.replaced(),
        source_errors: shared.source_errors.load(Ordering::Relaxed),
        frame_errors,
    };
    let mut frames_out = 0u64;
    let mut frame_errors = 0u64;
    loop {
        match results.next(config.status_period) {
            Next::Item(r) => {
                if output_error.is_none() {
                    let c = counters(frames_out + 1, frame_errors + r.error.is_some() as u64);
                    if let Err(e) = output.frame(&r, &c) {
                        output_error = Some(e);
                        stop.store(true, Ordering::Relaxed);
                    }
                }
                frames_out += 1;
                frame_errors += r.error.is_some() as u64;
                summary.objects += r.poses.len() as u64;
                summary.skips.add(&r.skips);
                if let Some(e) = &r.error {
                    summary.last_frame_error = Some(e.clone());
                }
                summary.segment.record(r.times.segment_us);
                summary.prep.record(r.times.prep_us);
                summary.estimate.record(r.times.estimate_us);
                summary.post.record(r.times.post_us);
                summary.total.record(r.arrived.elapsed().as_micros() as u64);
                results.recycle(r);
            }
            Next::Timeout => {
                if output_error.is_none() {
                    if let Err(e) =
                        output.idle(start.elapsed(), &counters(frames_out, frame_errors))
                    {
                        output_error = Some(e);
                        stop.store(true, Ordering::Relaxed);
                    }
                }
            }
            Next::Closed => break,
        }
    }
    let _ = inference_thread.join();
    frames.close();
    let _ = source_thread.join();
    let finished = output.finish();
    summary.output_report = output.report();
    summary.counters = counters(frames_out, frame_errors);
    summary.source_error = shared
        .source_error
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take();
    summary.wall = start.elapsed();
    if let Some(e) = output_error {
        return Err(e);
    }
    finished?;
    Ok(summary)
}

fn source_loop<S, F>(
    open: F,
    opened: std::sync::mpsc::SyncSender<Result<String, SourceError>>,
    frames: &Handoff<Captured>,
    shared: &Shared,
    config: PipelineConfig,
    stop: &AtomicBool,
) where
    S: Source,
    F: FnOnce() -> Result<S, SourceError>,
{
    let mut source = match open() {
        Ok(s) => s,
        Err(e) => {
            let _ = opened.send(Err(e));
            frames.close();
            return;
        }
    };
    let k = source.intrinsics();
    for _ in 0..HANDOFF_BUFFERS {
        frames.recycle(Captured {
            frame: Frame::new(k),
            truth: Annotation::default(),
            arrived: Instant::now(),
        });
    }
    if opened.send(Ok(source.describe())).is_err() {
        return;
    }
    let mut delivered = 0u64;
    while config.max_frames.is_none_or(|n| delivered < n) {
        let Some(mut buf) = frames.take_free(stop) else {
            break;
        };
        match source.next_frame(&mut buf.frame, &mut buf.truth) {
            Ok(true) => {
                buf.arrived = Instant::now();
                delivered += 1;
                shared.frames_in.fetch_add(1, Ordering::Relaxed);
                frames.publish(buf, stop);
            }
            Ok(false) => {
                frames.recycle(buf);
                break;
            }
            Err(e) if e.is_transient() => {
                shared.source_errors.fetch_add(1, Ordering::Relaxed);
                frames.recycle(buf);
                // A reconnecting source paces its own retries; this only
                // keeps a source that fails at once from spinning.
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => {
                shared.source_errors.fetch_add(1, Ordering::Relaxed);
                *shared
                    .source_error
                    .lock()
                    .unwrap_or_else(|e| e.into_inner()) = Some(e.to_string());
                frames.recycle(buf);
                break;
            }
        }
    }
    frames.close();
}

fn inference_loop(
    inference: &mut Inference,
    frames: &Handoff<Captured>,
    results: &Handoff<FrameResult>,
    config: PipelineConfig,
    stop: &AtomicBool,
) {
    // The stop flag ends the source; what it delivered before is still
    // processed and output (the output thread always takes results).
    let drain = AtomicBool::new(false);
    loop {
        let buf = match frames.next(Duration::from_millis(100)) {
            Next::Item(b) => b,
            // A source stuck in its driver after a stop: leave it.
            Next::Timeout if stop.load(Ordering::Relaxed) => break,
            Next::Timeout => continue,
            Next::Closed => break,
        };
        let Some(mut out) = results.take_free(&drain) else {
            frames.recycle(buf);
            break;
        };
        inference.process(&buf.frame, &buf.truth, &mut out);
        out.sequence = buf.frame.sequence;
        out.timestamp_us = buf.frame.timestamp_us;
        out.intrinsics = buf.frame.intrinsics;
        out.arrived = buf.arrived;
        out.rgb.clear();
        if config
            .keep_images_every
            .is_some_and(|n| buf.frame.sequence % n.max(1) == 0)
        {
            out.rgb.extend_from_slice(&buf.frame.rgb);
        }
        frames.recycle(buf);
        results.publish(out, &drain);
    }
    results.close();
}
