//! Intel RealSense D400-series cameras (D405, D415, D435, D455) through
//! librealsense2 and the realsense-rust bindings (cargo feature
//! `realsense`; docs/CAMERAS.md).
//!
//! Depth and colour at one configured size and rate, depth aligned to
//! colour by librealsense's align block, the colour stream's intrinsics and
//! the depth unit read from the device, hardware timestamps and frame
//! counters through [`FrameClock`]. The SDK calls live here; everything
//! they hand over goes through [`convert`](super::convert).

use std::collections::HashSet;
use std::ffi::CString;
use std::time::Duration;

use realsense_rust::config::Config;
use realsense_rust::context::Context;
use realsense_rust::frame::{ColorFrame, DepthFrame, FrameEx};
use realsense_rust::kind::{Rs2CameraInfo, Rs2Format, Rs2StreamKind};
use realsense_rust::pipeline::{ActivePipeline, InactivePipeline};
use realsense_rust::processing_blocks::align::Align;

use super::convert::{
    fill_frame, ColorBuffer, ColorFormat, DepthBuffer, DeviceIntrinsics, FrameClock,
};
use super::{CameraMode, DeviceInfo, Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

/// How to open a RealSense camera.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RealSenseConfig {
    /// Serial number; `None` takes the only camera connected.
    pub serial: Option<String>,
    pub mode: CameraMode,
}

/// How long a frame may take before the camera counts as lost.
const FRAME_TIMEOUT: Duration = Duration::from_millis(1000);

/// The RealSense cameras librealsense sees.
pub fn list_devices() -> Result<Vec<DeviceInfo>, SourceError> {
    let context = Context::new().map_err(|e| SourceError::device(format!("librealsense: {e}")))?;
    Ok(context
        .query_devices(HashSet::new())
        .iter()
        .map(|d| {
            let text = |i| {
                d.info(i)
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_else(|| "?".into())
            };
            DeviceInfo {
                driver: "realsense",
                name: text(Rs2CameraInfo::Name),
                id: text(Rs2CameraInfo::SerialNumber),
            }
        })
        .collect())
}

/// A RealSense camera streaming aligned colour and depth.
pub struct RealSenseSource {
    pipeline: ActivePipeline,
    align: Align,
    intrinsics: Intrinsics,
    clock: FrameClock,
    name: String,
    fps: u32,
    /// Kept alive for the pipeline.
    _context: Context,
}

impl RealSenseSource {
    /// Finds the camera, starts colour (RGB8) and depth (Z16) at the
    /// configured mode and waits for the first frames to read the
    /// intrinsics. Errors name what was asked for and what was found.
    pub fn open(cfg: &RealSenseConfig) -> Result<RealSenseSource, SourceError> {
        let found = list_devices()?;
        let listing = || {
            found
                .iter()
                .map(|d| format!("{} (serial {})", d.name, d.id))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let device = match &cfg.serial {
            None if found.is_empty() => {
                return Err(SourceError::device(
                    "no RealSense camera found (librealsense sees none)",
                ))
            }
            None if found.len() > 1 => {
                return Err(SourceError::device(format!(
                    "{} RealSense cameras found ({}): choose one with realsense:SERIAL",
                    found.len(),
                    listing()
                )))
            }
            None => found[0].clone(),
            Some(serial) => found
                .iter()
                .find(|d| &d.id == serial)
                .cloned()
                .ok_or_else(|| {
                    SourceError::device(format!(
                        "no RealSense camera with serial {serial}; found: {}",
                        if found.is_empty() {
                            "none".into()
                        } else {
                            listing()
                        }
                    ))
                })?,
        };
        let name = format!("realsense:{} ({})", device.id, device.name);
        let context =
            Context::new().map_err(|e| SourceError::device(format!("librealsense: {e}")))?;
        let pipeline = InactivePipeline::try_from(&context)
            .map_err(|e| SourceError::device(format!("{name}: {e}")))?;
        let mut config = Config::new();
        let serial = CString::new(device.id.clone())
            .map_err(|_| SourceError::device(format!("{name}: serial number with a NUL byte")))?;
        let m = cfg.mode;
        let (w, h, fps) = (m.width as usize, m.height as usize, m.fps as usize);
        let mode = m.to_string();
        config
            .enable_device_from_serial(&serial)
            .and_then(|c| c.enable_stream(Rs2StreamKind::Depth, None, w, h, Rs2Format::Z16, fps))
            .and_then(|c| c.enable_stream(Rs2StreamKind::Color, None, w, h, Rs2Format::Rgb8, fps))
            .map_err(|e| SourceError::device(format!("{name}: cannot configure {mode}: {e}")))?;
        let pipeline = pipeline.start(Some(config)).map_err(|e| {
            SourceError::device(format!(
                "{name}: colour and depth at {mode} not supported or not startable: {e}"
            ))
        })?;
        let align = Align::new(Rs2StreamKind::Color, 2)
            .map_err(|e| SourceError::device(format!("{name}: align block: {e}")))?;
        let mut source = RealSenseSource {
            pipeline,
            align,
            intrinsics: Intrinsics {
                width: m.width,
                height: m.height,
                fx: 1.0,
                fy: 1.0,
                cx: 0.0,
                cy: 0.0,
            },
            clock: FrameClock::new(),
            name,
            fps: m.fps,
            _context: context,
        };
        source.intrinsics = source.read_intrinsics()?;
        Ok(source)
    }

    /// Frames the device skipped so far (frame counter gaps).
    pub fn dropped(&self) -> u64 {
        self.clock.dropped
    }

    fn wait_aligned(&mut self) -> Result<realsense_rust::frame::CompositeFrame, SourceError> {
        let frames = self
            .pipeline
            .wait(Some(FRAME_TIMEOUT))
            .map_err(|e| SourceError::device(format!("{}: {e}", self.name)))?;
        self.align
            .queue(frames)
            .map_err(|e| SourceError::device(format!("{}: align: {e}", self.name)))?;
        self.align
            .wait(FRAME_TIMEOUT)
            .map_err(|e| SourceError::device(format!("{}: align: {e}", self.name)))
    }

    /// The colour stream's intrinsics, from its first frame's profile.
    fn read_intrinsics(&mut self) -> Result<Intrinsics, SourceError> {
        let frames = self.wait_aligned()?;
        let color: Vec<ColorFrame> = frames.frames_of_type();
        let color = color
            .first()
            .ok_or_else(|| SourceError::device(format!("{}: no colour frame", self.name)))?;
        let k = color
            .stream_profile()
            .intrinsics()
            .map_err(|e| SourceError::device(format!("{}: intrinsics: {e}", self.name)))?;
        let d = k.distortion();
        let device = DeviceIntrinsics {
            width: k.width() as u32,
            height: k.height() as u32,
            fx: k.fx() as f64,
            fy: k.fy() as f64,
            cx: k.ppx() as f64,
            cy: k.ppy() as f64,
            max_distortion: d
                .coeffs
                .iter()
                .fold(0.0f64, |m, &c| m.max((c as f64).abs())),
        };
        let (intrinsics, warning) =
            device
                .to_intrinsics()
                .map_err(|error| SourceError::Convert {
                    device: self.name.clone(),
                    error,
                })?;
        if let Some(w) = warning {
            eprintln!("istnet: warning: {}: {w}", self.name);
        }
        Ok(intrinsics)
    }
}

fn color_format(f: Rs2Format) -> Option<ColorFormat> {
    Some(match f {
        Rs2Format::Rgb8 => ColorFormat::Rgb8,
        Rs2Format::Bgr8 => ColorFormat::Bgr8,
        Rs2Format::Rgba8 => ColorFormat::Rgba8,
        Rs2Format::Bgra8 => ColorFormat::Bgra8,
        Rs2Format::Yuyv => ColorFormat::Yuyv,
        _ => return None,
    })
}

/// The bytes of an image frame.
fn bytes(data: &std::os::raw::c_void, len: usize) -> &[u8] {
    // SAFETY: librealsense guarantees `get_data_size()` readable bytes at
    // `get_data()` for as long as the frame lives; the slice borrows the
    // frame through `data`'s lifetime.
    unsafe { std::slice::from_raw_parts(data as *const std::os::raw::c_void as *const u8, len) }
}

impl Source for RealSenseSource {
    fn describe(&self) -> String {
        self.name.clone()
    }

    fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    fn frame_rate(&self) -> f64 {
        self.fps as f64
    }

    fn next_frame(
        &mut self,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<bool, SourceError> {
        let frames = self.wait_aligned()?;
        let color: Vec<ColorFrame> = frames.frames_of_type();
        let depth: Vec<DepthFrame> = frames.frames_of_type();
        let (Some(color), Some(depth)) = (color.first(), depth.first()) else {
            return Err(SourceError::device(format!(
                "{}: frame set without colour or depth",
                self.name
            )));
        };
        let format = color.stream_profile().format();
        let format = color_format(format).ok_or_else(|| {
            SourceError::device(format!(
                "{}: colour format {format:?} not supported",
                self.name
            ))
        })?;
        let unit = depth
            .depth_units()
            .map_err(|e| SourceError::device(format!("{}: depth units: {e}", self.name)))?;
        // SAFETY: see `bytes`; both frames outlive the buffers below.
        let (color_data, depth_data) = unsafe { (color.get_data(), depth.get_data()) };
        let color_buf = ColorBuffer {
            data: bytes(color_data, color.get_data_size()),
            width: color.width() as u32,
            height: color.height() as u32,
            stride: color.stride(),
            format,
        };
        let depth_buf = DepthBuffer {
            data: bytes(depth_data, depth.get_data_size()),
            width: depth.width() as u32,
            height: depth.height() as u32,
            stride: depth.stride(),
            metres_per_unit: unit,
        };
        fill_frame(frame, self.intrinsics, &color_buf, &depth_buf).map_err(|error| {
            SourceError::Convert {
                device: self.name.clone(),
                error,
            }
        })?;
        let period_us = 1_000_000 / self.fps.max(1) as u64;
        let (ts, seq) = self
            .clock
            .stamp(color.timestamp(), Some(color.frame_number()), period_us);
        frame.timestamp_us = ts;
        frame.sequence = seq;
        annotation.clear();
        Ok(true)
    }
}
