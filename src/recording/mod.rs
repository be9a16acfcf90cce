//! Recordings on disk in the NOCS file layout (docs/RECORDING.md): per frame
//! `NNNN_color.png`, `NNNN_depth.png`, and when the truth is known
//! `NNNN_mask.png`, `NNNN_coord.png`, `NNNN_meta.txt`, `NNNN_label.json`;
//! one `recording.json` for the whole recording.
//!
//! [`RecordingWriter`] writes them, [`Recording`] reads and validates them;
//! [`NocsDataset`] reads the NOCS release's own folders (REAL275, CAMERA25),
//! which have no labels, making each instance's pose from its NOCS map.
//! Every reader error names the file and what is wrong with it.

mod nocs;
mod png_io;
mod reader;
mod writer;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::frame::Intrinsics;

pub use nocs::{
    align_similarity, umeyama, AlignScratch, NocsDataset, NocsFrameSkips, NocsRelease, Similarity,
    MIN_ALIGN_PIXELS,
};
pub use reader::Recording;
pub use writer::RecordingWriter;

/// Name of the per-recording description file.
pub const RECORDING_FILE: &str = "recording.json";
/// Layout version written to `recording.json`.
pub const FORMAT_VERSION: u32 = 1;

/// What produced a recording.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// `sim`, `replay`, `realsense`, `oak`, ...
    pub source: String,
    /// istnet-edge version that wrote it.
    pub crate_version: String,
    /// Simulator generator version ([`crate::sim::GENERATOR_VERSION`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub generator_version: Option<u32>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub split: Option<String>,
    /// Free-form details (device serial, sensor settings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub details: Option<String>,
}

/// Contents of `recording.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RecordingInfo {
    pub format_version: u32,
    pub intrinsics: Intrinsics,
    /// Millimetres per depth unit in `NNNN_depth.png` (1 here).
    pub depth_unit_mm: f64,
    /// Nominal frame rate, frames per second.
    pub frame_rate: f64,
    pub frames: u32,
    pub provenance: Provenance,
}

/// Contents of `NNNN_label.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrameLabel {
    pub frame: u32,
    pub timestamp_us: u64,
    pub instances: Vec<crate::annotation::InstanceLabel>,
}

/// One line of `NNNN_meta.txt`: `instance class model` (REAL275), or
/// `instance class synset model` (CAMERA25).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MetaLine {
    pub instance: u8,
    /// NOCS class id, 0 = distractor/background.
    pub class_id: u8,
    /// CAMERA25's ShapeNet synset (the four-column form), else `None`.
    pub synset: Option<String>,
    pub model: String,
}

/// A recording error, always naming the file.
#[derive(Debug, thiserror::Error)]
pub enum RecordingError {
    #[error("{}: {error}", path.display())]
    Io {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{}: {what}", path.display())]
    Format { path: PathBuf, what: String },
}

impl RecordingError {
    fn io(path: &Path, error: std::io::Error) -> RecordingError {
        RecordingError::Io {
            path: path.to_path_buf(),
            error,
        }
    }

    fn format(path: &Path, what: impl Into<String>) -> RecordingError {
        RecordingError::Format {
            path: path.to_path_buf(),
            what: what.into(),
        }
    }
}

/// The file of `kind` (`color`, `depth`, ...) for frame `index`.
pub fn frame_file(dir: &Path, index: u32, kind: &str, ext: &str) -> PathBuf {
    dir.join(format!("{index:04}_{kind}.{ext}"))
}

/// Parses `NNNN_meta.txt` text.
pub fn parse_meta(path: &Path, text: &str) -> Result<Vec<MetaLine>, RecordingError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split_whitespace().collect();
        let bad = |what: String| RecordingError::format(path, format!("line {}: {what}", n + 1));
        if fields.len() != 3 && fields.len() != 4 {
            return Err(bad(format!(
                "expected `instance class model`, found {} fields",
                fields.len()
            )));
        }
        let instance: u8 = fields[0]
            .parse()
            .map_err(|_| bad(format!("instance id `{}` is not 0..=255", fields[0])))?;
        let class_id: u8 = fields[1]
            .parse()
            .ok()
            .filter(|&c: &u8| c <= 6)
            .ok_or_else(|| bad(format!("class id `{}` is not 0..=6", fields[1])))?;
        if out.iter().any(|m: &MetaLine| m.instance == instance) {
            return Err(bad(format!("instance id {instance} listed twice")));
        }
        out.push(MetaLine {
            instance,
            class_id,
            synset: (fields.len() == 4).then(|| fields[2].to_string()),
            model: fields[fields.len() - 1].to_string(),
        });
    }
    Ok(out)
}

/// Writes an RGB8 image as PNG (used for overlays and pictures).
pub fn write_rgb_png(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> Result<(), RecordingError> {
    png_io::write_png(path, width, height, png_io::PixelKind::Rgb8, rgb)
}
