//! The serial sink on real pseudo-terminal pairs: the sink opens the slave
//! end as its serial port, the test reads the master end.
//!
//! Every test here is named `pty_*`: qemu-user does not emulate the
//! termios2 ioctl (TCSETS2) that serialport sets the baud rate with, so
//! cross/build.sh skips them under emulation; they run natively.

mod common;
#[path = "support/pty.rs"]
mod pty;

use std::io::Read;
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use pty::{open_pty, reader};

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{ReplayRate, ReplaySource, Source};
use istnet_edge::frame::Frame;
use istnet_edge::pose::Pose;
use istnet_edge::protocol::{DecodeError, Message};
use istnet_edge::sink::serial::{SerialConfig, SerialSink, SinkStats};
use istnet_edge::sink::{Counters, PoseStream, ReportedPose};

/// The next `n` outcomes, waiting at most 10 s for each.
fn take(
    rx: &mpsc::Receiver<Result<Message, DecodeError>>,
    n: usize,
) -> Vec<Result<Message, DecodeError>> {
    (0..n)
        .map_while(|_| rx.recv_timeout(Duration::from_secs(10)).ok())
        .collect()
}

fn config(path: &Path) -> SerialConfig {
    let mut c = SerialConfig::new(path.to_str().expect("utf-8 path"), 921_600);
    c.backoff_min = Duration::from_millis(10);
    c.backoff_max = Duration::from_millis(100);
    c
}

/// Waits (bounded) until the sink has written `n` frames.
fn wait_written(sink: &SerialSink, n: u64) -> SinkStats {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let s = sink.stats();
        if s.written >= n || Instant::now() > deadline {
            return s;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn fixture_frames() -> Vec<(u64, u64, Vec<ReportedPose>)> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/sim_test_8");
    let mut src = ReplaySource::open(&dir, ReplayRate::Unlimited, false).expect("fixture");
    let (mut f, mut a) = (Frame::new(src.intrinsics()), Annotation::default());
    let mut out = Vec::new();
    while src.next_frame(&mut f, &mut a).expect("frame") {
        let poses = a
            .instances
            .iter()
            .filter_map(ReportedPose::ground_truth)
            .collect();
        out.push((f.sequence, f.timestamp_us, poses));
    }
    out
}

/// A sink writing to a fresh pty, and the decoded outcomes read from it.
fn sink_on_pty() -> (SerialSink, mpsc::Receiver<Result<Message, DecodeError>>) {
    let pty = open_pty();
    let rx = reader(pty.master);
    (SerialSink::start(config(&pty.slave_path)), rx)
}

#[test]
fn pty_every_pose_of_every_frame_arrives_in_order() {
    let (sink, rx) = sink_on_pty();
    let frames = fixture_frames();
    let mut stream = PoseStream::new();
    for (i, (seq, t, poses)) in frames.iter().enumerate() {
        sink.send(stream.frame(*seq, *t, poses, &Counters::default()));
        // One frame at a time, so latest-wins never replaces one here.
        wait_written(&sink, i as u64 + 1);
    }
    // Each frame: its poses, its end, and a status in the first frame.
    let expected: usize = frames.iter().map(|f| f.2.len() + 1).sum::<usize>() + 1;
    let outcomes = take(&rx, expected);
    let stats = sink.close();
    assert_eq!(stats.written, frames.len() as u64, "{stats:?}");
    assert_eq!(stats.dropped(), 0);
    let mut got = outcomes
        .into_iter()
        .map(|r| r.expect("valid frame"))
        .filter(|m| !matches!(m, Message::Status(..)));
    for (seq, t, poses) in &frames {
        for p in poses {
            match got.next() {
                Some(Message::Pose(h, body)) => {
                    assert_eq!(h.timestamp_us, *t);
                    assert_eq!(body.object_id, p.object_id);
                    let back = Pose::from_message(&body).expect("category");
                    assert!((back.translation - p.pose.translation).norm() < 1e-6);
                    assert!((back.size - p.pose.size).norm() < 1e-4);
                }
                other => panic!("frame {seq}: expected a pose, got {other:?}"),
            }
        }
        match got.next() {
            Some(Message::EndOfFrame(_, e)) => {
                assert_eq!(e.frame_sequence as u64, *seq);
                assert_eq!(e.objects as usize, poses.len());
            }
            other => panic!("frame {seq}: expected its end, got {other:?}"),
        }
    }
    assert!(got.next().is_none());
}

#[test]
fn pty_garbage_and_corrupted_frames_are_dropped_exactly() {
    let (sink, rx) = sink_on_pty();
    let frames = fixture_frames();
    let mut stream = PoseStream::new();
    let (seq, t, poses) = &frames[0];
    let good = stream.frame(*seq, *t, poses, &Counters::default()).to_vec();
    let messages_per_copy = good.iter().filter(|&&b| b == 0).count();
    let mut line = vec![0xDE, 0xAD, 0xBE, 0xEF, 0x00];
    line.extend(&good);
    let mut corrupt = good.clone();
    corrupt[5] ^= 0x40; // inside the first message
    assert_ne!(corrupt[5], 0, "the corruption must not add a delimiter");
    line.extend(&corrupt);
    line.extend(&good);
    sink.send(&line);
    let outcomes = take(&rx, 1 + 3 * messages_per_copy);
    sink.close();
    let bad = outcomes.iter().filter(|r| r.is_err()).count();
    assert_eq!(
        bad, 2,
        "the garbage and the one corrupted message: {outcomes:?}"
    );
    let ok = outcomes.iter().filter(|r| r.is_ok()).count();
    assert_eq!(ok, 3 * messages_per_copy - 1);
}

#[test]
fn pty_the_sink_reconnects_when_its_port_returns() {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("ttyISTNET");
    let mut first = open_pty();
    std::os::unix::fs::symlink(&first.slave_path, &link).expect("symlink");
    let sink = SerialSink::start(config(&link));
    let frame = [0x02u8, 0x11, 0x00];
    sink.send(&frame);
    let s = wait_written(&sink, 1);
    assert_eq!(s.written, 1, "{s:?}");
    let mut got = [0u8; 3];
    first
        .master
        .read_exact(&mut got)
        .expect("first frame on the line");
    assert_eq!(got, frame);

    // Unplug: the master goes away, the device path disappears.
    drop(first);
    std::fs::remove_file(&link).expect("rm link");
    let deadline = Instant::now() + Duration::from_secs(10);
    while sink.stats().lost == 0 && Instant::now() < deadline {
        sink.send(&frame);
        std::thread::sleep(Duration::from_millis(5));
    }
    let during = sink.stats();
    assert!(during.lost >= 1 && !during.connected, "{during:?}");

    // Plug back in: a new device at the same path.
    let second = open_pty();
    std::os::unix::fs::symlink(&second.slave_path, &link).expect("symlink");
    let rx_second = reader(second.master);
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut received = 0;
    while received < 3 && Instant::now() < deadline {
        sink.send(&frame);
        std::thread::sleep(Duration::from_millis(10));
        while rx_second.try_recv().is_ok() {
            received += 1;
        }
    }
    let after = sink.close();
    assert!(
        received >= 3,
        "frames after the reconnect: {received}, {after:?}"
    );
    assert!(after.reconnects >= 1, "{after:?}");
    assert!(after.lost >= during.lost);
}

#[test]
fn pty_a_slow_reader_never_stalls_the_sender() {
    let pty = open_pty();
    let mut master = pty.master;
    let sink = SerialSink::start(config(&pty.slave_path));
    // Wait until the port is open, then flood it while nobody reads.
    let deadline = Instant::now() + Duration::from_secs(5);
    while !sink.stats().connected && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(1));
    }
    let big: Vec<u8> = (0..4000u32)
        .map(|i| (i % 255 + 1) as u8)
        .chain([0])
        .collect();
    for _ in 0..2000 {
        sink.send(&big); // returns at once: the writer is blocked, not us
    }
    let stats = sink.stats();
    assert!(stats.replaced > 0, "{stats:?}");
    // Drain the line; the sink still works afterwards.
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut buf = [0u8; 65536];
        while let Ok(n) = master.read(&mut buf) {
            if n == 0 || tx.send(n).is_err() {
                break;
            }
        }
    });
    let before = sink.stats().written;
    sink.send(&[0x02, 0x42, 0x00]);
    let after = wait_written(&sink, before + 1);
    assert!(after.written > before, "{after:?}");
    assert!(rx.recv_timeout(Duration::from_secs(5)).is_ok());
    let total = sink.close();
    assert_eq!(
        total.written + total.dropped(),
        2001,
        "every frame accounted for: {total:?}"
    );
}

#[test]
fn pty_replay_poses_streams_a_recording_over_a_serial_port() {
    let pty = open_pty();
    let rx = reader(pty.master);
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/sim_test_8");
    let out = common::istnet()
        .args(["replay-poses", "--realtime", "--source"])
        .arg(format!("replay:{fixture}"))
        .arg("--output")
        .arg(format!("serial:{}@115200", pty.slave_path.display()))
        .output()
        .expect("run istnet");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let poses = fixture_frames().iter().map(|f| f.2.len()).sum::<usize>();
    let messages = take(&rx, poses + 8 + 1);
    let got = messages
        .iter()
        .filter(|m| matches!(m, Ok(Message::Pose(..))))
        .count();
    assert_eq!(got, poses, "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn pty_listen_prints_one_json_line_per_message() {
    use std::io::{BufRead, BufReader, Write};
    let mut pty = open_pty();
    let mut child = common::istnet()
        .arg("listen")
        .arg(format!("{}@115200", pty.slave_path.display()))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run istnet listen");
    let stdout = child.stdout.take().expect("stdout");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut stream = PoseStream::new();
    let frames = fixture_frames();
    let (seq, t, poses) = &frames[0];
    let bytes = stream.frame(*seq, *t, poses, &Counters::default()).to_vec();
    let expected = bytes.iter().filter(|&&b| b == 0).count();
    // Until listen has opened the port, writes to the master just queue.
    let mut lines = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(20);
    while lines.len() < expected && Instant::now() < deadline {
        pty.master.write_all(&bytes).expect("write to master");
        std::thread::sleep(Duration::from_millis(100));
        lines.extend(rx.try_iter());
    }
    let _ = child.kill();
    let _ = child.wait();
    assert!(lines.len() >= expected, "{lines:?}");
    let first: serde_json::Value = serde_json::from_str(&lines[0]).expect("JSON line");
    assert!(["pose", "end_of_frame", "status"].contains(&first["type"].as_str().unwrap_or("")));
    assert!(lines.iter().any(|l| l.contains("\"type\":\"pose\"")));
    assert!(lines
        .iter()
        .any(|l| l.contains("\"type\":\"end_of_frame\"")));
}
