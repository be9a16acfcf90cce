//! Recording summaries and overlay pictures, for people checking what a
//! recording (simulated or captured) contains.

use std::fmt;
use std::path::Path;

use crate::annotation::{Annotation, BACKGROUND};
use crate::frame::{Frame, Intrinsics};
use crate::math::Vec3;
use crate::pose::{Category, Pose};
use crate::recording::{Recording, RecordingError};

/// Totals over a recording.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub frames: u32,
    pub intrinsics: Intrinsics,
    pub frame_rate: f64,
    pub source: String,
    /// Instances seen per category (index order), over all frames.
    pub per_category: [u32; 6],
    pub distractors: u32,
    /// Mugs whose handle is visible / all mugs.
    pub mug_handles_visible: u32,
    /// Frames with ground truth (mask present).
    pub annotated_frames: u32,
    /// Mean fraction of pixels with depth, whole image.
    pub depth_validity: f64,
    /// Mean fraction of category-object pixels with depth.
    pub object_depth_validity: f64,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let k = &self.intrinsics;
        writeln!(f, "frames            {}", self.frames)?;
        writeln!(f, "source            {}", self.source)?;
        writeln!(
            f,
            "image             {}x{}  fx {:.3} fy {:.3} cx {:.3} cy {:.3}",
            k.width, k.height, k.fx, k.fy, k.cx, k.cy
        )?;
        writeln!(f, "frame rate        {} fps", self.frame_rate)?;
        writeln!(f, "annotated frames  {}", self.annotated_frames)?;
        writeln!(f, "instances per category:")?;
        for c in Category::ALL {
            writeln!(f, "  {:<8} {}", c.name(), self.per_category[c.index()])?;
        }
        writeln!(f, "  {:<8} {}", "other", self.distractors)?;
        writeln!(
            f,
            "mug handles visible  {} of {}",
            self.mug_handles_visible,
            self.per_category[Category::Mug.index()]
        )?;
        writeln!(
            f,
            "depth validity    {:.1} % of pixels",
            100.0 * self.depth_validity
        )?;
        write!(
            f,
            "                  {:.1} % of object pixels",
            100.0 * self.object_depth_validity
        )
    }
}

/// Reads every frame of `dir` and totals it.
pub fn summarize(dir: &Path) -> Result<Summary, RecordingError> {
    let mut rec = Recording::open(dir)?;
    let info = rec.info.clone();
    let mut frame = Frame::new(info.intrinsics);
    let mut ann = Annotation::default();
    let mut s = Summary {
        frames: info.frames,
        intrinsics: info.intrinsics,
        frame_rate: info.frame_rate,
        source: info.provenance.source.clone(),
        per_category: [0; 6],
        distractors: 0,
        mug_handles_visible: 0,
        annotated_frames: 0,
        depth_validity: 0.0,
        object_depth_validity: 0.0,
    };
    let (mut obj_valid, mut obj_total) = (0u64, 0u64);
    for i in 0..info.frames {
        rec.read_frame(i, &mut frame, &mut ann)?;
        s.depth_validity += frame.depth_validity();
        if !ann.is_known() {
            continue;
        }
        s.annotated_frames += 1;
        for inst in &ann.instances {
            match inst.category {
                Some(c) => s.per_category[c.index()] += 1,
                None => s.distractors += 1,
            }
            if inst.handle_visible == Some(true) {
                s.mug_handles_visible += 1;
            }
        }
        let mut is_object = [false; 256];
        for inst in ann.instances.iter().filter(|i| i.category.is_some()) {
            is_object[inst.id as usize] = true;
        }
        is_object[BACKGROUND as usize] = false;
        for (&m, &d) in ann.mask.iter().zip(&frame.depth_mm) {
            if is_object[m as usize] {
                obj_total += 1;
                obj_valid += (d > 0) as u64;
            }
        }
    }
    if info.frames > 0 {
        s.depth_validity /= info.frames as f64;
    }
    if obj_total > 0 {
        s.object_depth_validity = obj_valid as f64 / obj_total as f64;
    }
    Ok(s)
}

/// Display colour of a category (distractors grey).
pub fn category_color(c: Option<Category>) -> [u8; 3] {
    match c {
        Some(Category::Bottle) => [230, 25, 75],
        Some(Category::Bowl) => [60, 180, 75],
        Some(Category::Camera) => [255, 225, 25],
        Some(Category::Can) => [0, 130, 200],
        Some(Category::Laptop) => [245, 130, 48],
        Some(Category::Mug) => [145, 30, 180],
        None => [128, 128, 128],
    }
}

/// An RGB8 canvas with line drawing.
struct Canvas<'a> {
    w: i64,
    h: i64,
    rgb: &'a mut [u8],
}

impl Canvas<'_> {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && x < self.w && y < self.h {
            let i = ((y * self.w + x) * 3) as usize;
            self.rgb[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A line two pixels wide; clipped to a generous window around the image
    /// so that far-off endpoints cost nothing.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), c: [u8; 3]) {
        let lim = 4.0 * (self.w.max(self.h) as f64);
        if [a.0, a.1, b.0, b.1]
            .iter()
            .any(|v| !v.is_finite() || v.abs() > lim)
        {
            return;
        }
        let steps = (b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil().max(1.0) as i64;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let x = (a.0 + (b.0 - a.0) * t).round() as i64;
            let y = (a.1 + (b.1 - a.1) * t).round() as i64;
            self.put(x, y, c);
            self.put(x + 1, y, c);
            self.put(x, y + 1, c);
        }
    }
}

/// Draws masks (tinted by category) and each instance's projected 3D box
/// and canonical axes (x red, y green, z blue) onto a copy of the colour
/// image; returns RGB8 pixels.
pub fn overlay(frame: &Frame, ann: &Annotation) -> Vec<u8> {
    let k = frame.intrinsics;
    let mut rgb = frame.rgb.clone();
    let color_of = |id: u8| {
        ann.instances
            .iter()
            .find(|i| i.id == id)
            .map(|i| category_color(i.category))
    };
    for (i, &m) in ann.mask.iter().enumerate() {
        if m == BACKGROUND {
            continue;
        }
        if let Some(c) = color_of(m) {
            for ch in 0..3 {
                let v = &mut rgb[i * 3 + ch];
                *v = ((*v as u16 * 11 + c[ch] as u16 * 9) / 20) as u8;
            }
        }
    }
    let poses: Vec<Pose> = ann.instances.iter().filter_map(|i| i.pose()).collect();
    draw_poses(&mut rgb, &k, &poses);
    rgb
}

/// Draws each pose's projected 3D box (in its category's colour) and
/// canonical axes (x red, y green, z blue) onto `rgb` (RGB8, the size of
/// `k`).
pub fn draw_poses(rgb: &mut [u8], k: &Intrinsics, poses: &[Pose]) {
    let mut canvas = Canvas {
        w: k.width as i64,
        h: k.height as i64,
        rgb,
    };
    // Edges of the corner order of `Pose::box_corners` (bit 2: x, 1: y, 0: z).
    const EDGES: [(usize, usize); 12] = [
        (0, 1),
        (2, 3),
        (4, 5),
        (6, 7),
        (0, 2),
        (1, 3),
        (4, 6),
        (5, 7),
        (0, 4),
        (1, 5),
        (2, 6),
        (3, 7),
    ];
    for pose in poses {
        let c = category_color(Some(pose.category));
        let corners = pose.box_corners().map(|p| k.project(p));
        for (a, b) in EDGES {
            if let (Some(pa), Some(pb)) = (corners[a], corners[b]) {
                canvas.line(pa, pb, c);
            }
        }
        let centre = k.project(pose.translation);
        let axis_len = 0.5 * pose.size.x.min(pose.size.y).min(pose.size.z);
        let axes = [
            (Vec3::new(axis_len, 0.0, 0.0), [255, 0, 0]),
            (Vec3::new(0.0, axis_len, 0.0), [0, 255, 0]),
            (Vec3::new(0.0, 0.0, axis_len), [0, 0, 255]),
        ];
        for (dir, col) in axes {
            if let (Some(o), Some(e)) = (centre, k.project(pose.to_camera(dir))) {
                canvas.line(o, e, col);
            }
        }
    }
}

/// Reads frame `index` of `dir` and writes its overlay to `out`.
pub fn write_overlay(dir: &Path, index: u32, out: &Path) -> Result<(), RecordingError> {
    let mut rec = Recording::open(dir)?;
    let mut frame = Frame::new(rec.info.intrinsics);
    let mut ann = Annotation::default();
    rec.read_frame(index, &mut frame, &mut ann)?;
    let rgb = overlay(&frame, &ann);
    crate::recording::write_rgb_png(out, frame.width(), frame.height(), &rgb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::annotation::InstanceLabel;

    #[test]
    fn overlay_tints_masks_and_draws_boxes() {
        let k = Intrinsics::REAL275;
        let mut frame = Frame::new(k);
        frame.rgb.fill(100);
        let mut ann = Annotation {
            mask: vec![BACKGROUND; k.pixel_count()],
            coord: Vec::new(),
            instances: vec![InstanceLabel {
                id: 1,
                category: Some(Category::Can),
                model: "can_x".into(),
                rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                translation: [0.0, 0.0, 1.0],
                size: [0.1, 0.1, 0.1],
                scale: 0.1732,
                bbox: [0, 0, 0, 0],
                visible_pixels: 1,
                handle_visible: None,
            }],
        };
        ann.mask[0] = 1;
        let out = overlay(&frame, &ann);
        assert_ne!(out[0..3], [100, 100, 100], "mask pixel tinted");
        // The front face's top edge runs at v = cy - fy·0.05/0.95.
        let v = (k.cy - k.fy * 0.05 / 0.95).round() as usize;
        let u = k.cx.round() as usize;
        let i = (v * k.width as usize + u) * 3;
        assert_eq!(out[i..i + 3], category_color(Some(Category::Can)));
        let far = (10 * k.width as usize + 600) * 3;
        assert_eq!(out[far..far + 3], [100, 100, 100], "untouched elsewhere");
    }
}
