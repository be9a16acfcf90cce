//! Writes a recording frame by frame; `recording.json` last, so a
//! recording without it is recognisably incomplete.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::png_io::{write_png, PixelKind};
use super::{
    frame_file, FrameLabel, Provenance, RecordingError, RecordingInfo, FORMAT_VERSION,
    RECORDING_FILE,
};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

pub struct RecordingWriter {
    dir: PathBuf,
    info: RecordingInfo,
    depth_bytes: Vec<u8>,
}

impl RecordingWriter {
    /// Creates `dir` (and parents) for a new recording.
    pub fn create(
        dir: &Path,
        intrinsics: Intrinsics,
        frame_rate: f64,
        provenance: Provenance,
    ) -> Result<RecordingWriter, RecordingError> {
        std::fs::create_dir_all(dir).map_err(|e| RecordingError::io(dir, e))?;
        Ok(RecordingWriter {
            dir: dir.to_path_buf(),
            info: RecordingInfo {
                format_version: FORMAT_VERSION,
                intrinsics,
                depth_unit_mm: 1.0,
                frame_rate,
                frames: 0,
                provenance,
            },
            depth_bytes: Vec::new(),
        })
    }

    /// Appends a frame; the annotation's files are written when it is known.
    pub fn write(&mut self, frame: &Frame, annotation: &Annotation) -> Result<(), RecordingError> {
        let k = self.info.intrinsics;
        if frame.intrinsics != k {
            return Err(RecordingError::format(
                &self.dir,
                format!(
                    "frame {} has intrinsics {:?}, the recording {:?}",
                    frame.sequence, frame.intrinsics, k
                ),
            ));
        }
        let index = self.info.frames;
        let (w, h) = (k.width, k.height);
        let file = |kind: &str, ext: &str| frame_file(&self.dir, index, kind, ext);
        write_png(&file("color", "png"), w, h, PixelKind::Rgb8, &frame.rgb)?;
        self.depth_bytes.clear();
        self.depth_bytes
            .extend(frame.depth_mm.iter().flat_map(|d| d.to_be_bytes()));
        write_png(
            &file("depth", "png"),
            w,
            h,
            PixelKind::Gray16,
            &self.depth_bytes,
        )?;
        if annotation.is_known() {
            write_png(
                &file("mask", "png"),
                w,
                h,
                PixelKind::Gray8,
                &annotation.mask,
            )?;
            write_png(
                &file("coord", "png"),
                w,
                h,
                PixelKind::Rgb8,
                &annotation.coord,
            )?;
            let mut meta = String::new();
            for inst in &annotation.instances {
                // Infallible: writing to a String.
                let _ = writeln!(meta, "{} {} {}", inst.id, inst.class_id(), inst.model);
            }
            let path = file("meta", "txt");
            std::fs::write(&path, meta).map_err(|e| RecordingError::io(&path, e))?;
            let label = FrameLabel {
                frame: index,
                timestamp_us: frame.timestamp_us,
                instances: annotation.instances.clone(),
            };
            let path = file("label", "json");
            let text = serde_json::to_string_pretty(&label)
                .map_err(|e| RecordingError::format(&path, format!("cannot encode labels: {e}")))?;
            std::fs::write(&path, text).map_err(|e| RecordingError::io(&path, e))?;
        }
        self.info.frames += 1;
        Ok(())
    }

    /// Writes `recording.json`; returns what it wrote.
    pub fn finish(self) -> Result<RecordingInfo, RecordingError> {
        let path = self.dir.join(RECORDING_FILE);
        let text = serde_json::to_string_pretty(&self.info)
            .map_err(|e| RecordingError::format(&path, format!("cannot encode: {e}")))?;
        std::fs::write(&path, text).map_err(|e| RecordingError::io(&path, e))?;
        Ok(self.info)
    }
}
