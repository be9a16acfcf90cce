//! The simulation harness: the recorded frames of tests/fixtures/sim_test_8
//! through the whole pipeline (replay source → recorded masks → Prep →
//! tract → post → tracker → the serial protocol on a pseudo-terminal and
//! `istnet eval`'s results file), with the shipped model.
//!
//! Checked against things computed elsewhere:
//! - every pose against PyTorch's for the same frames
//!   (tests/fixtures/sim_test_8_pytorch.jsonl, `python -m
//!   training.predict`), within float tolerance;
//! - the stream decoded from the tty: every pose of every frame, in order;
//! - two threads giving one thread's poses exactly;
//! - the evaluator's eight columns (legacy IoU) at or above the model
//!   card's simulated-test figures less [`MARGIN`] points.
//!
//! The tty test is named `pty_*`: qemu-user cannot set a tty's baud rate
//! (cross/build.sh skips these under emulation); its twin writes the
//! stream to a file and runs there.

#[path = "support/pty.rs"]
mod pty;

#[path = "support/fixture.rs"]
mod fixture;

use std::path::Path;
use std::time::Duration;

use istnet_edge::estimator::Threads;
use istnet_edge::output::{ProtocolOutput, ResultsFile};
use istnet_edge::pipeline::Output;
use istnet_edge::protocol::{Decoder, Message};
use istnet_edge::segment::RecordedMasks;
use istnet_edge::sink::serial::{SerialConfig, SerialSink};
use istnet_edge::sink::Wire;

use fixture::{
    card_row, fixture_columns, in_crate, read_results, run_fixture, run_fixture_with, Pose, FLOAT,
};

/// Points below the model card a fixture column may fall. The fixture's
/// 8 frames hold a few objects a category where the card scores the
/// 300-frame test split, so its columns scatter about the card's even
/// with the pipeline exactly PyTorch's; the margin passes that scatter
/// and still fails a wrong pipeline (a swapped channel or axis costs far
/// more). docs/PIPELINE.md, "The harness", has the measured spread.
const MARGIN: f64 = 10.0;

/// The model card's row `edge float, legacy IoU`: the eight columns.
fn model_card_row() -> [f64; 8] {
    card_row("| edge float, legacy IoU |")
}

#[test]
fn pty_harness_poses_match_pytorch_reach_the_tty_and_score_above_the_floor() {
    let pty = pty::open_pty();
    let messages = pty::reader(pty.master);
    let mut serial = SerialConfig::new(pty.slave_path.to_str().expect("utf-8"), 921_600);
    serial.backoff_min = Duration::from_millis(10);
    harness(Wire::Serial(SerialSink::start(serial)), Whole, || {
        let mut stream = Vec::new();
        let mut frames = 0;
        while frames < 8 {
            match messages.recv_timeout(Duration::from_secs(10)) {
                Ok(Ok(m)) => {
                    frames += usize::from(matches!(m, Message::EndOfFrame(..)));
                    stream.push(m);
                }
                Ok(Err(e)) => panic!("a bad frame on the tty: {e:?}"),
                Err(_) => panic!("the tty went quiet after {frames} frames"),
            }
        }
        stream
    });
}

/// The same harness with the protocol bytes in a file: what runs under
/// qemu-user (cross/build.sh --test, and again on a Cortex-A72 in
/// .ci/run), which has no tty to give the serial port. There every
/// object costs seconds: the first two frames (7 objects), one thread;
/// the tty test runs two threads and scores the whole fixture.
#[test]
fn harness_poses_match_pytorch_and_reach_a_file_stream() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let path = tmp.path().join("stream.bin");
    let file = std::fs::File::create(&path).expect("stream file");
    harness(Wire::Writer(Box::new(file)), Emulated, || {
        let mut decoder = Decoder::new();
        let bytes = std::fs::read(&path).expect("stream file");
        bytes
            .iter()
            .filter_map(|&b| decoder.push(b))
            .map(|m| m.expect("a bad frame in the stream"))
            .collect()
    });
}

/// How much of the fixture [`harness`] runs.
#[derive(Clone, Copy, PartialEq)]
enum Extent {
    /// Every frame, one thread and two, and the evaluator's columns.
    Whole,
    /// The first [`EMULATED_FRAMES`] frames, one thread, no scoring.
    Emulated,
}
use Extent::{Emulated, Whole};

/// The fixture's first frames an emulated run takes (6 and 1 objects).
const EMULATED_FRAMES: usize = 2;

/// The fixture through the pipeline with the shipped float model, its
/// protocol bytes on `wire` and its results in a file; `stream` gives the
/// decoded messages once the run is over. Checks the poses against
/// PyTorch's, each frame's poses and end of frame in the stream, and for
/// the [`Whole`] fixture two threads against one and the evaluator's
/// columns against the card.
fn harness(wire: Wire, extent: Extent, stream: impl FnOnce() -> Vec<Message>) {
    let tmp = tempfile::tempdir().expect("tempdir");
    let results = tmp.path().join("results.jsonl");
    let outputs: Vec<Box<dyn Output>> = vec![
        Box::new(ProtocolOutput::new(wire)),
        Box::new(ResultsFile::create(results.clone()).expect("results file")),
    ];
    let frames = (extent == Emulated).then_some(EMULATED_FRAMES as u64);
    let summary = run_fixture_with(
        Path::new(FLOAT),
        Threads::One,
        Box::new(RecordedMasks),
        frames,
        outputs,
    );
    let expected_frames = frames.unwrap_or(8);
    assert_eq!(
        summary.counters.frames_out,
        expected_frames,
        "{}",
        summary.describe()
    );
    assert_eq!(summary.skips.objects(), 0, "{}", summary.describe());
    assert_eq!(summary.counters.dropped_frames(), 0);

    let ours = read_results(&results);
    let mut torch = read_results(&in_crate("tests/fixtures/sim_test_8_pytorch.jsonl"));
    torch.truncate(expected_frames as usize);
    let poses = compare(&ours, &torch, 1e-4, 1e-5);
    assert_eq!(poses as u64, summary.objects);

    if extent == Whole {
        // Two threads: the same poses, bit for bit.
        let two = tmp.path().join("two.jsonl");
        let outputs: Vec<Box<dyn Output>> =
            vec![Box::new(ResultsFile::create(two.clone()).expect("results"))];
        run_fixture(Path::new(FLOAT), Threads::Two, outputs);
        assert_eq!(read_results(&two), ours);
    }

    // The stream: each frame's poses, then its end of frame.
    let mut per_frame = Vec::new();
    let mut count = 0u8;
    for message in stream() {
        match message {
            Message::Pose(..) => count += 1,
            Message::EndOfFrame(_, e) => {
                assert_eq!(e.objects, count, "frame {}", e.frame_sequence);
                per_frame.push((e.frame_sequence, count));
                count = 0;
            }
            _ => {}
        }
    }
    let expected: Vec<(u32, u8)> = torch
        .iter()
        .map(|(i, p)| (*i as u32, p.len() as u8))
        .collect();
    assert_eq!(per_frame, expected);

    if extent == Whole {
        score(&results);
    }
}

/// Checks `ours` against `torch` frame by frame and object by object:
/// rotation entries within `rotation`, translation and size within
/// `metres`. The number of poses.
fn compare(
    ours: &[(u64, Vec<Pose>)],
    torch: &[(u64, Vec<Pose>)],
    rotation: f64,
    metres: f64,
) -> usize {
    assert_eq!(ours.len(), torch.len());
    let mut poses = 0;
    for ((i, a), (j, b)) in ours.iter().zip(torch) {
        assert_eq!(i, j);
        assert_eq!(a.len(), b.len(), "frame {i}");
        for (p, q) in a.iter().zip(b) {
            assert_eq!(p.0, q.0, "frame {i}");
            let worst = |x: &[f64], y: &[f64]| {
                x.iter()
                    .zip(y)
                    .map(|(u, v)| (u - v).abs())
                    .fold(0.0, f64::max)
            };
            let r = worst(p.1.as_flattened(), q.1.as_flattened());
            assert!(r < rotation, "frame {i} rotation: {r}");
            assert!(worst(&p.2, &q.2) < metres, "frame {i} translation");
            assert!(worst(&p.3, &q.3) < metres, "frame {i} size");
            poses += 1;
        }
    }
    poses
}

/// The results file scored: each of the eight columns (legacy IoU) at or
/// above the model card's less the margin.
fn score(results: &Path) {
    score_against(results, model_card_row());
}

fn score_against(results: &Path, card: [f64; 8]) {
    let got = fixture_columns(results);
    for (k, (g, c)) in got.iter().zip(card).enumerate() {
        assert!(
            *g >= c - MARGIN,
            "column {k}: {g:.1} on the fixture, the card says {c:.1} (floor {:.1}); all: {got:.1?}",
            c - MARGIN
        );
    }
}

/// The same frames with no masks used: the tabletop segmenter and the
/// shipped classifier find and name the objects. The floor is the model
/// card's tabletop row (the test split, unseen instances) less the margin.
#[test]
fn pipeline_tabletop_segmenter_scores_above_its_floor() {
    use istnet_edge::classify::{Classifier, TabletopSegmenter};
    let classifier = Classifier::load(
        &in_crate("models/istnet-classifier.onnx"),
        istnet_edge::model::Isa::from_env().expect("isa"),
    )
    .expect("shipped classifier");
    let segmenter = TabletopSegmenter::new(Default::default(), classifier);
    let tmp = tempfile::tempdir().expect("tempdir");
    let results = tmp.path().join("tabletop.jsonl");
    let outputs: Vec<Box<dyn Output>> = vec![Box::new(
        ResultsFile::create(results.clone()).expect("results"),
    )];
    let summary = run_fixture_with(
        Path::new(FLOAT),
        Threads::One,
        Box::new(segmenter),
        None,
        outputs,
    );
    assert_eq!(summary.counters.frames_in, 8, "{}", summary.describe());
    score_against(
        &results,
        card_row("| edge float, tabletop segmenter, legacy IoU |"),
    );
}
