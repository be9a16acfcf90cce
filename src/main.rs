//! `istnet`: the command-line front end. Thin: parses arguments, calls the
//! library, reports errors with context.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::capture::{Capture, Event};
use istnet_edge::camera::{
    CameraMode, DeviceInfo, Rate, ReplayRate, ReplaySource, SimSource, Source, SourceError,
};
use istnet_edge::dataset::{self, Augment, DatasetKind, DatasetSpec, FrameSource};
use istnet_edge::eval::{self, IouMode};
use istnet_edge::frame::{Frame, Intrinsics};
use istnet_edge::inspect;
use istnet_edge::pose::Category;
use istnet_edge::prep::PrepConfig;
use istnet_edge::protocol::{Decoder, Message, QUATERNION_SCALE, SIZE_UNIT_M, TRANSLATION_UNIT_M};
use istnet_edge::recording::{Provenance, Recording, RecordingWriter};
use istnet_edge::sim::sensor::SensorModel;
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::{SimConfig, GENERATOR_VERSION};
use istnet_edge::sink::serial::SerialConfig;
use istnet_edge::sink::{Counters, PoseStream, ReportedPose, Wire};
use istnet_edge::spec::{OutputSpec, SourceSpec};

#[derive(Parser)]
#[command(
    name = "istnet",
    version,
    about = "Category-level 6D object pose estimation (IST-Net) for robot CPUs",
    long_about = "Category-level 6D object pose estimation (IST-Net) for robot CPUs: \
                  depth camera in, object poses (rotation, translation, size) out.\n\n\
                  Recordings use the NOCS file layout (docs/RECORDING.md)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum SplitArg {
    /// Instances from the training seed range.
    Train,
    /// Instances from the disjoint test seed range (unseen shapes).
    Test,
}

#[derive(Subcommand)]
enum Command {
    /// The main job: frames from a source through segmentation, the model
    /// (tract), post-processing and tracking to poses on an output. With no
    /// arguments: the shipped model on the simulator, one JSON line per pose.
    Run(RunArgs),
    /// Render simulated tabletop RGB-D frames with ground truth into a
    /// recording (NOCS layout: colour, depth, mask, coord, meta, labels).
    Sim {
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Number of frames.
        #[arg(long, default_value_t = 100)]
        frames: u64,
        /// Recording seed; frame i shows scene derive(seed, i).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Which instance pool to draw objects from.
        #[arg(long, value_enum, default_value_t = SplitArg::Train)]
        split: SplitArg,
        /// Camera intrinsics: `real275`, `camera25`, or a JSON file
        /// {width, height, fx, fy, cx, cy}.
        #[arg(long, default_value = "real275")]
        intrinsics: String,
        /// Frame rate written to recording.json (sets the timestamps).
        #[arg(long, default_value_t = 30.0)]
        frame_rate: f64,
        /// Simulate IR-projector shadows (emitter 5 cm to the right).
        #[arg(long)]
        ir_shadow: bool,
    },
    /// Write training samples (docs/TRAINING.md): every object of the
    /// frames through the runtime's input preparation, with its targets,
    /// as shards of .npy arrays and a manifest.
    Dataset {
        /// `sim:SEED` (rendered in memory), a recording directory with
        /// masks and labels, or a REAL275 / CAMERA25 folder as the NOCS
        /// release lays it out (`Real/train`, `CAMERA/val`, one scene).
        #[arg(long)]
        from: String,
        /// The NOCS release's `obj_models` folder (default: next to the
        /// `Real` and `CAMERA` folders).
        #[arg(long)]
        nocs_models: Option<PathBuf>,
        /// Number of frames (all of a recording's by default).
        #[arg(long)]
        frames: Option<u64>,
        /// Instance pool of simulated frames; training splits are
        /// augmented, test splits are not.
        #[arg(long, value_enum, default_value_t = SplitArg::Train)]
        split: SplitArg,
        /// Network configuration: `edge` or `paper`.
        #[arg(long, default_value = "edge")]
        config: String,
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Leave the points as measured (no jitter, stretch or rotation).
        #[arg(long)]
        no_augment: bool,
        /// Write the category classifier's samples instead: one per region
        /// the tabletop segmenter finds, labelled by the ground truth
        /// (docs/SEGMENTATION.md).
        #[arg(long)]
        regions: bool,
        /// Camera intrinsics of simulated frames: `real275`, `camera25`
        /// or a JSON file.
        #[arg(long, default_value = "real275")]
        intrinsics: String,
        /// Simulate IR-projector shadows in the depth.
        #[arg(long)]
        ir_shadow: bool,
        /// Frames per shard.
        #[arg(long, default_value_t = 250)]
        shard_frames: u64,
        /// Worker threads (default: every core).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Stream a recording's ground-truth poses in the serial protocol
    /// (docs/PROTOCOL.md): a known stream for bringing up a controller
    /// without a camera.
    ReplayPoses {
        /// `replay:DIR`, a recording with labels.
        #[arg(long)]
        source: String,
        /// `serial:PORT[@BAUD][,even|odd][,rtscts|xonxoff]` (default 921600
        /// baud, 8N1, no flow control), `file:PATH`, or `-` for stdout.
        #[arg(long, default_value = "-")]
        output: String,
        /// Send at the recording's frame rate instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Start over at the end, forever.
        #[arg(long = "loop")]
        looping: bool,
    },
    /// Decode a pose stream from a serial port (or a captured file) and
    /// print one JSON line per message, for bringing up a controller.
    Listen {
        /// `PORT[@BAUD][,even|odd][,rtscts|xonxoff]` (default 921600 8N1),
        /// e.g. /dev/ttyUSB0@115200, or a file holding a captured stream.
        port: String,
    },
    /// Summarise a recording (frames, instances per category, depth
    /// validity) and write an overlay PNG of one frame: masks tinted by
    /// category, 3D boxes and canonical axes projected.
    Inspect {
        /// Recording directory.
        dir: PathBuf,
        /// Frame to draw.
        #[arg(long, default_value_t = 0)]
        frame: u32,
        /// Where to write the overlay PNG.
        #[arg(long, default_value = "overlay.png")]
        overlay: PathBuf,
    },
    /// Record RGB-D frames from a source into a recording (docs/RECORDING.md;
    /// masks and labels only where the source knows them), with a progress
    /// bar and a dropped-frame count. Cameras that are unplugged are waited
    /// for and reopened; the gap is counted.
    Record {
        /// `sim[:SEED]`, `replay:DIR`, `realsense[:SERIAL]` or `oak[:MXID]`
        /// (cameras need the `realsense` / `oak` build features,
        /// docs/CAMERAS.md).
        #[arg(long)]
        source: String,
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Stop after this many frames.
        #[arg(long, conflicts_with = "seconds")]
        frames: Option<u64>,
        /// Stop after this many seconds.
        #[arg(long)]
        seconds: Option<f64>,
        /// Camera image width.
        #[arg(long, default_value_t = 640)]
        width: u32,
        /// Camera image height.
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// Camera (and simulator) frame rate.
        #[arg(long, default_value_t = 30)]
        fps: u32,
    },
    /// List the cameras the built-in drivers can see.
    Devices,
    /// Score pose predictions with the REAL275 protocol (docs/EVALUATION.md)
    /// and print the paper's table (3D25 ... 10°10cm, per category and
    /// mean) as Markdown.
    /// Segment a recording from its depth alone (the tabletop segmenter)
    /// and measure the masks against the recording's ground truth.
    Segment {
        /// Recording with masks and labels.
        #[arg(long)]
        gt: PathBuf,
        /// Frames to use (all by default).
        #[arg(long)]
        frames: Option<u32>,
        /// Name the regions with this classifier (`training.classifier
        /// export`) and score the mask AP per category.
        #[arg(long)]
        classifier: Option<PathBuf>,
    },
    Eval {
        /// Predictions: JSON lines `{"image", "predictions"}` when --gt is
        /// given; otherwise one JSON list of `{"image", "gt", "pred"}`.
        #[arg(long)]
        results: PathBuf,
        /// Recording whose labels are the ground truth.
        #[arg(long)]
        gt: Option<PathBuf>,
        /// 3D IoU definition(s), comma-separated: `legacy` (the published
        /// computation, comparable with papers), `aabb` (corrected),
        /// `exact` (oriented boxes). One table each.
        #[arg(long, value_enum, value_delimiter = ',', default_value = "legacy")]
        iou: Vec<IouArg>,
        /// Write every AP curve (full threshold grids) as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write PNG plots of AP against IoU, rotation and translation
        /// thresholds into this directory.
        #[arg(long)]
        plots: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum SegmenterArg {
    Recorded,
    Tabletop,
}

#[derive(Clone, Copy, ValueEnum)]
enum IouArg {
    Legacy,
    Aabb,
    Exact,
}

impl From<IouArg> for IouMode {
    fn from(a: IouArg) -> IouMode {
        match a {
            IouArg::Legacy => IouMode::Legacy,
            IouArg::Aabb => IouMode::Aabb,
            IouArg::Exact => IouMode::Exact,
        }
    }
}

/// Writes `text` and a newline to stdout; a closed pipe (`| head`) ends
/// quietly instead of panicking.
fn print_stdout(text: &str) -> Result<()> {
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

fn run_eval(
    results: &Path,
    gt: Option<&Path>,
    modes: &[IouArg],
    json: Option<&Path>,
    plots: Option<&Path>,
) -> Result<()> {
    let loaded = match gt {
        Some(dir) => eval::input::load_recording_and_results(dir, results)?,
        None => eval::input::load_combined(results)?,
    };
    for w in &loaded.warnings {
        eprintln!("istnet: warning: {w}");
    }
    let grids = eval::Grids::published();
    let mut reports = Vec::new();
    for &mode in modes {
        let evaluation = eval::evaluate(&loaded.images, mode.into(), &grids);
        for c in evaluation.classes.iter().filter(|c| c.ground_truth == 0) {
            eprintln!(
                "istnet: warning: no ground truth of class {}: its AP is undefined and left out \
                 of the mean",
                c.category.name()
            );
        }
        print_stdout(&evaluation.markdown())?;
        if let Some(dir) = plots {
            write_plots(&evaluation, dir)?;
        }
        reports.push(evaluation.to_json());
    }
    if let Some(path) = json {
        let text = serde_json::to_string_pretty(&serde_json::json!({ "evaluations": reports }))?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        eprintln!("AP curves written to {}", path.display());
    }
    Ok(())
}

/// Provenance of a recording made by `istnet record`.
fn provenance(source: &str, details: String) -> Provenance {
    Provenance {
        source: source.into(),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        generator_version: None,
        seed: None,
        split: None,
        details: Some(details),
    }
}

/// Opens a source on the capture thread.
type Opener = Box<dyn FnOnce() -> Result<Box<dyn Source>, SourceError> + Send>;

/// What `--source` opens: the simulator (paced like a camera), a recording
/// (at its recorded rate), or a camera wrapped to survive unplugging. The
/// source is opened later, on the capture thread.
fn source_opener(spec: &str, mode: CameraMode, replay: ReplayRate) -> Result<(Opener, Provenance)> {
    let parsed: SourceSpec = spec.parse().map_err(|e| anyhow::anyhow!("--source {e}"))?;
    match parsed {
        SourceSpec::Sim { seed } => {
            let config = SimConfig::default();
            let k = config.intrinsics;
            if (mode.width, mode.height) != (k.width, k.height) {
                bail!(
                    "--source {spec}: the simulator renders {}x{} (--width/--height are for \
                     cameras)",
                    k.width,
                    k.height
                );
            }
            let mut p = provenance("sim", format!("recorded live at {} fps", mode.fps));
            p.generator_version = Some(GENERATOR_VERSION);
            p.seed = Some(seed);
            p.split = Some(config.split.name().into());
            let fps = mode.fps as f64;
            let open: Opener = Box::new(move || {
                let source = SimSource::new(config, seed, None, fps, Rate::Fps(fps));
                Ok(Box::new(source) as Box<dyn Source>)
            });
            Ok((open, p))
        }
        SourceSpec::Replay { dir } => {
            let details = format!("from {}", dir.display());
            let open: Opener = Box::new(move || {
                let source = ReplaySource::open(&dir, replay, false)?;
                Ok(Box::new(source) as Box<dyn Source>)
            });
            Ok((open, provenance("replay", details)))
        }
        SourceSpec::RealSense { serial } => open_realsense(serial, mode),
        SourceSpec::Oak { mx_id } => open_oak(mx_id, mode),
    }
}

/// A camera opened on the capture thread behind [`Reconnecting`].
#[cfg(any(feature = "realsense", feature = "oak"))]
fn camera_opener<S, F>(driver: &str, open: F, mode: CameraMode) -> (Opener, Provenance)
where
    S: Source + 'static,
    F: FnMut() -> Result<S, SourceError> + Send + 'static,
{
    use istnet_edge::camera::{Reconnecting, RetryPolicy};
    let open: Opener = Box::new(move || {
        let source = Reconnecting::new(open, RetryPolicy::default())?;
        Ok(Box::new(source) as Box<dyn Source>)
    });
    (open, provenance(driver, mode.to_string()))
}

#[cfg(feature = "realsense")]
fn open_realsense(serial: Option<String>, mode: CameraMode) -> Result<(Opener, Provenance)> {
    use istnet_edge::camera::realsense::{RealSenseConfig, RealSenseSource};
    let cfg = RealSenseConfig { serial, mode };
    Ok(camera_opener(
        "realsense",
        move || RealSenseSource::open(&cfg),
        mode,
    ))
}

#[cfg(not(feature = "realsense"))]
fn open_realsense(_: Option<String>, _: CameraMode) -> Result<(Opener, Provenance)> {
    bail!("this istnet was built without the `realsense` feature (docs/CAMERAS.md)")
}

#[cfg(feature = "oak")]
fn open_oak(mx_id: Option<String>, mode: CameraMode) -> Result<(Opener, Provenance)> {
    use istnet_edge::camera::oak::{OakConfig, OakSource};
    let cfg = OakConfig { mx_id, mode };
    Ok(camera_opener("oak", move || OakSource::open(&cfg), mode))
}

#[cfg(not(feature = "oak"))]
fn open_oak(_: Option<String>, _: CameraMode) -> Result<(Opener, Provenance)> {
    bail!("this istnet was built without the `oak` feature (docs/CAMERAS.md)")
}

fn run_record(
    spec: &str,
    out: &Path,
    frames: Option<u64>,
    seconds: Option<f64>,
    mode: CameraMode,
) -> Result<()> {
    if let Some(s) = seconds {
        if !(s.is_finite() && s > 0.0) {
            bail!("--seconds {s} must be a positive number");
        }
    }
    if mode.fps == 0 {
        bail!("--fps must be positive");
    }
    let (open, mut provenance) = source_opener(spec, mode, ReplayRate::Recorded)?;
    let (capture, info) = Capture::spawn(open, 4).with_context(|| format!("--source {spec}"))?;
    let name = info.name;
    provenance.details = provenance.details.map(|d| format!("{name}: {d}"));
    let mut writer = RecordingWriter::create(out, info.intrinsics, info.frame_rate, provenance)?;
    let bar = match frames {
        Some(n) => progress(n, "recording"),
        None => ProgressBar::new_spinner(),
    };
    let started = std::time::Instant::now();
    let (mut written, mut dropped, mut outages) = (0u64, 0u64, 0u64);
    let mut last_sequence: Option<u64> = None;
    let mut waiting = false;
    let done = |written: u64| {
        frames.is_some_and(|n| written >= n)
            || seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s)
    };
    while !done(written) {
        match capture.next(std::time::Duration::from_millis(200)) {
            Some(Event::Frame(buffer)) => {
                let seq = buffer.frame.sequence;
                if let Some(last) = last_sequence {
                    dropped += seq.saturating_sub(last + 1);
                }
                last_sequence = Some(seq);
                let result = writer.write(&buffer.frame, &buffer.annotation);
                capture.recycle(buffer);
                result?;
                written += 1;
                waiting = false;
                bar.inc(1);
                bar.set_message(format!("recording, {dropped} dropped"));
            }
            Some(Event::Waiting(buffer, e)) => {
                capture.recycle(buffer);
                if !waiting {
                    outages += 1;
                    bar.println(format!("istnet: {e}"));
                }
                waiting = true;
                bar.set_message(format!("waiting for the camera ({e})"));
            }
            Some(Event::End(None)) => break,
            Some(Event::End(Some(e))) => {
                bar.finish_and_clear();
                writer.finish()?;
                return Err(e).with_context(|| format!("recording from {name}"));
            }
            None => {}
        }
        bar.tick();
    }
    bar.finish_and_clear();
    let info = writer.finish()?;
    println!(
        "wrote {} frames of {name} to {} ({dropped} dropped, {outages} outages)",
        info.frames,
        out.display()
    );
    Ok(())
}

type DeviceLister = fn() -> Result<Vec<DeviceInfo>, SourceError>;

/// The camera drivers this build has.
const CAMERA_DRIVERS: &[(&str, DeviceLister)] = &[
    #[cfg(feature = "realsense")]
    ("realsense", istnet_edge::camera::realsense::list_devices),
    #[cfg(feature = "oak")]
    ("oak", istnet_edge::camera::oak::list_devices),
];

fn run_devices() -> Result<()> {
    println!("built-in sources: sim[:SEED], replay:DIR");
    if CAMERA_DRIVERS.is_empty() {
        println!(
            "cameras: this istnet was built without camera drivers; build with \
             --features realsense and/or oak (docs/CAMERAS.md)"
        );
    }
    for (driver, list) in CAMERA_DRIVERS {
        match list() {
            Ok(found) if found.is_empty() => println!("{driver}: no cameras found"),
            Ok(found) => {
                for d in found {
                    println!("{driver}: {} (use --source {driver}:{})", d.name, d.id);
                }
            }
            Err(e) => println!("{driver}: {e}"),
        }
    }
    Ok(())
}

fn parse_intrinsics(s: &str) -> Result<Intrinsics> {
    Ok(match s {
        "real275" => Intrinsics::REAL275,
        "camera25" => Intrinsics::CAMERA25,
        file => Intrinsics::from_json_file(Path::new(file))?,
    })
}

fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    let style = ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} {per_sec} eta {eta}")
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> ");
    bar.set_style(style);
    bar.set_message(what.to_string());
    bar
}

fn sim_config(intrinsics: Intrinsics, split: Split, ir_shadow: bool) -> SimConfig {
    SimConfig {
        intrinsics,
        split,
        sensor: SensorModel {
            ir_shadow_baseline_m: ir_shadow.then_some(0.05),
            ..SensorModel::default()
        },
        ..SimConfig::default()
    }
}

#[allow(clippy::too_many_arguments)]
fn run_sim(
    out: &Path,
    frames: u64,
    seed: u64,
    split: SplitArg,
    intrinsics: &str,
    frame_rate: f64,
    ir_shadow: bool,
) -> Result<()> {
    if !(frame_rate.is_finite() && frame_rate > 0.0) {
        bail!("--frame-rate {frame_rate} must be a positive number");
    }
    let split = match split {
        SplitArg::Train => Split::Train,
        SplitArg::Test => Split::Test,
    };
    let k = parse_intrinsics(intrinsics)?;
    let config = sim_config(k, split, ir_shadow);
    let provenance = Provenance {
        source: "sim".into(),
        crate_version: env!("CARGO_PKG_VERSION").into(),
        generator_version: Some(GENERATOR_VERSION),
        seed: Some(seed),
        split: Some(split.name().into()),
        details: Some(format!("intrinsics={intrinsics} ir_shadow={ir_shadow}")),
    };
    let mut source = SimSource::new(config, seed, Some(frames), frame_rate, Rate::Unlimited);
    let mut writer = RecordingWriter::create(out, k, frame_rate, provenance)?;
    let mut frame = Frame::new(k);
    let mut ann = Annotation::default();
    let bar = progress(frames, "rendering");
    while source.next_frame(&mut frame, &mut ann)? {
        writer.write(&frame, &ann)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    let info = writer.finish()?;
    println!(
        "wrote {} frames of {} to {}",
        info.frames,
        source.describe(),
        out.display()
    );
    Ok(())
}

/// `istnet run`'s arguments.
#[derive(clap::Args)]
struct RunArgs {
    /// A board profile (boards/*.toml, docs/BOARDS.md): its camera and
    /// mode, model, threads and serial port, each overridden by its flag.
    #[arg(long)]
    board: Option<PathBuf>,
    /// `sim[:SEED]` (paced at 30 fps), `replay:DIR` (every frame, as fast
    /// as it runs; --realtime for its recorded rate), `realsense[:SERIAL]`
    /// or `oak[:MXID]` [default: sim, or the board's camera].
    #[arg(long)]
    source: Option<String>,
    /// Camera image width [default: 640, or the board's].
    #[arg(long)]
    width: Option<u32>,
    /// Camera image height [default: 480, or the board's].
    #[arg(long)]
    height: Option<u32>,
    /// Camera (and simulator) frame rate [default: 30, or the board's].
    #[arg(long)]
    fps: Option<u32>,
    /// An ONNX model training/ exported, float or int8 (default: the
    /// board's, else the shipped edge model, int8 where the kernels'
    /// integer products outrun float ones).
    #[arg(long)]
    model: Option<PathBuf>,
    /// `jsonl[:FILE]` (one JSON object per pose), `serial:PORT[@BAUD][,OPTION...]`
    /// or `file:PATH` (the serial protocol, docs/PROTOCOL.md), or `-`
    /// (protocol bytes to stdout) [default: jsonl, or the board's serial
    /// port].
    #[arg(long)]
    output: Option<String>,
    /// Also write `istnet eval`'s results format here.
    #[arg(long)]
    results: Option<PathBuf>,
    /// Draw the poses on every Nth frame (--overlay-every) into PNGs here.
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// With --overlay: draw every Nth frame.
    #[arg(long, default_value_t = 30)]
    overlay_every: u64,
    /// Stop after this many frames from the source.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Threads for the model: 1, or 2 (the kernels split their work)
    /// [default: 1, or the board's].
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    threads: Option<u8>,
    /// Replay a recording at its recorded rate, newest frame winning.
    #[arg(long)]
    realtime: bool,
    /// Pose smoothing weight α in (0, 1]: 1 is none; the pose lags by
    /// (1 − α)/α frames.
    #[arg(long, default_value_t = 1.0)]
    smoothing: f64,
    /// `recorded` (the source's own masks: replay, sim) or `tabletop`
    /// (objects found from depth and named by the classifier,
    /// docs/SEGMENTATION.md). Default: recorded where the source carries
    /// masks, tabletop for cameras.
    #[arg(long, value_enum)]
    segmenter: Option<SegmenterArg>,
    /// The tabletop segmenter's classifier (default: the shipped
    /// models/istnet-classifier.onnx).
    #[arg(long)]
    classifier: Option<PathBuf>,
}

#[cfg(not(feature = "model"))]
fn run_pipeline(_: RunArgs) -> Result<()> {
    bail!("this istnet was built without the `model` feature: it cannot run the network")
}

/// The tabletop segmenter with `classifier` (default: the shipped one).
#[cfg(feature = "model")]
fn tabletop_segmenter(
    classifier: Option<&Path>,
    isa: istnet_edge::model::Isa,
) -> Result<Box<dyn istnet_edge::segment::Segmenter>> {
    use istnet_edge::classify::{Classifier, TabletopSegmenter};
    let path = classifier.map_or_else(
        || istnet_edge::estimator::shipped("istnet-classifier.onnx"),
        Path::to_path_buf,
    );
    let classifier = Classifier::load(&path, isa)?;
    Ok(Box::new(TabletopSegmenter::new(
        Default::default(),
        classifier,
    )))
}

#[cfg(feature = "model")]
fn run_pipeline(args: RunArgs) -> Result<()> {
    use istnet_edge::estimator::{Estimator, EstimatorOptions, Threads};
    use istnet_edge::output::Outputs;
    use istnet_edge::pipeline::{self, Delivery, PipelineConfig};
    use istnet_edge::segment::RecordedMasks;
    use istnet_edge::tracker::TrackerConfig;

    if !(args.smoothing > 0.0 && args.smoothing <= 1.0) {
        bail!(
            "--smoothing {}: expected a weight in (0, 1]",
            args.smoothing
        );
    }
    let board = args
        .board
        .as_deref()
        .map(istnet_edge::board::Board::load)
        .transpose()?;
    let from_board = board.as_ref().map(istnet_edge::board::Board::run_settings);
    let source = args
        .source
        .or_else(|| from_board.as_ref().map(|b| b.source.clone()))
        .unwrap_or_else(|| "sim".into());
    let output = args
        .output
        .or_else(|| from_board.as_ref().map(|b| b.output.clone()))
        .unwrap_or_else(|| "jsonl".into());
    let threads = args
        .threads
        .or(from_board.as_ref().map(|b| b.threads))
        .unwrap_or(1);
    let base_mode = from_board
        .as_ref()
        .map_or_else(CameraMode::default, |b| b.mode);
    let mode = CameraMode {
        width: args.width.unwrap_or(base_mode.width),
        height: args.height.unwrap_or(base_mode.height),
        fps: args.fps.unwrap_or(base_mode.fps),
    };
    if mode.fps == 0 {
        bail!("--fps must be positive");
    }
    let spec: SourceSpec = source
        .parse()
        .map_err(|e| anyhow::anyhow!("--source {e}"))?;
    let delivery = Delivery::for_source(&spec, args.realtime);
    let rate = if args.realtime {
        ReplayRate::Recorded
    } else {
        ReplayRate::Unlimited
    };
    let output_spec: OutputSpec = output
        .parse()
        .map_err(|e| anyhow::anyhow!("--output {e}"))?;
    let options = EstimatorOptions {
        threads: if threads == 2 {
            Threads::Two
        } else {
            Threads::One
        },
        ..EstimatorOptions::default()
    };
    if let Some(board) = &board {
        let level = istnet_edge::model::Level::from_name(&board.cpu.isa)
            .and_then(istnet_edge::model::Isa::new);
        if level.is_none() {
            eprintln!(
                "istnet run: warning: board {} expects the kernels at `{}`, which this CPU \
                 does not run (it runs at best {:?}): is it the right profile?",
                board.name,
                board.cpu.isa,
                istnet_edge::model::Isa::best().level()
            );
        }
    }
    let model = match (args.model.clone(), &from_board) {
        (Some(model), _) => model,
        (None, Some(b)) => istnet_edge::estimator::shipped(&b.model),
        (None, None) => {
            let (model, why) = istnet_edge::estimator::default_model(options.isa);
            eprintln!("istnet run: the shipped model, {why} (--model to choose)");
            model
        }
    };
    istnet_edge::model::keep_freed_memory();
    let estimator = Estimator::load(&model, options)?;
    let (open, _) = source_opener(&source, mode, rate)?;
    let carries_masks = matches!(spec, SourceSpec::Sim { .. } | SourceSpec::Replay { .. });
    let segmenter: Box<dyn istnet_edge::segment::Segmenter> = match args.segmenter {
        Some(SegmenterArg::Recorded) => Box::new(RecordedMasks),
        Some(SegmenterArg::Tabletop) => {
            tabletop_segmenter(args.classifier.as_deref(), options.isa)?
        }
        None if carries_masks => Box::new(RecordedMasks),
        None => tabletop_segmenter(args.classifier.as_deref(), options.isa)?,
    };
    eprintln!("istnet run: segmentation by {}", segmenter.describe());

    let keep_images_every = args.overlay.is_some().then_some(args.overlay_every.max(1));
    let outputs = Outputs::open(&output_spec, args.results, args.overlay)
        .with_context(|| format!("--output {output}"))?;
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = stop.clone();
        ctrlc::set_handler(move || stop.store(true, std::sync::atomic::Ordering::Relaxed))
            .context("installing the Ctrl-C handler")?;
    }
    let info = estimator.info();
    if let (Some(board), Some(b), None) = (&board, &from_board, &args.model) {
        if info.precision != b.precision.name() {
            bail!(
                "board {}: model.precision is {} but {} is {}",
                board.name,
                b.precision.name(),
                model.display(),
                info.precision
            );
        }
    }
    if info.precision == "int8" && !options.isa.int8_products() {
        eprintln!(
            "istnet run: warning: an int8 model at a level where the kernels' integer \
             products do not outrun float ones runs slower than the float one (docs/MODEL.md, \"int8\")"
        );
    }
    eprintln!(
        "istnet run: {} ({} {}, {} weights), {} thread(s), kernels at {:?}",
        model.display(),
        info.config,
        info.precision,
        info.weights,
        threads,
        options.isa.level()
    );
    let config = PipelineConfig {
        delivery,
        max_frames: args.max_frames,
        keep_images_every,
        tracker: TrackerConfig {
            smoothing: args.smoothing,
            ..TrackerConfig::default()
        },
        ..PipelineConfig::default()
    };
    let summary = pipeline::run(open, segmenter, estimator, Box::new(outputs), config, stop)
        .with_context(|| format!("--source {source}"))?;
    eprintln!("{}", summary.describe());
    Ok(())
}

#[cfg(feature = "plots")]
fn write_plots(evaluation: &eval::Evaluation, dir: &Path) -> Result<()> {
    for path in eval::plot::write_plots(evaluation, dir)? {
        eprintln!("plot written to {}", path.display());
    }
    Ok(())
}

#[cfg(not(feature = "plots"))]
fn write_plots(_: &eval::Evaluation, dir: &Path) -> Result<()> {
    bail!(
        "--plots {}: this istnet was built without the `plots` feature",
        dir.display()
    )
}

fn run_replay_poses(source: &str, output: &str, realtime: bool, looping: bool) -> Result<()> {
    let spec: SourceSpec = source
        .parse()
        .map_err(|e| anyhow::anyhow!("--source {e}"))?;
    let SourceSpec::Replay { dir } = spec else {
        bail!("--source {source}: replay-poses streams a recording's labels: expected replay:DIR");
    };
    let rate = if realtime {
        ReplayRate::Recorded
    } else {
        ReplayRate::Unlimited
    };
    let mut src = ReplaySource::open(&dir, rate, looping)?;
    let spec: OutputSpec = output
        .parse()
        .map_err(|e| anyhow::anyhow!("--output {e}"))?;
    let mut out = Wire::open(&spec).with_context(|| format!("--output {output}"))?;
    let mut frame = Frame::new(src.intrinsics());
    let mut ann = Annotation::default();
    let mut stream = PoseStream::new();
    let mut poses = Vec::new();
    let mut counters = Counters::default();
    while src.next_frame(&mut frame, &mut ann)? {
        poses.clear();
        poses.extend(ann.instances.iter().filter_map(ReportedPose::ground_truth));
        counters.frames += 1;
        counters.dropped_messages = out.dropped() as u32;
        let bytes = stream.frame(frame.sequence, frame.timestamp_us, &poses, &counters);
        out.send(bytes)
            .with_context(|| format!("writing to {output}"))?;
    }
    if let Some(s) = out.close() {
        eprintln!(
            "{output}: {} frames written, {} replaced (latest wins), {} lost, {} reconnects",
            s.written, s.replaced, s.lost, s.reconnects
        );
    }
    Ok(())
}

fn message_json(m: &Message) -> serde_json::Value {
    use serde_json::json;
    match m {
        Message::Pose(h, p) => json!({
            "type": "pose", "sequence": h.sequence, "timestamp_us": h.timestamp_us,
            "object_id": p.object_id,
            "category": Category::from_index(p.category as usize).map(Category::name),
            "flags": p.flags,
            "quaternion_wxyz": p.quaternion.map(|v| v as f64 / QUATERNION_SCALE),
            "translation_m": p.translation_um.map(|v| v as f64 * TRANSLATION_UNIT_M),
            "size_m": p.size_100um.map(|v| v as f64 * SIZE_UNIT_M),
            "confidence": p.confidence(),
        }),
        Message::EndOfFrame(h, e) => json!({
            "type": "end_of_frame", "sequence": h.sequence, "timestamp_us": h.timestamp_us,
            "frame_sequence": e.frame_sequence, "objects": e.objects,
        }),
        Message::Status(h, s) => json!({
            "type": "status", "sequence": h.sequence, "timestamp_us": h.timestamp_us,
            "uptime_ms": s.uptime_ms, "frames": s.frames, "dropped_frames": s.dropped_frames,
            "dropped_messages": s.dropped_messages, "errors": s.errors,
        }),
        Message::Unknown {
            header,
            type_byte,
            body_len,
        } => json!({
            "type": "unknown", "type_byte": type_byte, "body_len": body_len,
            "sequence": header.sequence, "timestamp_us": header.timestamp_us,
        }),
    }
}

fn run_listen(port: &str) -> Result<()> {
    let mut input: Box<dyn Read> = if Path::new(port).is_file() {
        Box::new(std::fs::File::open(port).with_context(|| format!("opening {port}"))?)
    } else {
        let c = SerialConfig::parse(port).map_err(|why| anyhow::anyhow!("{port}: {why}"))?;
        let p = serialport::new(&c.path, c.baud_rate)
            .parity(c.parity)
            .flow_control(c.flow_control)
            .timeout(std::time::Duration::from_secs(3600))
            .open()
            .with_context(|| format!("opening serial port {}", c.path))?;
        Box::new(p)
    };
    let mut decoder = Decoder::new();
    let mut buf = [0u8; 4096];
    let (mut good, mut bad) = (0u64, 0u64);
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    loop {
        let n = match input.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => n,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => continue,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e).with_context(|| format!("reading {port}")),
        };
        for &b in &buf[..n] {
            match decoder.push(b) {
                Some(Ok(m)) => {
                    good += 1;
                    writeln!(out, "{}", message_json(&m)).context("writing to stdout")?;
                }
                Some(Err(e)) => {
                    bad += 1;
                    eprintln!("{port}: dropped a frame: {e:?}");
                }
                None => {}
            }
        }
    }
    eprintln!("{port}: {good} messages, {bad} bad frames");
    Ok(())
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Sim {
            out,
            frames,
            seed,
            split,
            intrinsics,
            frame_rate,
            ir_shadow,
        } => run_sim(
            &out,
            frames,
            seed,
            split,
            &intrinsics,
            frame_rate,
            ir_shadow,
        ),
        Command::Dataset {
            from,
            nocs_models,
            frames,
            split,
            config,
            out,
            no_augment,
            regions,
            intrinsics,
            ir_shadow,
            shard_frames,
            threads,
        } => {
            let split = match split {
                SplitArg::Train => Split::Train,
                SplitArg::Test => Split::Test,
            };
            let Some(prep) = PrepConfig::named(&config) else {
                bail!("--config {config}: expected edge or paper");
            };
            let source = if let Some(seed) = from.strip_prefix("sim:") {
                let seed: u64 = seed
                    .parse()
                    .with_context(|| format!("--from {from}: the seed is not a number"))?;
                FrameSource::Sim {
                    config: sim_config(parse_intrinsics(&intrinsics)?, split, ir_shadow),
                    seed,
                }
            } else {
                FrameSource::from_dir(Path::new(&from), nocs_models.as_deref())
            };
            let frames = match (&source, frames) {
                (_, Some(n)) => n,
                (FrameSource::Recording(_) | FrameSource::Nocs { .. }, None) => u64::MAX,
                (FrameSource::Sim { .. }, None) => bail!("--frames is needed with --from sim:SEED"),
            };
            let spec = DatasetSpec {
                source,
                frames,
                prep,
                config_name: if regions { "regions".into() } else { config },
                kind: if regions {
                    DatasetKind::Regions
                } else {
                    DatasetKind::Poses
                },
                augment: (split == Split::Train && !no_augment && !regions)
                    .then_some(Augment::TRAINING),
                out: out.clone(),
                shard_frames,
                threads: threads
                    .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            };
            let bar = progress(if frames == u64::MAX { 0 } else { frames }, "samples");
            let manifest = dataset::write_dataset(&spec, &|done| bar.set_position(done))?;
            bar.finish_and_clear();
            println!(
                "wrote {} samples of {} frames ({}) to {}; skipped: {} without category, {} empty masks, {} with too few pixels, {} without a mask, {} without a pose, {} frames without a table",
                manifest.samples,
                manifest.frames,
                manifest.source,
                out.display(),
                manifest.skipped.no_category,
                manifest.skipped.empty_mask,
                manifest.skipped.too_few_pixels,
                manifest.skipped.no_mask,
                manifest.skipped.no_pose,
                manifest.skipped.no_table
            );
            Ok(())
        }
        Command::Run(args) => run_pipeline(args),
        Command::ReplayPoses {
            source,
            output,
            realtime,
            looping,
        } => run_replay_poses(&source, &output, realtime, looping),
        Command::Listen { port } => run_listen(&port),
        Command::Inspect {
            dir,
            frame,
            overlay,
        } => {
            let summary = inspect::summarize(&dir)
                .with_context(|| format!("inspecting {}", dir.display()))?;
            println!("{summary}");
            if frame >= summary.frames {
                bail!(
                    "--frame {frame}: the recording has {} frames",
                    summary.frames
                );
            }
            inspect::write_overlay(&dir, frame, &overlay)?;
            println!("overlay of frame {frame} written to {}", overlay.display());
            Ok(())
        }
        Command::Record {
            source,
            out,
            frames,
            seconds,
            width,
            height,
            fps,
        } => run_record(
            &source,
            &out,
            frames,
            seconds,
            CameraMode { width, height, fps },
        ),
        Command::Devices => run_devices(),
        Command::Segment {
            gt,
            frames,
            classifier,
        } => run_segment(&gt, frames, classifier.as_deref()),
        Command::Eval {
            results,
            gt,
            iou,
            json,
            plots,
        } => run_eval(
            &results,
            gt.as_deref(),
            &iou,
            json.as_deref(),
            plots.as_deref(),
        ),
    }
}

/// `istnet segment`: the tabletop segmenter over a recording, its masks
/// (and with a classifier their classes) scored against the recording's,
/// its time per frame.
fn run_segment(gt: &Path, frames: Option<u32>, classifier: Option<&Path>) -> Result<()> {
    use istnet_edge::eval::masks::{MaskEvaluation, ScoredRegion};
    use istnet_edge::segment::tabletop::{Tabletop, TabletopConfig};
    use istnet_edge::segment::Segmentation;
    let mut rec = Recording::open(gt)?;
    let n = frames.map_or(rec.len(), |f| f.min(rec.len()));
    let mut frame = Frame::new(rec.info.intrinsics);
    let mut truth = Annotation::default();
    let mut segmenter = RegionSegmenter::new(classifier)?;
    let mut out = Segmentation::default();
    let mut regions = Vec::new();
    let mut eval = MaskEvaluation::default();
    let mut times = Vec::with_capacity(n as usize);
    let bar = progress(n as u64, "frames");
    for i in 0..n {
        rec.read_frame(i, &mut frame, &mut truth)?;
        if !truth.is_known() {
            bail!("{}: frame {i} has no masks to score against", gt.display());
        }
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let start = std::time::Instant::now();
        let found = segmenter.segment(&frame, &mut out, &mut regions);
        times.push(start.elapsed().as_secs_f64() * 1e3);
        match found {
            Ok(()) => eval.add(&truth, &out.mask, &regions, w, h),
            Err(_) => eval.add_failed(&truth, w, h),
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    times.sort_by(f64::total_cmp);
    let pick = |q: f64| times.get(((times.len() as f64 - 1.0) * q).round() as usize);
    print!("{}", eval.markdown());
    if let (Some(median), Some(p95)) = (pick(0.5), pick(0.95)) {
        println!(
            "{} per frame: median {median:.2} ms, 95th percentile {p95:.2} ms (one thread)",
            segmenter.describe()
        );
    }
    return Ok(());

    /// The tabletop regions, with the classifier's classes where there is
    /// one.
    enum RegionSegmenter {
        Regions(Box<Tabletop>),
        #[cfg(feature = "model")]
        Classified(Box<istnet_edge::classify::TabletopSegmenter>),
    }

    impl RegionSegmenter {
        #[cfg_attr(not(feature = "model"), allow(unused_variables))]
        fn new(classifier: Option<&Path>) -> Result<RegionSegmenter> {
            #[cfg(feature = "model")]
            if let Some(path) = classifier {
                let isa = istnet_edge::model::Isa::from_env()?;
                let c = istnet_edge::classify::Classifier::load(path, isa)?;
                return Ok(RegionSegmenter::Classified(Box::new(
                    istnet_edge::classify::TabletopSegmenter::new(TabletopConfig::default(), c),
                )));
            }
            #[cfg(not(feature = "model"))]
            if classifier.is_some() {
                bail!("--classifier: this istnet was built without the `model` feature");
            }
            Ok(RegionSegmenter::Regions(Box::new(Tabletop::new(
                TabletopConfig::default(),
            ))))
        }

        fn describe(&self) -> String {
            match self {
                RegionSegmenter::Regions(_) => "tabletop regions".into(),
                #[cfg(feature = "model")]
                RegionSegmenter::Classified(s) => {
                    use istnet_edge::segment::Segmenter;
                    s.describe()
                }
            }
        }

        fn segment(
            &mut self,
            frame: &Frame,
            out: &mut Segmentation,
            regions: &mut Vec<ScoredRegion>,
        ) -> Result<()> {
            regions.clear();
            match self {
                RegionSegmenter::Regions(t) => {
                    let found = t.find(frame, &mut out.mask)?;
                    regions.extend(found.iter().map(|r| ScoredRegion {
                        id: r.id,
                        class: None,
                    }));
                }
                #[cfg(feature = "model")]
                RegionSegmenter::Classified(s) => {
                    use istnet_edge::segment::Segmenter;
                    s.segment(frame, &Annotation::default(), out)?;
                    regions.extend(s.regions().iter().map(|r| {
                        ScoredRegion {
                            id: r.id,
                            class: out
                                .instances
                                .iter()
                                .find(|i| i.id == r.id)
                                .map(|i| (i.category, i.score)),
                        }
                    }));
                }
            }
            Ok(())
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("istnet: {e:#}");
            ExitCode::FAILURE
        }
    }
}
