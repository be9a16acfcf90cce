//! Per-object input preparation: one frame, one instance mask, and out come
//! the network's inputs for that object (docs/MODEL.md, "Inputs"; the
//! rules of ../shared/design/ISTNET.md).
//!
//! This is the only implementation: the runtime runs it before the
//! network, and `istnet dataset` runs it to write training samples, so
//! training sees exactly what inference sees. `training/prep.py` is its
//! independent restatement in numpy, and the tests compare the two.
//!
//! The steps, for an instance of mask value `id`:
//!
//! 1. **Window**: the mask's bounding box `y1, x1, y2, x2` (exclusive
//!    ends), a square of side `(max(y2 − y1, x2 − x1) / 40 + 1) · 40`
//!    capped at 440 px (and at the image), centred on
//!    `((y1 + y2) / 2, (x1 + x2) / 2)` and shifted to stay in the image.
//! 2. **Choose**: the window's pixels (row-major, flat index `k`) in the
//!    mask with depth > 0. More than N of them: N drawn without
//!    replacement (a partial Fisher–Yates shuffle with the object's
//!    [`Rng`]), in ascending order. Fewer: all of them, then the rest
//!    drawn with replacement. 16 or fewer: the object is skipped.
//! 3. **Points**: each chosen pixel back-projected, `z = depth / 1000`,
//!    `x = (col − cx) · z / fx`, `y = (row − cy) · z / fy` in f64, stored
//!    as f32.
//! 4. **Crop**: the window resized to S x S, bilinear with pixel centres
//!    at half-integers (source `(i + ½) · win / S − ½`, clamped at 0),
//!    computed in f64 and rounded to u8; then ImageNet-normalised,
//!    `(v / 255 − mean) / std` in f32, channels first.
//! 5. **Choose in the crop**: `floor(row · r) · S + floor(col · r)` with
//!    `r = S / win` (f64).
//! 6. **PointNet++ indices** of the centred points ([`PointNetIndices`]):
//!    the centre is the f64 mean of the points, summed in order, as f32.
//!
//! Every buffer is sized when a [`Prep`] is made: preparing an object
//! allocates nothing.

use crate::frame::Frame;
use crate::sim::rng::Rng;

/// Largest crop window side, pixels.
pub const MAX_WINDOW: usize = 440;

/// Objects with this many valid pixels or fewer are skipped.
pub const MIN_PIXELS: usize = 16;

/// Window sides are multiples of this, pixels.
const WINDOW_STEP: usize = 40;

/// One PointNet++ set-abstraction level: `npoint` centroids, one ball
/// query per (radius, neighbours) scale.
#[derive(Clone, Debug, PartialEq)]
pub struct Level {
    pub npoint: usize,
    /// Ball radii, metres (or world units for the world-space enhancer).
    pub radii: Vec<f64>,
    pub nsamples: Vec<usize>,
}

/// What a [`Prep`] makes: N points, an S x S crop, the PointNet++ levels
/// and the colour normalisation. A model's metadata names all of them.
#[derive(Clone, Debug, PartialEq)]
pub struct PrepConfig {
    pub n_points: usize,
    pub crop: usize,
    pub levels: Vec<Level>,
    pub rgb_mean: [f32; 3],
    pub rgb_std: [f32; 3],
}

/// ImageNet's colour statistics, RGB.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

fn levels(npoints: [usize; 4], radii: [[f64; 2]; 4]) -> Vec<Level> {
    npoints
        .iter()
        .zip(radii)
        .map(|(&npoint, r)| Level {
            npoint,
            radii: r.to_vec(),
            nsamples: vec![16, 32],
        })
        .collect()
}

/// The camera-space point extractor's radii (both configurations).
pub const CAMERA_RADII: [[f64; 2]; 4] = [[0.01, 0.02], [0.02, 0.04], [0.04, 0.08], [0.08, 0.16]];

/// The world-space enhancer's radii (training only).
pub const WORLD_RADII: [[f64; 2]; 4] = [[0.05, 0.10], [0.10, 0.20], [0.20, 0.30], [0.30, 0.40]];

impl PrepConfig {
    /// The `edge` configuration of training/config.py.
    pub fn edge() -> PrepConfig {
        PrepConfig {
            n_points: 512,
            crop: 96,
            levels: levels([256, 128, 64, 32], CAMERA_RADII),
            rgb_mean: IMAGENET_MEAN,
            rgb_std: IMAGENET_STD,
        }
    }

    /// The `paper` configuration of training/config.py.
    pub fn paper() -> PrepConfig {
        PrepConfig {
            n_points: 1024,
            crop: 192,
            levels: levels([512, 256, 128, 64], CAMERA_RADII),
            rgb_mean: IMAGENET_MEAN,
            rgb_std: IMAGENET_STD,
        }
    }

    /// The configuration by name (`edge`, `paper`).
    pub fn named(name: &str) -> Option<PrepConfig> {
        match name {
            "edge" => Some(PrepConfig::edge()),
            "paper" => Some(PrepConfig::paper()),
            _ => None,
        }
    }

    /// The same levels with other radii (the world-space enhancer's).
    pub fn with_radii(&self, radii: &[[f64; 2]]) -> Vec<Level> {
        self.levels
            .iter()
            .zip(radii)
            .map(|(l, r)| Level {
                radii: r.to_vec(),
                ..l.clone()
            })
            .collect()
    }

    /// Checks the sizes fit together: points and crop above zero, each
    /// level no larger than the one before, radii and neighbour counts
    /// paired and positive.
    pub fn validate(&self) -> Result<(), String> {
        if self.n_points == 0 || self.crop == 0 {
            return Err(format!(
                "n_points {} and crop {} must be above zero",
                self.n_points, self.crop
            ));
        }
        validate_levels(self.n_points, &self.levels)
    }
}

fn validate_levels(n: usize, levels: &[Level]) -> Result<(), String> {
    let mut previous = n;
    for (l, level) in levels.iter().enumerate() {
        if level.npoint == 0 || level.npoint > previous {
            return Err(format!(
                "level {l}: {} centroids from {previous} points",
                level.npoint
            ));
        }
        if level.radii.len() != level.nsamples.len() || level.radii.is_empty() {
            return Err(format!(
                "level {l}: {} radii for {} neighbour counts",
                level.radii.len(),
                level.nsamples.len()
            ));
        }
        if level.radii.iter().any(|r| !(r.is_finite() && *r > 0.0)) || level.nsamples.contains(&0) {
            return Err(format!(
                "level {l}: radii and neighbour counts must be positive"
            ));
        }
        previous = level.npoint;
    }
    Ok(())
}

/// Why an object gave no inputs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Skip {
    /// No pixel of the image carries the instance's mask value.
    EmptyMask,
    /// Too few mask pixels with depth in the window (at most
    /// [`MIN_PIXELS`]).
    TooFewPixels { valid: usize },
    /// A mask of another size than the frame.
    MaskSize { len: usize, pixels: usize },
}

impl core::fmt::Display for Skip {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Skip::EmptyMask => write!(f, "empty mask"),
            Skip::TooFewPixels { valid } => {
                write!(f, "{valid} mask pixels with depth, {} or fewer", MIN_PIXELS)
            }
            Skip::MaskSize { len, pixels } => {
                write!(f, "a mask of {len} values for a frame of {pixels} pixels")
            }
        }
    }
}

/// The crop window in image pixels: rows `top..top + side`, columns
/// `left..left + side`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub top: usize,
    pub left: usize,
    pub side: usize,
}

impl Window {
    /// The window of a bounding box (exclusive ends) in a `width x height`
    /// image.
    pub fn around(
        y1: usize,
        x1: usize,
        y2: usize,
        x2: usize,
        width: usize,
        height: usize,
    ) -> Window {
        let extent = (y2 - y1).max(x2 - x1);
        let side = ((extent / WINDOW_STEP + 1) * WINDOW_STEP)
            .min(MAX_WINDOW)
            .min(width)
            .min(height);
        let half = side / 2;
        let place = |centre: usize, limit: usize| {
            // The window's first pixel: centred, then moved inside [0, limit).
            let start = centre as i64 - half as i64;
            start.clamp(0, (limit - side) as i64) as usize
        };
        Window {
            top: place((y1 + y2) / 2, height),
            left: place((x1 + x2) / 2, width),
            side,
        }
    }
}

/// Farthest point sampling, ball query and three-nearest-neighbour
/// interpolation indices for one cloud (docs/MODEL.md, "PointNet++ indices
/// are inputs"), computed in f32 in the order of training/prep.py.
#[derive(Clone, Debug)]
pub struct PointNetIndices {
    levels: Vec<Level>,
    /// Per level: the centroids, indices into the level before (level 0:
    /// the input points).
    centroids: Vec<Vec<u32>>,
    /// Per level, per scale: `npoint x nsample` neighbour indices.
    groups: Vec<Vec<Vec<u32>>>,
    /// Per propagation step i: for each point of level i, its three
    /// nearest points of level i + 1 and their weights.
    nn_idx: Vec<Vec<u32>>,
    nn_weight: Vec<Vec<f32>>,
    /// Per level (0 = input): the points, structure of arrays.
    xs: Vec<Vec<f32>>,
    ys: Vec<Vec<f32>>,
    zs: Vec<Vec<f32>>,
    /// Farthest point sampling's distances to the chosen points.
    distance: Vec<f32>,
    /// One point's squared distances to a cloud.
    near: Vec<f32>,
}

impl PointNetIndices {
    /// Buffers for clouds of `n` points.
    ///
    /// Panics when the levels do not fit `n` ([`PrepConfig::validate`]).
    pub fn new(n: usize, levels: &[Level]) -> PointNetIndices {
        if let Err(e) = validate_levels(n, levels) {
            panic!("PointNet++ levels: {e}");
        }
        let sizes: Vec<usize> = core::iter::once(n)
            .chain(levels.iter().map(|l| l.npoint))
            .collect();
        PointNetIndices {
            levels: levels.to_vec(),
            centroids: levels.iter().map(|l| vec![0; l.npoint]).collect(),
            groups: levels
                .iter()
                .map(|l| l.nsamples.iter().map(|&k| vec![0; l.npoint * k]).collect())
                .collect(),
            nn_idx: sizes[..levels.len()]
                .iter()
                .map(|&m| vec![0; m * 3])
                .collect(),
            nn_weight: sizes[..levels.len()]
                .iter()
                .map(|&m| vec![0.0; m * 3])
                .collect(),
            xs: sizes.iter().map(|&m| vec![0.0; m]).collect(),
            ys: sizes.iter().map(|&m| vec![0.0; m]).collect(),
            zs: sizes.iter().map(|&m| vec![0.0; m]).collect(),
            distance: vec![0.0; n],
            near: vec![0.0; n],
        }
    }

    pub fn levels(&self) -> &[Level] {
        &self.levels
    }

    /// Number of points of a cloud.
    pub fn n_points(&self) -> usize {
        self.xs[0].len()
    }

    /// Computes every index for the cloud `points` (as many points as
    /// [`n_points`](Self::n_points); panics otherwise).
    pub fn compute(&mut self, points: &[[f32; 3]]) {
        assert_eq!(points.len(), self.n_points(), "cloud size");
        for (i, p) in points.iter().enumerate() {
            self.xs[0][i] = p[0];
            self.ys[0][i] = p[1];
            self.zs[0][i] = p[2];
        }
        for l in 0..self.levels.len() {
            self.sample_level(l);
        }
        for i in 0..self.levels.len() {
            self.three_nn(i);
        }
    }

    /// Level `l`'s centroids by farthest point sampling of level `l`'s
    /// input (the points of level `l`, 0 = the cloud), each centroid's
    /// groups by ball query on the same distances, and the centroids'
    /// coordinates as level `l + 1`.
    fn sample_level(&mut self, l: usize) {
        let (head, tail) = self.xs.split_at_mut(l + 1);
        let (xs, new_xs) = (&head[l], &mut tail[0]);
        let (head, tail) = self.ys.split_at_mut(l + 1);
        let (ys, new_ys) = (&head[l], &mut tail[0]);
        let (head, tail) = self.zs.split_at_mut(l + 1);
        let (zs, new_zs) = (&head[l], &mut tail[0]);
        let n = xs.len();
        let distance = &mut self.distance[..n];
        let near = &mut self.near[..n];
        distance.fill(1e10);
        let centroids = &mut self.centroids[l];
        let level = &self.levels[l];
        let mut far = 0usize;
        for (m, centroid) in centroids.iter_mut().enumerate() {
            *centroid = far as u32;
            let (cx, cy, cz) = (xs[far], ys[far], zs[far]);
            new_xs[m] = cx;
            new_ys[m] = cy;
            new_zs[m] = cz;
            squared_distances(xs, ys, zs, (cx, cy, cz), near);
            // The same distances make the centroid's groups.
            for (s, (&radius, &k)) in level.radii.iter().zip(&level.nsamples).enumerate() {
                ball_query(
                    near,
                    (radius * radius) as f32,
                    &mut self.groups[l][s][m * k..(m + 1) * k],
                );
            }
            for (d, &e) in distance.iter_mut().zip(near.iter()) {
                if e < *d {
                    *d = e;
                }
            }
            // The first of the largest: argmax's rule.
            let best = largest(distance);
            far = distance.iter().position(|&d| d == best).unwrap_or(0);
        }
    }

    /// Step `i`: the three nearest points of level `i + 1` for each point
    /// of level `i`, lower index first among equals, and their weights
    /// `1 / (d + 1e-8)` normalised to sum 1.
    fn three_nn(&mut self, i: usize) {
        let (xs, ys, zs) = (&self.xs[i], &self.ys[i], &self.zs[i]);
        let (kx, ky, kz) = (&self.xs[i + 1], &self.ys[i + 1], &self.zs[i + 1]);
        let (idx, weight) = (&mut self.nn_idx[i], &mut self.nn_weight[i]);
        let near = &mut self.near[..kx.len()];
        for p in 0..xs.len() {
            squared_distances(kx, ky, kz, (xs[p], ys[p], zs[p]), near);
            let mut best = [(f32::INFINITY, 0u32); 3];
            for (c, chunk) in near.chunks(LANES).enumerate() {
                if !any_below(chunk, best[2].0) {
                    continue;
                }
                for (j, &d) in chunk.iter().enumerate() {
                    if d >= best[2].0 {
                        continue;
                    }
                    let entry = (d, (c * LANES + j) as u32);
                    if d < best[0].0 {
                        best = [entry, best[0], best[1]];
                    } else if d < best[1].0 {
                        best = [best[0], entry, best[1]];
                    } else {
                        best[2] = entry;
                    }
                }
            }
            let recip = best.map(|(d, _)| 1.0 / (d.max(0.0).sqrt() + 1e-8));
            let sum = recip[0] + recip[1] + recip[2];
            for j in 0..3 {
                idx[p * 3 + j] = best[j].1;
                weight[p * 3 + j] = recip[j] / sum;
            }
        }
    }

    /// Level `l`'s centroids (indices into level `l − 1`'s points).
    pub fn centroids(&self, l: usize) -> &[u32] {
        &self.centroids[l]
    }

    /// Level `l`'s scale `s` groups, `npoint x nsample` row-major.
    pub fn group(&self, l: usize, s: usize) -> &[u32] {
        &self.groups[l][s]
    }

    /// Propagation step `i`'s neighbours, `N_i x 3` row-major.
    pub fn nn_idx(&self, i: usize) -> &[u32] {
        &self.nn_idx[i]
    }

    /// Propagation step `i`'s weights, `N_i x 3` row-major.
    pub fn nn_weight(&self, i: usize) -> &[f32] {
        &self.nn_weight[i]
    }
}

/// `out[j] = (x_j − c_x)² + (y_j − c_y)² + (z_j − c_z)²` in f32, summed in
/// that order (the sign of each difference does not change its square).
fn squared_distances(xs: &[f32], ys: &[f32], zs: &[f32], c: (f32, f32, f32), out: &mut [f32]) {
    for (((d, &x), &y), &z) in out.iter_mut().zip(xs).zip(ys).zip(zs) {
        let (dx, dy, dz) = (x - c.0, y - c.1, z - c.2);
        *d = dx * dx + dy * dy + dz * dz;
    }
}

/// The first `out.len()` indices whose distance is below `limit`, in
/// order, the rest filled with the first (a centroid is one of the points,
/// at distance 0 from itself, so one is always found).
fn ball_query(near: &[f32], limit: f32, out: &mut [u32]) {
    let k = out.len();
    let mut found = 0;
    'scan: for (c, chunk) in near.chunks(LANES).enumerate() {
        if !any_below(chunk, limit) {
            continue;
        }
        for (j, &d) in chunk.iter().enumerate() {
            if d < limit {
                out[found] = (c * LANES + j) as u32;
                found += 1;
                if found == k {
                    break 'scan;
                }
            }
        }
    }
    let first = out[0];
    out[found..].fill(first);
}

/// Distances scanned at once: a chunk with none below a limit is skipped
/// after one vector comparison.
const LANES: usize = 16;

/// Whether any of `chunk` is below `limit` (no early exit, so it
/// vectorises).
fn any_below(chunk: &[f32], limit: f32) -> bool {
    chunk.iter().map(|&d| (d < limit) as u32).sum::<u32>() > 0
}

/// The largest of `values` (none of them NaN), by eight running maxima
/// the compiler keeps in vector registers.
fn largest(values: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let mut chunks = values.chunks_exact(8);
    for chunk in &mut chunks {
        for (l, &v) in lanes.iter_mut().zip(chunk) {
            *l = if v > *l { v } else { *l };
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .fold(f32::NEG_INFINITY, |a, &v| a.max(v));
    lanes.iter().fold(tail, |a, &v| a.max(v))
}

/// The f64 mean of `points`, summed in order, as f32.
pub fn centre(points: &[[f32; 3]]) -> [f32; 3] {
    let mut sum = [0.0f64; 3];
    for p in points {
        for (s, &v) in sum.iter_mut().zip(p) {
            *s += v as f64;
        }
    }
    let n = points.len().max(1) as f64;
    sum.map(|s| (s / n) as f32)
}

/// Prepares objects of one configuration into buffers it keeps.
#[derive(Clone, Debug)]
pub struct Prep {
    config: PrepConfig,
    window: Window,
    /// Valid window pixels (flat indices), then the chosen ones.
    valid: Vec<u32>,
    choose_window: Vec<u32>,
    choose: Vec<u32>,
    points: Vec<[f32; 3]>,
    centred: Vec<[f32; 3]>,
    crop_u8: Vec<u8>,
    rgb: Vec<f32>,
    taps: Vec<Tap>,
    indices: PointNetIndices,
}

/// One output coordinate's bilinear taps.
#[derive(Clone, Copy, Debug, Default)]
struct Tap {
    i0: usize,
    i1: usize,
    frac: f64,
}

impl Prep {
    /// Panics when the configuration is not valid ([`PrepConfig::validate`]).
    pub fn new(config: PrepConfig) -> Prep {
        if let Err(e) = config.validate() {
            panic!("prep configuration: {e}");
        }
        let (n, s) = (config.n_points, config.crop);
        Prep {
            window: Window {
                top: 0,
                left: 0,
                side: 0,
            },
            valid: Vec::with_capacity(MAX_WINDOW * MAX_WINDOW),
            choose_window: vec![0; n],
            choose: vec![0; n],
            points: vec![[0.0; 3]; n],
            centred: vec![[0.0; 3]; n],
            crop_u8: vec![0; s * s * 3],
            rgb: vec![0.0; 3 * s * s],
            taps: vec![Tap::default(); s],
            indices: PointNetIndices::new(n, &config.levels),
            config,
        }
    }

    pub fn config(&self) -> &PrepConfig {
        &self.config
    }

    /// Everything for instance `id` of `mask` (one byte a pixel, the
    /// frame's size), with `rng` drawing the sampled pixels.
    pub fn prepare(
        &mut self,
        frame: &Frame,
        mask: &[u8],
        id: u8,
        rng: &mut Rng,
    ) -> Result<Window, Skip> {
        let window = self.prepare_pixels(frame, mask, id, rng)?;
        self.compute_indices();
        Ok(window)
    }

    /// Steps 1 to 5: window, choose, points, crop. The points may be
    /// changed ([`points_mut`](Self::points_mut), the training
    /// augmentations) before [`compute_indices`](Self::compute_indices).
    pub fn prepare_pixels(
        &mut self,
        frame: &Frame,
        mask: &[u8],
        id: u8,
        rng: &mut Rng,
    ) -> Result<Window, Skip> {
        let (w, h) = (frame.width() as usize, frame.height() as usize);
        if mask.len() != w * h || frame.depth_mm.len() != w * h || frame.rgb.len() != 3 * w * h {
            return Err(Skip::MaskSize {
                len: mask.len(),
                pixels: w * h,
            });
        }
        let window = mask_window(mask, id, w, h).ok_or(Skip::EmptyMask)?;
        self.window = window;
        self.collect_valid(frame, mask, id);
        if self.valid.len() <= MIN_PIXELS {
            return Err(Skip::TooFewPixels {
                valid: self.valid.len(),
            });
        }
        self.sample(rng);
        self.back_project(frame);
        self.resize(frame);
        self.normalise();
        Ok(window)
    }

    fn collect_valid(&mut self, frame: &Frame, mask: &[u8], id: u8) {
        let Window { top, left, side } = self.window;
        let w = frame.width() as usize;
        self.valid.clear();
        for r in 0..side {
            let row = (top + r) * w + left;
            let (m, d) = (&mask[row..row + side], &frame.depth_mm[row..row + side]);
            for c in 0..side {
                if m[c] == id && d[c] > 0 {
                    self.valid.push((r * side + c) as u32);
                }
            }
        }
    }

    fn sample(&mut self, rng: &mut Rng) {
        let n = self.config.n_points;
        let count = self.valid.len();
        if count >= n {
            for i in 0..n {
                let j = i + rng.index(count - i);
                self.valid.swap(i, j);
            }
            let chosen = &mut self.valid[..n];
            chosen.sort_unstable();
            self.choose_window.copy_from_slice(chosen);
        } else {
            self.choose_window[..count].copy_from_slice(&self.valid);
            for i in count..n {
                self.choose_window[i] = self.valid[rng.index(count)];
            }
        }
        let s = self.config.crop;
        let side = self.window.side;
        let ratio = s as f64 / side as f64;
        for (c, &k) in self.choose.iter_mut().zip(&self.choose_window) {
            let (row, col) = ((k as usize / side) as f64, (k as usize % side) as f64);
            *c = ((row * ratio).floor() as usize * s + (col * ratio).floor() as usize) as u32;
        }
    }

    fn back_project(&mut self, frame: &Frame) {
        let Window { top, left, side } = self.window;
        let k = &frame.intrinsics;
        let w = frame.width() as usize;
        for (p, &i) in self.points.iter_mut().zip(&self.choose_window) {
            let (row, col) = (top + i as usize / side, left + i as usize % side);
            let z = frame.depth_mm[row * w + col] as f64 / 1000.0;
            let x = (col as f64 - k.cx) * z / k.fx;
            let y = (row as f64 - k.cy) * z / k.fy;
            *p = [x as f32, y as f32, z as f32];
        }
    }

    fn resize(&mut self, frame: &Frame) {
        let Window { top, left, side } = self.window;
        let s = self.config.crop;
        let scale = side as f64 / s as f64;
        for (i, tap) in self.taps.iter_mut().enumerate() {
            let src = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(side - 1);
            *tap = Tap {
                i0,
                i1: (i0 + 1).min(side - 1),
                frac: src - i0 as f64,
            };
        }
        let w = frame.width() as usize;
        let px =
            |r: usize, c: usize, ch: usize| frame.rgb[((top + r) * w + left + c) * 3 + ch] as f64;
        for (y, ty) in self.taps.iter().enumerate() {
            for (x, tx) in self.taps.iter().enumerate() {
                for ch in 0..3 {
                    let upper =
                        (1.0 - tx.frac) * px(ty.i0, tx.i0, ch) + tx.frac * px(ty.i0, tx.i1, ch);
                    let lower =
                        (1.0 - tx.frac) * px(ty.i1, tx.i0, ch) + tx.frac * px(ty.i1, tx.i1, ch);
                    let v = (1.0 - ty.frac) * upper + ty.frac * lower;
                    // Rounded half up: v + ½ is not negative, so the cast's
                    // truncation is its floor.
                    self.crop_u8[(y * s + x) * 3 + ch] = (v.clamp(0.0, 255.0) + 0.5) as u8;
                }
            }
        }
    }

    fn normalise(&mut self) {
        let plane = self.config.crop * self.config.crop;
        for ch in 0..3 {
            let (mean, std) = (self.config.rgb_mean[ch], self.config.rgb_std[ch]);
            let out = &mut self.rgb[ch * plane..(ch + 1) * plane];
            for (o, px) in out.iter_mut().zip(self.crop_u8.chunks_exact(3)) {
                *o = (px[ch] as f32 / 255.0 - mean) / std;
            }
        }
    }

    /// Step 6: the PointNet++ indices of the current points, centred.
    pub fn compute_indices(&mut self) {
        let c = centre(&self.points);
        for (d, p) in self.centred.iter_mut().zip(&self.points) {
            *d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
        }
        self.indices.compute(&self.centred);
    }

    /// The window of the last prepared object.
    pub fn window(&self) -> Window {
        self.window
    }

    /// `choose`: N pixel indices into the S x S crop.
    pub fn choose(&self) -> &[u32] {
        &self.choose
    }

    /// The chosen pixels as flat indices into the window (row-major).
    pub fn choose_window(&self) -> &[u32] {
        &self.choose_window
    }

    /// N points, metres, camera frame.
    pub fn points(&self) -> &[[f32; 3]] {
        &self.points
    }

    /// The points, for changes before [`compute_indices`](Self::compute_indices).
    pub fn points_mut(&mut self) -> &mut [[f32; 3]] {
        &mut self.points
    }

    /// The S x S crop, RGB8, row-major, before normalisation.
    pub fn crop_u8(&self) -> &[u8] {
        &self.crop_u8
    }

    /// The normalised crop, 3 x S x S (channels first).
    pub fn rgb(&self) -> &[f32] {
        &self.rgb
    }

    pub fn indices(&self) -> &PointNetIndices {
        &self.indices
    }
}

/// The crop window of instance `id`, from its bounding box; `None` when no
/// pixel has that value.
fn mask_window(mask: &[u8], id: u8, w: usize, h: usize) -> Option<Window> {
    let (mut y1, mut x1, mut y2, mut x2) = (usize::MAX, usize::MAX, 0, 0);
    for (r, row) in mask.chunks_exact(w).enumerate() {
        // Most rows hold none of the instance: one vector comparison per
        // 32 pixels finds that.
        if !row
            .chunks(32)
            .any(|c| c.iter().fold(false, |a, &m| a | (m == id)))
        {
            continue;
        }
        let first = row.iter().position(|&m| m == id).unwrap_or(0);
        let last = row.iter().rposition(|&m| m == id).unwrap_or(first);
        y1 = y1.min(r);
        y2 = r + 1;
        x1 = x1.min(first);
        x2 = x2.max(last + 1);
    }
    (y1 != usize::MAX).then(|| Window::around(y1, x1, y2, x2, w, h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_rule_at_the_borders_and_the_cap() {
        // 50 x 30 box: side (50 / 40 + 1) * 40 = 80, centred.
        let w = Window::around(100, 200, 150, 230, 640, 480);
        assert_eq!(
            w,
            Window {
                top: 85,
                left: 175,
                side: 80
            }
        );
        // At the top-left corner: shifted inside.
        let w = Window::around(0, 0, 10, 10, 640, 480);
        assert_eq!(
            w,
            Window {
                top: 0,
                left: 0,
                side: 40
            }
        );
        // At the bottom-right corner.
        let w = Window::around(470, 630, 480, 640, 640, 480);
        assert_eq!(
            w,
            Window {
                top: 440,
                left: 600,
                side: 40
            }
        );
        // Larger than the cap: 440, kept inside.
        let w = Window::around(0, 0, 480, 640, 640, 480);
        assert_eq!(
            w,
            Window {
                top: 20,
                left: 100,
                side: 440
            }
        );
        // Exactly 40: the next step up (the rule's `+ 1`).
        assert_eq!(Window::around(0, 0, 40, 40, 640, 480).side, 80);
    }

    #[test]
    fn farthest_point_sampling_on_a_line() {
        // Points 0, 1, ..., 9 on x (exact in f32): start at 0, then 9, then
        // 4 or 5, equally far: 4, the first.
        let levels = vec![Level {
            npoint: 3,
            radii: vec![1.5],
            nsamples: vec![4],
        }];
        let mut idx = PointNetIndices::new(10, &levels);
        let pts: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        idx.compute(&pts);
        assert_eq!(idx.centroids(0), &[0, 9, 4]);
        // Around point 0: 0 and 1 within 1.5, padded with 0.
        assert_eq!(&idx.group(0, 0)[..4], &[0, 1, 0, 0]);
        // Point 2's nearest centroids: points 0 and 4 (2 away; the lower
        // index first), then 9.
        assert_eq!(&idx.nn_idx(0)[6..9], &[0, 2, 1]);
        let w = &idx.nn_weight(0)[6..9];
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((w[0] - w[1]).abs() < 1e-6 && w[2] < w[0]);
    }

    fn frame_with_box(depth: u16) -> (Frame, Vec<u8>) {
        let k = crate::frame::Intrinsics::REAL275;
        let mut frame = Frame::new(k);
        let mut mask = vec![255u8; k.pixel_count()];
        for r in 200..260 {
            for c in 300..340 {
                let i = r * 640 + c;
                mask[i] = 3;
                frame.depth_mm[i] = depth;
                frame.rgb[i * 3] = 200;
            }
        }
        (frame, mask)
    }

    #[test]
    fn prepares_a_box_and_skips_empty_or_depthless_masks() {
        let (frame, mask) = frame_with_box(800);
        let mut prep = Prep::new(PrepConfig::edge());
        let mut rng = Rng::new(1);
        let w = prep.prepare(&frame, &mask, 3, &mut rng).expect("a box");
        assert_eq!(w.side, 80);
        // 2400 valid pixels: 512 distinct, ascending.
        assert!(prep.choose_window().windows(2).all(|p| p[0] < p[1]));
        assert!(prep.points().iter().all(|p| (p[2] - 0.8).abs() < 1e-6));
        assert_eq!(
            prep.prepare(&frame, &mask, 4, &mut rng),
            Err(Skip::EmptyMask)
        );
        let (frame, mask) = frame_with_box(0);
        assert_eq!(
            prep.prepare(&frame, &mask, 3, &mut rng),
            Err(Skip::TooFewPixels { valid: 0 })
        );
    }

    #[test]
    fn fewer_pixels_than_points_are_all_kept_then_drawn_again() {
        let (frame, mut mask) = frame_with_box(700);
        // Keep 5 x 10 = 50 pixels of the instance.
        for (i, m) in mask.iter_mut().enumerate() {
            let (r, c) = (i / 640, i % 640);
            if !(200..205).contains(&r) || !(300..310).contains(&c) {
                *m = 255;
            }
        }
        let mut prep = Prep::new(PrepConfig::edge());
        prep.prepare(&frame, &mask, 3, &mut Rng::new(2))
            .expect("50 pixels");
        let chosen = prep.choose_window();
        let mut distinct: Vec<u32> = chosen.to_vec();
        distinct.sort_unstable();
        distinct.dedup();
        assert_eq!(distinct.len(), 50);
        assert_eq!(&distinct[..], &chosen[..50]);
    }
}
