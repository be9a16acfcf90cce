//! The NOCS datasets as their release lays them out, REAL275 and CAMERA25,
//! read frame by frame into the [`Frame`] and [`Annotation`] a recording
//! gives, so that `istnet dataset --from DIR` makes training samples of
//! them exactly as of simulated frames (docs/TRAINING.md, "NOCS data").
//!
//! ```text
//! ROOT/Real/{train,test}/scene_K/NNNN_{color,depth,mask,coord}.png, NNNN_meta.txt
//! ROOT/CAMERA/{train,val}/SSSSS/NNNN_{color,depth,mask,coord}.png, NNNN_meta.txt
//! ROOT/camera_full_depths/{train,val}/SSSSS/NNNN_composed.png
//! ROOT/obj_models/real_{train,test}/MODEL.txt           box extents
//! ROOT/obj_models/{train,val}/SYNSET/MODEL/bbox.txt     box corners
//! ```
//!
//! The image folders hold no poses. They are made here as NOCS made its
//! own: each instance's NOCS map aligned to its back-projected depth by a
//! similarity transform ([`umeyama`] inside RANSAC, [`align_similarity`]),
//! its box sized by the object model's extents. CAMERA25 frames use the
//! composed depth (the rendered objects over a real background), not the
//! object-only `NNNN_depth.png`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::png_io::{read_png, PixelKind};
use super::{parse_meta, MetaLine, RecordingError};
use crate::annotation::{Annotation, InstanceLabel, BACKGROUND};
use crate::frame::{Frame, Intrinsics};
use crate::math::{Mat3, Vec3};
use crate::pose::Category;
use crate::sim::rng::{derive, Rng};

/// Instances with fewer valid depth pixels than this get no pose (as in
/// the NOCS tools).
pub const MIN_ALIGN_PIXELS: usize = 64;
/// RANSAC hypotheses at most, each from this many correspondences.
const RANSAC_ITERATIONS: usize = 128;
const RANSAC_SAMPLE: usize = 5;
/// RANSAC stops once a better hypothesis is this unlikely.
const RANSAC_CONFIDENCE: f64 = 0.99;
/// Inlier distance as a fraction of the NOCS points' diameter.
const INLIER_FRACTION: f64 = 0.1;
/// Below this fraction of inliers the alignment is refused.
const MIN_INLIER_RATIO: f64 = 0.1;
/// Masks wider or taller than this are CAMERA25 rendering errors.
const MAX_BOX: [u32; 2] = [600, 440];
/// The CAMERA25 training mug whose model the NOCS tools leave out.
const IMPROPER_MODEL: &str = "b9be7cfe653740eb7633a2dd89cec754";
/// NOCS frames carry no time stamps; they are numbered at this rate.
const FRAME_RATE: f64 = 30.0;

/// Which release a folder holds, told by its `meta.txt` (four columns in
/// CAMERA25, three in REAL275).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NocsRelease {
    Real275,
    Camera25,
}

impl NocsRelease {
    pub fn name(self) -> &'static str {
        match self {
            NocsRelease::Real275 => "REAL275",
            NocsRelease::Camera25 => "CAMERA25",
        }
    }

    /// The release's camera.
    pub fn intrinsics(self) -> Intrinsics {
        match self {
            NocsRelease::Real275 => Intrinsics::REAL275,
            NocsRelease::Camera25 => Intrinsics::CAMERA25,
        }
    }
}

/// `p ↦ scale · rotation · p + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub scale: f64,
    pub rotation: Mat3,
    pub translation: Vec3,
}

impl Similarity {
    pub fn apply(&self, p: Vec3) -> Vec3 {
        self.rotation * p * self.scale + self.translation
    }
}

/// The least-squares similarity taking `source[i]` to `target[i]`
/// (Umeyama 1991), a proper rotation even where the best fit would be a
/// reflection. `None` for fewer than three pairs or a degenerate source.
pub fn umeyama(source: &[[f64; 3]], target: &[[f64; 3]]) -> Option<Similarity> {
    let n = source.len().min(target.len());
    if n < 3 {
        return None;
    }
    let mean = |pts: &[[f64; 3]]| {
        pts[..n]
            .iter()
            .fold(Vec3::ZERO, |acc, &p| acc + Vec3::from_array(p))
            * (1.0 / n as f64)
    };
    let (ms, mt) = (mean(source), mean(target));
    let mut cov = nalgebra::Matrix3::<f64>::zeros();
    let mut var = 0.0;
    for (s, t) in source[..n].iter().zip(&target[..n]) {
        let ds = nalgebra::Vector3::from(Vec3::from_array(*s) - ms);
        let dt = nalgebra::Vector3::from(Vec3::from_array(*t) - mt);
        cov += dt * ds.transpose();
        var += ds.norm_squared();
    }
    cov /= n as f64;
    var /= n as f64;
    if var <= f64::EPSILON {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = svd.singular_values;
    let mut u = u;
    if u.determinant() * v_t.determinant() < 0.0 {
        d[2] = -d[2];
        u.set_column(2, &(-u.column(2)));
    }
    let rotation = Mat3::from(u * v_t);
    let scale = d.sum() / var;
    let translation = mt - rotation * ms * scale;
    let finite = scale.is_finite()
        && scale > 0.0
        && rotation.m.iter().flatten().all(|v| v.is_finite())
        && [translation.x, translation.y, translation.z]
            .iter()
            .all(|v| v.is_finite());
    finite.then_some(Similarity {
        scale,
        rotation,
        translation,
    })
}

/// Reused buffers of [`align_similarity`].
#[derive(Default)]
pub struct AlignScratch {
    best: Vec<usize>,
    candidate: Vec<usize>,
    source: Vec<[f64; 3]>,
    target: Vec<[f64; 3]>,
}

/// [`umeyama`] inside RANSAC: hypotheses from five random pairs, inliers
/// within a tenth of the source's diameter (carried to the target by each
/// hypothesis' scale), the final fit on the best hypothesis' inliers.
/// `None` when no hypothesis explains a tenth of the pairs.
pub fn align_similarity(
    source: &[[f64; 3]],
    target: &[[f64; 3]],
    rng: &mut Rng,
    scratch: &mut AlignScratch,
) -> Option<Similarity> {
    let n = source.len().min(target.len());
    if n < RANSAC_SAMPLE {
        return None;
    }
    let centre = source[..n]
        .iter()
        .fold(Vec3::ZERO, |acc, &p| acc + Vec3::from_array(p))
        * (1.0 / n as f64);
    let diameter = 2.0
        * source[..n]
            .iter()
            .map(|&p| (Vec3::from_array(p) - centre).norm())
            .fold(0.0, f64::max);
    let threshold = INLIER_FRACTION * diameter;
    scratch.best.clear();
    let mut sample_s = [[0.0; 3]; RANSAC_SAMPLE];
    let mut sample_t = [[0.0; 3]; RANSAC_SAMPLE];
    for tried in 1..=RANSAC_ITERATIONS {
        for k in 0..RANSAC_SAMPLE {
            let i = rng.index(n);
            (sample_s[k], sample_t[k]) = (source[i], target[i]);
        }
        let Some(h) = umeyama(&sample_s, &sample_t) else {
            continue;
        };
        let limit = h.scale * threshold;
        scratch.candidate.clear();
        scratch.candidate.extend((0..n).filter(|&i| {
            (Vec3::from_array(target[i]) - h.apply(Vec3::from_array(source[i]))).norm() < limit
        }));
        if scratch.candidate.len() > scratch.best.len() {
            std::mem::swap(&mut scratch.best, &mut scratch.candidate);
        }
        let ratio = scratch.best.len() as f64 / n as f64;
        if 1.0 - (1.0 - ratio.powi(RANSAC_SAMPLE as i32)).powi(tried as i32) > RANSAC_CONFIDENCE {
            break;
        }
    }
    if (scratch.best.len() as f64) < MIN_INLIER_RATIO * n as f64 {
        return None;
    }
    scratch.source.clear();
    scratch.target.clear();
    for &i in &scratch.best {
        scratch.source.push(source[i]);
        scratch.target.push(target[i]);
    }
    umeyama(&scratch.source, &scratch.target)
}

/// Instances of a frame that got no label, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NocsFrameSkips {
    /// Class 0 in `meta.txt`: objects of no category.
    pub distractors: usize,
    /// No pose could be made: fewer than [`MIN_ALIGN_PIXELS`] pixels with
    /// depth, a rendering error (a mask over the whole image), the one
    /// model the NOCS tools leave out, or no alignment.
    pub unaligned: usize,
}

/// One frame's files.
struct FramePaths {
    /// `DIR/NNNN`: the colour, mask, coord and meta files add `_KIND.EXT`.
    stem: PathBuf,
    depth: PathBuf,
}

impl FramePaths {
    fn file(&self, suffix: &str) -> PathBuf {
        let mut s = self.stem.clone().into_os_string();
        s.push(suffix);
        PathBuf::from(s)
    }
}

/// An opened NOCS folder: a subset (`Real/test`, `CAMERA/val`) or one of
/// its scene folders.
pub struct NocsDataset {
    dir: PathBuf,
    release: NocsRelease,
    subset: String,
    scenes: usize,
    frames: Vec<FramePaths>,
    incomplete: usize,
    models: PathBuf,
    /// Unit-diagonal box extents per model file, read once.
    extents: HashMap<PathBuf, Vec3>,
    meta: Vec<MetaLine>,
    scratch: Vec<u8>,
    bytes: Vec<u8>,
    source: Vec<[f64; 3]>,
    target: Vec<[f64; 3]>,
    align: AlignScratch,
}

/// The frame stems (`DIR/NNNN`) of a scene folder, in order.
fn stems(dir: &Path) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Vec::new();
    };
    let mut out: Vec<PathBuf> = entries
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            let index = name.strip_suffix("_color.png")?;
            (!index.is_empty() && index.bytes().all(|b| b.is_ascii_digit()))
                .then(|| dir.join(index))
        })
        .collect();
    out.sort();
    out
}

impl NocsDataset {
    /// Whether `dir` looks like a NOCS folder: `NNNN_color.png` with its
    /// `NNNN_meta.txt` in it or in its subfolders, and no `recording.json`.
    pub fn is_layout(dir: &Path) -> bool {
        let has_frames = |d: &Path| {
            stems(d).first().is_some_and(|s| {
                FramePaths {
                    stem: s.clone(),
                    depth: PathBuf::new(),
                }
                .file("_meta.txt")
                .is_file()
            })
        };
        if dir.join(super::RECORDING_FILE).is_file() {
            return false;
        }
        has_frames(dir)
            || std::fs::read_dir(dir).is_ok_and(|entries| {
                entries
                    .flatten()
                    .any(|e| e.path().is_dir() && has_frames(&e.path()))
            })
    }

    /// Opens `dir`, finding its scenes and frames. `models` is the
    /// `obj_models` folder (by default `ROOT/obj_models`). Frames that lack
    /// a file are counted ([`NocsDataset::incomplete`]) and left out, as
    /// the release has some.
    pub fn open(dir: &Path, models: Option<&Path>) -> Result<NocsDataset, RecordingError> {
        let mut scene_dirs = Vec::new();
        let mut subset_dir = dir.to_path_buf();
        if stems(dir).is_empty() {
            let entries = std::fs::read_dir(dir).map_err(|e| RecordingError::io(dir, e))?;
            let mut dirs: Vec<PathBuf> = entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect();
            dirs.sort();
            scene_dirs.extend(dirs.into_iter().filter(|d| !stems(d).is_empty()));
        } else {
            scene_dirs.push(dir.to_path_buf());
            subset_dir = dir.parent().unwrap_or(Path::new(".")).to_path_buf();
        }
        let Some(first) = scene_dirs.first().and_then(|d| stems(d).into_iter().next()) else {
            return Err(RecordingError::format(
                dir,
                "no NNNN_color.png here or in its subfolders: not a NOCS folder",
            ));
        };
        let first_meta = FramePaths {
            stem: first,
            depth: PathBuf::new(),
        }
        .file("_meta.txt");
        let text =
            std::fs::read_to_string(&first_meta).map_err(|e| RecordingError::io(&first_meta, e))?;
        let lines = parse_meta(&first_meta, &text)?;
        let release = if lines.iter().any(|m| m.synset.is_some()) {
            NocsRelease::Camera25
        } else {
            NocsRelease::Real275
        };
        let name = |p: &Path| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        };
        let subset = name(&subset_dir);
        let root = subset_dir
            .parent()
            .and_then(Path::parent)
            .unwrap_or(Path::new("."))
            .to_path_buf();
        let models = models.map_or_else(|| root.join("obj_models"), Path::to_path_buf);
        if !models.is_dir() {
            return Err(RecordingError::format(
                &models,
                format!(
                    "not a folder: the {} object models give the boxes' sizes (--nocs-models DIR)",
                    release.name()
                ),
            ));
        }
        let mut frames = Vec::new();
        let mut incomplete = 0;
        for scene in &scene_dirs {
            for stem in stems(scene) {
                let depth = match release {
                    NocsRelease::Real275 => FramePaths {
                        stem: stem.clone(),
                        depth: PathBuf::new(),
                    }
                    .file("_depth.png"),
                    NocsRelease::Camera25 => root
                        .join("camera_full_depths")
                        .join(&subset)
                        .join(name(scene))
                        .join(format!("{}_composed.png", name(&stem))),
                };
                let paths = FramePaths { stem, depth };
                let complete = paths.depth.is_file()
                    && ["_mask.png", "_coord.png", "_meta.txt"]
                        .iter()
                        .all(|s| paths.file(s).is_file());
                if complete {
                    frames.push(paths);
                } else {
                    incomplete += 1;
                }
            }
        }
        Ok(NocsDataset {
            dir: dir.to_path_buf(),
            release,
            subset,
            scenes: scene_dirs.len(),
            frames,
            incomplete,
            models,
            extents: HashMap::new(),
            meta: Vec::new(),
            scratch: Vec::new(),
            bytes: Vec::new(),
            source: Vec::new(),
            target: Vec::new(),
            align: AlignScratch::default(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn release(&self) -> NocsRelease {
        self.release
    }

    /// The subset's folder name (`train`, `test`, `val`).
    pub fn subset(&self) -> &str {
        &self.subset
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Frames left out because a file of theirs is missing.
    pub fn incomplete(&self) -> usize {
        self.incomplete
    }

    /// One line: release, subset, frames, scenes, frames left out.
    pub fn describe(&self) -> String {
        format!(
            "{} {} at {}: {} frames in {} scenes, {} left out for a missing file",
            self.release.name(),
            self.subset,
            self.dir.display(),
            self.frames.len(),
            self.scenes,
            self.incomplete
        )
    }

    /// Reads frame `index` into `frame` and `annotation`: the images, and a
    /// label for every instance of a category that could be aligned.
    pub fn read_frame(
        &mut self,
        index: usize,
        frame: &mut Frame,
        annotation: &mut Annotation,
    ) -> Result<NocsFrameSkips, RecordingError> {
        let Some(paths) = self.frames.get(index) else {
            return Err(RecordingError::format(
                &self.dir,
                format!(
                    "frame {index} requested, the folder has {}",
                    self.frames.len()
                ),
            ));
        };
        let k = self.release.intrinsics();
        let (w, h) = (k.width, k.height);
        frame.reshape(k);
        read_png(
            &paths.file("_color.png"),
            w,
            h,
            PixelKind::Rgb8,
            &mut self.scratch,
            &mut frame.rgb,
        )?;
        read_png(
            &paths.depth,
            w,
            h,
            PixelKind::Depth,
            &mut self.scratch,
            &mut self.bytes,
        )?;
        for (d, b) in frame.depth_mm.iter_mut().zip(self.bytes.chunks_exact(2)) {
            *d = u16::from_be_bytes([b[0], b[1]]);
        }
        frame.sequence = index as u64;
        frame.timestamp_us = (index as f64 * 1e6 / FRAME_RATE).round() as u64;
        annotation.clear();
        read_png(
            &paths.file("_mask.png"),
            w,
            h,
            PixelKind::Gray8,
            &mut self.scratch,
            &mut annotation.mask,
        )?;
        read_png(
            &paths.file("_coord.png"),
            w,
            h,
            PixelKind::Rgb8,
            &mut self.scratch,
            &mut annotation.coord,
        )?;
        let meta_path = paths.file("_meta.txt");
        let text =
            std::fs::read_to_string(&meta_path).map_err(|e| RecordingError::io(&meta_path, e))?;
        self.meta = parse_meta(&meta_path, &text)?;
        let mut skips = NocsFrameSkips::default();
        for m in std::mem::take(&mut self.meta) {
            match self.label(index, &m, frame, annotation)? {
                Labelled::Absent => {}
                Labelled::Distractor => skips.distractors += 1,
                Labelled::Unaligned => skips.unaligned += 1,
                Labelled::Label(label) => annotation.instances.push(*label),
            }
        }
        Ok(skips)
    }

    /// The label of the instance `m` describes.
    fn label(
        &mut self,
        index: usize,
        m: &MetaLine,
        frame: &Frame,
        annotation: &Annotation,
    ) -> Result<Labelled, RecordingError> {
        if m.instance == BACKGROUND {
            return Ok(Labelled::Absent);
        }
        let k = frame.intrinsics;
        let w = k.width as usize;
        let mut bbox = [u32::MAX, u32::MAX, 0, 0];
        let mut visible = 0u32;
        self.source.clear();
        self.target.clear();
        for (i, _) in annotation
            .mask
            .iter()
            .enumerate()
            .filter(|&(_, &id)| id == m.instance)
        {
            let (u, v) = ((i % w) as u32, (i / w) as u32);
            bbox = [
                bbox[0].min(u),
                bbox[1].min(v),
                bbox[2].max(u),
                bbox[3].max(v),
            ];
            visible += 1;
            let z = frame.depth_mm[i];
            if z == 0 {
                continue;
            }
            let c = &annotation.coord[3 * i..3 * i + 3];
            self.source.push([
                c[0] as f64 / 255.0 - 0.5,
                c[1] as f64 / 255.0 - 0.5,
                0.5 - c[2] as f64 / 255.0,
            ]);
            let z = z as f64;
            self.target.push([
                (u as f64 - k.cx) * z / k.fx,
                (v as f64 - k.cy) * z / k.fy,
                z,
            ]);
        }
        if visible == 0 {
            return Ok(Labelled::Absent);
        }
        let Some(category) = Category::from_nocs_class_id(m.class_id) else {
            return Ok(Labelled::Distractor);
        };
        let too_big = bbox[2] - bbox[0] + 1 > MAX_BOX[0] || bbox[3] - bbox[1] + 1 > MAX_BOX[1];
        if too_big || m.model == IMPROPER_MODEL || self.source.len() < MIN_ALIGN_PIXELS {
            return Ok(Labelled::Unaligned);
        }
        let unit = self.extents(m)?;
        let mut rng = Rng::new(derive(index as u64, m.instance as u64));
        let Some(fit) = align_similarity(&self.source, &self.target, &mut rng, &mut self.align)
        else {
            return Ok(Labelled::Unaligned);
        };
        let scale = fit.scale / 1000.0;
        let size = unit * scale;
        let t = fit.translation * (1.0 / 1000.0);
        Ok(Labelled::Label(Box::new(InstanceLabel {
            id: m.instance,
            category: Some(category),
            model: m.model.clone(),
            rotation: fit.rotation.m,
            translation: [t.x, t.y, t.z],
            size: [size.x, size.y, size.z],
            scale,
            bbox,
            visible_pixels: visible,
            handle_visible: (category == Category::Mug).then_some(true),
        })))
    }

    /// The unit-diagonal box extents of `m`'s model, from
    /// `real_SUBSET/MODEL.txt` (three extents) or
    /// `SUBSET/SYNSET/MODEL/bbox.txt` (two corners).
    fn extents(&mut self, m: &MetaLine) -> Result<Vec3, RecordingError> {
        let path = match &m.synset {
            Some(synset) => self
                .models
                .join(&self.subset)
                .join(synset)
                .join(&m.model)
                .join("bbox.txt"),
            None => self
                .models
                .join(format!("real_{}", self.subset))
                .join(format!("{}.txt", m.model)),
        };
        if let Some(&e) = self.extents.get(&path) {
            return Ok(e);
        }
        let text = std::fs::read_to_string(&path).map_err(|e| RecordingError::io(&path, e))?;
        let values: Vec<f64> = text
            .split_whitespace()
            .map(str::parse)
            .collect::<Result<_, _>>()
            .map_err(|e| RecordingError::format(&path, format!("not a list of numbers: {e}")))?;
        let e = match (&m.synset, values.as_slice()) {
            (None, [x, y, z]) => Vec3::new(*x, *y, *z),
            (Some(_), [x0, y0, z0, x1, y1, z1]) => {
                Vec3::new((x0 - x1).abs(), (y0 - y1).abs(), (z0 - z1).abs())
            }
            _ => {
                return Err(RecordingError::format(
                    &path,
                    format!(
                        "{} numbers; expected {}",
                        values.len(),
                        if m.synset.is_some() {
                            "6 (two box corners)"
                        } else {
                            "3 (box extents)"
                        }
                    ),
                ))
            }
        };
        let norm = e.norm();
        if !(norm.is_finite() && e.x > 0.0 && e.y > 0.0 && e.z > 0.0) {
            return Err(RecordingError::format(
                &path,
                format!("box extents {:?} are not positive", [e.x, e.y, e.z]),
            ));
        }
        let unit = e * (1.0 / norm);
        self.extents.insert(path, unit);
        Ok(unit)
    }
}

enum Labelled {
    /// Listed in `meta.txt` but not in the mask.
    Absent,
    Distractor,
    Unaligned,
    Label(Box<InstanceLabel>),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(rng: &mut Rng, n: usize) -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| {
                [
                    rng.range(-0.3, 0.3),
                    rng.range(-0.4, 0.4),
                    rng.range(-0.2, 0.2),
                ]
            })
            .collect()
    }

    fn truth() -> Similarity {
        Similarity {
            scale: 180.0,
            rotation: Mat3::rot_y(0.9) * Mat3::rot_x(-0.4) * Mat3::rot_z(2.1),
            translation: Vec3::new(35.0, -60.0, 720.0),
        }
    }

    fn assert_close(a: &Similarity, b: &Similarity, tol: f64) {
        assert!((a.scale - b.scale).abs() < tol * b.scale, "{a:?} {b:?}");
        assert!(a.rotation.angle_to(&b.rotation) < tol, "{a:?} {b:?}");
        assert!(
            (a.translation - b.translation).norm() < tol * 1e3,
            "{a:?} {b:?}"
        );
    }

    #[test]
    fn umeyama_recovers_an_exact_similarity_and_refuses_degenerate_input() {
        let mut rng = Rng::new(7);
        let src = cloud(&mut rng, 40);
        let t = truth();
        let dst: Vec<[f64; 3]> = src
            .iter()
            .map(|&p| t.apply(Vec3::from_array(p)).to_array())
            .collect();
        assert_close(&umeyama(&src, &dst).expect("fit"), &t, 1e-9);
        let line: Vec<[f64; 3]> = (0..10).map(|i| [i as f64, 0.0, 0.0]).collect();
        let same = vec![[0.1, 0.2, 0.3]; 10];
        assert!(umeyama(&same, &line).is_none());
        assert!(umeyama(&src[..2], &dst[..2]).is_none());
    }

    #[test]
    fn umeyama_returns_a_rotation_for_mirrored_targets() {
        let mut rng = Rng::new(8);
        let src = cloud(&mut rng, 30);
        let dst: Vec<[f64; 3]> = src.iter().map(|p| [-p[0], p[1], p[2]]).collect();
        let fit = umeyama(&src, &dst).expect("fit");
        assert!((fit.rotation.det() - 1.0).abs() < 1e-9);
        assert!(fit.rotation.orthonormality_error() < 1e-9);
    }

    #[test]
    fn ransac_ignores_a_third_of_outliers() {
        let mut rng = Rng::new(9);
        let src = cloud(&mut rng, 300);
        let t = truth();
        let mut dst: Vec<[f64; 3]> = src
            .iter()
            .map(|&p| t.apply(Vec3::from_array(p)).to_array())
            .collect();
        for (i, p) in dst.iter_mut().enumerate().filter(|(i, _)| i % 3 == 0) {
            let dir = Vec3::new(rng.normal(), rng.normal(), rng.normal()).normalized();
            let off = dir * (40.0 + i as f64 % 50.0);
            *p = (Vec3::from_array(*p) + off).to_array();
        }
        assert!(
            umeyama(&src, &dst).is_some_and(|f| (f.translation - t.translation).norm() > 1.0),
            "plain least squares is pulled off by the outliers"
        );
        let mut scratch = AlignScratch::default();
        let fit = align_similarity(&src, &dst, &mut Rng::new(1), &mut scratch).expect("fit");
        assert_close(&fit, &t, 1e-9);
        assert_eq!(scratch.best.len(), 200);
        let noise: Vec<[f64; 3]> = cloud(&mut rng, 300)
            .iter()
            .map(|p| [p[0] * 900.0, p[1] * 900.0, p[2] * 900.0])
            .collect();
        assert!(align_similarity(&src, &noise, &mut Rng::new(1), &mut scratch).is_none());
    }
}
