//! The support plane and what stands on it: object regions from the depth
//! image and intrinsics alone, for cameras that carry no masks.
//!
//! 1. **Plane**: RANSAC over a subsampled point cloud (seeded per frame),
//!    refined by least squares on its inliers. Its normal is turned towards
//!    the camera and must lie within `max_tilt_deg` of the camera's up
//!    (image −y): the camera is not upside down, and a plane facing it
//!    square (a wall ahead, or a table seen exactly from above) is not
//!    taken for the table. A plane
//!    holding less than `min_plane_fraction` of the sampled depth is no
//!    table ([`NoTable`]), reported rather than guessed.
//! 2. **Table**: the convex hull of the inliers in the plane's coordinates.
//!    Objects occlude the table, but they stand inside its outline.
//! 3. **Candidates**: pixels between `min_height_m` and `max_height_m`
//!    above the plane (the lower bound grows with the sensor noise) whose
//!    foot on the plane lies on the table (walls and the room do not).
//! 4. **Regions**: 4-connected candidates whose depths are continuous, the
//!    allowed step growing with depth as the noise does; a depth step
//!    larger than that splits touching objects. Regions smaller than
//!    `min_pixels` are dropped; pixels without depth on a region's rim are
//!    taken in, `rim_fill` pixels deep.
//!
//! The mask holds region ids 1, 2, ... in raster order of their first
//! pixel, [`BACKGROUND`] elsewhere. Every buffer is sized by the first
//! frame and reused: a frame of the same size allocates nothing.

use crate::annotation::BACKGROUND;
use crate::frame::Frame;
use crate::math::Vec3;
use crate::sim::rng::{derive, Rng};

/// The segmenter's parameters (defaults for a VGA depth camera at table
/// range, with the sensor noise of a RealSense D435).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TabletopConfig {
    /// Every `stride`-th pixel of every `stride`-th row is sampled for the
    /// plane.
    pub stride: usize,
    /// RANSAC hypotheses, each scored on at most `score_points` samples.
    pub ransac_iterations: usize,
    pub score_points: usize,
    /// Inlier distance from the plane: this plus `plane_sigmas` noise
    /// deviations.
    pub plane_tolerance_m: f64,
    pub plane_sigmas: f64,
    /// The plane must hold this fraction of the sampled depth.
    pub min_plane_fraction: f64,
    /// Largest angle between the plane's normal and the camera's up.
    pub max_tilt_deg: f64,
    /// Heights above the plane that are objects: from `min_height_m` plus
    /// `height_sigmas` noise deviations up to `max_height_m`.
    pub min_height_m: f64,
    pub height_sigmas: f64,
    pub max_height_m: f64,
    /// How far beyond the table's outline a foot may lie.
    pub table_margin_m: f64,
    /// Depth noise `base + quadratic · z²` (metres), as in the sensor model.
    pub noise_base_m: f64,
    pub noise_quadratic: f64,
    /// Largest depth step between neighbours of one region: this plus
    /// `continuity_per_m · z` plus three deviations of the difference.
    pub continuity_m: f64,
    pub continuity_per_m: f64,
    /// Neighbours whose feet on the plane are this close join one region
    /// whatever their depth step.
    pub foot_gap_m: f64,
    /// Runs of up to this many pixels without depth are stepped over
    /// when growing, and filled when a region lies on both sides.
    pub bridge_px: usize,
    /// Regions with fewer pixels are dropped.
    pub min_pixels: u32,
    /// Passes that take depth holes on a region's rim into it.
    pub rim_fill: usize,
    pub seed: u64,
}

impl Default for TabletopConfig {
    fn default() -> Self {
        TabletopConfig {
            stride: 4,
            ransac_iterations: 96,
            score_points: 1200,
            plane_tolerance_m: 0.0015,
            plane_sigmas: 2.0,
            min_plane_fraction: 0.12,
            max_tilt_deg: 85.0,
            min_height_m: 0.0015,
            height_sigmas: 1.2,
            max_height_m: 0.5,
            table_margin_m: 0.02,
            noise_base_m: 0.0008,
            noise_quadratic: 0.0022,
            continuity_m: 0.006,
            continuity_per_m: 0.012,
            foot_gap_m: 0.01,
            bridge_px: 10,
            min_pixels: 150,
            rim_fill: 2,
            seed: 0x7AB1E,
        }
    }
}

impl TabletopConfig {
    fn sigma(&self, z: f64) -> f64 {
        self.noise_base_m + self.noise_quadratic * z * z
    }
}

/// `height(p) = normal · p + offset`, metres; `normal` is a unit vector
/// pointing to the camera's side.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    pub normal: Vec3,
    pub offset: f64,
}

impl Plane {
    pub fn height(&self, p: Vec3) -> f64 {
        self.normal.dot(p) + self.offset
    }

    /// Two unit vectors spanning the plane: its coordinates are a point's
    /// dot products with them.
    pub fn basis(&self) -> (Vec3, Vec3) {
        let n = self.normal;
        let helper = if n.x.abs() < 0.9 {
            Vec3::new(1.0, 0.0, 0.0)
        } else {
            Vec3::new(0.0, 0.0, 1.0)
        };
        let e1 = n.cross(helper).normalized();
        (e1, n.cross(e1))
    }
}

/// One region of a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Region {
    /// Its value in the mask.
    pub id: u8,
    /// Mask pixels (rim holes included).
    pub pixels: u32,
    /// `[x_min, y_min, x_max, y_max]`, inclusive.
    pub bbox: [u32; 4],
    /// Whether the region touches the image border.
    pub at_border: bool,
}

/// Why a frame has no table.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum NoTable {
    #[error("frame {frame}: {valid} of {sampled} sampled pixels have depth, too few for a plane")]
    TooLittleDepth {
        frame: u64,
        valid: usize,
        sampled: usize,
    },
    #[error(
        "frame {frame}: no support plane in view: the best plane facing up holds {percent:.1}% of the depth, {needed:.0}% needed"
    )]
    NoPlane {
        frame: u64,
        percent: f64,
        needed: f64,
    },
}

/// The tabletop region finder with its reused buffers.
pub struct Tabletop {
    config: TabletopConfig,
    samples: Vec<Vec3>,
    /// Each sample's pixel (column, row).
    sample_pixel: Vec<[u16; 2]>,
    /// Inliers in plane coordinates, and whether at the image border.
    on_plane: Vec<([f64; 2], bool)>,
    hull: Vec<([f64; 2], bool)>,
    /// Unit outward edge normals of the hull and their offsets.
    edges: Vec<([f64; 2], f64)>,
    column: Vec<[f64; 3]>,
    row: Vec<[f64; 3]>,
    /// Per pixel: 0 none, 1 candidate, k ≥ 2 found region k − 2.
    state: Vec<u32>,
    stack: Vec<u32>,
    sizes: Vec<u32>,
    /// Each found region's pixel box `[x0, y0, x1, y1]`, inclusive.
    boxes: Vec<[u32; 4]>,
    ids: Vec<u8>,
    regions: Vec<Region>,
    plane: Option<Plane>,
}

/// Below this many sampled points with depth there is no plane fit.
const MIN_SAMPLES: usize = 64;

impl Tabletop {
    pub fn new(config: TabletopConfig) -> Tabletop {
        Tabletop {
            config,
            samples: Vec::new(),
            sample_pixel: Vec::new(),
            on_plane: Vec::new(),
            hull: Vec::new(),
            edges: Vec::new(),
            column: Vec::new(),
            row: Vec::new(),
            state: Vec::new(),
            stack: Vec::new(),
            sizes: Vec::new(),
            boxes: Vec::new(),
            ids: Vec::new(),
            regions: Vec::new(),
            plane: None,
        }
    }

    pub fn config(&self) -> &TabletopConfig {
        &self.config
    }

    /// The last frame's support plane.
    pub fn plane(&self) -> Option<Plane> {
        self.plane
    }

    /// The last frame's regions.
    pub fn regions(&self) -> &[Region] {
        &self.regions
    }

    /// Finds the regions of `frame` and writes their ids into `mask`
    /// (resized to the frame; [`BACKGROUND`] where none).
    pub fn find(&mut self, frame: &Frame, mask: &mut Vec<u8>) -> Result<&[Region], NoTable> {
        let k = frame.intrinsics;
        let n = k.pixel_count();
        mask.clear();
        mask.resize(n, BACKGROUND);
        self.regions.clear();
        self.plane = None;
        let plane = self.fit_plane(frame)?;
        self.plane = Some(plane);
        self.table_outline(&plane, k.width as usize, k.height as usize);
        self.candidates(frame, &plane);
        self.grow(frame);
        self.write_mask(frame, mask);
        Ok(&self.regions)
    }

    fn back_project(frame: &Frame, u: usize, v: usize) -> Option<Vec3> {
        let k = frame.intrinsics;
        let d = frame.depth_mm[v * k.width as usize + u];
        (d > 0).then(|| k.back_project(u as f64, v as f64, d as f64 / 1000.0))
    }

    fn fit_plane(&mut self, frame: &Frame) -> Result<Plane, NoTable> {
        let c = self.config;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let stride = c.stride.max(1);
        self.samples.clear();
        self.sample_pixel.clear();
        let mut sampled = 0;
        for v in (stride / 2..h).step_by(stride) {
            for u in (stride / 2..w).step_by(stride) {
                sampled += 1;
                if let Some(p) = Self::back_project(frame, u, v) {
                    self.samples.push(p);
                    self.sample_pixel.push([u as u16, v as u16]);
                }
            }
        }
        let valid = self.samples.len();
        if valid < MIN_SAMPLES {
            return Err(NoTable::TooLittleDepth {
                frame: frame.sequence,
                valid,
                sampled,
            });
        }
        let mut rng = Rng::new(derive(c.seed, frame.sequence));
        let min_up = c.max_tilt_deg.to_radians().cos();
        let step = valid.div_ceil(c.score_points.max(1));
        let tol = |z: f64| c.plane_tolerance_m + c.plane_sigmas * c.sigma(z);
        let mut best: Option<(usize, Plane)> = None;
        for _ in 0..c.ransac_iterations {
            let a = self.samples[rng.index(valid)];
            let b = self.samples[rng.index(valid)];
            let d = self.samples[rng.index(valid)];
            let cross = (b - a).cross(d - a);
            let norm = cross.norm();
            if norm.is_nan() || norm <= 1e-9 {
                continue;
            }
            let mut normal = cross * (1.0 / norm);
            if normal.dot(a) > 0.0 {
                normal = -normal;
            }
            if -normal.y < min_up {
                continue;
            }
            let plane = Plane {
                normal,
                offset: -normal.dot(a),
            };
            let score = self
                .samples
                .iter()
                .step_by(step)
                .filter(|&&p| plane.height(p).abs() < tol(p.z))
                .count();
            if best.is_none_or(|(s, _)| score > s) {
                best = Some((score, plane));
            }
        }
        let no_plane = |inliers: usize| NoTable::NoPlane {
            frame: frame.sequence,
            percent: 100.0 * inliers as f64 / valid as f64,
            needed: 100.0 * c.min_plane_fraction,
        };
        let Some((_, mut plane)) = best else {
            return Err(no_plane(0));
        };
        for _ in 0..2 {
            plane = match self.refine(&plane, &tol) {
                Some(p) if -p.normal.y >= min_up => p,
                _ => break,
            };
        }
        let inliers = self
            .samples
            .iter()
            .filter(|&&p| plane.height(p).abs() < tol(p.z))
            .count();
        if (inliers as f64) < c.min_plane_fraction * valid as f64 {
            return Err(no_plane(inliers));
        }
        Ok(plane)
    }

    /// The least-squares plane of `plane`'s inliers, facing the camera.
    fn refine(&self, plane: &Plane, tol: &dyn Fn(f64) -> f64) -> Option<Plane> {
        let mut count = 0.0;
        let mut mean = Vec3::ZERO;
        for &p in &self.samples {
            if plane.height(p).abs() < tol(p.z) {
                count += 1.0;
                mean = mean + p;
            }
        }
        if count < 3.0 {
            return None;
        }
        mean = mean * (1.0 / count);
        let mut cov = nalgebra::Matrix3::<f64>::zeros();
        for &p in &self.samples {
            if plane.height(p).abs() < tol(p.z) {
                let d = nalgebra::Vector3::from(p - mean);
                cov += d * d.transpose();
            }
        }
        let eigen = cov.symmetric_eigen();
        let (i, _) = eigen
            .eigenvalues
            .iter()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(b.1))?;
        let mut normal = Vec3::from(eigen.eigenvectors.column(i).into_owned());
        if normal.dot(mean) > 0.0 {
            normal = -normal;
        }
        let normal = normal.normalized();
        normal.x.is_finite().then_some(Plane {
            normal,
            offset: -normal.dot(mean),
        })
    }

    /// The convex hull of the inliers in plane coordinates (Andrew's
    /// monotone chain), as outward edge normals and offsets. An edge
    /// between two inliers at the image border is where the view, not the
    /// table, ends: it does not bound the table. The image of a convex
    /// region is convex, so each sample row's first and last inlier give
    /// the same hull as all of them.
    fn table_outline(&mut self, plane: &Plane, width: usize, height: usize) {
        let c = self.config;
        let stride = c.stride.max(1);
        let (e1, e2) = plane.basis();
        self.on_plane.clear();
        let mut row: Option<(u16, usize, usize)> = None;
        let flush = |row: Option<(u16, usize, usize)>, out: &mut Vec<([f64; 2], bool)>| {
            if let Some((_, first, last)) = row {
                let ends = [first, last];
                for &i in &ends[..if first == last { 1 } else { 2 }] {
                    let (p, [u, v]) = (self.samples[i], self.sample_pixel[i]);
                    let (u, v) = (u as usize, v as usize);
                    let border =
                        u < stride || v < stride || u + stride >= width || v + stride >= height;
                    out.push(([e1.dot(p), e2.dot(p)], border));
                }
            }
        };
        for (i, (&p, px)) in self.samples.iter().zip(&self.sample_pixel).enumerate() {
            if plane.height(p).abs() >= c.plane_tolerance_m + c.plane_sigmas * c.sigma(p.z) {
                continue;
            }
            row = match row {
                Some((v, first, _)) if v == px[1] => Some((v, first, i)),
                other => {
                    flush(other, &mut self.on_plane);
                    Some((px[1], i, i))
                }
            };
        }
        flush(row, &mut self.on_plane);
        let pts = &mut self.on_plane;
        pts.sort_unstable_by(|a, b| a.0[0].total_cmp(&b.0[0]).then(a.0[1].total_cmp(&b.0[1])));
        let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
            (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
        };
        self.hull.clear();
        for pass in 0..2 {
            let start = self.hull.len();
            let push = |p: ([f64; 2], bool), hull: &mut Vec<([f64; 2], bool)>| {
                while hull.len() >= start + 2
                    && cross(hull[hull.len() - 2].0, hull[hull.len() - 1].0, p.0) <= 0.0
                {
                    hull.pop();
                }
                hull.push(p);
            };
            if pass == 0 {
                for &p in pts.iter() {
                    push(p, &mut self.hull);
                }
            } else {
                for &p in pts.iter().rev() {
                    push(p, &mut self.hull);
                }
            }
            self.hull.pop();
        }
        self.edges.clear();
        let m = self.hull.len();
        for i in 0..m {
            let ((a, a_border), (b, b_border)) = (self.hull[i], self.hull[(i + 1) % m]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len = (dx * dx + dy * dy).sqrt();
            if len > 0.0 && !(a_border && b_border) {
                let out = [dy / len, -dx / len];
                self.edges.push((out, out[0] * a[0] + out[1] * a[1]));
            }
        }
    }

    /// Marks the pixels above the table.
    fn candidates(&mut self, frame: &Frame, plane: &Plane) {
        let c = self.config;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let (e1, e2) = plane.basis();
        let n = plane.normal;
        // p = z · (ray_u + ray_v + ẑ): every projection separates into a
        // column term and a row term.
        self.column.clear();
        self.column.extend((0..w).map(|u| {
            let x = (u as f64 - k.cx) / k.fx;
            [n.x * x, e1.x * x, e2.x * x]
        }));
        self.row.clear();
        self.row.extend((0..h).map(|v| {
            let y = (v as f64 - k.cy) / k.fy;
            [n.y * y + n.z, e1.y * y + e1.z, e2.y * y + e2.z]
        }));
        self.state.clear();
        self.state.resize(w * h, 0);
        let degenerate = self.hull.len() < 3;
        for v in 0..h {
            let r = self.row[v];
            for u in 0..w {
                let d = frame.depth_mm[v * w + u];
                if d == 0 {
                    continue;
                }
                let z = d as f64 / 1000.0;
                let col = self.column[u];
                let height = z * (col[0] + r[0]) + plane.offset;
                if height <= c.min_height_m + c.height_sigmas * c.sigma(z)
                    || height > c.max_height_m
                {
                    continue;
                }
                let foot = [z * (col[1] + r[1]), z * (col[2] + r[2])];
                let on_table = degenerate
                    || self
                        .edges
                        .iter()
                        .all(|(o, off)| o[0] * foot[0] + o[1] * foot[1] - off <= c.table_margin_m);
                if on_table {
                    self.state[v * w + u] = 1;
                }
            }
        }
    }

    /// Flood-fills the candidates into regions: neighbours join where
    /// their depths are continuous, or where their feet on the plane are
    /// within `foot_gap_m` (a bowl's rim and the inside seen over it);
    /// runs of up to `bridge_px` pixels without depth are stepped over.
    fn grow(&mut self, frame: &Frame) {
        let c = self.config;
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        self.sizes.clear();
        self.boxes.clear();
        let depth = &frame.depth_mm;
        let (column, row) = (&self.column, &self.row);
        let foot = |i: usize| {
            let z = depth[i] as f64 / 1000.0;
            let (col, r) = (column[i % w], row[i / w]);
            [z * (col[1] + r[1]), z * (col[2] + r[2])]
        };
        let gap2 = c.foot_gap_m * c.foot_gap_m;
        for start in 0..w * h {
            if self.state[start] != 1 {
                continue;
            }
            let label = self.sizes.len() as u32 + 2;
            self.state[start] = label;
            self.stack.clear();
            self.stack.push(start as u32);
            let mut size = 0u32;
            let mut bbox = [u32::MAX, u32::MAX, 0, 0];
            while let Some(i) = self.stack.pop() {
                let i = i as usize;
                size += 1;
                let (x, y) = ((i % w) as u32, (i / w) as u32);
                bbox = [
                    bbox[0].min(x),
                    bbox[1].min(y),
                    bbox[2].max(x),
                    bbox[3].max(y),
                ];
                let z = depth[i] as f64 / 1000.0;
                let step = c.continuity_m
                    + c.continuity_per_m * z
                    + 3.0 * std::f64::consts::SQRT_2 * c.sigma(z);
                let step_mm = (step * 1000.0) as i32;
                let fi = foot(i);
                let (u, v) = (i % w, i / w);
                // (pixels to the border in this direction, index step)
                let directions = [
                    (u, -1isize),
                    (w - 1 - u, 1),
                    (v, -(w as isize)),
                    (h - 1 - v, w as isize),
                ];
                for (room, delta) in directions {
                    let mut j = i;
                    for hop in 1..=room.min(c.bridge_px + 1) {
                        j = (i as isize + delta * hop as isize) as usize;
                        if depth[j] != 0 {
                            break;
                        }
                    }
                    if self.state[j] != 1 {
                        continue;
                    }
                    let continuous = (depth[j] as i32 - depth[i] as i32).abs() <= step_mm || {
                        let fj = foot(j);
                        let (dx, dy) = (fj[0] - fi[0], fj[1] - fi[1]);
                        dx * dx + dy * dy <= gap2
                    };
                    if continuous {
                        self.state[j] = label;
                        self.stack.push(j as u32);
                    }
                }
            }
            self.sizes.push(size);
            self.boxes.push(bbox);
        }
    }

    /// Gives pixels without depth inside `area` (`[x0, y0, x1, y1]`,
    /// inclusive) to the region on both sides of them, in runs of up to
    /// `bridge_px` along rows and columns.
    fn fill_holes(&self, frame: &Frame, mask: &mut [u8], area: [usize; 4]) {
        let w = frame.intrinsics.width as usize;
        let max = self.config.bridge_px;
        let [x0, y0, x1, y1] = area;
        // (lines, first and last position along a line, index of a position)
        let rows = (y0..=y1, x0, x1, |line: usize, t: usize| line * w + t);
        let cols = (x0..=x1, y0, y1, |line: usize, t: usize| t * w + line);
        let fill = |lines: std::ops::RangeInclusive<usize>,
                    first: usize,
                    last: usize,
                    at: &dyn Fn(usize, usize) -> usize,
                    mask: &mut [u8]| {
            for line in lines {
                let mut t = first + 1;
                while t <= last {
                    if frame.depth_mm[at(line, t)] != 0 {
                        t += 1;
                        continue;
                    }
                    let run_start = t;
                    while t <= last && frame.depth_mm[at(line, t)] == 0 {
                        t += 1;
                    }
                    if t <= last && t - run_start <= max {
                        let (a, b) = (mask[at(line, run_start - 1)], mask[at(line, t)]);
                        if a == b && a != BACKGROUND {
                            for s in run_start..t {
                                mask[at(line, s)] = a;
                            }
                        }
                    }
                }
            }
        };
        fill(rows.0, rows.1, rows.2, &rows.3, mask);
        fill(cols.0, cols.1, cols.2, &cols.3, mask);
    }

    /// Writes the kept regions' ids (with their rim holes) into `mask`.
    fn write_mask(&mut self, frame: &Frame, mask: &mut [u8]) {
        let k = frame.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let mut next = 1u8;
        self.ids.clear();
        for &size in &self.sizes {
            if size >= self.config.min_pixels && next < BACKGROUND {
                self.ids.push(next);
                next += 1;
            } else {
                self.ids.push(BACKGROUND);
            }
        }
        for (m, &s) in mask.iter_mut().zip(&self.state) {
            if s >= 2 {
                *m = self.ids[(s - 2) as usize];
            }
        }
        // Everything below happens near the kept regions: their boxes,
        // grown by how far the fills reach.
        let reach = (self.config.bridge_px + self.config.rim_fill) as u32;
        let area = |b: [u32; 4]| {
            [
                b[0].saturating_sub(reach) as usize,
                b[1].saturating_sub(reach) as usize,
                (b[2] + reach).min(w as u32 - 1) as usize,
                (b[3] + reach).min(h as u32 - 1) as usize,
            ]
        };
        for (k, &id) in self.ids.iter().enumerate() {
            if id != BACKGROUND {
                self.fill_holes(frame, mask, area(self.boxes[k]));
            }
        }
        for _ in 0..self.config.rim_fill {
            // Fill from the previous pass only: `state` keeps 1 for a hole
            // taken in this pass.
            for (k, &id) in self.ids.iter().enumerate() {
                if id == BACKGROUND {
                    continue;
                }
                let [x0, y0, x1, y1] = area(self.boxes[k]);
                for v in y0..=y1 {
                    for u in x0..=x1 {
                        let i = v * w + u;
                        if frame.depth_mm[i] != 0 || mask[i] != BACKGROUND {
                            continue;
                        }
                        let neighbours = [
                            (u > 0).then(|| i - 1),
                            (u + 1 < w).then(|| i + 1),
                            (v > 0).then(|| i - w),
                            (v + 1 < h).then(|| i + w),
                        ];
                        if let Some(j) = neighbours
                            .into_iter()
                            .flatten()
                            .find(|&j| mask[j] != BACKGROUND && self.state[j] != 1)
                        {
                            mask[i] = mask[j];
                            self.state[i] = 1;
                        }
                    }
                }
            }
            for (k, &id) in self.ids.iter().enumerate() {
                if id == BACKGROUND {
                    continue;
                }
                let [x0, y0, x1, y1] = area(self.boxes[k]);
                for v in y0..=y1 {
                    let row = v * w + x0..=v * w + x1;
                    for (s, &m) in self.state[row.clone()].iter_mut().zip(&mask[row]) {
                        if *s == 1 && m != BACKGROUND {
                            *s = 0;
                        }
                    }
                }
            }
        }
        self.regions.extend((1..next).map(|id| Region {
            id,
            pixels: 0,
            bbox: [u32::MAX, u32::MAX, 0, 0],
            at_border: false,
        }));
        for (k, &id) in self.ids.iter().enumerate() {
            if id == BACKGROUND {
                continue;
            }
            let [x0, y0, x1, y1] = area(self.boxes[k]);
            let r = &mut self.regions[id as usize - 1];
            for v in y0..=y1 {
                for u in x0..=x1 {
                    if mask[v * w + u] == id {
                        r.pixels += 1;
                        r.bbox = [
                            r.bbox[0].min(u as u32),
                            r.bbox[1].min(v as u32),
                            r.bbox[2].max(u as u32),
                            r.bbox[3].max(v as u32),
                        ];
                    }
                }
            }
        }
        for r in &mut self.regions {
            r.at_border = r.bbox[0] == 0
                || r.bbox[1] == 0
                || r.bbox[2] + 1 == w as u32
                || r.bbox[3] + 1 == h as u32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::Intrinsics;

    /// An axis-aligned box on the table, in table coordinates (y up, the
    /// table top at y = 0).
    struct Box3 {
        min: Vec3,
        max: Vec3,
    }

    /// A camera `height` above the table at distance `back`, looking at the
    /// table's origin, rolled by `roll` about its axis; ray-casts the
    /// table (|x|, |z| < `half`) and boxes into depth, and returns the box
    /// (or none) seen at each pixel.
    fn render(
        frame: &mut Frame,
        height: f64,
        back: f64,
        roll: f64,
        half: f64,
        boxes: &[Box3],
    ) -> Vec<Option<usize>> {
        let k = frame.intrinsics;
        let eye = Vec3::new(0.0, height, -back);
        let forward = (Vec3::ZERO - eye).normalized();
        let right0 = Vec3::new(0.0, 1.0, 0.0).cross(forward).normalized() * -1.0;
        let down0 = forward.cross(right0);
        let (right, down) = (
            right0 * roll.cos() + down0 * roll.sin(),
            down0 * roll.cos() - right0 * roll.sin(),
        );
        let mut seen = vec![None; k.pixel_count()];
        for v in 0..k.height as usize {
            for u in 0..k.width as usize {
                let (x, y) = ((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy);
                let dir = forward + right * x + down * y;
                let mut best = (f64::INFINITY, None);
                if dir.y < 0.0 {
                    let t = -eye.y / dir.y;
                    let p = eye + dir * t;
                    if p.x.abs() < half && p.z.abs() < half {
                        best = (t, None);
                    }
                }
                for (b, bx) in boxes.iter().enumerate() {
                    let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                    for axis in 0..3 {
                        let (o, d, lo, hi) = match axis {
                            0 => (eye.x, dir.x, bx.min.x, bx.max.x),
                            1 => (eye.y, dir.y, bx.min.y, bx.max.y),
                            _ => (eye.z, dir.z, bx.min.z, bx.max.z),
                        };
                        let (a, c) = ((lo - o) / d, (hi - o) / d);
                        t0 = t0.max(a.min(c));
                        t1 = t1.min(a.max(c));
                    }
                    if t0 <= t1 && t0 < best.0 {
                        best = (t0, Some(b));
                    }
                }
                let i = v * k.width as usize + u;
                frame.depth_mm[i] = if best.0.is_finite() {
                    (best.0 * 1000.0).round() as u16
                } else {
                    0
                };
                seen[i] = best.1;
            }
        }
        seen
    }

    fn cube(x: f64, z: f64, half: f64, height: f64) -> Box3 {
        Box3 {
            min: Vec3::new(x - half, 0.0, z - half),
            max: Vec3::new(x + half, height, z + half),
        }
    }

    /// For each box, the region covering most of its pixels and the IoU.
    fn matches(mask: &[u8], seen: &[Option<usize>], boxes: usize) -> Vec<(u8, f64)> {
        (0..boxes)
            .map(|b| {
                let mut counts = [0u32; 256];
                for (m, s) in mask.iter().zip(seen) {
                    if *s == Some(b) {
                        counts[*m as usize] += 1;
                    }
                }
                counts[BACKGROUND as usize] = 0;
                let (id, _) = counts
                    .iter()
                    .enumerate()
                    .max_by_key(|(_, c)| **c)
                    .expect("ids");
                let id = id as u8;
                let inter = mask
                    .iter()
                    .zip(seen)
                    .filter(|(m, s)| **m == id && **s == Some(b))
                    .count();
                let union = mask
                    .iter()
                    .zip(seen)
                    .filter(|(m, s)| **m == id || **s == Some(b))
                    .count();
                (id, inter as f64 / union.max(1) as f64)
            })
            .collect()
    }

    fn frame() -> Frame {
        Frame::new(Intrinsics::REAL275)
    }

    #[test]
    fn boxes_on_a_plane_are_one_region_each() {
        let mut f = frame();
        let boxes = [
            cube(-0.15, 0.0, 0.04, 0.12),
            cube(0.1, 0.05, 0.05, 0.06),
            cube(0.0, -0.15, 0.03, 0.2),
        ];
        let seen = render(&mut f, 0.5, 0.6, 0.0, 0.6, &boxes);
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        let regions = seg.find(&f, &mut mask).expect("a table").len();
        assert_eq!(regions, 3);
        let plane = seg.plane().expect("plane");
        assert!(plane.normal.y < -0.5, "{plane:?}");
        let m = matches(&mask, &seen, boxes.len());
        let mut ids: Vec<u8> = m.iter().map(|(id, _)| *id).collect();
        ids.dedup();
        assert_eq!(ids.len(), 3, "{m:?}");
        // The bottom centimetre, within the noise of the table, is lost.
        for (id, iou) in &m {
            assert!(*iou > 0.85, "region {id}: IoU {iou}");
        }
    }

    #[test]
    fn a_tilted_plane_and_a_rolled_camera() {
        let mut f = frame();
        let boxes = [cube(-0.1, 0.05, 0.04, 0.1), cube(0.12, -0.05, 0.05, 0.08)];
        let seen = render(&mut f, 0.35, 0.7, 0.5, 0.6, &boxes);
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        assert_eq!(seg.find(&f, &mut mask).expect("a table").len(), 2);
        for (id, iou) in matches(&mask, &seen, boxes.len()) {
            assert!(iou > 0.85, "region {id}: IoU {iou}");
        }
    }

    #[test]
    fn touching_boxes_split_where_the_depth_steps() {
        // The taller box in front: the camera looks over its back edge onto
        // the lower box's top, a step in depth.
        let mut f = frame();
        let boxes = [
            Box3 {
                min: Vec3::new(-0.05, 0.0, -0.1),
                max: Vec3::new(0.05, 0.15, 0.0),
            },
            Box3 {
                min: Vec3::new(-0.05, 0.0, 0.0),
                max: Vec3::new(0.05, 0.07, 0.12),
            },
        ];
        let seen = render(&mut f, 0.8, 0.35, 0.0, 0.6, &boxes);
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        assert_eq!(seg.find(&f, &mut mask).expect("a table").len(), 2);
        let m = matches(&mask, &seen, 2);
        assert_ne!(m[0].0, m[1].0, "{m:?}");
        for (id, iou) in m {
            assert!(iou > 0.8, "region {id}: IoU {iou}");
        }
    }

    #[test]
    fn depth_holes_inside_a_box_are_taken_in() {
        let mut f = frame();
        let boxes = [cube(0.0, 0.0, 0.06, 0.1)];
        let seen = render(&mut f, 0.5, 0.6, 0.0, 0.6, &boxes);
        // A hole on the box's rim and a speckle inside: no depth there.
        let w = f.intrinsics.width as usize;
        let inside: Vec<usize> = (0..seen.len()).filter(|&i| seen[i] == Some(0)).collect();
        let hole = inside[inside.len() / 2];
        f.depth_mm[hole] = 0;
        f.depth_mm[hole + 1] = 0;
        let first = inside[0];
        f.depth_mm[first] = 0;
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        assert_eq!(seg.find(&f, &mut mask).expect("a table").len(), 1);
        assert_eq!((mask[hole], mask[hole + 1], mask[first]), (1, 1, 1));
        assert_eq!(mask[hole + w], 1);
    }

    #[test]
    fn an_empty_table_has_no_regions() {
        let mut f = frame();
        render(&mut f, 0.5, 0.6, 0.0, 0.6, &[]);
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        assert!(seg.find(&f, &mut mask).expect("a table").is_empty());
        assert!(mask.iter().all(|&m| m == BACKGROUND));
    }

    #[test]
    fn no_plane_or_no_depth_is_reported() {
        let mut f = frame();
        let mut seg = Tabletop::new(TabletopConfig::default());
        let mut mask = Vec::new();
        let e = seg.find(&f, &mut mask).expect_err("no depth");
        assert!(matches!(e, NoTable::TooLittleDepth { .. }), "{e}");
        // A wall facing the camera: a plane, but not one things stand on.
        f.depth_mm.fill(900);
        let e = seg.find(&f, &mut mask).expect_err("a wall");
        assert!(e.to_string().contains("no support plane"), "{e}");
        // Random depth: no plane at all.
        let mut rng = Rng::new(3);
        for d in &mut f.depth_mm {
            *d = rng.int(300, 3000) as u16;
        }
        let e = seg.find(&f, &mut mask).expect_err("noise");
        assert!(matches!(e, NoTable::NoPlane { .. }), "{e}");
        assert!(seg.plane().is_none() && seg.regions().is_empty());
    }
}
