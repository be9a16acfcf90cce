//! PNG encoding and checked decoding of the four image kinds a recording
//! holds, into caller-owned buffers.

use std::fs::File;
use std::io::{BufReader, BufWriter};
use std::path::Path;

use super::RecordingError;

/// The value CAMERA25's RGB-encoded depth gives pixels without depth.
const CAMERA25_NO_DEPTH: u16 = 32001;

/// What a decoded PNG must be.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelKind {
    /// 8-bit RGB (RGBA accepted, alpha dropped).
    Rgb8,
    /// 16-bit single channel.
    Gray16,
    /// 8-bit single channel (RGB accepted: the first channel is used, as the
    /// NOCS tools read 3-channel masks).
    Gray8,
    /// Depth in millimetres: 16-bit single channel, or CAMERA25's 8-bit
    /// RGB encoding (`256 · G + R`, 32001 = no depth), decoded into
    /// big-endian 16-bit samples like `Gray16`.
    Depth,
}

impl PixelKind {
    fn name(self) -> &'static str {
        match self {
            PixelKind::Rgb8 => "8-bit RGB",
            PixelKind::Gray16 => "16-bit grayscale",
            PixelKind::Gray8 => "8-bit grayscale",
            PixelKind::Depth => "16-bit grayscale or 8-bit RGB-encoded depth",
        }
    }
}

/// Writes `data` (row-major, 16-bit samples big-endian) as a PNG.
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    kind: PixelKind,
    data: &[u8],
) -> Result<(), RecordingError> {
    let file = File::create(path).map_err(|e| RecordingError::io(path, e))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    let (color, depth) = match kind {
        PixelKind::Rgb8 => (png::ColorType::Rgb, png::BitDepth::Eight),
        PixelKind::Gray16 | PixelKind::Depth => (png::ColorType::Grayscale, png::BitDepth::Sixteen),
        PixelKind::Gray8 => (png::ColorType::Grayscale, png::BitDepth::Eight),
    };
    enc.set_color(color);
    enc.set_depth(depth);
    enc.set_compression(png::Compression::Fast);
    let encode =
        |e: png::EncodingError| RecordingError::format(path, format!("PNG encoding failed: {e}"));
    let mut writer = enc.write_header().map_err(encode)?;
    writer.write_image_data(data).map_err(encode)?;
    writer.finish().map_err(encode)
}

/// Decodes the PNG at `path` into `out` as `kind`, checking it is
/// `width x height`. `scratch` is reused between calls.
pub fn read_png(
    path: &Path,
    width: u32,
    height: u32,
    kind: PixelKind,
    scratch: &mut Vec<u8>,
    out: &mut Vec<u8>,
) -> Result<(), RecordingError> {
    let file = File::open(path).map_err(|e| RecordingError::io(path, e))?;
    let decoder = png::Decoder::new(BufReader::new(file));
    let bad = |what: String| RecordingError::format(path, what);
    let mut reader = decoder
        .read_info()
        .map_err(|e| bad(format!("not a readable PNG: {e}")))?;
    let (color, depth, w, h) = {
        let info = reader.info();
        (info.color_type, info.bit_depth, info.width, info.height)
    };
    if (w, h) != (width, height) {
        return Err(bad(format!(
            "image is {w}x{h}, the recording is {width}x{height}"
        )));
    }
    let channels = match (kind, color, depth) {
        (PixelKind::Rgb8, png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        (PixelKind::Rgb8, png::ColorType::Rgba, png::BitDepth::Eight) => 4,
        (PixelKind::Gray16, png::ColorType::Grayscale, png::BitDepth::Sixteen) => 1,
        (PixelKind::Gray8, png::ColorType::Grayscale, png::BitDepth::Eight) => 1,
        (PixelKind::Gray8, png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        (PixelKind::Depth, png::ColorType::Grayscale, png::BitDepth::Sixteen) => 1,
        (PixelKind::Depth, png::ColorType::Rgb, png::BitDepth::Eight) => 3,
        _ => {
            return Err(bad(format!(
                "expected {} but the PNG is {:?} at {} bits",
                kind.name(),
                color,
                depth as u8
            )))
        }
    };
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| bad("image too large".into()))?;
    scratch.resize(size, 0);
    reader
        .next_frame(scratch)
        .map_err(|e| bad(format!("truncated or corrupt image data: {e}")))?;
    let n = width as usize * height as usize;
    out.clear();
    match (kind, channels) {
        (PixelKind::Rgb8, 3)
        | (PixelKind::Gray16, _)
        | (PixelKind::Gray8, 1)
        | (PixelKind::Depth, 1) => {
            out.extend_from_slice(&scratch[..size]);
        }
        (PixelKind::Rgb8, _) => {
            out.reserve(n * 3);
            for px in scratch[..size].chunks_exact(4) {
                out.extend_from_slice(&px[..3]);
            }
        }
        (PixelKind::Gray8, _) => {
            out.reserve(n);
            out.extend(scratch[..size].chunks_exact(3).map(|px| px[0]));
        }
        (PixelKind::Depth, _) => {
            out.reserve(n * 2);
            for px in scratch[..size].chunks_exact(3) {
                let mm = match u16::from_be_bytes([px[1], px[0]]) {
                    CAMERA25_NO_DEPTH => 0,
                    v => v,
                };
                out.extend_from_slice(&mm.to_be_bytes());
            }
        }
    }
    Ok(())
}
