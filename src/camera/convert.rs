//! Device buffers to [`Frame`]s: colour formats to RGB8, depth units to
//! millimetres, device intrinsics to [`Intrinsics`], device clocks and frame
//! counters to timestamps, sequence numbers and a dropped-frame count.
//!
//! Plain Rust over byte slices laid out as the SDKs document them
//! (librealsense `rs2_frame` data, DepthAI `ImgFrame` data), separate from
//! the SDK calls so that it is tested and benchmarked without a camera.
//! Nothing here allocates: output goes into the caller's frame.

use crate::frame::{Frame, Intrinsics};

/// Pixel layout of a colour buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorFormat {
    /// 3 bytes a pixel, R G B (RealSense `RGB8`, DepthAI `RGB888i`).
    Rgb8,
    /// 3 bytes a pixel, B G R (RealSense `BGR8`, DepthAI `BGR888i`).
    Bgr8,
    /// 4 bytes a pixel, R G B A (RealSense `RGBA8`).
    Rgba8,
    /// 4 bytes a pixel, B G R A (RealSense `BGRA8`).
    Bgra8,
    /// 4:2:2, Y0 U Y1 V per pixel pair (RealSense `YUYV`), BT.601 limited
    /// range.
    Yuyv,
    /// 4:2:0, a Y plane then an interleaved U V plane of half height
    /// (DepthAI `NV12`), BT.601 limited range. The UV plane starts at
    /// `stride · height` and has the same stride.
    Nv12,
    /// Planar B, G, R planes of `stride · height` bytes each (DepthAI
    /// `BGR888p`).
    Bgr8Planar,
}

impl ColorFormat {
    /// Bytes a buffer of `stride` and `height` must hold at least.
    fn min_len(self, width: usize, height: usize, stride: usize) -> usize {
        let row = |bpp: usize| stride * height.saturating_sub(1) + width * bpp;
        match self {
            ColorFormat::Rgb8 | ColorFormat::Bgr8 => row(3),
            ColorFormat::Rgba8 | ColorFormat::Bgra8 => row(4),
            ColorFormat::Yuyv => row(2),
            ColorFormat::Nv12 => stride * height + stride * (height / 2).saturating_sub(1) + width,
            ColorFormat::Bgr8Planar => 2 * stride * height + row(1),
        }
    }

    /// Bytes of one row of pixels (the smallest valid stride).
    fn row_bytes(self, width: usize) -> usize {
        match self {
            ColorFormat::Rgb8 | ColorFormat::Bgr8 => 3 * width,
            ColorFormat::Rgba8 | ColorFormat::Bgra8 => 4 * width,
            ColorFormat::Yuyv => 2 * width,
            ColorFormat::Nv12 | ColorFormat::Bgr8Planar => width,
        }
    }
}

/// A colour image as a device delivers it.
#[derive(Clone, Copy, Debug)]
pub struct ColorBuffer<'a> {
    pub data: &'a [u8],
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next (of the first plane).
    pub stride: usize,
    pub format: ColorFormat,
}

/// A 16-bit depth image as a device delivers it (`Z16`, little-endian).
#[derive(Clone, Copy, Debug)]
pub struct DepthBuffer<'a> {
    pub data: &'a [u8],
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next.
    pub stride: usize,
    /// Metres per depth unit, as the device reports it (RealSense D4xx
    /// 0.001, D405 0.0001; DepthAI 0.001 with millimetre output).
    pub metres_per_unit: f32,
}

/// Why a device buffer could not be converted.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ConvertError {
    #[error("{what} buffer {got_w}x{got_h} does not match the {want_w}x{want_h} frame")]
    Size {
        what: &'static str,
        got_w: u32,
        got_h: u32,
        want_w: u32,
        want_h: u32,
    },
    #[error("{what} buffer holds {have} bytes, {need} needed for its size and stride")]
    Short {
        what: &'static str,
        need: usize,
        have: usize,
    },
    #[error("{what} stride {stride} is less than one row ({row} bytes)")]
    Stride {
        what: &'static str,
        stride: usize,
        row: usize,
    },
    #[error("{width}x{height}: {format:?} needs an even width (and, for NV12, height)")]
    Subsampling {
        format: ColorFormat,
        width: u32,
        height: u32,
    },
    #[error("depth unit {0} m is not a positive finite number")]
    DepthUnit(f32),
    #[error("intrinsics: {0}")]
    Intrinsics(String),
}

/// Fills `frame` from a colour and an aligned depth buffer of the frame's
/// size (`intrinsics`); no allocation once the frame has that size.
pub fn fill_frame(
    frame: &mut Frame,
    intrinsics: Intrinsics,
    color: &ColorBuffer,
    depth: &DepthBuffer,
) -> Result<(), ConvertError> {
    let (w, h) = (intrinsics.width, intrinsics.height);
    for (what, bw, bh) in [
        ("colour", color.width, color.height),
        ("depth", depth.width, depth.height),
    ] {
        if (bw, bh) != (w, h) {
            return Err(ConvertError::Size {
                what,
                got_w: bw,
                got_h: bh,
                want_w: w,
                want_h: h,
            });
        }
    }
    frame.reshape(intrinsics);
    color_to_rgb(color, &mut frame.rgb)?;
    depth_to_mm(depth, &mut frame.depth_mm)
}

/// Converts `buf` into RGB8 rows in `out` (`3 · width · height` bytes).
pub fn color_to_rgb(buf: &ColorBuffer, out: &mut [u8]) -> Result<(), ConvertError> {
    let (w, h) = (buf.width as usize, buf.height as usize);
    let row = buf.format.row_bytes(w);
    if buf.stride < row {
        return Err(ConvertError::Stride {
            what: "colour",
            stride: buf.stride,
            row,
        });
    }
    let odd_width = matches!(buf.format, ColorFormat::Yuyv | ColorFormat::Nv12) && w % 2 != 0;
    if odd_width || (buf.format == ColorFormat::Nv12 && h % 2 != 0) {
        return Err(ConvertError::Subsampling {
            format: buf.format,
            width: buf.width,
            height: buf.height,
        });
    }
    let need = buf.format.min_len(w, h, buf.stride);
    if buf.data.len() < need {
        return Err(ConvertError::Short {
            what: "colour",
            need,
            have: buf.data.len(),
        });
    }
    let out = &mut out[..3 * w * h];
    let s = buf.stride;
    let d = buf.data;
    for (y, dst) in out.chunks_exact_mut(3 * w).enumerate() {
        let src = &d[y * s..];
        match buf.format {
            ColorFormat::Rgb8 => dst.copy_from_slice(&src[..3 * w]),
            ColorFormat::Bgr8 => {
                for (o, i) in dst.chunks_exact_mut(3).zip(src.chunks_exact(3)) {
                    o.copy_from_slice(&[i[2], i[1], i[0]]);
                }
            }
            ColorFormat::Rgba8 => {
                for (o, i) in dst.chunks_exact_mut(3).zip(src.chunks_exact(4)) {
                    o.copy_from_slice(&i[..3]);
                }
            }
            ColorFormat::Bgra8 => {
                for (o, i) in dst.chunks_exact_mut(3).zip(src.chunks_exact(4)) {
                    o.copy_from_slice(&[i[2], i[1], i[0]]);
                }
            }
            ColorFormat::Yuyv => {
                for (o, i) in dst.chunks_exact_mut(6).zip(src[..2 * w].chunks_exact(4)) {
                    yuv_pair_to_rgb(i[0], i[2], i[1], i[3], o);
                }
            }
            ColorFormat::Nv12 => {
                let uv = &d[s * h + (y / 2) * s..][..w];
                let luma = src[..w].chunks_exact(2);
                for ((o, l), c) in dst.chunks_exact_mut(6).zip(luma).zip(uv.chunks_exact(2)) {
                    yuv_pair_to_rgb(l[0], l[1], c[0], c[1], o);
                }
            }
            ColorFormat::Bgr8Planar => {
                let plane = s * h;
                for (x, o) in dst.chunks_exact_mut(3).enumerate() {
                    let i = y * s + x;
                    o.copy_from_slice(&[d[i + 2 * plane], d[i + plane], d[i]]);
                }
            }
        }
    }
    Ok(())
}

/// BT.601 limited range (Y 16..235, U/V 16..240) to RGB, the integer
/// approximation with 8 fractional bits.
pub fn yuv_to_rgb(y: u8, u: u8, v: u8) -> [u8; 3] {
    let mut out = [0; 6];
    yuv_pair_to_rgb(y, y, u, v, &mut out);
    [out[0], out[1], out[2]]
}

/// Two horizontally neighbouring pixels sharing one chroma sample, into
/// `out[..6]`: the chroma terms are computed once.
fn yuv_pair_to_rgb(y0: u8, y1: u8, u: u8, v: u8, out: &mut [u8]) {
    let d = u as i32 - 128;
    let e = v as i32 - 128;
    let (r, g, b) = (409 * e + 128, -100 * d - 208 * e + 128, 516 * d + 128);
    let clip = |x: i32| (x >> 8).clamp(0, 255) as u8;
    let (c0, c1) = (298 * (y0 as i32 - 16), 298 * (y1 as i32 - 16));
    out[..6].copy_from_slice(&[
        clip(c0 + r),
        clip(c0 + g),
        clip(c0 + b),
        clip(c1 + r),
        clip(c1 + g),
        clip(c1 + b),
    ]);
}

/// Converts depth units to millimetres into `out` (`width · height`
/// values): 0 stays 0 (no measurement), others round to the nearest
/// millimetre (ties up), saturating at 65535. The unit is read as the
/// decimal its float32 stands for; a unit of 1 mm is copied exactly.
pub fn depth_to_mm(buf: &DepthBuffer, out: &mut [u16]) -> Result<(), ConvertError> {
    let unit = buf.metres_per_unit;
    if !(unit.is_finite() && unit > 0.0) {
        return Err(ConvertError::DepthUnit(unit));
    }
    let (w, h) = (buf.width as usize, buf.height as usize);
    if buf.stride < 2 * w {
        return Err(ConvertError::Stride {
            what: "depth",
            stride: buf.stride,
            row: 2 * w,
        });
    }
    let need = buf.stride * h.saturating_sub(1) + 2 * w;
    if buf.data.len() < need {
        return Err(ConvertError::Short {
            what: "depth",
            need,
            have: buf.data.len(),
        });
    }
    let factor = decimal(unit) * 1000.0;
    let exact = (factor - 1.0).abs() < 1e-6;
    let factor = factor as f32;
    for (y, dst) in out[..w * h].chunks_exact_mut(w).enumerate() {
        let src = &buf.data[y * buf.stride..y * buf.stride + 2 * w];
        if exact {
            for (o, b) in dst.iter_mut().zip(src.chunks_exact(2)) {
                *o = u16::from_le_bytes([b[0], b[1]]);
            }
        } else {
            for (o, b) in dst.iter_mut().zip(src.chunks_exact(2)) {
                let raw = u16::from_le_bytes([b[0], b[1]]);
                // Anything past 65535 mm becomes 65535.
                *o = (raw as f32 * factor + 0.5).min(65535.0) as u16;
            }
        }
    }
    Ok(())
}

/// The decimal a float32 unit stands for (7 significant digits): devices
/// mean 0.0001 when they report the float32 nearest to it, 0.99999997e-4.
fn decimal(unit: f32) -> f64 {
    let u = unit as f64;
    let scale = 10f64.powi(6 - libm::floor(libm::log10(u)) as i32);
    libm::round(u * scale) / scale
}

/// Pinhole intrinsics as a device reports them for a stream: size, focal
/// lengths and principal point in pixels (pixel centres at integer
/// coordinates, as librealsense's `rs2_intrinsics` and OpenCV-style
/// camera matrices have them), and the largest distortion coefficient.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DeviceIntrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Largest |coefficient| of the lens distortion model (0 when none).
    pub max_distortion: f64,
}

/// Distortion coefficients above this are worth a warning: the pipeline
/// uses a pinhole model.
pub const DISTORTION_WARNING: f64 = 0.01;

impl DeviceIntrinsics {
    /// The [`Intrinsics`] of these, validated, and a warning when the lens
    /// distortion is large enough to matter to a pinhole model.
    pub fn to_intrinsics(&self) -> Result<(Intrinsics, Option<String>), ConvertError> {
        let k = Intrinsics {
            width: self.width,
            height: self.height,
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        };
        k.validate().map_err(ConvertError::Intrinsics)?;
        let warning = (self.max_distortion > DISTORTION_WARNING).then(|| {
            format!(
                "lens distortion coefficient up to {:.3}: poses use a pinhole model; \
                 enable the device's undistortion if it has one",
                self.max_distortion
            )
        });
        Ok((k, warning))
    }

    /// The intrinsics of this camera's image resized to `width x height`
    /// by scaling it to cover the output and cropping the centre (DepthAI's
    /// `ResizeMode::Crop`): scale `s = max(w'/w, h'/h)`, then
    /// `f' = s·f` and `c' = s·(c + ½) − ½ − crop`, with `crop` the pixels
    /// cut from the left (top) edge.
    pub fn resized_crop(&self, width: u32, height: u32) -> DeviceIntrinsics {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        let s = sx.max(sy);
        let crop_x = (self.width as f64 * s - width as f64) / 2.0;
        let crop_y = (self.height as f64 * s - height as f64) / 2.0;
        DeviceIntrinsics {
            width,
            height,
            fx: self.fx * s,
            fy: self.fy * s,
            cx: s * (self.cx + 0.5) - 0.5 - crop_x,
            cy: s * (self.cy + 0.5) - 0.5 - crop_y,
            max_distortion: self.max_distortion,
        }
    }
}

/// Turns device timestamps and frame counters into the frame's
/// `timestamp_us` (microseconds since the first frame, never going back)
/// and `sequence` (advancing by the device counter, so gaps show), and
/// counts frames the device numbered but never delivered.
#[derive(Clone, Debug, Default)]
pub struct FrameClock {
    origin_us: Option<i64>,
    last_us: u64,
    last_counter: Option<u64>,
    sequence: u64,
    /// Frames the device counter skipped.
    pub dropped: u64,
    /// Times the device clock or counter went backwards (a device reset):
    /// the output continues from where it was.
    pub resets: u64,
}

impl FrameClock {
    pub fn new() -> FrameClock {
        FrameClock::default()
    }

    /// Stamps a frame taken at `device_ms` (the device clock, milliseconds)
    /// with device frame number `counter` (if the device has one); returns
    /// `(timestamp_us, sequence)`. `period_us` is the nominal frame period,
    /// used to continue after a reset.
    pub fn stamp(&mut self, device_ms: f64, counter: Option<u64>, period_us: u64) -> (u64, u64) {
        let t = if device_ms.is_finite() {
            (device_ms * 1000.0).round() as i64
        } else {
            // No usable device time: continue at the nominal rate.
            self.origin_us.unwrap_or(0) + self.last_us as i64 + period_us as i64
        };
        let first = self.origin_us.is_none();
        let origin = *self.origin_us.get_or_insert(t);
        let mut out = t - origin;
        let counter_back = matches!((counter, self.last_counter), (Some(c), Some(l)) if c <= l);
        if !first && (out < self.last_us as i64 || counter_back) {
            // The device restarted its clock or counter.
            self.resets += 1;
            let resumed = self.last_us + period_us;
            self.origin_us = Some(t - resumed as i64);
            out = resumed as i64;
        }
        let step = match (counter, self.last_counter) {
            (Some(c), Some(l)) if c > l => c - l,
            _ => 1,
        };
        if !first {
            self.dropped += step - 1;
            self.sequence += step;
        }
        self.last_counter = counter;
        self.last_us = out as u64;
        (self.last_us, self.sequence)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rgb_of(format: ColorFormat, data: &[u8], w: u32, h: u32, stride: usize) -> Vec<u8> {
        let mut out = vec![0; 3 * (w * h) as usize];
        color_to_rgb(
            &ColorBuffer {
                data,
                width: w,
                height: h,
                stride,
                format,
            },
            &mut out,
        )
        .expect("converts");
        out
    }

    #[test]
    fn interleaved_formats_with_row_padding() {
        // 2x2 image, rows padded to 8 (3 bpp) or 10 (4 bpp) bytes.
        let rgb = [1, 2, 3, 4, 5, 6, 0, 0, 7, 8, 9, 10, 11, 12, 0, 0];
        let want = vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12];
        assert_eq!(rgb_of(ColorFormat::Rgb8, &rgb, 2, 2, 8), want);
        let bgr = [3, 2, 1, 6, 5, 4, 0, 0, 9, 8, 7, 12, 11, 10];
        assert_eq!(rgb_of(ColorFormat::Bgr8, &bgr, 2, 2, 8), want);
        let rgba = [
            1, 2, 3, 255, 4, 5, 6, 255, 0, 0, 7, 8, 9, 255, 10, 11, 12, 255,
        ];
        assert_eq!(rgb_of(ColorFormat::Rgba8, &rgba, 2, 2, 10), want);
        let bgra = [3, 2, 1, 0, 6, 5, 4, 0, 9, 9, 9, 8, 7, 0, 12, 11, 10, 0];
        assert_eq!(rgb_of(ColorFormat::Bgra8, &bgra, 2, 2, 10), want);
        let planar = [3, 6, 9, 12, 2, 5, 8, 11, 1, 4, 7, 10];
        assert_eq!(rgb_of(ColorFormat::Bgr8Planar, &planar, 2, 2, 2), want);
    }

    #[test]
    fn bt601_limited_range_reference_colours() {
        // Video black and white, and the BT.601 codes of the primaries
        // (hand-evaluated with the 8-bit formula, which lands one level off
        // in blue for green).
        assert_eq!(yuv_to_rgb(16, 128, 128), [0, 0, 0]);
        assert_eq!(yuv_to_rgb(235, 128, 128), [255, 255, 255]);
        assert_eq!(yuv_to_rgb(81, 90, 240), [255, 0, 0]);
        assert_eq!(yuv_to_rgb(145, 54, 34), [0, 255, 1]);
        assert_eq!(yuv_to_rgb(41, 240, 110), [0, 0, 255]);
    }

    #[test]
    fn yuyv_and_nv12_share_chroma_between_neighbours() {
        // 2x2: left column white, right column black; chroma neutral.
        let yuyv = [235, 128, 16, 128, 235, 128, 16, 128];
        let want = vec![255, 255, 255, 0, 0, 0, 255, 255, 255, 0, 0, 0];
        assert_eq!(rgb_of(ColorFormat::Yuyv, &yuyv, 2, 2, 4), want);
        let nv12 = [235, 16, 235, 16, 128, 128];
        assert_eq!(rgb_of(ColorFormat::Nv12, &nv12, 2, 2, 2), want);
        // Red chroma on a mid-grey luma turns both pixels of the pair red.
        let red = yuv_to_rgb(81, 90, 240);
        let yuyv = [81, 90, 81, 240];
        assert_eq!(rgb_of(ColorFormat::Yuyv, &yuyv, 2, 1, 4)[..3], red);
    }

    #[test]
    fn bad_colour_buffers_are_named() {
        let mut out = vec![0; 12];
        let short = ColorBuffer {
            data: &[0; 11],
            width: 2,
            height: 2,
            stride: 6,
            format: ColorFormat::Rgb8,
        };
        assert_eq!(
            color_to_rgb(&short, &mut out),
            Err(ConvertError::Short {
                what: "colour",
                need: 12,
                have: 11
            })
        );
        let narrow = ColorBuffer { stride: 5, ..short };
        assert!(matches!(
            color_to_rgb(&narrow, &mut out),
            Err(ConvertError::Stride { .. })
        ));
        let odd = ColorBuffer {
            data: &[0; 12],
            width: 3,
            height: 2,
            stride: 6,
            format: ColorFormat::Yuyv,
        };
        assert!(matches!(
            color_to_rgb(&odd, &mut out),
            Err(ConvertError::Subsampling { .. })
        ));
    }

    fn depth_of(raw: &[u16], unit: f32) -> Vec<u16> {
        let bytes: Vec<u8> = raw.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut out = vec![0; raw.len()];
        depth_to_mm(
            &DepthBuffer {
                data: &bytes,
                width: raw.len() as u32,
                height: 1,
                stride: bytes.len(),
                metres_per_unit: unit,
            },
            &mut out,
        )
        .expect("converts");
        out
    }

    #[test]
    fn depth_units_to_millimetres() {
        // D4xx: 1 mm units, reported as float32 0.001: copied exactly.
        assert_eq!(depth_of(&[0, 1, 1234, 65535], 0.001), [0, 1, 1234, 65535]);
        // D405: 0.1 mm units: 12345 units = 1234.5 mm → 1235 (ties up).
        assert_eq!(
            depth_of(&[0, 4, 5, 12345, 65535], 0.0001),
            [0, 0, 1, 1235, 6554]
        );
        // 2 mm units saturate past 65535 mm.
        assert_eq!(depth_of(&[0, 1000, 40000], 0.002), [0, 2000, 65535]);
        assert!(depth_to_mm(
            &DepthBuffer {
                data: &[0, 0],
                width: 1,
                height: 1,
                stride: 2,
                metres_per_unit: f32::NAN
            },
            &mut [0]
        )
        .is_err());
    }

    #[test]
    fn fill_frame_checks_both_sizes() {
        let k = Intrinsics {
            width: 2,
            height: 1,
            fx: 1.0,
            fy: 1.0,
            cx: 0.5,
            cy: 0.0,
        };
        let color = ColorBuffer {
            data: &[9, 8, 7, 6, 5, 4],
            width: 2,
            height: 1,
            stride: 6,
            format: ColorFormat::Rgb8,
        };
        let depth = DepthBuffer {
            data: &[0xe8, 0x03, 0, 0],
            width: 2,
            height: 1,
            stride: 4,
            metres_per_unit: 0.001,
        };
        let mut frame = Frame::new(k);
        fill_frame(&mut frame, k, &color, &depth).expect("fills");
        assert_eq!(frame.rgb, [9, 8, 7, 6, 5, 4]);
        assert_eq!(frame.depth_mm, [1000, 0]);
        let small = DepthBuffer { width: 1, ..depth };
        let e = fill_frame(&mut frame, k, &color, &small).unwrap_err();
        assert_eq!(
            e.to_string(),
            "depth buffer 1x1 does not match the 2x1 frame"
        );
    }

    #[test]
    fn device_intrinsics_map_and_resize() {
        let d = DeviceIntrinsics {
            width: 1280,
            height: 720,
            fx: 900.0,
            fy: 901.0,
            cx: 639.5,
            cy: 359.5,
            max_distortion: 0.0,
        };
        let (k, warning) = d.to_intrinsics().expect("valid");
        assert_eq!((k.fx, k.cy), (900.0, 359.5));
        assert!(warning.is_none());
        // Half size: the centred principal point stays centred.
        let h = d.resized_crop(640, 360);
        assert_eq!((h.fx, h.fy, h.cx, h.cy), (450.0, 450.5, 319.5, 179.5));
        // 1280x720 to 640x480: scale 2/3 covers the height, crops
        // (853.3 − 640)/2 px on each side.
        let c = d.resized_crop(640, 480);
        let s = 480.0 / 720.0;
        assert!((c.fx - 600.0).abs() < 1e-9);
        assert!((c.cx - (s * 640.0 - 0.5 - (1280.0 * s - 640.0) / 2.0)).abs() < 1e-9);
        assert!((c.cx - 319.5).abs() < 1e-9 && (c.cy - 239.5).abs() < 1e-9);
        let bad = DeviceIntrinsics { fx: 0.0, ..d };
        assert!(bad.to_intrinsics().is_err());
        let distorted = DeviceIntrinsics {
            max_distortion: 0.2,
            ..d
        };
        assert!(distorted.to_intrinsics().expect("valid").1.is_some());
    }

    #[test]
    fn frame_clock_counts_gaps_and_survives_resets() {
        let mut c = FrameClock::new();
        let period = 33_333;
        assert_eq!(c.stamp(1000.0, Some(10), period), (0, 0));
        assert_eq!(c.stamp(1033.3, Some(11), period), (33_300, 1));
        // Frames 12 and 13 never arrived.
        assert_eq!(c.stamp(1133.3, Some(14), period), (133_300, 4));
        assert_eq!(c.dropped, 2);
        // The device restarted: clock and counter back to zero. Output
        // continues one period later and keeps counting.
        assert_eq!(c.stamp(0.0, Some(0), period), (166_633, 5));
        assert_eq!(c.stamp(33.3, Some(1), period), (199_933, 6));
        assert_eq!((c.resets, c.dropped), (1, 2));
        // No device counter: one frame each.
        let mut n = FrameClock::new();
        n.stamp(5.0, None, period);
        assert_eq!(n.stamp(38.0, None, period), (33_000, 1));
    }
}
