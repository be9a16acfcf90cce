//! Training samples: objects of rendered or recorded frames through
//! [`Prep`](crate::prep::Prep), with their targets, written as shards of
//! `.npy` arrays that numpy maps straight from disk (docs/TRAINING.md).
//!
//! Per object: the crop, `choose`, the points, the category, every
//! PointNet++ index input, the ground-truth pose (the rotation
//! canonicalised about y for symmetric objects), the world coordinates
//! `Q_o = Rᵀ (P − t) / |s|` and the world-space enhancer's indices on
//! them. The training augmentations that move points (jitter, box
//! stretch, rotation and translation) are applied here, seeded per object,
//! before any index is computed, so training computes none.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::annotation::{Annotation, InstanceLabel};
use crate::frame::Frame;
use crate::math::{Mat3, Vec3};
use crate::prep::{Level, PointNetIndices, Prep, PrepConfig, Skip, WORLD_RADII};
use crate::sim::rng::{derive, Rng};

/// Version of the shard layout, in every manifest.
pub const FORMAT_VERSION: u32 = 1;

/// The manifest's file name.
pub const MANIFEST: &str = "manifest.json";

/// How points are augmented (ISTNET.md, as the public code runs it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Augment {
    /// Standard deviation of the per-coordinate jitter, metres.
    pub jitter_std_m: f64,
    /// The jitter's clip, metres.
    pub jitter_clip_m: f64,
    /// Probability and range of the per-axis box stretch.
    pub stretch_probability: f64,
    pub stretch: (f64, f64),
    /// Probability of the rotation and translation, their ranges
    /// (degrees per axis, metres per axis).
    pub rigid_probability: f64,
    pub rotation_deg: f64,
    pub translation_m: f64,
}

impl Augment {
    /// The published training's augmentations.
    pub const TRAINING: Augment = Augment {
        jitter_std_m: 0.001,
        jitter_clip_m: 0.005,
        stretch_probability: 0.3,
        stretch: (0.8, 1.2),
        rigid_probability: 0.3,
        rotation_deg: 15.0,
        translation_m: 0.05,
    };
}

/// One field of a sample: its name, numpy type and per-sample shape.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Field {
    pub name: String,
    /// numpy's type string: `|u1`, `<u2`, `<f4`.
    pub dtype: String,
    pub shape: Vec<usize>,
}

impl Field {
    fn new(name: impl Into<String>, dtype: &str, shape: &[usize]) -> Field {
        Field {
            name: name.into(),
            dtype: dtype.into(),
            shape: shape.to_vec(),
        }
    }

    fn item_bytes(&self) -> usize {
        match self.dtype.as_str() {
            "|u1" => 1,
            "<u2" => 2,
            _ => 4, // <f4, <u4
        }
    }

    /// Bytes per sample.
    pub fn sample_bytes(&self) -> usize {
        self.shape.iter().product::<usize>() * self.item_bytes()
    }
}

/// The fields of a configuration's samples, in manifest order.
pub fn fields(config: &PrepConfig) -> Vec<Field> {
    let (n, s) = (config.n_points, config.crop);
    let mut f = vec![
        Field::new("rgb", "|u1", &[s, s, 3]),
        Field::new("choose", "<u2", &[n]),
        Field::new("points", "<f4", &[n, 3]),
        Field::new("category", "|u1", &[]),
        Field::new("symmetric", "|u1", &[]),
        Field::new("rotation", "<f4", &[3, 3]),
        Field::new("translation", "<f4", &[3]),
        Field::new("size", "<f4", &[3]),
        Field::new("qo", "<f4", &[n, 3]),
        Field::new("frame", "<u4", &[]),
        Field::new("instance", "|u1", &[]),
    ];
    for prefix in ["", "world_"] {
        f.extend(index_fields(prefix, n, &config.levels));
    }
    f
}

fn index_fields(prefix: &str, n: usize, levels: &[Level]) -> Vec<Field> {
    let mut f = Vec::new();
    let mut sizes = vec![n];
    for (l, level) in levels.iter().enumerate() {
        f.push(Field::new(
            format!("{prefix}sa{l}_centroids"),
            "<u2",
            &[level.npoint],
        ));
        for (s, &k) in level.nsamples.iter().enumerate() {
            f.push(Field::new(
                format!("{prefix}sa{l}_group{s}"),
                "<u2",
                &[level.npoint, k],
            ));
        }
        sizes.push(level.npoint);
    }
    for (i, &m) in sizes[..levels.len()].iter().enumerate() {
        f.push(Field::new(format!("{prefix}fp{i}_nn_idx"), "<u2", &[m, 3]));
        f.push(Field::new(
            format!("{prefix}fp{i}_nn_weight"),
            "<f4",
            &[m, 3],
        ));
    }
    f
}

/// `dataset/manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format_version: u32,
    pub config: String,
    pub n_points: usize,
    pub crop: usize,
    pub rgb_mean: [f32; 3],
    pub rgb_std: [f32; 3],
    /// What the frames came from (`sim:seed=...`, a recording's path).
    pub source: String,
    pub split: String,
    pub frames: u64,
    pub augment: Option<Augment>,
    pub samples: usize,
    /// Objects skipped and why.
    pub skipped: SkipCounts,
    pub fields: Vec<Field>,
    /// Shard directories in order, with their sample counts.
    pub shards: Vec<ShardInfo>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardInfo {
    pub dir: String,
    pub samples: usize,
    /// The frames it holds, `[first, end)`.
    pub frames: [u64; 2],
}

/// Objects left out, by reason.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SkipCounts {
    /// Distractors (no category).
    pub no_category: usize,
    pub empty_mask: usize,
    pub too_few_pixels: usize,
    /// Objects of frames whose mask is missing or of another size.
    #[serde(default)]
    pub no_mask: usize,
    /// Region datasets: frames in which the segmenter found no table.
    #[serde(default)]
    pub no_table: usize,
    /// NOCS objects whose pose could not be made from their NOCS map
    /// (`recording::NocsFrameSkips::unaligned`).
    #[serde(default)]
    pub no_pose: usize,
}

impl SkipCounts {
    fn add(&mut self, o: &SkipCounts) {
        self.no_category += o.no_category;
        self.empty_mask += o.empty_mask;
        self.too_few_pixels += o.too_few_pixels;
        self.no_mask += o.no_mask;
        self.no_table += o.no_table;
        self.no_pose += o.no_pose;
    }
}

/// Why a dataset could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
    #[error("{path}: {what}")]
    Format { path: String, what: String },
}

impl DatasetError {
    fn io(path: &Path, error: std::io::Error) -> DatasetError {
        DatasetError::Io {
            path: path.display().to_string(),
            error,
        }
    }
}

/// Rotation about y that makes a symmetric object's rotation canonical
/// (ISTNET.md): with `a = R00 + R22`, `b = R02 − R20`, `n = √(a² + b²)`,
/// `R · [[a/n, 0, −b/n], [0, 1, 0], [b/n, 0, a/n]]`. Idempotent; keeps the
/// y axis, so a box symmetric about y is unchanged.
pub fn canonical_symmetric(r: &Mat3) -> Mat3 {
    let m = &r.m;
    let (a, b) = (m[0][0] + m[2][2], m[0][2] - m[2][0]);
    let n = (a * a + b * b).sqrt();
    if n < 1e-12 {
        return *r;
    }
    let s = Mat3::from_rows([[a / n, 0.0, -b / n], [0.0, 1.0, 0.0], [b / n, 0.0, a / n]]);
    *r * s
}

/// Rotation from angles (radians) about x, then y, then z.
fn euler(ax: f64, ay: f64, az: f64) -> Mat3 {
    Mat3::rot_z(az) * Mat3::rot_y(ay) * Mat3::rot_x(ax)
}

/// A training target: the pose of one object.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Target {
    pub rotation: Mat3,
    pub translation: Vec3,
    pub size: Vec3,
}

/// Applies the augmentations to `points` and `target` (in place), with
/// `symmetric` sharing the x and z stretch.
pub fn augment(
    aug: &Augment,
    points: &mut [[f32; 3]],
    target: &mut Target,
    symmetric: bool,
    rng: &mut Rng,
) {
    for p in points.iter_mut() {
        for v in p.iter_mut() {
            let j = (aug.jitter_std_m * rng.normal()).clamp(-aug.jitter_clip_m, aug.jitter_clip_m);
            *v = (*v as f64 + j) as f32;
        }
    }
    let (r, t) = (target.rotation, target.translation);
    if rng.chance(aug.stretch_probability) {
        let (lo, hi) = aug.stretch;
        let ex = rng.range(lo, hi);
        let ey = rng.range(lo, hi);
        let ez = if symmetric { ex } else { rng.range(lo, hi) };
        let e = Vec3::new(ex, ey, ez);
        let rt = r.transpose();
        for p in points.iter_mut() {
            let q = rt * (to_vec3(p) - t);
            *p = to_f32(t + r * q.mul_elem(e));
        }
        target.size = target.size.mul_elem(e);
    }
    if rng.chance(aug.rigid_probability) {
        let a = aug.rotation_deg.to_radians();
        let rd = euler(rng.range(-a, a), rng.range(-a, a), rng.range(-a, a));
        let m = aug.translation_m;
        let dt = Vec3::new(rng.range(-m, m), rng.range(-m, m), rng.range(-m, m));
        for p in points.iter_mut() {
            *p = to_f32(rd * (to_vec3(p) - t) + t + dt);
        }
        target.rotation = rd * target.rotation;
        target.translation = t + dt;
    }
}

fn to_vec3(p: &[f32; 3]) -> Vec3 {
    Vec3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

fn to_f32(v: Vec3) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// World coordinates `Rᵀ (P − t) / |s|` of each point.
pub fn world_coordinates(points: &[[f32; 3]], target: &Target, out: &mut [[f32; 3]]) {
    let rt = target.rotation.transpose();
    let inv = 1.0 / (target.size.norm() + 1e-8);
    for (o, p) in out.iter_mut().zip(points) {
        *o = to_f32(rt * (to_vec3(p) - target.translation) * inv);
    }
}

/// Writes samples into one shard's column buffers.
pub struct SampleWriter {
    prep: Prep,
    world: PointNetIndices,
    qo: Vec<[f32; 3]>,
    fields: Vec<Field>,
    columns: Vec<Vec<u8>>,
    augment: Option<Augment>,
    pub samples: usize,
    pub skipped: SkipCounts,
}

impl SampleWriter {
    pub fn new(config: PrepConfig, augment: Option<Augment>) -> SampleWriter {
        let world_levels = config.with_radii(&WORLD_RADII);
        let n = config.n_points;
        let fields = fields(&config);
        SampleWriter {
            columns: vec![Vec::new(); fields.len()],
            fields,
            world: PointNetIndices::new(n, &world_levels),
            qo: vec![[0.0; 3]; n],
            prep: Prep::new(config),
            augment,
            samples: 0,
            skipped: SkipCounts::default(),
        }
    }

    /// Adds every object of a frame with a category; `seed` makes the
    /// frame's random draws.
    pub fn add_frame(&mut self, frame: &Frame, ann: &Annotation, index: u64, seed: u64) {
        for label in &ann.instances {
            let Some(category) = label.category else {
                self.skipped.no_category += 1;
                continue;
            };
            let mut rng = Rng::new(derive(seed, label.id as u64));
            match self
                .prep
                .prepare_pixels(frame, &ann.mask, label.id, &mut rng)
            {
                Err(Skip::EmptyMask) => self.skipped.empty_mask += 1,
                Err(Skip::TooFewPixels { .. }) => self.skipped.too_few_pixels += 1,
                Err(Skip::MaskSize { .. }) => self.skipped.no_mask += 1,
                Ok(_) => self.add_object(label, category.index() as u8, index, &mut rng),
            }
        }
    }

    fn add_object(&mut self, label: &InstanceLabel, category: u8, frame: u64, rng: &mut Rng) {
        let symmetric = label.is_symmetric();
        let mut target = Target {
            rotation: Mat3::from_rows(label.rotation),
            translation: Vec3::from_array(label.translation),
            size: Vec3::from_array(label.size),
        };
        if let Some(aug) = &self.augment {
            augment(aug, self.prep.points_mut(), &mut target, symmetric, rng);
        }
        if symmetric {
            target.rotation = canonical_symmetric(&target.rotation);
        }
        self.prep.compute_indices();
        world_coordinates(self.prep.points(), &target, &mut self.qo);
        self.world.compute(&self.qo);
        let rotation: Vec<f32> = target
            .rotation
            .m
            .iter()
            .flatten()
            .map(|&v| v as f32)
            .collect();
        let mut col = 0;
        let mut put = |bytes: &[u8]| {
            self.columns[col].extend_from_slice(bytes);
            col += 1;
        };
        put(self.prep.crop_u8());
        put(&u16_bytes(self.prep.choose()));
        put(&f32_bytes(self.prep.points().iter().flatten()));
        put(&[category]);
        put(&[symmetric as u8]);
        put(&f32_bytes(&rotation));
        put(&f32_bytes(&to_f32(target.translation)));
        put(&f32_bytes(&to_f32(target.size)));
        put(&f32_bytes(self.qo.iter().flatten()));
        put(&(frame as u32).to_le_bytes());
        put(&[label.id]);
        for idx in [self.prep.indices(), &self.world] {
            let levels = idx.levels().len();
            for l in 0..levels {
                put(&u16_bytes(idx.centroids(l)));
                for s in 0..idx.levels()[l].nsamples.len() {
                    put(&u16_bytes(idx.group(l, s)));
                }
            }
            for i in 0..levels {
                put(&u16_bytes(idx.nn_idx(i)));
                put(&f32_bytes(idx.nn_weight(i)));
            }
        }
        self.samples += 1;
    }

    /// Writes the shard's `.npy` files into `dir` and empties the buffers.
    pub fn write(&mut self, dir: &Path) -> Result<usize, DatasetError> {
        write_columns(dir, &self.fields, &mut self.columns, self.samples)?;
        Ok(std::mem::take(&mut self.samples))
    }
}

/// What a dataset worker fills, shard by shard.
trait ShardWriter: Send {
    fn add_frame(&mut self, frame: &Frame, ann: &Annotation, index: u64, seed: u64);
    fn write(&mut self, dir: &Path) -> Result<usize, DatasetError>;
    fn skipped(&self) -> &SkipCounts;
    fn skipped_mut(&mut self) -> &mut SkipCounts;
}

impl ShardWriter for SampleWriter {
    fn add_frame(&mut self, frame: &Frame, ann: &Annotation, index: u64, seed: u64) {
        SampleWriter::add_frame(self, frame, ann, index, seed);
    }
    fn write(&mut self, dir: &Path) -> Result<usize, DatasetError> {
        SampleWriter::write(self, dir)
    }
    fn skipped(&self) -> &SkipCounts {
        &self.skipped
    }
    fn skipped_mut(&mut self) -> &mut SkipCounts {
        &mut self.skipped
    }
}

/// The fields of a region dataset's samples, in manifest order.
pub fn region_fields() -> Vec<Field> {
    let s = crate::classify::CROP;
    vec![
        Field::new("rgb", "|u1", &[s, s, 3]),
        Field::new("mask", "|u1", &[s, s]),
        Field::new("geometry", "<f4", &[crate::classify::GEOMETRY]),
        Field::new("label", "|u1", &[]),
        Field::new("iou", "<f4", &[]),
        Field::new("frame", "<u4", &[]),
        Field::new("region", "|u1", &[]),
    ]
}

/// Writes one sample per tabletop region into a shard's column buffers,
/// labelled by the frame's ground truth: the category of the instance the
/// region is (mask IoU ≥ 0.5), else `other`.
pub struct RegionWriter {
    tabletop: crate::segment::tabletop::Tabletop,
    prep: crate::classify::RegionPrep,
    overlap: crate::eval::masks::Overlap,
    mask: Vec<u8>,
    regions: Vec<crate::segment::tabletop::Region>,
    fields: Vec<Field>,
    columns: Vec<Vec<u8>>,
    pub samples: usize,
    pub skipped: SkipCounts,
}

impl Default for RegionWriter {
    fn default() -> Self {
        RegionWriter::new()
    }
}

impl RegionWriter {
    pub fn new() -> RegionWriter {
        let fields = region_fields();
        RegionWriter {
            tabletop: crate::segment::tabletop::Tabletop::new(Default::default()),
            prep: crate::classify::RegionPrep::new(),
            overlap: crate::eval::masks::Overlap::default(),
            mask: Vec::new(),
            regions: Vec::new(),
            columns: vec![Vec::new(); fields.len()],
            fields,
            samples: 0,
            skipped: SkipCounts::default(),
        }
    }
}

impl ShardWriter for RegionWriter {
    fn add_frame(&mut self, frame: &Frame, ann: &Annotation, index: u64, seed: u64) {
        use crate::eval::masks::RegionTruth;
        if !ann.is_known() {
            self.skipped.no_mask += 1;
            return;
        }
        let Ok(found) = self.tabletop.find(frame, &mut self.mask) else {
            self.skipped.no_table += 1;
            return;
        };
        self.regions.clear();
        self.regions.extend_from_slice(found);
        let Some(plane) = self.tabletop.plane() else {
            return;
        };
        self.overlap.compute(&ann.mask, &self.mask);
        for region in &self.regions {
            let (label, iou) = match self.overlap.judge(region.id, ann) {
                RegionTruth::Object { category, iou, .. } => {
                    (crate::classify::class_of(category), iou)
                }
                _ => (crate::classify::OTHER, 0.0),
            };
            let mut rng = Rng::new(derive(seed, region.id as u64));
            if self
                .prep
                .prepare(frame, &self.mask, region, &plane, &mut rng)
                .is_err()
            {
                self.skipped.too_few_pixels += 1;
                continue;
            }
            let c = &mut self.columns;
            c[0].extend_from_slice(self.prep.rgb_u8());
            c[1].extend_from_slice(self.prep.mask_u8());
            c[2].extend_from_slice(&f32_bytes(self.prep.geometry()));
            c[3].push(label as u8);
            c[4].extend_from_slice(&(iou as f32).to_le_bytes());
            c[5].extend_from_slice(&(index as u32).to_le_bytes());
            c[6].push(region.id);
            self.samples += 1;
        }
    }

    fn write(&mut self, dir: &Path) -> Result<usize, DatasetError> {
        write_columns(dir, &self.fields, &mut self.columns, self.samples)?;
        Ok(std::mem::take(&mut self.samples))
    }

    fn skipped(&self) -> &SkipCounts {
        &self.skipped
    }

    fn skipped_mut(&mut self) -> &mut SkipCounts {
        &mut self.skipped
    }
}

/// Writes each field's column as `.npy` into `dir` and empties them.
fn write_columns(
    dir: &Path,
    fields: &[Field],
    columns: &mut [Vec<u8>],
    samples: usize,
) -> Result<(), DatasetError> {
    fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    for (field, column) in fields.iter().zip(columns) {
        let mut shape = vec![samples];
        shape.extend(&field.shape);
        let path = dir.join(format!("{}.npy", field.name));
        write_npy(&path, &field.dtype, &shape, column)?;
        column.clear();
    }
    Ok(())
}

fn u16_bytes(v: &[u32]) -> Vec<u8> {
    v.iter().flat_map(|&i| (i as u16).to_le_bytes()).collect()
}

fn f32_bytes<'a>(v: impl IntoIterator<Item = &'a f32>) -> Vec<u8> {
    v.into_iter().flat_map(|f| f.to_le_bytes()).collect()
}

/// numpy's `.npy` version 1.0: the magic, a header dict padded to 64
/// bytes, the data in C order.
pub fn write_npy(
    path: &Path,
    dtype: &str,
    shape: &[usize],
    data: &[u8],
) -> Result<(), DatasetError> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header =
        format!("{{'descr': '{dtype}', 'fortran_order': False, 'shape': {shape_text}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut file = fs::File::create(path).map_err(|e| DatasetError::io(path, e))?;
    let mut head = b"\x93NUMPY\x01\x00".to_vec();
    head.extend_from_slice(&(header.len() as u16).to_le_bytes());
    head.extend_from_slice(header.as_bytes());
    file.write_all(&head)
        .and_then(|()| file.write_all(data))
        .map_err(|e| DatasetError::io(path, e))
}

/// Reads an `.npy` file written by [`write_npy`]: its type, shape and data
/// bytes, checked against each other.
pub fn read_npy(path: &Path) -> Result<(String, Vec<usize>, Vec<u8>), DatasetError> {
    let bytes = fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    let bad = |what: String| DatasetError::Format {
        path: path.display().to_string(),
        what,
    };
    if bytes.len() < 10 || &bytes[..8] != b"\x93NUMPY\x01\x00" {
        return Err(bad("not an .npy version 1.0 file".into()));
    }
    let len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = bytes
        .get(10..10 + len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("truncated header".into()))?;
    let field = |key: &str| {
        let start = header.find(key).map(|i| i + key.len());
        start.map(|s| header[s..].trim_start_matches([':', ' ', '\'']))
    };
    let dtype = field("'descr'")
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| bad(format!("no descr in header {header}")))?
        .to_string();
    let shape_text = field("'shape'")
        .and_then(|s| s.strip_prefix('('))
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad(format!("no shape in header {header}")))?;
    let shape = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad(format!("shape ({shape_text}): {e}")))?;
    let item = Field::new("", &dtype, &[]).item_bytes();
    let want = shape.iter().product::<usize>() * item;
    let data = bytes[10 + len..].to_vec();
    if data.len() != want {
        return Err(bad(format!(
            "{} data bytes, the header's {dtype} {shape:?} needs {want}",
            data.len()
        )));
    }
    Ok((dtype, shape, data))
}

/// Reads and checks a dataset's manifest and every shard's files against
/// it: each field's file present, of the manifest's type and shape.
pub fn verify(dir: &Path) -> Result<Manifest, DatasetError> {
    let path = dir.join(MANIFEST);
    let text = fs::read_to_string(&path).map_err(|e| DatasetError::io(&path, e))?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| DatasetError::Format {
        path: path.display().to_string(),
        what: format!("malformed manifest: {e}"),
    })?;
    for shard in &manifest.shards {
        for field in &manifest.fields {
            let file = dir.join(&shard.dir).join(format!("{}.npy", field.name));
            let (dtype, shape, _) = read_npy(&file)?;
            let mut want = vec![shard.samples];
            want.extend(&field.shape);
            if dtype != field.dtype || shape != want {
                return Err(DatasetError::Format {
                    path: file.display().to_string(),
                    what: format!(
                        "field {}: {dtype} {shape:?}, the manifest says {} {want:?}",
                        field.name, field.dtype
                    ),
                });
            }
        }
    }
    Ok(manifest)
}

/// Where the frames of a dataset come from.
pub enum FrameSource {
    /// Scenes `derive(seed, i)` rendered in memory.
    Sim {
        config: crate::sim::SimConfig,
        seed: u64,
    },
    /// A recording with labels and masks.
    Recording(PathBuf),
    /// A REAL275 or CAMERA25 folder as the NOCS release lays it out, with
    /// its `obj_models` folder when not the release's own.
    Nocs {
        dir: PathBuf,
        models: Option<PathBuf>,
    },
}

impl FrameSource {
    /// A recording, or a NOCS folder where `dir` has no `recording.json`
    /// but NOCS frames.
    pub fn from_dir(dir: &Path, nocs_models: Option<&Path>) -> FrameSource {
        if crate::recording::NocsDataset::is_layout(dir) {
            FrameSource::Nocs {
                dir: dir.to_path_buf(),
                models: nocs_models.map(Path::to_path_buf),
            }
        } else {
            FrameSource::Recording(dir.to_path_buf())
        }
    }
}

/// Which samples a dataset holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DatasetKind {
    /// One sample per object with a category: the pose network's inputs
    /// and targets.
    Poses,
    /// One sample per tabletop region: the classifier's inputs and the
    /// class the ground truth gives the region (`crate::classify`).
    Regions,
}

impl DatasetKind {
    /// The preparation the samples are made with.
    fn prep(self, poses: &PrepConfig) -> PrepConfig {
        match self {
            DatasetKind::Poses => poses.clone(),
            DatasetKind::Regions => PrepConfig {
                n_points: crate::classify::POINTS,
                crop: crate::classify::CROP,
                levels: Vec::new(),
                rgb_mean: poses.rgb_mean,
                rgb_std: poses.rgb_std,
            },
        }
    }
}

/// What to write.
pub struct DatasetSpec {
    pub source: FrameSource,
    pub frames: u64,
    pub prep: PrepConfig,
    pub config_name: String,
    pub kind: DatasetKind,
    pub augment: Option<Augment>,
    pub out: PathBuf,
    /// Frames per shard.
    pub shard_frames: u64,
    pub threads: usize,
}

/// Writes the dataset of `spec`: shards of `shard_frames` frames, made on
/// `threads` threads (each renders or reads its own frames), then the
/// manifest. `progress` is called with each finished frame count.
pub fn write_dataset(
    spec: &DatasetSpec,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Manifest, DatasetError> {
    use std::sync::atomic::{AtomicU64, Ordering};
    use std::sync::Mutex;
    fs::create_dir_all(&spec.out).map_err(|e| DatasetError::io(&spec.out, e))?;
    let (source_name, split, frames) = match &spec.source {
        FrameSource::Sim { config, seed } => (
            format!("sim:seed={seed}"),
            config.split.name().to_string(),
            spec.frames,
        ),
        FrameSource::Recording(dir) => {
            let rec = crate::recording::Recording::open(dir).map_err(|e| DatasetError::Format {
                path: dir.display().to_string(),
                what: e.to_string(),
            })?;
            let split = rec
                .info
                .provenance
                .split
                .clone()
                .unwrap_or_else(|| "recorded".into());
            (
                dir.display().to_string(),
                split,
                spec.frames.min(rec.len() as u64),
            )
        }
        FrameSource::Nocs { dir, models } => {
            let set = open_nocs(dir, models.as_deref())?;
            (
                set.describe(),
                set.subset().to_string(),
                spec.frames.min(set.len() as u64),
            )
        }
    };
    let shard_frames = spec.shard_frames.max(1);
    let n_shards = frames.div_ceil(shard_frames);
    let next = AtomicU64::new(0);
    let done = AtomicU64::new(0);
    let results: Mutex<Vec<Option<(ShardInfo, SkipCounts)>>> =
        Mutex::new(vec![None; n_shards as usize]);
    let first_error: Mutex<Option<DatasetError>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for _ in 0..spec.threads.max(1) {
            scope.spawn(|| {
                let mut worker = match Worker::new(spec) {
                    Ok(w) => w,
                    Err(e) => {
                        keep_first(&first_error, e);
                        return;
                    }
                };
                loop {
                    let shard = next.fetch_add(1, Ordering::Relaxed);
                    if shard >= n_shards || first_error.lock().is_ok_and(|g| g.is_some()) {
                        return;
                    }
                    let range = [
                        shard * shard_frames,
                        ((shard + 1) * shard_frames).min(frames),
                    ];
                    match worker.shard(spec, shard, range, &|| {
                        progress(done.fetch_add(1, Ordering::Relaxed) + 1)
                    }) {
                        Ok(r) => {
                            if let Ok(mut g) = results.lock() {
                                g[shard as usize] = Some(r);
                            }
                        }
                        Err(e) => {
                            keep_first(&first_error, e);
                            return;
                        }
                    }
                }
            });
        }
    });
    if let Some(e) = first_error.into_inner().ok().flatten() {
        return Err(e);
    }
    let mut shards = Vec::new();
    let mut skipped = SkipCounts::default();
    for r in results
        .into_inner()
        .unwrap_or_default()
        .into_iter()
        .flatten()
    {
        skipped.add(&r.1);
        shards.push(r.0);
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        config: spec.config_name.clone(),
        n_points: spec.kind.prep(&spec.prep).n_points,
        crop: spec.kind.prep(&spec.prep).crop,
        rgb_mean: spec.prep.rgb_mean,
        rgb_std: spec.prep.rgb_std,
        source: source_name,
        split,
        frames,
        augment: spec.augment,
        samples: shards.iter().map(|s| s.samples).sum(),
        skipped,
        fields: match spec.kind {
            DatasetKind::Poses => fields(&spec.prep),
            DatasetKind::Regions => region_fields(),
        },
        shards,
    };
    let path = spec.out.join(MANIFEST);
    let text = serde_json::to_string_pretty(&manifest).map_err(|e| DatasetError::Format {
        path: path.display().to_string(),
        what: e.to_string(),
    })?;
    fs::write(&path, text + "\n").map_err(|e| DatasetError::io(&path, e))?;
    Ok(manifest)
}

fn open_nocs(
    dir: &Path,
    models: Option<&Path>,
) -> Result<crate::recording::NocsDataset, DatasetError> {
    crate::recording::NocsDataset::open(dir, models).map_err(|e| DatasetError::Format {
        path: dir.display().to_string(),
        what: e.to_string(),
    })
}

fn keep_first(slot: &std::sync::Mutex<Option<DatasetError>>, e: DatasetError) {
    if let Ok(mut g) = slot.lock() {
        g.get_or_insert(e);
    }
}

/// One thread's frame source and writer.
struct Worker {
    writer: Box<dyn ShardWriter>,
    sim: Option<crate::sim::Simulator>,
    recording: Option<crate::recording::Recording>,
    nocs: Option<crate::recording::NocsDataset>,
    frame: Frame,
    ann: Annotation,
    clean_depth: Vec<f32>,
    seed: u64,
}

impl Worker {
    fn new(spec: &DatasetSpec) -> Result<Worker, DatasetError> {
        let writer: Box<dyn ShardWriter> = match spec.kind {
            DatasetKind::Poses => Box::new(SampleWriter::new(spec.prep.clone(), spec.augment)),
            DatasetKind::Regions => Box::new(RegionWriter::new()),
        };
        Ok(match &spec.source {
            FrameSource::Sim { config, seed } => Worker {
                writer,
                sim: Some(crate::sim::Simulator::new(*config)),
                recording: None,
                nocs: None,
                frame: Frame::new(config.intrinsics),
                ann: Annotation::default(),
                clean_depth: Vec::new(),
                seed: *seed,
            },
            FrameSource::Recording(dir) => {
                let rec =
                    crate::recording::Recording::open(dir).map_err(|e| DatasetError::Format {
                        path: dir.display().to_string(),
                        what: e.to_string(),
                    })?;
                Worker {
                    writer,
                    sim: None,
                    frame: Frame::new(rec.info.intrinsics),
                    recording: Some(rec),
                    nocs: None,
                    ann: Annotation::default(),
                    clean_depth: Vec::new(),
                    seed: 0,
                }
            }
            FrameSource::Nocs { dir, models } => {
                let set = open_nocs(dir, models.as_deref())?;
                Worker {
                    writer,
                    sim: None,
                    recording: None,
                    frame: Frame::new(set.release().intrinsics()),
                    nocs: Some(set),
                    ann: Annotation::default(),
                    clean_depth: Vec::new(),
                    seed: 0,
                }
            }
        })
    }

    fn shard(
        &mut self,
        spec: &DatasetSpec,
        shard: u64,
        range: [u64; 2],
        tick: &dyn Fn(),
    ) -> Result<(ShardInfo, SkipCounts), DatasetError> {
        let before = *self.writer.skipped();
        for i in range[0]..range[1] {
            let scene_seed = derive(self.seed, i);
            if let Some(sim) = &mut self.sim {
                let scene = crate::sim::scene::layout(scene_seed, sim.config.split);
                sim.render_into(
                    &scene,
                    &mut self.frame,
                    &mut self.ann,
                    &mut self.clean_depth,
                );
            } else if let Some(rec) = &mut self.recording {
                rec.read_frame(i as u32, &mut self.frame, &mut self.ann)
                    .map_err(|e| DatasetError::Format {
                        path: rec.dir().display().to_string(),
                        what: format!("frame {i}: {e}"),
                    })?;
            } else if let Some(set) = &mut self.nocs {
                let skips = set
                    .read_frame(i as usize, &mut self.frame, &mut self.ann)
                    .map_err(|e| DatasetError::Format {
                        path: set.dir().display().to_string(),
                        what: format!("frame {i}: {e}"),
                    })?;
                let skipped = self.writer.skipped_mut();
                skipped.no_category += skips.distractors;
                skipped.no_pose += skips.unaligned;
            }
            self.writer
                .add_frame(&self.frame, &self.ann, i, derive(scene_seed, 0xDA7A));
            tick();
        }
        let dir = format!("shard-{shard:05}");
        let samples = self.writer.write(&spec.out.join(&dir))?;
        let after = *self.writer.skipped();
        Ok((
            ShardInfo {
                dir,
                samples,
                frames: range,
            },
            SkipCounts {
                no_category: after.no_category - before.no_category,
                empty_mask: after.empty_mask - before.empty_mask,
                too_few_pixels: after.too_few_pixels - before.too_few_pixels,
                no_mask: after.no_mask - before.no_mask,
                no_table: after.no_table - before.no_table,
                no_pose: after.no_pose - before.no_pose,
            },
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonicalisation_is_idempotent_and_keeps_y() {
        let r = Mat3::rot_y(0.7) * Mat3::rot_x(0.3) * Mat3::rot_z(-1.1);
        let c = canonical_symmetric(&r);
        let cc = canonical_symmetric(&c);
        for i in 0..3 {
            for j in 0..3 {
                assert!((c.m[i][j] - cc.m[i][j]).abs() < 1e-12);
            }
        }
        let (y0, y1) = (r.col(1), c.col(1));
        assert!((y0 - y1).norm() < 1e-12);
        assert!((c.det() - 1.0).abs() < 1e-12 && c.orthonormality_error() < 1e-12);
        // Canonical: the rotation about y that remains makes a = R00 + R22
        // its largest, b = R02 − R20 zero.
        assert!((c.m[0][2] - c.m[2][0]).abs() < 1e-12);
    }

    #[test]
    fn npy_round_trip_and_truncation() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("a.npy");
        let data: Vec<u8> = (0..24u8).collect();
        write_npy(&path, "<u2", &[3, 4], &data).expect("write");
        let (dtype, shape, back) = read_npy(&path).expect("read");
        assert_eq!((dtype.as_str(), shape, back), ("<u2", vec![3, 4], data));
        let bytes = fs::read(&path).expect("read");
        fs::write(&path, &bytes[..bytes.len() - 1]).expect("truncate");
        let msg = read_npy(&path).expect_err("truncated").to_string();
        assert!(
            msg.contains("a.npy") && msg.contains("23 data bytes"),
            "{msg}"
        );
    }
}
