//! The pipeline's figures, on simulated test-split frames with exactly 5
//! objects each (held in memory, so the source's rendering or decoding is
//! not timed), with the shipped model `istnet run` takes on this CPU
//! (`estimator::default_model`: int8 where the kernels run integer
//! products):
//!
//! 1. per-object latency of each inference stage (segmenter, Prep,
//!    estimator, post with tracking), frames of 1 and of 5 objects, one and
//!    two threads (medians over the frames);
//! 2. frames per second of the whole pipeline (`pipeline::run`: source,
//!    inference and output threads, every frame, the serial protocol
//!    written to a discarding writer), one and two threads;
//! 3. one object's latency with the shipped float and int8 models, each
//!    in the estimator (tract) and in ONNX Runtime on the same ONNX file,
//!    input and threads, all four in each of the interleaved rounds (ONNX
//!    Runtime runs in a child, `training.onnxruntime_peer`, where
//!    training/.venv exists).
//!
//! `cargo bench --bench pipeline`

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{MemorySource, Rate, SimSource, Source};
use istnet_edge::estimator::{Estimator, EstimatorOptions, Threads};
use istnet_edge::frame::Frame;
use istnet_edge::output::ProtocolOutput;
use istnet_edge::pipeline::{self, Delivery, FrameResult, Inference, PipelineConfig};
use istnet_edge::prep::Prep;
use istnet_edge::segment::RecordedMasks;
use istnet_edge::sim::rng::{derive, Rng};
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::SimConfig;
use istnet_edge::sink::Wire;
use istnet_edge::tracker::TrackerConfig;

const FRAMES: usize = 24;
const ROUNDS: usize = 5;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// Test-split frames whose five categorised objects each show at least
/// 400 pixels.
fn five_object_frames() -> Vec<(Frame, Annotation)> {
    let config = SimConfig {
        split: Split::Test,
        ..SimConfig::default()
    };
    let mut sim = SimSource::new(config, 11, None, 30.0, Rate::Unlimited);
    let mut frames = Vec::new();
    while frames.len() < FRAMES {
        let mut f = Frame::new(sim.intrinsics());
        let mut a = Annotation::default();
        sim.next_frame(&mut f, &mut a).expect("sim");
        let objects: Vec<_> = a
            .instances
            .iter()
            .filter(|l| l.category.is_some())
            .collect();
        if objects.len() == 5 && objects.iter().all(|l| l.visible_pixels >= 400) {
            f.sequence = frames.len() as u64;
            frames.push((f, a));
        }
    }
    frames
}

/// The frames with only their first object.
fn one_object(frames: &[(Frame, Annotation)]) -> Vec<(Frame, Annotation)> {
    frames
        .iter()
        .map(|(f, a)| {
            let mut a = a.clone();
            let first = a
                .instances
                .iter()
                .position(|l| l.category.is_some())
                .expect("an object");
            a.instances = vec![a.instances.swap_remove(first)];
            (f.clone(), a)
        })
        .collect()
}

const FLOAT: &str = "models/istnet-edge.onnx";
const INT8: &str = "models/istnet-edge-int8.onnx";

/// The shipped model `istnet run` takes at the kernels' level.
fn pipeline_model() -> std::path::PathBuf {
    let isa = istnet_edge::model::Isa::from_env().expect("isa");
    let (model, _) = istnet_edge::estimator::default_model(isa);
    root().join(model)
}

fn estimator(threads: Threads) -> Estimator {
    estimator_at(&pipeline_model(), threads)
}

fn estimator_of(model: &str, threads: Threads) -> Estimator {
    estimator_at(&root().join(model), threads)
}

fn estimator_at(model: &Path, threads: Threads) -> Estimator {
    let options = EstimatorOptions {
        threads,
        ..EstimatorOptions::default()
    };
    Estimator::load(model, options).expect("shipped model")
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median per-object milliseconds of each stage over the frames.
fn stages(frames: &[(Frame, Annotation)], threads: Threads) -> [f64; 4] {
    let mut inference = Inference::new(
        Box::new(RecordedMasks),
        estimator(threads),
        TrackerConfig::default(),
    );
    let mut out = FrameResult::new();
    let mut per_stage: [Vec<f64>; 4] = Default::default();
    for round in 0..2 {
        for (f, a) in frames {
            inference.process(f, a, &mut out);
            let n = out.poses.len().max(1) as f64;
            let t = out.times;
            if round == 1 {
                for (v, us) in
                    per_stage
                        .iter_mut()
                        .zip([t.segment_us, t.prep_us, t.estimate_us, t.post_us])
                {
                    v.push(us as f64 / 1000.0 / n);
                }
            }
        }
    }
    per_stage.map(median)
}

fn frames_per_second(frames: &[(Frame, Annotation)], threads: Threads) -> (f64, String) {
    let source = MemorySource::new(frames.to_vec(), 30.0).playing(4 * frames.len());
    let summary = pipeline::run(
        move || Ok(source),
        Box::new(RecordedMasks),
        estimator(threads),
        Box::new(ProtocolOutput::new(Wire::Writer(Box::new(std::io::sink())))),
        PipelineConfig {
            delivery: Delivery::Every,
            ..PipelineConfig::default()
        },
        Arc::new(AtomicBool::new(false)),
    )
    .expect("run");
    (summary.frames_per_second(), summary.total.describe())
}

/// ONNX Runtime in a child process, answering `BATCH RUNS` with a median.
struct Peer {
    child: std::process::Child,
    lines: BufReader<std::process::ChildStdout>,
}

impl Peer {
    fn start(model: &str, vectors: &Path, threads: usize) -> Option<Peer> {
        let python = root().join("training/.venv/bin/python");
        if !python.is_file() {
            return None;
        }
        let mut child = Command::new(python)
            .args(["-m", "training.onnxruntime_peer"])
            .arg(root().join(model))
            .arg(vectors)
            .args(["--threads", &threads.to_string()])
            .current_dir(root())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .ok()?;
        let mut lines = BufReader::new(child.stdout.take()?);
        let mut ready = String::new();
        lines.read_line(&mut ready).ok()?;
        (ready.trim() == "ready").then_some(Peer { child, lines })
    }

    fn median_ms(&mut self, batch: usize, runs: usize) -> f64 {
        let stdin = self.child.stdin.as_mut().expect("stdin");
        writeln!(stdin, "{batch} {runs}").expect("peer");
        let mut line = String::new();
        self.lines.read_line(&mut line).expect("peer");
        line.trim().parse().expect("a median")
    }
}

/// Per-object milliseconds of tract float, tract int8, ONNX Runtime
/// float and ONNX Runtime int8 on the first object of `frame`, in
/// interleaved rounds (each round times all four, each as many runs as
/// fill about a second, 3 to 20): the medians of the rounds' medians,
/// and the median of the rounds' ratios of tract int8 to tract float and
/// to ONNX Runtime int8. None without the ONNX Runtime peer.
fn float_and_int8(frame: &(Frame, Annotation), threads: Threads) -> Option<([f64; 4], [f64; 2])> {
    let mut estimators = [estimator_of(FLOAT, threads), estimator_of(INT8, threads)];
    let mut prep = Prep::new(estimators[0].info().prep.clone());
    let (f, a) = frame;
    let label = a.instances.iter().find(|l| l.category.is_some())?;
    let mut rng = Rng::new(derive(derive(0, f.sequence), label.id as u64));
    prep.prepare(f, &a.mask, label.id, &mut rng)
        .expect("object");
    for est in &mut estimators {
        est.push(&prep, label.category.expect("category"));
    }
    let vectors = root().join("target/bench-pipeline/one.vectors");
    estimators[0].write_staged(&vectors).expect("vectors");
    let n = if threads == Threads::Two { 2 } else { 1 };
    let mut peers = [
        Peer::start(FLOAT, &vectors, n)?,
        Peer::start(INT8, &vectors, n)?,
    ];
    // Runs per round, from one warm run of each.
    let runs_for = |ms: f64| (1000.0 / ms).clamp(3.0, 20.0) as usize;
    let mut runs = [0; 4];
    for (k, est) in estimators.iter_mut().enumerate() {
        est.run().expect("run");
        let t = Instant::now();
        est.run().expect("run");
        runs[k] = runs_for(t.elapsed().as_secs_f64() * 1000.0);
    }
    for (k, peer) in peers.iter_mut().enumerate() {
        runs[2 + k] = runs_for(peer.median_ms(1, 1));
    }
    let mut times: [Vec<f64>; 4] = Default::default();
    let mut ratios: [Vec<f64>; 2] = Default::default();
    for _ in 0..ROUNDS {
        let mut round = [0.0; 4];
        for (k, est) in estimators.iter_mut().enumerate() {
            let mut per_run = Vec::new();
            for _ in 0..runs[k] {
                let t = Instant::now();
                est.run().expect("run");
                per_run.push(t.elapsed().as_secs_f64() * 1000.0);
            }
            round[k] = median(per_run);
        }
        for (k, peer) in peers.iter_mut().enumerate() {
            round[2 + k] = peer.median_ms(1, runs[2 + k]);
        }
        for (v, t) in times.iter_mut().zip(round) {
            v.push(t);
        }
        ratios[0].push(round[1] / round[0]);
        ratios[1].push(round[1] / round[3]);
    }
    Some((times.map(median), ratios.map(median)))
}

/// The frames as a recording, for timing `istnet run` on a replay.
fn write_recording(frames: &[(Frame, Annotation)], dir: &Path) {
    use istnet_edge::recording::{Provenance, RecordingWriter};
    let provenance = Provenance {
        source: "sim".into(),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        generator_version: Some(istnet_edge::sim::GENERATOR_VERSION),
        seed: Some(11),
        split: Some("test".into()),
        details: Some("frames of exactly five objects (benches/pipeline.rs)".into()),
    };
    let mut w =
        RecordingWriter::create(dir, frames[0].0.intrinsics, 30.0, provenance).expect("recording");
    for (f, a) in frames {
        w.write(f, a).expect("frame");
    }
    w.finish().expect("recording");
}

fn main() {
    istnet_edge::model::keep_freed_memory();
    let five = five_object_frames();
    let one = one_object(&five);
    let recording = root().join("target/bench-pipeline/five-objects");
    write_recording(&five, &recording);
    println!(
        "{FRAMES} simulated test-split frames of 5 objects (rendering not timed; also written \
         to {} for `istnet run --source replay:...`)",
        recording.display()
    );
    println!(
        "\n{}, as `istnet run` takes it here; per-object latency, median over the frames, ms:",
        pipeline_model().display()
    );
    println!("| objects | threads | segment | prep | estimate | post + track |");
    println!("|---:|---:|---:|---:|---:|---:|");
    for (objects, frames) in [(1, &one), (5, &five)] {
        for threads in [Threads::One, Threads::Two] {
            let s = stages(frames, threads);
            let t = if threads == Threads::Two { 2 } else { 1 };
            println!(
                "| {objects} | {t} | {:.3} | {:.2} | {:.2} | {:.3} |",
                s[0], s[1], s[2], s[3]
            );
        }
    }
    println!("\nthe whole pipeline, 5 objects a frame:");
    for threads in [Threads::One, Threads::Two] {
        let (fps, latency) = frames_per_second(&five, threads);
        println!(
            "  {threads:?} thread(s): {fps:.1} frames per second; frame in to poses out {latency}"
        );
    }
    println!(
        "\none object, ms, medians of {ROUNDS} interleaved rounds (kernels at {:?}):",
        istnet_edge::model::Isa::from_env().expect("isa")
    );
    println!(
        "| threads | tract float | tract int8 | ONNX Runtime float | ONNX Runtime int8 \
         | int8 / float (tract) | tract int8 / ONNX Runtime int8 |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|");
    for threads in [Threads::One, Threads::Two] {
        let t = if threads == Threads::Two { 2 } else { 1 };
        match float_and_int8(&five[0], threads) {
            Some((ms, ratio)) => println!(
                "| {t} | {:.2} | {:.2} | {:.2} | {:.2} | {:.3} | {:.3} |",
                ms[0], ms[1], ms[2], ms[3], ratio[0], ratio[1]
            ),
            None => {
                println!("no ONNX Runtime peer (make training/.venv: bash training/make_venv.sh)");
                return;
            }
        }
    }
}
