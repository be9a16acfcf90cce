//! Faults through the pipeline: models that are not ours, objects that
//! cannot be estimated, a source that goes away and comes back, an output
//! slower than the camera. Each is a clear error or a counted skip, never
//! a panic, and the run goes on where it can.
//!
//! The tests that run the model are named `pipeline_*` (cross/build.sh
//! skips them under emulation: minutes there).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use istnet_edge::annotation::{Annotation, InstanceLabel};
use istnet_edge::camera::{MemorySource, ReplayRate, ReplaySource, Source, SourceError};
use istnet_edge::estimator::{Estimator, EstimatorOptions};
use istnet_edge::frame::{Frame, Intrinsics};
use istnet_edge::model::tract_onnx::pb::ModelProto;
use istnet_edge::model::tract_onnx::prelude::*;
use istnet_edge::output::ProtocolOutput;
use istnet_edge::pipeline::{
    self, Counters, Delivery, FrameResult, Inference, Output, PipelineConfig, Summary,
};
use istnet_edge::pose::Category;
use istnet_edge::protocol::{Decoder, Message};
use istnet_edge::segment::RecordedMasks;
use istnet_edge::sink::Wire;
use istnet_edge::tracker::TrackerConfig;
use prost::Message as _;

fn in_crate(path: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(path)
}

fn shipped() -> PathBuf {
    in_crate("models/istnet-edge.onnx")
}

fn estimator() -> Estimator {
    let options = EstimatorOptions {
        max_batch: 1,
        ..EstimatorOptions::default()
    };
    Estimator::load(&shipped(), options).expect("the shipped model")
}

fn fixture_frames() -> Vec<(Frame, Annotation)> {
    let mut replay = ReplaySource::open(
        &in_crate("tests/fixtures/sim_test_8"),
        ReplayRate::Unlimited,
        false,
    )
    .expect("fixture");
    let memory = MemorySource::read(&mut replay, usize::MAX).expect("frames");
    memory.frames().to_vec()
}

fn load_error(path: &Path) -> String {
    Estimator::load(path, EstimatorOptions::default())
        .expect_err("refused")
        .to_string()
}

/// The shipped model's proto changed by `change`, written to `dir`.
fn altered(dir: &Path, name: &str, change: impl FnOnce(&mut ModelProto)) -> PathBuf {
    let mut proto = onnx()
        .proto_model_for_path(shipped())
        .expect("the shipped model");
    change(&mut proto);
    let path = dir.join(name);
    std::fs::write(&path, proto.encode_to_vec()).expect("write");
    path
}

#[test]
fn models_that_are_not_ours_are_refused_at_load_saying_why() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let missing = tmp.path().join("missing.onnx");
    assert!(load_error(&missing).contains("cannot read the model"));

    let bytes = std::fs::read(shipped()).expect("model");
    let truncated = tmp.path().join("truncated.onnx");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).expect("write");
    let e = load_error(&truncated);
    assert!(
        e.contains("truncated.onnx") && e.contains("not an ONNX model"),
        "{e}"
    );

    let text = tmp.path().join("notes.onnx");
    std::fs::write(&text, "these are notes, not a model\n").expect("write");
    let e = load_error(&text);
    assert!(e.contains("notes.onnx"), "{e}");

    let bare = altered(tmp.path(), "bare.onnx", |p| p.metadata_props.clear());
    let e = load_error(&bare);
    assert!(e.contains("bare.onnx") && e.contains("missing"), "{e}");

    let shuffled = altered(tmp.path(), "categories.onnx", |p| {
        for m in &mut p.metadata_props {
            if m.key == "categories" {
                m.value = "mug,can,bottle,bowl,camera,laptop".into();
            }
        }
    });
    let e = load_error(&shuffled);
    assert!(e.contains("`categories`") && e.contains("mug,can"), "{e}");

    let points = altered(tmp.path(), "points.onnx", |p| {
        for m in &mut p.metadata_props {
            if m.key == "n_points" {
                m.value = "1024".into();
            }
        }
    });
    let e = load_error(&points);
    assert!(
        e.contains("`choose` has shape") && e.contains("1024"),
        "{e}"
    );

    let renamed = altered(tmp.path(), "renamed.onnx", |p| {
        if let Some(g) = p.graph.as_mut() {
            g.input[0].name = "image".into();
        }
    });
    let e = load_error(&renamed);
    assert!(e.contains("input 0 is `image`, expected `rgb`"), "{e}");
}

fn label(id: u8, category: Category) -> InstanceLabel {
    InstanceLabel {
        id,
        category: Some(category),
        model: String::new(),
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0, 0.0, 1.0],
        size: [0.1; 3],
        scale: 0.17,
        bbox: [0; 4],
        visible_pixels: 0,
        handle_visible: None,
    }
}

#[test]
fn pipeline_objects_without_depth_or_pixels_are_counted_skips_and_border_objects_poses() {
    let (mut frame, mut truth) = fixture_frames().swap_remove(0);
    let width = frame.width() as usize;
    let first = truth
        .instances
        .iter()
        .find(|l| l.category.is_some())
        .expect("an object")
        .id;
    let objects = truth
        .instances
        .iter()
        .filter(|l| l.category.is_some())
        .count();
    // No depth anywhere in the first object's mask.
    for (d, &m) in frame.depth_mm.iter_mut().zip(&truth.mask) {
        if m == first {
            *d = 0;
        }
    }
    // An instance that has no pixels, and one cut by the image's corner.
    truth.instances.push(label(200, Category::Bowl));
    for row in 0..40 {
        for col in 0..30 {
            truth.mask[row * width + col] = 201;
            frame.depth_mm[row * width + col] = 600;
        }
    }
    truth.instances.push(label(201, Category::Can));

    let mut inference = Inference::new(
        Box::new(RecordedMasks),
        estimator(),
        TrackerConfig::default(),
    );
    let mut out = FrameResult::new();
    inference.process(&frame, &truth, &mut out);
    assert_eq!(out.skips.too_few_pixels, 1, "{:?}", out.skips);
    assert_eq!(out.skips.empty_mask, 1, "{:?}", out.skips);
    assert_eq!(out.skips.objects(), 2);
    assert_eq!(out.poses.len(), objects - 1 + 1);
    let corner = out
        .poses
        .iter()
        .find(|p| p.object.instance == 201)
        .expect("the corner object has a pose");
    assert!(corner
        .object
        .pose
        .translation
        .to_array()
        .iter()
        .all(|v| v.is_finite()));
    assert!(out.error.is_none());

    // A frame without recorded masks: an error for that frame, no poses.
    inference.process(&frame, &Annotation::default(), &mut out);
    assert!(out
        .error
        .as_deref()
        .unwrap_or("")
        .contains("no recorded masks"));
    assert_eq!((out.poses.len(), out.skips.unsegmented_frames), (0, 1));
}

/// Frames with a gap: before frame `lost_at` the device is lost, and
/// away for `away` calls of `pause` each, then back.
struct Flaky {
    frames: MemorySource,
    delivered: usize,
    lost_at: usize,
    away: usize,
    pause: Duration,
}

impl Source for Flaky {
    fn describe(&self) -> String {
        "flaky camera".into()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.frames.intrinsics()
    }

    fn frame_rate(&self) -> f64 {
        30.0
    }

    fn next_frame(&mut self, frame: &mut Frame, ann: &mut Annotation) -> Result<bool, SourceError> {
        if self.delivered == self.lost_at && self.away > 0 {
            self.away -= 1;
            std::thread::sleep(self.pause);
            return Err(SourceError::Unavailable {
                device: "flaky camera".into(),
                seconds: 0.1,
                last_error: "unplugged".into(),
            });
        }
        let more = self.frames.next_frame(frame, ann)?;
        self.delivered += more as usize;
        Ok(more)
    }
}

/// Bytes written, shared with the test.
#[derive(Clone, Default)]
struct Shared(Arc<Mutex<Vec<u8>>>);

impl Write for Shared {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().expect("lock").extend_from_slice(b);
        Ok(b.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

fn run(source: Flaky, output: Box<dyn Output>, delivery: Delivery) -> Summary {
    pipeline::run(
        move || Ok(source),
        Box::new(RecordedMasks),
        estimator(),
        output,
        PipelineConfig {
            delivery,
            status_period: Duration::from_millis(100),
            ..PipelineConfig::default()
        },
        Arc::new(AtomicBool::new(false)),
    )
    .expect("the run")
}

#[test]
fn pipeline_a_lost_camera_is_waited_for_with_heartbeats_and_counted() {
    let bytes = Shared::default();
    let source = Flaky {
        frames: MemorySource::new(fixture_frames(), 30.0),
        delivered: 0,
        lost_at: 3,
        away: 8,
        pause: Duration::from_millis(100),
    };
    let output = ProtocolOutput::new(Wire::Writer(Box::new(bytes.clone())));
    let summary = run(source, Box::new(output), Delivery::Every);
    assert_eq!(summary.counters.frames_in, 8, "{}", summary.describe());
    assert_eq!(summary.counters.frames_out, 8);
    assert_eq!(summary.counters.source_errors, 8);
    let mut decoder = Decoder::new();
    let (mut statuses, mut ends) = (Vec::new(), 0);
    for &b in bytes.0.lock().expect("lock").iter() {
        match decoder.push(b) {
            Some(Ok(Message::Status(_, s))) => statuses.push((ends, s.errors)),
            Some(Ok(Message::EndOfFrame(..))) => ends += 1,
            Some(Ok(_)) => {}
            Some(Err(e)) => panic!("{e:?}"),
            None => {}
        }
    }
    // While the camera was away (after the third frame), the status went
    // out every status period with the errors counted so far.
    let during: Vec<u32> = statuses
        .iter()
        .filter(|(after, _)| *after == 3)
        .map(|s| s.1)
        .collect();
    assert!(during.len() >= 4, "statuses: {statuses:?}");
    assert!(during.windows(2).all(|w| w[0] <= w[1]) && during.last() > Some(&0));
}

/// An output that takes `pause` per frame.
struct Slow {
    pause: Duration,
    frames: Arc<Mutex<Vec<u64>>>,
}

impl Output for Slow {
    fn frame(&mut self, r: &FrameResult, _: &Counters) -> anyhow::Result<()> {
        std::thread::sleep(self.pause);
        self.frames.lock().expect("lock").push(r.sequence);
        Ok(())
    }

    fn idle(&mut self, _: Duration, _: &Counters) -> anyhow::Result<()> {
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }
}

#[test]
fn pipeline_a_slow_output_costs_counted_frames_never_the_source() {
    let seen = Arc::new(Mutex::new(Vec::new()));
    let source = Flaky {
        frames: MemorySource::new(fixture_frames(), 30.0).playing(32),
        delivered: 0,
        lost_at: usize::MAX,
        away: 0,
        pause: Duration::ZERO,
    };
    let output = Slow {
        pause: Duration::from_millis(300),
        frames: seen.clone(),
    };
    let summary = run(source, Box::new(output), Delivery::Latest);
    let c = summary.counters;
    assert_eq!(c.frames_in, 32, "{}", summary.describe());
    assert!(c.dropped_frames() > 0, "{}", summary.describe());
    assert_eq!(
        c.frames_out + c.dropped_frames(),
        32,
        "{}",
        summary.describe()
    );
    let seen = seen.lock().expect("lock");
    assert!(seen.windows(2).all(|w| w[0] < w[1]), "in order: {seen:?}");
    assert_eq!(seen.last(), Some(&31), "the newest frame is never lost");
}

#[test]
fn handoffs_of_nothing_close_cleanly() {
    let h: pipeline::Handoff<u8> = pipeline::Handoff::new(vec![1, 2, 3], Delivery::Latest);
    h.close();
    assert!(matches!(
        h.next(Duration::from_millis(1)),
        pipeline::Next::Closed
    ));
    assert!(h.take_free(&AtomicBool::new(false)).is_none());
}
