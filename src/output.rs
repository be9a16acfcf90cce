//! Where a run's poses go ([`crate::pipeline::Output`] implementations):
//!
//! - [`ProtocolOutput`]: the serial protocol (docs/PROTOCOL.md) to a
//!   [`Wire`](crate::sink::Wire): a serial port (latest wins, reconnecting), a file or
//!   standard output. A status message goes out at least once a second,
//!   also while no frames arrive.
//! - [`JsonLines`]: one JSON object per pose, for people and scripts.
//! - [`ResultsFile`]: `istnet eval`'s results format, a line per frame.
//! - [`Overlay`]: the poses' boxes and axes drawn on the frames that carry
//!   their image, as PNGs.
//! - [`Outputs`]: several at once.
//!
//! The text outputs format into a buffered writer (no allocation per pose);
//! the overlay allocates its picture (it runs on the frames asked for).

use std::io::Write;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::pipeline::{Counters, FrameResult, Output};
use crate::protocol::flags;
use crate::sink::{self, PoseStream, ReportedPose, Wire};
use crate::spec::OutputSpec;
use crate::tracker::TrackedPose;

fn saturate(v: u64) -> u32 {
    v.min(u32::MAX as u64) as u32
}

/// The protocol's status counters from the pipeline's.
fn status_counters(c: &Counters, dropped_messages: u64) -> sink::Counters {
    sink::Counters {
        frames: saturate(c.frames_out),
        dropped_frames: saturate(c.dropped_frames()),
        dropped_messages: saturate(dropped_messages),
        errors: saturate(c.source_errors + c.frame_errors),
    }
}

/// The serial protocol to a [`Wire`].
pub struct ProtocolOutput {
    wire: Option<Wire>,
    stream: PoseStream,
    reported: Vec<ReportedPose>,
    /// The last frame's timestamp and when it was sent, for idle statuses.
    last: Option<(u64, Instant)>,
    /// What the serial sink did, once closed.
    serial_stats: Option<sink::serial::SinkStats>,
}

impl ProtocolOutput {
    pub fn new(wire: Wire) -> ProtocolOutput {
        ProtocolOutput {
            wire: Some(wire),
            stream: PoseStream::new(),
            reported: Vec::with_capacity(64),
            last: None,
            serial_stats: None,
        }
    }
}

/// The protocol's view of a tracked pose.
pub fn reported(t: &TrackedPose) -> ReportedPose {
    let mut f = 0;
    if t.object.symmetric {
        f |= flags::SYMMETRIC;
    }
    if t.tracked {
        f |= flags::TRACKED;
    }
    ReportedPose {
        object_id: t.object_id,
        pose: t.object.pose,
        confidence: t.object.score as f64,
        flags: f,
    }
}

impl Output for ProtocolOutput {
    fn frame(&mut self, r: &FrameResult, counters: &Counters) -> anyhow::Result<()> {
        let Some(wire) = self.wire.as_mut() else {
            return Ok(());
        };
        self.reported.clear();
        self.reported.extend(r.poses.iter().map(reported));
        let c = status_counters(counters, wire.dropped());
        let bytes = self
            .stream
            .frame(r.sequence, r.timestamp_us, &self.reported, &c);
        wire.send(bytes).context("writing the pose stream")?;
        self.last = Some((r.timestamp_us, Instant::now()));
        Ok(())
    }

    fn idle(&mut self, elapsed: Duration, counters: &Counters) -> anyhow::Result<()> {
        let Some(wire) = self.wire.as_mut() else {
            return Ok(());
        };
        // The stream's clock runs on from the last frame's timestamp (from
        // the run's start before the first frame).
        let now = match self.last {
            Some((ts, at)) => ts + at.elapsed().as_micros() as u64,
            None => elapsed.as_micros() as u64,
        };
        let c = status_counters(counters, wire.dropped());
        let bytes = self.stream.status(now, &c);
        wire.send(bytes).context("writing the pose stream")
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        if let Some(wire) = self.wire.take() {
            self.serial_stats = wire.close();
        }
        Ok(())
    }

    fn report(&self) -> Option<String> {
        self.serial_stats.map(|s| {
            format!(
                "serial port: {} frames written, {} replaced (latest wins), {} lost, {} reconnects",
                s.written, s.replaced, s.lost, s.reconnects
            )
        })
    }
}

/// Writes `[a, b, c]`.
fn triple(w: &mut impl Write, v: [f64; 3]) -> std::io::Result<()> {
    write!(w, "[{}, {}, {}]", v[0], v[1], v[2])
}

fn pose_fields(w: &mut impl Write, t: &TrackedPose) -> std::io::Result<()> {
    let p = &t.object.pose;
    write!(
        w,
        "\"category\": \"{}\", \"score\": {}, \"rotation\": [",
        p.category.name(),
        t.object.score
    )?;
    for (i, row) in p.rotation.m.iter().enumerate() {
        if i > 0 {
            w.write_all(b", ")?;
        }
        triple(w, *row)?;
    }
    w.write_all(b"], \"translation\": ")?;
    triple(w, p.translation.to_array())?;
    w.write_all(b", \"size\": ")?;
    triple(w, p.size.to_array())
}

/// One JSON object per pose:
/// `{"frame", "timestamp_us", "object_id", "tracked", "symmetric",
/// "category", "score", "rotation" (row-major, canonical → camera),
/// "translation" (m), "size" (m)}`.
pub struct JsonLines {
    out: std::io::BufWriter<Box<dyn Write + Send>>,
}

impl JsonLines {
    /// To `path`, or standard output.
    pub fn open(path: Option<&PathBuf>) -> anyhow::Result<JsonLines> {
        let w: Box<dyn Write + Send> = match path {
            Some(p) => Box::new(
                std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
            ),
            None => Box::new(std::io::stdout()),
        };
        Ok(JsonLines {
            out: std::io::BufWriter::with_capacity(64 * 1024, w),
        })
    }
}

impl Output for JsonLines {
    fn frame(&mut self, r: &FrameResult, _: &Counters) -> anyhow::Result<()> {
        let w = &mut self.out;
        for t in &r.poses {
            write!(
                w,
                "{{\"frame\": {}, \"timestamp_us\": {}, \"object_id\": {}, \"tracked\": {}, \
                 \"symmetric\": {}, ",
                r.sequence, r.timestamp_us, t.object_id, t.tracked, t.object.symmetric
            )?;
            pose_fields(w, t)?;
            w.write_all(b"}\n")?;
        }
        w.flush().context("writing JSON lines")
    }

    fn idle(&mut self, _: Duration, _: &Counters) -> anyhow::Result<()> {
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        self.out.flush().context("writing JSON lines")
    }
}

/// `istnet eval`'s results format: `{"image": FRAME, "predictions": [...]}`
/// per frame (docs/EVALUATION.md).
pub struct ResultsFile {
    path: PathBuf,
    out: std::io::BufWriter<std::fs::File>,
}

impl ResultsFile {
    pub fn create(path: PathBuf) -> anyhow::Result<ResultsFile> {
        let f =
            std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        Ok(ResultsFile {
            path,
            out: std::io::BufWriter::with_capacity(64 * 1024, f),
        })
    }
}

impl Output for ResultsFile {
    fn frame(&mut self, r: &FrameResult, _: &Counters) -> anyhow::Result<()> {
        let w = &mut self.out;
        let write = |w: &mut std::io::BufWriter<std::fs::File>| -> std::io::Result<()> {
            write!(w, "{{\"image\": {}, \"predictions\": [", r.sequence)?;
            for (i, t) in r.poses.iter().enumerate() {
                w.write_all(if i > 0 { b", {" } else { b"{" })?;
                pose_fields(w, t)?;
                w.write_all(b"}")?;
            }
            w.write_all(b"]}\n")
        };
        write(w).with_context(|| format!("writing {}", self.path.display()))
    }

    fn idle(&mut self, _: Duration, _: &Counters) -> anyhow::Result<()> {
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// `DIR/overlay_FRAME.png` for each frame that carries its image
/// ([`crate::pipeline::PipelineConfig::keep_images_every`]).
pub struct Overlay {
    dir: PathBuf,
    written: u64,
}

impl Overlay {
    pub fn create(dir: PathBuf) -> anyhow::Result<Overlay> {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        Ok(Overlay { dir, written: 0 })
    }
}

impl Output for Overlay {
    fn frame(&mut self, r: &FrameResult, _: &Counters) -> anyhow::Result<()> {
        if r.rgb.is_empty() {
            return Ok(());
        }
        let mut rgb = r.rgb.clone();
        let poses: Vec<_> = r.poses.iter().map(|t| t.object.pose).collect();
        crate::inspect::draw_poses(&mut rgb, &r.intrinsics, &poses);
        let path = self.dir.join(format!("overlay_{:06}.png", r.sequence));
        crate::recording::write_rgb_png(&path, r.intrinsics.width, r.intrinsics.height, &rgb)?;
        self.written += 1;
        Ok(())
    }

    fn idle(&mut self, _: Duration, _: &Counters) -> anyhow::Result<()> {
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        Ok(())
    }

    fn report(&self) -> Option<String> {
        Some(format!(
            "overlays: {} pictures in {}",
            self.written,
            self.dir.display()
        ))
    }
}

/// Several outputs, in order; the first error ends the frame.
pub struct Outputs(pub Vec<Box<dyn Output>>);

impl Outputs {
    /// `istnet run`'s outputs: the poses to `spec` (JSON lines or the
    /// protocol), and optionally a results file and overlay pictures.
    pub fn open(
        spec: &OutputSpec,
        results: Option<PathBuf>,
        overlay: Option<PathBuf>,
    ) -> anyhow::Result<Outputs> {
        let mut outputs: Vec<Box<dyn Output>> = Vec::new();
        match spec {
            OutputSpec::JsonLines(path) => outputs.push(Box::new(JsonLines::open(path.as_ref())?)),
            wire => outputs.push(Box::new(ProtocolOutput::new(Wire::open(wire)?))),
        }
        if let Some(path) = results {
            outputs.push(Box::new(ResultsFile::create(path)?));
        }
        if let Some(dir) = overlay {
            outputs.push(Box::new(Overlay::create(dir)?));
        }
        Ok(Outputs(outputs))
    }
}

impl Output for Outputs {
    fn frame(&mut self, r: &FrameResult, c: &Counters) -> anyhow::Result<()> {
        self.0.iter_mut().try_for_each(|o| o.frame(r, c))
    }

    fn idle(&mut self, elapsed: Duration, c: &Counters) -> anyhow::Result<()> {
        self.0.iter_mut().try_for_each(|o| o.idle(elapsed, c))
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        // Every output is closed, and the first error reported.
        let mut first = Ok(());
        for o in &mut self.0 {
            let r = o.finish();
            if first.is_ok() {
                first = r;
            }
        }
        first
    }

    fn report(&self) -> Option<String> {
        let lines: Vec<String> = self.0.iter().filter_map(|o| o.report()).collect();
        (!lines.is_empty()).then(|| lines.join("\n"))
    }
}
