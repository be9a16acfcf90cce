//! The sim and replay sources: end of stream, looping, sequence numbers,
//! timestamps and pacing.

use std::path::Path;
use std::time::{Duration, Instant};

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{Rate, ReplayRate, ReplaySource, SimSource, Source};
use istnet_edge::frame::Frame;
use istnet_edge::recording::Recording;
use istnet_edge::sim::SimConfig;

fn fixture_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8")
}

#[test]
fn replay_once_delivers_every_frame_then_ends() {
    let mut src = ReplaySource::open(&fixture_dir(), ReplayRate::Unlimited, false).expect("open");
    let mut rec = Recording::open(&fixture_dir()).expect("open");
    let k = src.intrinsics();
    let (mut f, mut a) = (Frame::new(k), Annotation::default());
    let (mut rf, mut ra) = (Frame::new(k), Annotation::default());
    let mut n = 0;
    while src.next_frame(&mut f, &mut a).expect("frame") {
        rec.read_frame(n, &mut rf, &mut ra).expect("read");
        assert!(f == rf && a == ra, "frame {n} differs from the recording");
        n += 1;
    }
    assert_eq!(n, rec.len());
    assert!(!src.next_frame(&mut f, &mut a).expect("still ended"));
}

#[test]
fn looping_replay_keeps_counting() {
    let mut src = ReplaySource::open(&fixture_dir(), ReplayRate::Unlimited, true).expect("open");
    let len = src.recording().len() as u64;
    let rate = src.frame_rate();
    let k = src.intrinsics();
    let (mut f, mut a) = (Frame::new(k), Annotation::default());
    let mut first = None;
    let mut last_ts = None;
    for i in 0..(2 * len + 3) {
        assert!(src.next_frame(&mut f, &mut a).expect("frame"));
        assert_eq!(f.sequence, i);
        let expect_ts = (i as f64 * 1e6 / rate).round() as u64;
        assert!(
            f.timestamp_us.abs_diff(expect_ts) <= 1,
            "frame {i}: {}",
            f.timestamp_us
        );
        if let Some(t) = last_ts {
            assert!(f.timestamp_us > t);
        }
        last_ts = Some(f.timestamp_us);
        if i == 0 {
            first = Some(f.rgb.clone());
        }
        if i == len {
            assert!(first.as_ref() == Some(&f.rgb), "the loop starts over");
        }
    }
}

#[test]
fn replay_at_recorded_rate_is_paced() {
    let mut src = ReplaySource::open(&fixture_dir(), ReplayRate::Recorded, false).expect("open");
    let period = Duration::from_secs_f64(1.0 / src.frame_rate());
    let (mut f, mut a) = (Frame::new(src.intrinsics()), Annotation::default());
    let start = Instant::now();
    for _ in 0..5 {
        assert!(src.next_frame(&mut f, &mut a).expect("frame"));
    }
    // A lower bound only: a busy machine may be slower, never faster.
    assert!(start.elapsed() >= period * 4);
}

#[test]
fn unbounded_sim_source_keeps_rendering_with_simulated_timestamps() {
    let mut src = SimSource::new(SimConfig::default(), 5, None, 10.0, Rate::Fps(200.0));
    let (mut f, mut a) = (Frame::new(src.intrinsics()), Annotation::default());
    let start = Instant::now();
    for i in 0..4 {
        assert!(src.next_frame(&mut f, &mut a).expect("frame"));
        assert_eq!(f.sequence, i);
        assert_eq!(f.timestamp_us, i * 100_000);
        assert!(a.is_known() && !a.instances.is_empty());
    }
    assert!(start.elapsed() >= Duration::from_millis(15));
    assert!(src.describe().contains("seed=5"));
}

#[test]
fn replay_of_a_missing_directory_names_it() {
    let msg = ReplaySource::open(Path::new("/nonexistent/rec"), ReplayRate::Unlimited, false)
        .err()
        .expect("missing")
        .to_string();
    assert!(msg.contains("/nonexistent/rec/recording.json"), "{msg}");
}
