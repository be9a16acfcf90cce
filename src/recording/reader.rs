//! Reads and validates a recording, frame by frame, into caller-owned
//! buffers.

use std::path::{Path, PathBuf};

use super::png_io::{read_png, PixelKind};
use super::{
    frame_file, parse_meta, FrameLabel, MetaLine, RecordingError, RecordingInfo, FORMAT_VERSION,
    RECORDING_FILE,
};
use crate::annotation::{Annotation, BACKGROUND};
use crate::frame::Frame;
use crate::math::Mat3;

/// An opened recording.
pub struct Recording {
    dir: PathBuf,
    pub info: RecordingInfo,
    scratch: Vec<u8>,
    bytes: Vec<u8>,
}

impl Recording {
    /// Opens `dir`, reading `recording.json` and checking that every frame's
    /// colour and depth files exist.
    pub fn open(dir: &Path) -> Result<Recording, RecordingError> {
        let path = dir.join(RECORDING_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| RecordingError::io(&path, e))?;
        let info: RecordingInfo = serde_json::from_str(&text)
            .map_err(|e| RecordingError::format(&path, format!("malformed: {e}")))?;
        if info.format_version > FORMAT_VERSION {
            return Err(RecordingError::format(
                &path,
                format!(
                    "format version {} is newer than this reader ({FORMAT_VERSION})",
                    info.format_version
                ),
            ));
        }
        info.intrinsics
            .validate()
            .map_err(|what| RecordingError::format(&path, format!("intrinsics: {what}")))?;
        if !(info.frame_rate.is_finite() && info.frame_rate > 0.0) {
            return Err(RecordingError::format(
                &path,
                format!("frame_rate {} is not a positive number", info.frame_rate),
            ));
        }
        if info.depth_unit_mm != 1.0 {
            return Err(RecordingError::format(
                &path,
                format!(
                    "depth_unit_mm {} is not supported (only 1)",
                    info.depth_unit_mm
                ),
            ));
        }
        for i in 0..info.frames {
            for kind in ["color", "depth"] {
                let f = frame_file(dir, i, kind, "png");
                if !f.is_file() {
                    return Err(RecordingError::format(
                        &f,
                        format!("missing: {RECORDING_FILE} lists {} frames", info.frames),
                    ));
                }
            }
        }
        Ok(Recording {
            dir: dir.to_path_buf(),
            info,
            scratch: Vec::new(),
            bytes: Vec::new(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn len(&self) -> u32 {
        self.info.frames
    }

    pub fn is_empty(&self) -> bool {
        self.info.frames == 0
    }

    /// Reads frame `index` into `frame` and `annotation` (the annotation is
    /// left empty when the recording has no mask for the frame).
    pub fn read_frame(
        &mut self,
        index: u32,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<(), RecordingError> {
        let k = self.info.intrinsics;
        let (w, h) = (k.width, k.height);
        let dir = self.dir.clone();
        let file = |kind: &str, ext: &str| frame_file(&dir, index, kind, ext);
        if index >= self.info.frames {
            return Err(RecordingError::format(
                &dir.join(RECORDING_FILE),
                format!(
                    "frame {index} requested, the recording has {}",
                    self.info.frames
                ),
            ));
        }
        frame.reshape(k);
        read_png(
            &file("color", "png"),
            w,
            h,
            PixelKind::Rgb8,
            &mut self.scratch,
            &mut frame.rgb,
        )?;
        read_png(
            &file("depth", "png"),
            w,
            h,
            PixelKind::Gray16,
            &mut self.scratch,
            &mut self.bytes,
        )?;
        for (d, b) in frame.depth_mm.iter_mut().zip(self.bytes.chunks_exact(2)) {
            *d = u16::from_be_bytes([b[0], b[1]]);
        }
        frame.sequence = index as u64;
        frame.timestamp_us = (index as f64 * 1e6 / self.info.frame_rate).round() as u64;

        annotation.clear();
        let mask_path = file("mask", "png");
        if !mask_path.is_file() {
            return Ok(());
        }
        read_png(
            &mask_path,
            w,
            h,
            PixelKind::Gray8,
            &mut self.scratch,
            &mut annotation.mask,
        )?;
        let coord_path = file("coord", "png");
        if coord_path.is_file() {
            read_png(
                &coord_path,
                w,
                h,
                PixelKind::Rgb8,
                &mut self.scratch,
                &mut annotation.coord,
            )?;
        }
        let meta_path = file("meta", "txt");
        let meta = read_meta(&meta_path)?;
        let mut listed = [false; 256];
        for m in &meta {
            listed[m.instance as usize] = true;
        }
        if let Some(pos) = annotation
            .mask
            .iter()
            .position(|&id| id != BACKGROUND && !listed[id as usize])
        {
            let id = annotation.mask[pos];
            return Err(RecordingError::format(
                &mask_path,
                format!(
                    "instance id {id} at pixel ({}, {}) is not listed in {}",
                    pos % w as usize,
                    pos / w as usize,
                    meta_path.display()
                ),
            ));
        }
        let Some(label) = read_label(&file("label", "json"), &meta_path, &meta)? else {
            return Ok(());
        };
        frame.timestamp_us = label.timestamp_us;
        annotation.instances = label.instances;
        Ok(())
    }

    /// Reads and validates the instance labels of frame `index` (its
    /// `NNNN_label.json` checked against `NNNN_meta.txt`), without decoding
    /// any image; `None` when the frame has no labels.
    pub fn read_label(&self, index: u32) -> Result<Option<FrameLabel>, RecordingError> {
        let label_path = frame_file(&self.dir, index, "label", "json");
        if !label_path.is_file() {
            return Ok(None);
        }
        let meta_path = frame_file(&self.dir, index, "meta", "txt");
        let meta = read_meta(&meta_path)?;
        read_label(&label_path, &meta_path, &meta)
    }
}

fn read_meta(meta_path: &Path) -> Result<Vec<MetaLine>, RecordingError> {
    let text = std::fs::read_to_string(meta_path).map_err(|e| RecordingError::io(meta_path, e))?;
    parse_meta(meta_path, &text)
}

/// Reads `label_path` if it exists and checks every instance against the
/// frame's meta lines: listed, same class, finite numbers, orthonormal
/// rotation, positive size.
fn read_label(
    label_path: &Path,
    meta_path: &Path,
    meta: &[MetaLine],
) -> Result<Option<FrameLabel>, RecordingError> {
    if !label_path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(label_path).map_err(|e| RecordingError::io(label_path, e))?;
    let label: FrameLabel = serde_json::from_str(&text)
        .map_err(|e| RecordingError::format(label_path, format!("malformed label JSON: {e}")))?;
    for inst in &label.instances {
        let bad = |what: String| {
            RecordingError::format(label_path, format!("instance {}: {what}", inst.id))
        };
        let m = meta
            .iter()
            .find(|m| m.instance == inst.id)
            .ok_or_else(|| bad(format!("not listed in {}", meta_path.display())))?;
        if m.class_id != inst.class_id() {
            return Err(bad(format!(
                "class id {} but {} says {}",
                inst.class_id(),
                meta_path.display(),
                m.class_id
            )));
        }
        let numbers = inst
            .rotation
            .iter()
            .flatten()
            .chain(&inst.translation)
            .chain(&inst.size)
            .chain(std::iter::once(&inst.scale));
        if numbers.clone().any(|v| !v.is_finite()) {
            return Err(bad("non-finite rotation, translation, size or scale".into()));
        }
        let err = Mat3::from_rows(inst.rotation).orthonormality_error();
        if err > 1e-6 {
            return Err(bad(format!(
                "rotation is not orthonormal (error {err:.2e})"
            )));
        }
        if inst.size.iter().any(|&s| s <= 0.0) {
            return Err(bad(format!("size {:?} is not positive", inst.size)));
        }
    }
    Ok(Some(label))
}
