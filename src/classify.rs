//! Naming tabletop regions: each region's classifier inputs, made by the
//! same rules for training samples (`istnet dataset --regions`) and at run
//! time, and the seven classes (the six categories and `other`:
//! distractors, table fragments, merged or partial objects).
//!
//! Inputs of one region (docs/SEGMENTATION.md, "The classifier"):
//! - `crop`: the region's window ([`Prep`]'s rule) resized to S x S, its
//!   RGB normalised with the ImageNet statistics, and the region's mask
//!   (1 inside, 0 outside, nearest sample) as a fourth channel;
//! - `geometry`: [`GEOMETRY`] numbers measured on N sampled points against
//!   the support plane: height above it (95th percentile and median),
//!   the extents of its footprint on the plane (major and minor axis),
//!   the median depth, the square root of its area (pixels times the
//!   pixel's footprint at that depth), the share of the window it fills,
//!   and whether it touches the image border.

use crate::frame::Frame;
use crate::pose::Category;
use crate::prep::{Prep, PrepConfig, Skip, Window, IMAGENET_MEAN, IMAGENET_STD};
use crate::segment::tabletop::{Plane, Region};
use crate::sim::rng::Rng;

/// The six categories, then `other`.
pub const CLASSES: usize = 7;
pub const OTHER: usize = 6;
/// Numbers in `geometry`.
pub const GEOMETRY: usize = 8;
/// The classifier's crop side and sampled points.
pub const CROP: usize = 64;
pub const POINTS: usize = 256;

/// Class index of a category (its index), `OTHER` for none.
pub fn class_of(category: Option<Category>) -> usize {
    category.map_or(OTHER, Category::index)
}

/// The category of a class index, `None` for `other`.
pub fn category_of(class: usize) -> Option<Category> {
    Category::ALL.get(class).copied()
}

/// One region's classifier inputs, in buffers it keeps.
pub struct RegionPrep {
    prep: Prep,
    mask: Vec<u8>,
    geometry: [f32; GEOMETRY],
    heights: Vec<f32>,
    feet: Vec<[f64; 2]>,
}

impl Default for RegionPrep {
    fn default() -> Self {
        RegionPrep::new()
    }
}

impl RegionPrep {
    pub fn new() -> RegionPrep {
        RegionPrep {
            prep: Prep::new(PrepConfig {
                n_points: POINTS,
                crop: CROP,
                levels: Vec::new(),
                rgb_mean: IMAGENET_MEAN,
                rgb_std: IMAGENET_STD,
            }),
            mask: vec![0; CROP * CROP],
            geometry: [0.0; GEOMETRY],
            heights: Vec::with_capacity(POINTS),
            feet: Vec::with_capacity(POINTS),
        }
    }

    /// Prepares `region` of `mask` (the tabletop's) in `frame`, standing
    /// on `plane`.
    pub fn prepare(
        &mut self,
        frame: &Frame,
        mask: &[u8],
        region: &Region,
        plane: &Plane,
        rng: &mut Rng,
    ) -> Result<(), Skip> {
        let id = region.id;
        let window = self.prep.prepare_pixels(frame, mask, id, rng)?;
        let w = frame.width() as usize;
        let Window { top, left, side } = window;
        let scale = side as f64 / CROP as f64;
        let mut inside = 0usize;
        for y in 0..CROP {
            let r = (((y as f64 + 0.5) * scale) as usize).min(side - 1);
            for x in 0..CROP {
                let c = (((x as f64 + 0.5) * scale) as usize).min(side - 1);
                let m = (mask[(top + r) * w + left + c] == id) as u8;
                self.mask[y * CROP + x] = m;
                inside += m as usize;
            }
        }
        let (e1, e2) = plane.basis();
        self.heights.clear();
        self.feet.clear();
        let mut depths = [0f32; POINTS];
        for (d, p) in depths.iter_mut().zip(self.prep.points()) {
            let v = crate::math::Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            self.heights.push(plane.height(v) as f32);
            self.feet.push([e1.dot(v), e2.dot(v)]);
            *d = p[2];
        }
        self.heights.sort_unstable_by(f32::total_cmp);
        depths.sort_unstable_by(f32::total_cmp);
        let pick = |v: &[f32], q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        let (major, minor) = footprint(&self.feet);
        let z = pick(&depths, 0.5) as f64;
        let k = frame.intrinsics;
        let area = region.pixels as f64 * (z / k.fx) * (z / k.fy);
        self.geometry = [
            pick(&self.heights, 0.95),
            pick(&self.heights, 0.5),
            major as f32,
            minor as f32,
            z as f32,
            area.sqrt() as f32,
            inside as f32 / (CROP * CROP) as f32,
            region.at_border as u8 as f32,
        ];
        Ok(())
    }

    /// The resized RGB crop, `S x S x 3` bytes.
    pub fn rgb_u8(&self) -> &[u8] {
        self.prep.crop_u8()
    }

    /// The region's mask in the crop, `S x S`, 0 or 1.
    pub fn mask_u8(&self) -> &[u8] {
        &self.mask
    }

    pub fn geometry(&self) -> &[f32; GEOMETRY] {
        &self.geometry
    }

    /// The network's `crop` input, channels first: the normalised RGB
    /// planes, then the mask plane.
    pub fn write_crop(&self, out: &mut [f32]) {
        let plane = CROP * CROP;
        out[..3 * plane].copy_from_slice(self.prep.rgb());
        for (o, &m) in out[3 * plane..4 * plane].iter_mut().zip(&self.mask) {
            *o = m as f32;
        }
    }
}

#[cfg(feature = "model")]
pub use runner::{Classifier, TabletopSegmenter};

/// The classifier network in tract, and the segmenter that joins the
/// tabletop regions and their classes.
#[cfg(feature = "model")]
mod runner {
    use std::path::{Path, PathBuf};

    use super::*;
    use crate::annotation::Annotation;
    use crate::estimator::{property, read_proto, ModelError};
    use crate::model::tract_onnx::prelude::*;
    use crate::model::Isa;
    use crate::segment::tabletop::{Tabletop, TabletopConfig};
    use crate::segment::{Instance, SegmentError, Segmentation, Segmenter};
    use crate::sim::rng::derive;

    /// The classes a classifier file must name, in order.
    const CLASS_NAMES: &str = "bottle,bowl,camera,can,laptop,mug,other";
    const GEOMETRY_NAMES: &str = "height_p95,height_median,footprint_major,footprint_minor,\
                                  depth_median,sqrt_area,window_fill,at_border";

    /// A region classifier file made into a tract plan (one region a run).
    pub struct Classifier {
        path: PathBuf,
        state: TypedSimpleState,
        crop: Arc<Tensor>,
        geometry: Arc<Tensor>,
        scores: [f32; CLASSES],
    }

    impl Classifier {
        /// Loads `path` (`training.classifier export`), checking its
        /// metadata and making the plan.
        pub fn load(path: &Path, isa: Isa) -> Result<Classifier, ModelError> {
            let proto = read_proto(path)?;
            let expect = |key: &'static str, want: &str| -> Result<(), ModelError> {
                let got = property(path, &proto, key)?;
                if got != want {
                    return Err(ModelError::Metadata {
                        path: path.into(),
                        key,
                        why: format!("`{got}`, this build needs `{want}`"),
                    });
                }
                Ok(())
            };
            expect("model", "region-classifier")?;
            expect("crop", &CROP.to_string())?;
            expect("n_points", &POINTS.to_string())?;
            expect("classes", CLASS_NAMES)?;
            expect("geometry", GEOMETRY_NAMES)?;
            let plan_error = |e: anyhow::Error| ModelError::Plan {
                path: path.into(),
                why: format!("{e:#}"),
            };
            let facts = [
                InferenceFact::dt_shape(f32::datum_type(), [1, 4, CROP, CROP]),
                InferenceFact::dt_shape(f32::datum_type(), [1, GEOMETRY]),
            ];
            let plan = crate::model::plan_for(path, &facts, isa).map_err(plan_error)?;
            let state = TypedSimpleState::new(&plan).map_err(plan_error)?;
            let tensor = |shape: &[usize]| Tensor::zero::<f32>(shape).map(Arc::new);
            Ok(Classifier {
                path: path.into(),
                state,
                crop: tensor(&[1, 4, CROP, CROP]).map_err(plan_error)?,
                geometry: tensor(&[1, GEOMETRY]).map_err(plan_error)?,
                scores: [0.0; CLASSES],
            })
        }

        pub fn path(&self) -> &Path {
            &self.path
        }

        /// The class probabilities of the prepared region.
        pub fn run(&mut self, region: &RegionPrep) -> TractResult<&[f32; CLASSES]> {
            region.write_crop(
                Arc::make_mut(&mut self.crop)
                    .try_as_plain_ram_mut()?
                    .as_slice_mut::<f32>()?,
            );
            Arc::make_mut(&mut self.geometry)
                .try_as_plain_ram_mut()?
                .as_slice_mut::<f32>()?
                .copy_from_slice(region.geometry());
            self.state
                .set_input(0, TValue::from_const(self.crop.clone()))?;
            self.state
                .set_input(1, TValue::from_const(self.geometry.clone()))?;
            self.state.exec()?;
            let outputs = self.state.outputs()?;
            self.state.reset_turn()?;
            let scores = outputs
                .first()
                .ok_or_else(|| anyhow::anyhow!("the plan gave no output"))?
                .try_as_plain_ram()?;
            let scores = scores.as_slice::<f32>()?;
            if scores.len() != CLASSES {
                anyhow::bail!("{} scores, {CLASSES} classes", scores.len());
            }
            self.scores.copy_from_slice(scores);
            Ok(&self.scores)
        }
    }

    /// The live segmenter for cameras: tabletop regions from depth, each
    /// named by the classifier; regions it calls `other`, or scores under
    /// `min_score`, are no instance.
    pub struct TabletopSegmenter {
        tabletop: Tabletop,
        classifier: Classifier,
        prep: RegionPrep,
        pub min_score: f32,
    }

    impl TabletopSegmenter {
        pub fn new(config: TabletopConfig, classifier: Classifier) -> TabletopSegmenter {
            TabletopSegmenter {
                tabletop: Tabletop::new(config),
                classifier,
                prep: RegionPrep::new(),
                min_score: 0.0,
            }
        }
    }

    impl TabletopSegmenter {
        /// The last frame's regions, classified or not.
        pub fn regions(&self) -> &[crate::segment::tabletop::Region] {
            self.tabletop.regions()
        }
    }

    impl Segmenter for TabletopSegmenter {
        fn describe(&self) -> String {
            format!("tabletop segmenter ({})", self.classifier.path().display())
        }

        fn segment(
            &mut self,
            frame: &Frame,
            _truth: &Annotation,
            out: &mut Segmentation,
        ) -> Result<(), SegmentError> {
            out.clear();
            let found = self
                .tabletop
                .find(frame, &mut out.mask)
                .map_err(|e| SegmentError::NoTable {
                    segmenter: "tabletop segmenter".into(),
                    why: e.to_string(),
                })?
                .len();
            let Some(plane) = self.tabletop.plane() else {
                return Ok(());
            };
            for i in 0..found {
                let region = &self.tabletop.regions()[i];
                let mut rng = Rng::new(derive(frame.sequence, region.id as u64));
                if self
                    .prep
                    .prepare(frame, &out.mask, region, &plane, &mut rng)
                    .is_err()
                {
                    continue;
                }
                let scores =
                    self.classifier
                        .run(&self.prep)
                        .map_err(|e| SegmentError::Classifier {
                            segmenter: "tabletop segmenter".into(),
                            frame: frame.sequence,
                            why: format!("{e:#}"),
                        })?;
                let (class, &score) = scores
                    .iter()
                    .enumerate()
                    .max_by(|a, b| a.1.total_cmp(b.1))
                    .unwrap_or((OTHER, &0.0));
                if let Some(category) = category_of(class).filter(|_| score >= self.min_score) {
                    out.instances.push(Instance {
                        id: region.id,
                        category,
                        score,
                        handle_visible: None,
                    });
                }
            }
            Ok(())
        }
    }
}

/// Extents of 2D points along their principal axes.
fn footprint(points: &[[f64; 2]]) -> (f64, f64) {
    let n = points.len().max(1) as f64;
    let (mx, my) = points
        .iter()
        .fold((0.0, 0.0), |(a, b), p| (a + p[0] / n, b + p[1] / n));
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in points {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += dx * dx;
        sxy += dx * dy;
        syy += dy * dy;
    }
    let angle = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    let (c, s) = (angle.cos(), angle.sin());
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        let a = [dx * c + dy * s, -dx * s + dy * c];
        for k in 0..2 {
            lo[k] = lo[k].min(a[k]);
            hi[k] = hi[k].max(a[k]);
        }
    }
    let (e0, e1) = ((hi[0] - lo[0]).max(0.0), (hi[1] - lo[1]).max(0.0));
    (e0.max(e1), e0.min(e1))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn footprint_of_a_rotated_rectangle() {
        let (a, b) = (0.3f64, 0.1f64);
        let angle = 0.6f64;
        let mut pts = Vec::new();
        for i in 0..=30 {
            for j in 0..=10 {
                let (x, y) = (a * (i as f64 / 30.0 - 0.5), b * (j as f64 / 10.0 - 0.5));
                pts.push([
                    x * angle.cos() - y * angle.sin() + 1.0,
                    x * angle.sin() + y * angle.cos() - 2.0,
                ]);
            }
        }
        let (major, minor) = footprint(&pts);
        assert!(
            (major - a).abs() < 1e-9 && (minor - b).abs() < 1e-9,
            "{major} {minor}"
        );
    }

    #[test]
    fn classes_round_trip() {
        for c in Category::ALL {
            assert_eq!(category_of(class_of(Some(c))), Some(c));
        }
        assert_eq!(class_of(None), OTHER);
        assert_eq!(category_of(OTHER), None);
    }
}
