//! `istnet`: the command-line front end. Thin: parses arguments, calls the
//! library, reports errors with context.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};

use istnet_edge::annotation::Annotation;
use istnet_edge::camera::{Rate, ReplayRate, ReplaySource, SimSource, Source};
use istnet_edge::frame::{Frame, Intrinsics};
use istnet_edge::inspect;
use istnet_edge::protocol::flags;
use istnet_edge::recording::{Provenance, RecordingWriter};
use istnet_edge::sim::sensor::SensorModel;
use istnet_edge::sim::shapes::Split;
use istnet_edge::sim::{SimConfig, GENERATOR_VERSION};
use istnet_edge::sink::{Counters, PoseStream, ReportedPose};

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
    /// Stream a recording's ground-truth poses in the serial protocol
    /// (docs/PROTOCOL.md): a known stream for bringing up a controller
    /// without a camera.
    ReplayPoses {
        /// `replay:DIR`, a recording with labels.
        #[arg(long)]
        source: String,
        /// `file:PATH` (a file, FIFO or tty device) or `-` for stdout.
        #[arg(long, default_value = "-")]
        output: String,
        /// Send at the recording's frame rate instead of as fast as possible.
        #[arg(long)]
        realtime: bool,
        /// Start over at the end, forever.
        #[arg(long = "loop")]
        looping: bool,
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
    let config = SimConfig {
        intrinsics: k,
        split,
        sensor: SensorModel {
            ir_shadow_baseline_m: ir_shadow.then_some(0.05),
            ..SensorModel::default()
        },
        ..SimConfig::default()
    };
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

fn run_replay_poses(source: &str, output: &str, realtime: bool, looping: bool) -> Result<()> {
    let Some(dir) = source.strip_prefix("replay:") else {
        bail!("--source {source}: expected replay:DIR");
    };
    let rate = if realtime {
        ReplayRate::Recorded
    } else {
        ReplayRate::Unlimited
    };
    let mut src = ReplaySource::open(Path::new(dir), rate, looping)?;
    let mut out: Box<dyn Write> = match output {
        "-" => Box::new(std::io::stdout().lock()),
        o => match o.strip_prefix("file:") {
            Some(path) => {
                Box::new(std::fs::File::create(path).with_context(|| format!("--output {o}"))?)
            }
            None => bail!("--output {o}: expected file:PATH or -"),
        },
    };
    let mut frame = Frame::new(src.intrinsics());
    let mut ann = Annotation::default();
    let mut stream = PoseStream::new();
    let mut poses = Vec::new();
    let mut counters = Counters::default();
    while src.next_frame(&mut frame, &mut ann)? {
        poses.clear();
        poses.extend(ann.instances.iter().filter_map(|label| {
            let pose = label.pose()?;
            let symmetric = if label.is_symmetric() {
                flags::SYMMETRIC
            } else {
                0
            };
            Some(ReportedPose {
                object_id: label.id as u16,
                pose,
                confidence: 1.0,
                flags: flags::GROUND_TRUTH | symmetric,
            })
        }));
        counters.frames += 1;
        let bytes = stream.frame(frame.sequence, frame.timestamp_us, &poses, &counters);
        out.write_all(bytes)
            .and_then(|()| out.flush())
            .with_context(|| format!("writing to {output}"))?;
    }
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
        Command::ReplayPoses {
            source,
            output,
            realtime,
            looping,
        } => run_replay_poses(&source, &output, realtime, looping),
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
