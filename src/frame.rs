//! Camera frames: the RGB-D image every source produces and every later
//! stage consumes, with its pinhole intrinsics.
//!
//! A [`Frame`] owns its pixel buffers. Sources fill a caller's frame in
//! place ([`Frame::reshape`] keeps the allocation when the size is
//! unchanged), so the per-frame path allocates nothing in steady state.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::math::Vec3;

/// Default image size (REAL275, CAMERA25, most depth cameras' VGA mode).
pub const DEFAULT_WIDTH: u32 = 640;
pub const DEFAULT_HEIGHT: u32 = 480;

/// Pinhole intrinsics shared by the colour and (aligned) depth images.
/// Pixel `(u, v)` (column, row, integers at pixel centres) sees the ray
/// `((u − cx)/fx, (v − cy)/fy, 1)` in the OpenCV camera frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Why intrinsics could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum IntrinsicsError {
    #[error("{path}: cannot read intrinsics: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("{path}: not an intrinsics JSON object {{width, height, fx, fy, cx, cy}}: {error}")]
    Parse {
        path: String,
        error: serde_json::Error,
    },
    #[error("{path}: invalid intrinsics: {what}")]
    Invalid { path: String, what: String },
}

impl Intrinsics {
    /// REAL275's camera (ISTNET.md), 640x480.
    pub const REAL275: Intrinsics = Intrinsics {
        width: DEFAULT_WIDTH,
        height: DEFAULT_HEIGHT,
        fx: 591.0125,
        fy: 590.16775,
        cx: 322.525,
        cy: 244.11084,
    };

    /// CAMERA25's synthetic camera, 640x480.
    pub const CAMERA25: Intrinsics = Intrinsics {
        width: DEFAULT_WIDTH,
        height: DEFAULT_HEIGHT,
        fx: 577.5,
        fy: 577.5,
        cx: 319.5,
        cy: 239.5,
    };

    /// Reads `{width, height, fx, fy, cx, cy}` from a JSON file.
    pub fn from_json_file(path: &Path) -> Result<Intrinsics, IntrinsicsError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|error| IntrinsicsError::Io {
            path: p.clone(),
            error,
        })?;
        let k: Intrinsics =
            serde_json::from_str(&text).map_err(|error| IntrinsicsError::Parse {
                path: p.clone(),
                error,
            })?;
        k.validate()
            .map_err(|what| IntrinsicsError::Invalid { path: p, what })?;
        Ok(k)
    }

    /// Checks the values are usable: positive finite focal lengths, a
    /// non-empty image of at most 8192 px a side, a finite principal point.
    pub fn validate(&self) -> Result<(), String> {
        if self.width == 0 || self.height == 0 || self.width > 8192 || self.height > 8192 {
            return Err(format!(
                "image size {}x{} outside 1..=8192",
                self.width, self.height
            ));
        }
        for (name, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v} is not a positive finite number"));
            }
        }
        for (name, v) in [("cx", self.cx), ("cy", self.cy)] {
            if !v.is_finite() {
                return Err(format!("{name} = {v} is not finite"));
            }
        }
        Ok(())
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Back-projects pixel `(u, v)` at depth `z` metres into the camera frame.
    pub fn back_project(&self, u: f64, v: f64, z: f64) -> Vec3 {
        Vec3::new((u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy, z)
    }

    /// Projects a camera-frame point to `(u, v)`; `None` behind the camera.
    pub fn project(&self, p: Vec3) -> Option<(f64, f64)> {
        if p.z <= 0.0 {
            return None;
        }
        Some((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }
}

/// One RGB-D frame: RGB8 row-major (3 bytes a pixel) and depth in
/// millimetres (0 = no measurement), both `intrinsics.width x height`.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub intrinsics: Intrinsics,
    pub rgb: Vec<u8>,
    pub depth_mm: Vec<u16>,
    /// Capture time in microseconds (source clock: device, recording or
    /// simulation time).
    pub timestamp_us: u64,
    /// Frame number from the source, starting at 0.
    pub sequence: u64,
}

impl Frame {
    /// A black frame with no depth.
    pub fn new(intrinsics: Intrinsics) -> Frame {
        let n = intrinsics.pixel_count();
        Frame {
            intrinsics,
            rgb: vec![0; n * 3],
            depth_mm: vec![0; n],
            timestamp_us: 0,
            sequence: 0,
        }
    }

    pub fn width(&self) -> u32 {
        self.intrinsics.width
    }

    pub fn height(&self) -> u32 {
        self.intrinsics.height
    }

    /// Makes the buffers fit `intrinsics`, reusing their allocations (no
    /// allocation when the size does not grow). Pixel contents are
    /// unspecified afterwards: the caller overwrites them.
    pub fn reshape(&mut self, intrinsics: Intrinsics) {
        let n = intrinsics.pixel_count();
        self.intrinsics = intrinsics;
        self.rgb.resize(n * 3, 0);
        self.depth_mm.resize(n, 0);
    }

    /// Fraction of pixels with a depth measurement.
    pub fn depth_validity(&self) -> f64 {
        if self.depth_mm.is_empty() {
            return 0.0;
        }
        let valid = self.depth_mm.iter().filter(|&&d| d > 0).count();
        valid as f64 / self.depth_mm.len() as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_inverts_back_projection() {
        let k = Intrinsics::REAL275;
        let p = k.back_project(100.0, 400.0, 0.75);
        let (u, v) = k.project(p).expect("in front");
        assert!((u - 100.0).abs() < 1e-9 && (v - 400.0).abs() < 1e-9);
        assert!(k.project(Vec3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn reshape_keeps_allocation() {
        let mut f = Frame::new(Intrinsics::REAL275);
        let ptr = f.rgb.as_ptr();
        f.reshape(Intrinsics::CAMERA25);
        assert_eq!(ptr, f.rgb.as_ptr());
        assert_eq!(f.depth_mm.len(), 640 * 480);
    }

    #[test]
    fn bad_intrinsics_file_is_named() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("k.json");
        std::fs::write(
            &path,
            r#"{"width":640,"height":480,"fx":-1,"fy":1,"cx":0,"cy":0}"#,
        )
        .expect("write");
        let err = Intrinsics::from_json_file(&path).expect_err("negative fx");
        let msg = err.to_string();
        assert!(msg.contains("k.json") && msg.contains("fx"), "{msg}");
        std::fs::write(&path, "{").expect("write");
        let msg = Intrinsics::from_json_file(&path)
            .expect_err("truncated")
            .to_string();
        assert!(msg.contains("k.json"), "{msg}");
    }
}
