//! Luxonis OAK-D cameras (OAK-D, Lite, Pro, S2) through DepthAI-Core v3 and
//! the `depthai` bindings (cargo feature `oak`; docs/CAMERAS.md).
//!
//! Pipeline on the device: the colour camera (CAM_A) at the configured size
//! (scaled to cover it and centre-cropped), the two mono cameras into
//! StereoDepth with its depth aligned to CAM_A and sized like it, and an
//! RGBD node that pairs colour and depth frames. Intrinsics come from the
//! device calibration (EEPROM JSON), scaled and cropped like the image.
//!
//! What the depthai 0.1.3 bindings do not expose, and what this driver does
//! instead (docs/CAMERAS.md, "Known limits"): device selection by MX id (an
//! error says so; one OAK at a time), device timestamps and sequence numbers
//! (host arrival time through [`FrameClock`]), and borrowed frame data (each
//! frame's bytes are copied into a new buffer by the bindings).

use std::time::{Duration, Instant};

use depthai::camera::{CameraNode, CameraOutputConfig};
use depthai::common::{CameraBoardSocket, ImageFrameType, ResizeMode};
use depthai::pipeline::Pipeline;
use depthai::{Device, RgbdNode, StereoDepthNode, StereoPresetMode};
use serde_json::Value;

use super::convert::{
    fill_frame, ColorBuffer, ColorFormat, DepthBuffer, DeviceIntrinsics, FrameClock,
};
use super::{CameraMode, DeviceInfo, Source, SourceError};
use crate::annotation::Annotation;
use crate::frame::{Frame, Intrinsics};

/// How to open an OAK camera (StereoDepth wants widths divisible by 128:
/// the default 640 is).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct OakConfig {
    /// MX id; not selectable through depthai 0.1.3 (an error says so).
    pub mx_id: Option<String>,
    pub mode: CameraMode,
}

const FRAME_TIMEOUT: Duration = Duration::from_millis(1000);

/// The OAK the bindings connect to (they open the first one they find).
pub fn list_devices() -> Result<Vec<DeviceInfo>, SourceError> {
    let device = match Device::new() {
        Ok(d) => d,
        Err(e) => {
            return Err(SourceError::device(format!(
                "DepthAI found no usable OAK: {e}"
            )));
        }
    };
    let platform = device
        .platform()
        .map(|p| format!("{p:?}"))
        .unwrap_or_else(|_| "?".into());
    let cameras = device
        .connected_cameras()
        .map(|c| format!("{c:?}"))
        .unwrap_or_else(|_| "?".into());
    let _ = device.close();
    Ok(vec![DeviceInfo {
        driver: "oak",
        name: format!("OAK ({platform}, cameras {cameras})"),
        id: "first device (MX id not exposed by depthai 0.1.3)".into(),
    }])
}

/// The intrinsics of camera `socket` in DepthAI's calibration JSON
/// (`cameraData`: a list of `[socket, {intrinsicMatrix, width, height,
/// distortionCoeff, ...}]` pairs), for an output of `width x height` made
/// by scaling to cover and cropping the centre.
pub fn intrinsics_from_calibration(
    calibration: &Value,
    socket: i64,
    width: u32,
    height: u32,
) -> Result<DeviceIntrinsics, String> {
    let entries = calibration["cameraData"]
        .as_array()
        .ok_or("calibration JSON has no cameraData list")?;
    let data = entries
        .iter()
        .find(|e| e[0].as_i64() == Some(socket))
        .map(|e| &e[1])
        .ok_or_else(|| format!("calibration has no camera {socket}"))?;
    let k = &data["intrinsicMatrix"];
    let num = |v: &Value, what: &str| {
        v.as_f64()
            .ok_or_else(|| format!("calibration camera {socket}: {what} is not a number"))
    };
    let calib = DeviceIntrinsics {
        width: num(&data["width"], "width")? as u32,
        height: num(&data["height"], "height")? as u32,
        fx: num(&k[0][0], "intrinsicMatrix[0][0]")?,
        fy: num(&k[1][1], "intrinsicMatrix[1][1]")?,
        cx: num(&k[0][2], "intrinsicMatrix[0][2]")?,
        cy: num(&k[1][2], "intrinsicMatrix[1][2]")?,
        max_distortion: data["distortionCoeff"].as_array().map_or(0.0, |c| {
            c.iter()
                .filter_map(Value::as_f64)
                .fold(0.0, |m, v| m.max(v.abs()))
        }),
    };
    if calib.width == 0 || calib.height == 0 {
        return Err(format!("calibration camera {socket}: zero width or height"));
    }
    Ok(calib.resized_crop(width, height))
}

/// An OAK streaming colour and aligned stereo depth.
pub struct OakSource {
    device: Device,
    queue: depthai::camera::OutputQueue,
    intrinsics: Intrinsics,
    clock: FrameClock,
    started: Instant,
    fps: f32,
    name: String,
    /// Kept alive while streaming.
    _pipeline: Pipeline,
}

impl OakSource {
    pub fn open(cfg: &OakConfig) -> Result<OakSource, SourceError> {
        if let Some(id) = &cfg.mx_id {
            return Err(SourceError::device(format!(
                "oak:{id}: selecting an OAK by MX id needs DepthAI's device list, which the \
                 depthai 0.1.3 bindings do not expose; connect only that OAK and use `oak`"
            )));
        }
        let name = "oak".to_string();
        let dai = |what: &str| {
            let name = name.clone();
            let what = what.to_string();
            move |e: depthai::DepthaiError| SourceError::device(format!("{name}: {what}: {e}"))
        };
        let device = Device::new().map_err(|e| {
            SourceError::device(format!(
                "no OAK found (DepthAI could not open a device): {e}"
            ))
        })?;
        let pipeline = Pipeline::new()
            .with_device(&device)
            .build()
            .map_err(dai("pipeline"))?;
        let (w, h) = (cfg.mode.width, cfg.mode.height);
        let fps = cfg.mode.fps as f32;
        let mode = cfg.mode.to_string();
        let camera = |socket| {
            pipeline
                .create_with::<CameraNode, _>(socket)
                .map_err(dai("camera"))
        };
        let output = |cam: &CameraNode, frame_type| {
            cam.request_output(CameraOutputConfig {
                size: (w, h),
                frame_type: Some(frame_type),
                resize_mode: ResizeMode::Crop,
                fps: Some(fps),
                enable_undistortion: None,
            })
            .map_err(|e| SourceError::device(format!("oak: {mode} not supported: {e}")))
        };
        let color = camera(CameraBoardSocket::CamA)?;
        let left = camera(CameraBoardSocket::CamB)?;
        let right = camera(CameraBoardSocket::CamC)?;
        let out_color = output(&color, ImageFrameType::RGB888i)?;
        let out_left = output(&left, ImageFrameType::GRAY8)?;
        let out_right = output(&right, ImageFrameType::GRAY8)?;
        let stereo = pipeline
            .create::<StereoDepthNode>()
            .map_err(dai("stereo depth"))?;
        stereo.set_default_profile_preset(StereoPresetMode::Robotics);
        stereo.set_left_right_check(true);
        stereo.set_output_size(w as i32, h as i32);
        stereo.set_output_keep_aspect_ratio(true);
        out_left
            .link_to(stereo.as_node(), Some("left"))
            .and_then(|()| out_right.link_to(stereo.as_node(), Some("right")))
            .and_then(|()| out_color.link_to(stereo.as_node(), Some("inputAlignTo")))
            .map_err(dai("linking stereo"))?;
        let depth_out = stereo
            .as_node()
            .output("depth")
            .map_err(dai("depth output"))?;
        let rgbd = pipeline.create::<RgbdNode>().map_err(dai("rgbd"))?;
        rgbd.build_ex(
            false,
            StereoPresetMode::Robotics,
            (w as i32, h as i32),
            Some(fps),
        )
        .map_err(dai("rgbd"))?;
        out_color
            .link_to(rgbd.as_node(), Some("inColorSync"))
            .and_then(|()| depth_out.link_to(rgbd.as_node(), Some("inDepthSync")))
            .map_err(dai("linking rgbd"))?;
        let queue = rgbd
            .as_node()
            .output("rgbd")
            .and_then(|o| o.create_queue(2, false))
            .map_err(dai("rgbd queue"))?;
        let calibration = pipeline
            .calibration_data_json()
            .map_err(dai("calibration"))?
            .ok_or_else(|| SourceError::device("oak: the device has no calibration data"))?;
        let device_k = intrinsics_from_calibration(&calibration, 0, w, h)
            .map_err(|e| SourceError::device(format!("oak: {e}")))?;
        let (intrinsics, warning) =
            device_k
                .to_intrinsics()
                .map_err(|error| SourceError::Convert {
                    device: name.clone(),
                    error,
                })?;
        if let Some(w) = warning {
            eprintln!("istnet: warning: oak: {w}");
        }
        pipeline
            .start()
            .map_err(|e| SourceError::device(format!("oak: cannot start {mode}: {e}")))?;
        Ok(OakSource {
            device,
            queue,
            intrinsics,
            clock: FrameClock::new(),
            started: Instant::now(),
            fps,
            name,
            _pipeline: pipeline,
        })
    }
}

impl Source for OakSource {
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
        if !self.device.is_connected() {
            return Err(SourceError::device(format!(
                "{}: device disconnected",
                self.name
            )));
        }
        let err = |e: depthai::DepthaiError| SourceError::device(format!("oak: {e}"));
        let rgbd = self
            .queue
            .blocking_next_rgbd(Some(FRAME_TIMEOUT))
            .map_err(err)?
            .ok_or_else(|| {
                SourceError::device(format!("{}: no frame within {FRAME_TIMEOUT:?}", self.name))
            })?;
        let color = rgbd.rgb_frame().map_err(err)?;
        let depth = rgbd.depth_frame().map_err(err)?;
        let color_format = match color.format() {
            Some(ImageFrameType::RGB888i) => ColorFormat::Rgb8,
            Some(ImageFrameType::BGR888i) => ColorFormat::Bgr8,
            Some(ImageFrameType::BGR888p) => ColorFormat::Bgr8Planar,
            Some(ImageFrameType::NV12) => ColorFormat::Nv12,
            other => {
                return Err(SourceError::device(format!(
                    "{}: colour frame type {other:?} not supported",
                    self.name
                )))
            }
        };
        let (color_bytes, depth_bytes) = (color.bytes(), depth.bytes());
        let color_buf = ColorBuffer {
            data: &color_bytes,
            width: color.width(),
            height: color.height(),
            stride: match color_format {
                ColorFormat::Rgb8 | ColorFormat::Bgr8 => 3 * color.width() as usize,
                _ => color.width() as usize,
            },
            format: color_format,
        };
        let depth_buf = DepthBuffer {
            data: &depth_bytes,
            width: depth.width(),
            height: depth.height(),
            stride: 2 * depth.width() as usize,
            metres_per_unit: 0.001,
        };
        fill_frame(frame, self.intrinsics, &color_buf, &depth_buf).map_err(|error| {
            SourceError::Convert {
                device: self.name.clone(),
                error,
            }
        })?;
        let host_ms = self.started.elapsed().as_secs_f64() * 1000.0;
        let period_us = (1e6 / self.fps.max(1.0) as f64) as u64;
        let (ts, seq) = self.clock.stamp(host_ms, None, period_us);
        frame.timestamp_us = ts;
        frame.sequence = seq;
        annotation.clear();
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_json_to_output_intrinsics() {
        // Layout of DepthAI's EEPROM JSON (CalibrationHandler::eepromToJson).
        let json: Value = serde_json::from_str(
            r#"{"cameraData": [[1, {"width": 1280, "height": 800, "intrinsicMatrix": [[800,0,640],[0,800,400],[0,0,1]]}],
                               [0, {"width": 1920, "height": 1080, "distortionCoeff": [0.001, -0.002],
                                    "intrinsicMatrix": [[1500,0,959.5],[0,1500,539.5],[0,0,1]]}]]}"#,
        )
        .unwrap();
        let k = intrinsics_from_calibration(&json, 0, 640, 480).unwrap();
        // Cover 640x480 from 1920x1080: scale 480/1080, crop the sides.
        let s = 480.0 / 1080.0;
        assert!((k.fx - 1500.0 * s).abs() < 1e-9);
        assert!((k.cx - 319.5).abs() < 1e-9 && (k.cy - 239.5).abs() < 1e-9);
        assert!(intrinsics_from_calibration(&json, 2, 640, 480).is_err());
    }
}
