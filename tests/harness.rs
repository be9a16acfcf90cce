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
//! Named `pty_*`: qemu-user cannot set a tty's baud rate (cross/build.sh
//! skips these under emulation).

#[path = "support/pty.rs"]
mod pty;

#[path = "support/fixture.rs"]
mod fixture;

use std::path::Path;
use std::time::Duration;

use istnet_edge::estimator::Threads;
use istnet_edge::output::{ProtocolOutput, ResultsFile};
use istnet_edge::pipeline::Output;
use istnet_edge::protocol::Message;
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
    let tmp = tempfile::tempdir().expect("tempdir");
    let results = tmp.path().join("results.jsonl");
    let outputs: Vec<Box<dyn Output>> = vec![
        Box::new(ProtocolOutput::new(Wire::Serial(SerialSink::start(serial)))),
        Box::new(ResultsFile::create(results.clone()).expect("results file")),
    ];
    let summary = run_fixture(Path::new(FLOAT), Threads::One, outputs);
    assert_eq!(summary.counters.frames_out, 8, "{}", summary.describe());
    assert_eq!(summary.skips.objects(), 0, "{}", summary.describe());
    assert_eq!(summary.counters.dropped_frames(), 0);

    let ours = read_results(&results);
    let torch = read_results(&in_crate("tests/fixtures/sim_test_8_pytorch.jsonl"));
    let poses = compare(&ours, &torch, 1e-4, 1e-5);
    assert_eq!(poses as u64, summary.objects);

    // Two threads: the same poses, bit for bit.
    let two = tmp.path().join("two.jsonl");
    let outputs: Vec<Box<dyn Output>> =
        vec![Box::new(ResultsFile::create(two.clone()).expect("results"))];
    run_fixture(Path::new(FLOAT), Threads::Two, outputs);
    assert_eq!(read_results(&two), ours);

    // The tty: each frame's poses, then its end of frame.
    let mut per_frame = Vec::new();
    let mut count = 0u8;
    while per_frame.len() < 8 {
        match messages.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(Message::Pose(..))) => count += 1,
            Ok(Ok(Message::EndOfFrame(_, e))) => {
                assert_eq!(e.objects, count, "frame {}", e.frame_sequence);
                per_frame.push((e.frame_sequence, count));
                count = 0;
            }
            Ok(Ok(_)) => {}
            Ok(Err(e)) => panic!("a bad frame on the tty: {e:?}"),
            Err(_) => panic!("the tty went quiet after {} frames", per_frame.len()),
        }
    }
    let expected: Vec<(u32, u8)> = torch
        .iter()
        .map(|(i, p)| (*i as u32, p.len() as u8))
        .collect();
    assert_eq!(per_frame, expected);

    score(&results);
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
    let summary = run_fixture_with(Path::new(FLOAT), Threads::One, Box::new(segmenter), outputs);
    assert_eq!(summary.counters.frames_in, 8, "{}", summary.describe());
    score_against(
        &results,
        card_row("| edge float, tabletop segmenter, legacy IoU |"),
    );
}
