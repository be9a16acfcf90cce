//! The simulator: tabletop RGB-D scenes of the six NOCS categories with full
//! ground truth, the stand-in for CAMERA25/REAL275 that cannot be
//! downloaded here.
//!
//! Data path: [`scene::layout`] (seeded scene) → triangles into the camera
//! frame → [`raster::Raster`] (z-buffer) → deferred shading, mask and NOCS
//! map per pixel → [`sensor::SensorModel`] (depth noise and holes). The whole
//! chain is deterministic for a seed on every architecture.

pub mod mesh;
pub mod raster;
pub mod rng;
pub mod scene;
pub mod sensor;
pub mod shapes;

use crate::annotation::{encode_nocs, Annotation, InstanceLabel, BACKGROUND};
use crate::frame::{Frame, Intrinsics};
use crate::math::{floor_i64, round_clamped, Mat3, Vec3};
use crate::pose::Category;
use raster::{surface_point, CameraTriangle, Raster, NO_TRIANGLE};
use rng::{derive, mix64, GaussTable};
use scene::{Scene, TableTexture};
use sensor::{SensorInput, SensorModel};
use shapes::{Split, MUG_HANDLE_PART};

/// Version of the generator, recorded in every recording's provenance.
/// Bump it whenever a change alters the rendered pixels for a seed.
pub const GENERATOR_VERSION: u32 = 1;

/// Mug handles with at least this many visible pixels count as visible.
pub const HANDLE_VISIBLE_PIXELS: u32 = 10;

/// What to render.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimConfig {
    pub intrinsics: Intrinsics,
    pub split: Split,
    pub sensor: SensorModel,
    /// Standard deviation of the colour noise, in 8-bit levels.
    pub rgb_noise: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            intrinsics: Intrinsics::REAL275,
            split: Split::Train,
            sensor: SensorModel::default(),
            rgb_noise: 1.5,
        }
    }
}

/// A rendered frame with its ground truth and the exact depth the sensor
/// model started from.
#[derive(Clone, Debug)]
pub struct Rendered {
    pub frame: Frame,
    pub annotation: Annotation,
    /// Exact camera-frame depth in metres before noise; `INFINITY` where the
    /// ray leaves the room.
    pub clean_depth_m: Vec<f32>,
}

impl Rendered {
    pub fn new(intrinsics: Intrinsics) -> Rendered {
        Rendered {
            frame: Frame::new(intrinsics),
            annotation: Annotation::default(),
            clean_depth_m: Vec::new(),
        }
    }
}

/// Renders scenes into caller-owned buffers; keeps its scratch space.
pub struct Simulator {
    pub config: SimConfig,
    triangles: Vec<CameraTriangle>,
    raster: Raster,
    gauss: GaussTable,
    cos_view: Vec<f32>,
    luminance: Vec<f32>,
    shadow: Vec<bool>,
    rays: RayTable,
    tallies: Vec<Tally>,
}

/// What the shading pass counts per object, for its label.
#[derive(Clone, Copy)]
struct Tally {
    visible: u32,
    handle: u32,
    /// `[x_min, y_min, x_max, y_max]`.
    bbox: [u32; 4],
}

impl Tally {
    const EMPTY: Tally = Tally {
        visible: 0,
        handle: 0,
        bbox: [u32::MAX, u32::MAX, 0, 0],
    };
}

/// Per-intrinsics constants of the pixel rays, computed once: the ray of
/// pixel `(u, v)` is `(col[u], row[v], 1)` and `inv_norm` its inverse length.
#[derive(Default)]
struct RayTable {
    intrinsics: Option<Intrinsics>,
    col: Vec<f64>,
    row: Vec<f64>,
    inv_norm: Vec<f64>,
}

impl RayTable {
    fn prepare(&mut self, k: &Intrinsics) {
        if self.intrinsics.as_ref() == Some(k) {
            return;
        }
        self.col = (0..k.width).map(|u| (u as f64 - k.cx) / k.fx).collect();
        self.row = (0..k.height).map(|v| (v as f64 - k.cy) / k.fy).collect();
        self.inv_norm = self
            .row
            .iter()
            .flat_map(|&y| {
                self.col
                    .iter()
                    .map(move |&x| 1.0 / Vec3::new(x, y, 1.0).norm())
            })
            .collect();
        self.intrinsics = Some(*k);
    }
}

/// Side of the square lattice of random values behind [`value_noise`]
/// (a power of two: indices are masked and shifted).
const LATTICE: usize = 256;

/// The lattice: fixed random values in [0, 1), made once. A fixed-size
/// array, so masked indices need no bounds checks.
fn lattice() -> &'static [f32; LATTICE * LATTICE] {
    static VALUES: std::sync::OnceLock<Box<[f32; LATTICE * LATTICE]>> = std::sync::OnceLock::new();
    VALUES.get_or_init(|| {
        let mut rng = rng::Rng::new(0x1A77_1CE5);
        let mut values = Box::new([0.0f32; LATTICE * LATTICE]);
        for v in values.iter_mut() {
            *v = rng.unit() as f32;
        }
        values
    })
}

/// Smoothly interpolated lattice noise in [0, 1); `seed` shifts the
/// lattice so different surfaces get different patterns.
fn value_noise(x: f64, y: f64, seed: u64) -> f64 {
    let (fx, fy) = (floor_i64(x), floor_i64(y));
    let (tx, ty) = (x - fx as f64, y - fy as f64);
    let m = LATTICE as i64 - 1;
    let (ix, iy) = (
        fx.wrapping_add(seed as i64),
        fy.wrapping_add((seed >> 16) as i64),
    );
    let values = lattice();
    let h = |a: i64, b: i64| values[(((b & m) << 8) | (a & m)) as usize] as f64;
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(tx), s(ty));
    let (a, b, c, d) = (h(ix, iy), h(ix + 1, iy), h(ix, iy + 1), h(ix + 1, iy + 1));
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// A sine-like wave of period 2π in [−1, 1] (two parabolic arcs, smooth
/// at the zero crossings), for textures: far cheaper than `sin`.
fn wave(x: f64) -> f64 {
    let t = x * (1.0 / core::f64::consts::TAU);
    let f = t - floor_i64(t) as f64;
    if f < 0.5 {
        16.0 * f * (0.5 - f)
    } else {
        -16.0 * (f - 0.5) * (1.0 - f)
    }
}

fn lerp(a: Vec3, b: Vec3, t: f64) -> Vec3 {
    a + (b - a) * t
}

fn pow_int(mut x: f64, mut n: u32) -> f64 {
    let mut r = 1.0;
    while n > 0 {
        if n & 1 == 1 {
            r *= x;
        }
        x *= x;
        n >>= 1;
    }
    r
}

fn luminance(c: Vec3) -> f64 {
    0.2126 * c.x + 0.7152 * c.y + 0.0722 * c.z
}

/// Background surface hit by a camera ray: (depth, camera-frame normal,
/// albedo, specular).
/// `cam_to_world` is the transpose of `scene.cam_rotation`.
fn background(scene: &Scene, cam_to_world: &Mat3, ray_cam: Vec3) -> (f64, Vec3, Vec3, f64) {
    let dir = *cam_to_world * ray_cam;
    let c = scene.cam_position;
    let table = &scene.table;
    if dir.y < 0.0 {
        let t = -c.y / dir.y;
        let p = c + dir * t;
        let (lx, lz) = (p.x - table.centre.x, p.z - table.centre.z);
        if lx.abs() <= table.half_x && lz.abs() <= table.half_z {
            let mix = |f: f64| lerp(table.color_a, table.color_b, f);
            let albedo = match table.texture {
                TableTexture::Wood { freq, warp } => {
                    let n = value_noise(lx * 4.0, lz * 30.0, table.seed);
                    mix(0.5 + 0.5 * wave(lz * freq + n * warp * 6.0))
                }
                TableTexture::Tiles { size, grout } => {
                    let (a, b) = (floor_i64(lx / size), floor_i64(lz / size));
                    // Position inside the tile, for the grout lines.
                    let (mx, mz) = (lx - a as f64 * size, lz - b as f64 * size);
                    if mx < 0.06 * size || mz < 0.06 * size {
                        grout
                    } else {
                        let parity = (a + b).rem_euclid(2) as f64;
                        let n = value_noise(lx * 80.0, lz * 80.0, table.seed);
                        mix(0.15 + 0.7 * parity + 0.15 * n)
                    }
                }
                TableTexture::Speckle { scale } => {
                    mix(value_noise(lx * scale, lz * scale, table.seed))
                }
                TableTexture::Cloth { freq } => {
                    let a = wave(lx * freq) * wave(lz * freq);
                    mix(0.5 + 0.35 * a + 0.15 * value_noise(lx * 20.0, lz * 20.0, table.seed))
                }
            };
            let normal = scene.cam_rotation.col(1);
            return (t, normal, albedo, 0.15);
        }
    }
    // Inside the room box: the first face the ray leaves through.
    let room = &scene.room;
    let ceiling = 2.2;
    let mut best = (f64::INFINITY, Vec3::ZERO);
    let mut consider = |t: f64, n: Vec3| {
        if t > 0.0 && t < best.0 {
            best = (t, n);
        }
    };
    if dir.x != 0.0 {
        let bound = if dir.x > 0.0 { room.half } else { -room.half };
        consider((bound - c.x) / dir.x, Vec3::new(-bound.signum(), 0.0, 0.0));
    }
    if dir.z != 0.0 {
        let bound = if dir.z > 0.0 { room.half } else { -room.half };
        consider((bound - c.z) / dir.z, Vec3::new(0.0, 0.0, -bound.signum()));
    }
    if dir.y != 0.0 {
        let bound = if dir.y > 0.0 { ceiling } else { room.floor_y };
        consider((bound - c.y) / dir.y, Vec3::new(0.0, -dir.y.signum(), 0.0));
    }
    let (t, n_world) = best;
    let p = c + dir * t;
    let (albedo, spec) = if n_world.y > 0.5 {
        let n = value_noise(p.x * 6.0, p.z * 6.0, scene.seed);
        (room.floor_color * (0.8 + 0.4 * n), 0.05)
    } else {
        let n = value_noise(p.x * 2.0 + p.z * 2.0, p.y * 2.0, scene.seed ^ 1);
        (room.wall_color * (0.9 + 0.2 * n), 0.02)
    };
    (t, scene.cam_rotation * n_world, albedo, spec)
}

impl Simulator {
    pub fn new(config: SimConfig) -> Simulator {
        Simulator {
            config,
            triangles: Vec::new(),
            raster: Raster::default(),
            gauss: GaussTable::new(),
            cos_view: Vec::new(),
            luminance: Vec::new(),
            shadow: Vec::new(),
            rays: RayTable::default(),
            tallies: Vec::new(),
        }
    }

    /// Lays out and renders the scene of `seed` into `out`.
    pub fn render_seed(&mut self, seed: u64, out: &mut Rendered) {
        let scene = scene::layout(seed, self.config.split);
        self.render(&scene, out);
    }

    /// Renders `scene` into `out` (frame sequence and timestamp untouched).
    pub fn render(&mut self, scene: &Scene, out: &mut Rendered) {
        self.render_into(
            scene,
            &mut out.frame,
            &mut out.annotation,
            &mut out.clean_depth_m,
        );
    }

    /// Renders `scene` into caller-owned buffers: the frame's pixels, the
    /// ground truth, and the exact depth before the sensor model.
    pub fn render_into(
        &mut self,
        scene: &Scene,
        frame: &mut Frame,
        ann: &mut Annotation,
        clean_depth_m: &mut Vec<f32>,
    ) {
        let k = self.config.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let n = w * h;
        frame.reshape(k);
        ann.mask.clear();
        ann.mask.resize(n, BACKGROUND);
        ann.coord.clear();
        ann.coord.resize(n * 3, 0);
        ann.instances.clear();
        // Every pixel of these is written below: size them, don't clear.
        clean_depth_m.resize(n, f32::INFINITY);
        self.cos_view.resize(n, 1.0);
        self.luminance.resize(n, 1.0);

        self.triangles.clear();
        for (oi, obj) in scene.objects.iter().enumerate() {
            let m = &obj.instance.mesh;
            let s = obj.instance.scale;
            for (t, &part) in m.triangles.iter().zip(&m.parts) {
                let idx = t.map(|i| i as usize);
                self.triangles.push(CameraTriangle {
                    object: oi as u16,
                    part,
                    vertices: idx.map(|i| obj.rotation * (m.positions[i] * s) + obj.translation),
                    normals: idx.map(|i| obj.rotation * m.normals[i]),
                    nocs: idx.map(|i| m.positions[i]),
                });
            }
        }
        self.raster.clear(w, h);
        for (id, tri) in self.triangles.iter().enumerate() {
            self.raster.draw(&k, id as u32, tri);
        }

        self.tallies.clear();
        self.tallies.resize(scene.objects.len(), Tally::EMPTY);
        let light = scene.light;
        let rgb_stream = derive(scene.seed, 0x0C01_0EE5);
        self.rays.prepare(&k);
        let cam_to_world = scene.cam_rotation.transpose();
        for y in 0..h {
            // Row slices: bounds are checked once a row, not per access.
            let row = y * w;
            let triangles_row = &self.raster.triangle[row..row + w];
            let inv_norm_row = &self.rays.inv_norm[row..row + w];
            let mask_row = &mut ann.mask[row..row + w];
            let depth_row = &mut clean_depth_m[row..row + w];
            let cos_row = &mut self.cos_view[row..row + w];
            let lum_row = &mut self.luminance[row..row + w];
            let rgb_px = frame.rgb[row * 3..(row + w) * 3].chunks_exact_mut(3);
            let coord_px = ann.coord[row * 3..(row + w) * 3].chunks_exact_mut(3);
            let ray_y = self.rays.row[y];
            for (x, (rgb, coord)) in rgb_px.zip(coord_px).enumerate() {
                let ray = Vec3::new(self.rays.col[x], ray_y, 1.0);
                let (z, mut normal, albedo, specular, shininess) = match triangles_row[x] {
                    NO_TRIANGLE => {
                        let (z, n, a, s) = background(scene, &cam_to_world, ray);
                        (z, n, a, s, 16)
                    }
                    t => {
                        let tri = &self.triangles[t as usize];
                        let obj = &scene.objects[tri.object as usize];
                        let (p, wts) = surface_point(&k, tri, x as f64, y as f64);
                        let nocs =
                            tri.nocs[0] * wts[0] + tri.nocs[1] * wts[1] + tri.nocs[2] * wts[2];
                        let normal = (tri.normals[0] * wts[0]
                            + tri.normals[1] * wts[1]
                            + tri.normals[2] * wts[2])
                            .normalized();
                        let mat = &obj.instance.materials[tri.part as usize];
                        let oi = tri.object as usize;
                        mask_row[x] = (oi + 1) as u8;
                        let tally = &mut self.tallies[oi];
                        tally.visible += 1;
                        let b = &mut tally.bbox;
                        *b = [
                            b[0].min(x as u32),
                            b[1].min(y as u32),
                            b[2].max(x as u32),
                            b[3].max(y as u32),
                        ];
                        if let Some(c) = obj.instance.category {
                            coord.copy_from_slice(&encode_nocs(nocs));
                            if c == Category::Mug && tri.part == MUG_HANDLE_PART {
                                tally.handle += 1;
                            }
                        }
                        let albedo = mat.albedo(nocs, obj.instance.nocs_extent);
                        (p.z, normal, albedo, mat.specular, mat.shininess as u32)
                    }
                };
                let view = (-ray) * inv_norm_row[x];
                let mut cos = normal.dot(view);
                if cos < 0.0 {
                    normal = -normal;
                    cos = -cos;
                }
                let diffuse = normal.dot(light.direction).max(0.0);
                let spec = if diffuse > 0.0 {
                    let half = (light.direction + view).normalized();
                    specular * light.intensity * pow_int(normal.dot(half).max(0.0), shininess)
                } else {
                    0.0
                };
                let lit = albedo.mul_elem(light.tint) * (light.ambient + light.intensity * diffuse);
                let bits = mix64(rgb_stream ^ (row + x) as u64);
                for (ch, (v, out)) in [lit.x, lit.y, lit.z].into_iter().zip(rgb).enumerate() {
                    let noise = self.config.rgb_noise * self.gauss.sample(bits >> (ch * 13)) as f64;
                    *out = round_clamped((v + spec) * 255.0 + noise, 255.0) as u8;
                }
                depth_row[x] = z as f32;
                cos_row[x] = cos as f32;
                lum_row[x] = luminance(albedo) as f32;
            }
        }

        let input = SensorInput {
            width: w,
            height: h,
            fx: k.fx,
            depth_m: clean_depth_m,
            cos_view: &self.cos_view,
            luminance: &self.luminance,
        };
        self.config.sensor.measure(
            &input,
            scene.seed,
            &self.gauss,
            &mut self.shadow,
            &mut frame.depth_mm,
        );

        for (oi, (obj, tally)) in scene.objects.iter().zip(&self.tallies).enumerate() {
            if tally.visible == 0 {
                continue;
            }
            let c = obj.instance.category;
            ann.instances.push(InstanceLabel {
                id: (oi + 1) as u8,
                category: c,
                model: obj.instance.model.clone(),
                rotation: obj.rotation.m,
                translation: obj.translation.to_array(),
                size: obj.instance.size().to_array(),
                scale: obj.instance.scale,
                bbox: tally.bbox,
                visible_pixels: tally.visible,
                handle_visible: (c == Some(Category::Mug))
                    .then_some(tally.handle >= HANDLE_VISIBLE_PIXELS),
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_noise_is_continuous_and_bounded() {
        for i in 0..1000 {
            let x = i as f64 * 0.0137 - 3.0;
            let a = value_noise(x, 0.5 * x, 9);
            let b = value_noise(x + 1e-6, 0.5 * x, 9);
            assert!((0.0..1.0).contains(&a));
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn wave_follows_sine_closely() {
        for i in -200..200 {
            let x = i as f64 * 0.05;
            assert!((wave(x) - libm::sin(x)).abs() < 0.06, "{x}");
        }
    }

    #[test]
    fn pow_int_matches_repeated_multiplication() {
        assert_eq!(pow_int(0.9, 0), 1.0);
        assert!((pow_int(0.9, 5) - 0.9 * 0.9 * 0.9 * 0.9 * 0.9).abs() < 1e-15);
    }

    #[test]
    fn frame_has_objects_table_and_valid_depth() {
        let mut sim = Simulator::new(SimConfig::default());
        let mut out = Rendered::new(sim.config.intrinsics);
        sim.render_seed(5, &mut out);
        let n = out.annotation.instances.len();
        assert!(n >= 2, "{n} instances visible");
        let validity = out.frame.depth_validity();
        assert!(
            validity > 0.6 && validity < 1.0,
            "depth validity {validity}"
        );
        // Every instance's mask pixel count equals its label.
        for inst in &out.annotation.instances {
            let count = out
                .annotation
                .mask
                .iter()
                .filter(|&&m| m == inst.id)
                .count();
            assert_eq!(count as u32, inst.visible_pixels);
        }
    }
}
