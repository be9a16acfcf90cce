//! Procedural object instances: for each NOCS category a parametric shape
//! with at least five continuous shape parameters, a realistic metric size
//! and a material set; plus distractor objects of no category.
//!
//! An instance is a pure function of `(category, instance seed)`. Training
//! and test instances come from disjoint seed ranges ([`Split`]), so a test
//! split measures generalisation to unseen instances.
//!
//! Canonical frames follow ISTNET.md: y up, the tight box centred at the
//! origin, mug handles on +x; additionally camera lenses and laptop fronts
//! face +z. Meshes are stored NOCS-normalised (tight box diagonal 1); the
//! metric object is the mesh times [`Instance::scale`].

use crate::math::{Mat3, Vec3};
use crate::pose::Category;
use crate::sim::mesh::Mesh;
use crate::sim::rng::{derive, Rng};

/// Which instance pool a scene draws from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Test,
}

impl Split {
    /// Instance seeds of this split: train `[0, 2^31)`, test `[2^31, 2^32)`.
    pub const fn seed_range(self) -> core::ops::Range<u64> {
        match self {
            Split::Train => 0..(1 << 31),
            Split::Test => (1 << 31)..(1 << 32),
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Test => "test",
        }
    }

    pub fn from_name(s: &str) -> Option<Split> {
        match s {
            "train" => Some(Split::Train),
            "test" => Some(Split::Test),
            _ => None,
        }
    }

    /// The split an instance seed belongs to; `None` outside both ranges.
    pub fn of_instance_seed(seed: u64) -> Option<Split> {
        [Split::Train, Split::Test]
            .into_iter()
            .find(|s| s.seed_range().contains(&seed))
    }
}

/// How a part is painted, evaluated at NOCS coordinates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    Solid,
    /// A band `y0 <= h < y1` in a second colour (e.g. a label), where `h`
    /// is the height as a fraction of the tight box, 0 at the bottom.
    Band {
        y0: f64,
        y1: f64,
        color: Vec3,
    },
    /// Vertical stripes around the y axis, `count` per turn.
    Stripes {
        count: f64,
        color: Vec3,
    },
}

/// Surface appearance of one part (linear RGB in 0..1).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    pub color: Vec3,
    pub pattern: Pattern,
    /// Specular strength 0..1 and Blinn-Phong exponent.
    pub specular: f64,
    pub shininess: f64,
}

impl Material {
    pub const fn solid(color: Vec3, specular: f64) -> Material {
        Material {
            color,
            pattern: Pattern::Solid,
            specular,
            shininess: 32.0,
        }
    }

    /// The albedo at NOCS point `p` of an object with NOCS extents `extent`.
    pub fn albedo(&self, p: Vec3, extent: Vec3) -> Vec3 {
        match self.pattern {
            Pattern::Solid => self.color,
            Pattern::Band { y0, y1, color } => {
                let h = p.y / extent.y + 0.5;
                if h >= y0 && h < y1 {
                    color
                } else {
                    self.color
                }
            }
            Pattern::Stripes { count, color } => {
                let a = libm::atan2(p.z, p.x) / core::f64::consts::TAU + 0.5;
                if libm::fmod(a * count, 1.0) < 0.5 {
                    color
                } else {
                    self.color
                }
            }
        }
    }
}

/// Mug part index of the handle (used for handle visibility).
pub const MUG_HANDLE_PART: u8 = 1;

/// One object: category (or none for a distractor), identity, shape.
#[derive(Clone, Debug)]
pub struct Instance {
    pub category: Option<Category>,
    pub seed: u64,
    /// Model name as written to `meta.txt`, e.g. `mug_80000a1f`.
    pub model: String,
    /// The named continuous shape parameters this instance was built from.
    pub params: Vec<(&'static str, f64)>,
    /// NOCS-normalised mesh (tight box diagonal 1, centred).
    pub mesh: Mesh,
    /// Tight box extents of `mesh` (norm 1).
    pub nocs_extent: Vec3,
    /// Metric scale: tight box diagonal in metres.
    pub scale: f64,
    pub materials: Vec<Material>,
}

impl Instance {
    /// Metric tight box extents in metres.
    pub fn size(&self) -> Vec3 {
        self.nocs_extent * self.scale
    }
}

/// Lathe segments around the axis; profile curves use about as many steps.
const SEGMENTS: usize = 40;

fn hsv(h: f64, s: f64, v: f64) -> Vec3 {
    let h6 = libm::fmod(h, 1.0) * 6.0;
    let c = v * s;
    let x = c * (1.0 - (libm::fmod(h6, 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    Vec3::new(r + m, g + m, b + m)
}

fn random_color(rng: &mut Rng, s: (f64, f64), v: (f64, f64)) -> Vec3 {
    hsv(rng.unit(), rng.range(s.0, s.1), rng.range(v.0, v.1))
}

fn grey(rng: &mut Rng, lo: f64, hi: f64) -> Vec3 {
    let g = rng.range(lo, hi);
    Vec3::new(g, g, g * rng.range(0.95, 1.05))
}

/// Samples `n` points of a curve `f(t)`, t in [0, 1].
fn curve(n: usize, f: impl Fn(f64) -> (f64, f64)) -> Vec<(f64, f64)> {
    (0..=n).map(|i| f(i as f64 / n as f64)).collect()
}

/// Builds the instance of `category` identified by `seed`.
pub fn category_instance(category: Category, seed: u64) -> Instance {
    let mut rng = Rng::new(derive(seed, 0xC0FFEE + category.index() as u64));
    let mut mesh = Mesh::default();
    let id = Mat3::IDENTITY;
    let (params, materials, metric_dim): (Vec<(&'static str, f64)>, Vec<Material>, f64);
    match category {
        Category::Bottle => {
            let radius = rng.range(0.13, 0.24);
            let shoulder = rng.range(0.48, 0.72);
            let neck_r = rng.range(0.25, 0.45) * radius;
            let neck_len = rng.range(0.07, 0.2);
            let roundness = rng.range(0.0, 1.0);
            let cap_h = rng.range(0.03, 0.07);
            let neck_top = 1.0 - cap_h;
            let neck_bottom = neck_top - neck_len;
            let mut prof = vec![(0.0, 0.0), (radius * 0.9, 0.0), (radius, 0.03)];
            prof.extend(curve(12, |t| {
                let lin = radius + (neck_r - radius) * t;
                let round =
                    neck_r + (radius - neck_r) * libm::cos(t * core::f64::consts::FRAC_PI_2);
                let r = lin + (round - lin) * roundness;
                (r, shoulder + (neck_bottom - shoulder) * t)
            }));
            prof.extend([(neck_r, neck_top), (neck_r * 1.15, neck_top)]);
            mesh.add_lathe(&prof, SEGMENTS, 0, id, Vec3::ZERO);
            mesh.add_lathe(
                &[(neck_r * 1.15, neck_top), (neck_r * 1.15, 1.0), (0.0, 1.0)],
                SEGMENTS,
                2,
                id,
                Vec3::ZERO,
            );
            // Label band from 20 % to 45..70 % of the height.
            let band_top = rng.range(0.45, 0.7).min(shoulder);
            let body = random_color(&mut rng, (0.3, 0.9), (0.15, 0.8));
            let label = random_color(&mut rng, (0.0, 0.9), (0.3, 1.0));
            let cap = random_color(&mut rng, (0.0, 1.0), (0.1, 0.9));
            params = vec![
                ("radius_to_height", radius),
                ("shoulder_height", shoulder),
                ("neck_radius", neck_r),
                ("neck_length", neck_len),
                ("shoulder_roundness", roundness),
                ("cap_height", cap_h),
            ];
            materials = vec![
                Material {
                    color: body,
                    pattern: Pattern::Band {
                        y0: 0.2,
                        y1: band_top,
                        color: label,
                    },
                    specular: 0.6,
                    shininess: 64.0,
                },
                Material::solid(body, 0.6),
                Material::solid(cap, 0.3),
            ];
            metric_dim = rng.range(0.16, 0.32);
        }
        Category::Bowl => {
            let height = rng.range(0.5, 0.9);
            let foot_r = rng.range(0.35, 0.55);
            let foot_h = rng.range(0.03, 0.08) * height;
            let wall = rng.range(0.03, 0.07);
            let flare = rng.range(0.0, 0.12);
            let curvature = rng.range(0.5, 1.5);
            let outer = |t: f64| {
                let s = libm::pow(libm::sin(t * core::f64::consts::FRAC_PI_2), curvature);
                (
                    foot_r + (1.0 + flare - foot_r) * s,
                    foot_h + (height - foot_h) * t,
                )
            };
            let mut prof = vec![(0.0, 0.0), (foot_r, 0.0), (foot_r, foot_h)];
            prof.extend(curve(14, outer).into_iter().skip(1));
            let mut inner: Vec<(f64, f64)> = curve(14, outer)
                .into_iter()
                .rev()
                .map(|(r, y)| ((r - wall).max(0.0), y.max(foot_h + wall)))
                .collect();
            inner.push((0.0, foot_h + wall));
            prof.extend(inner);
            mesh.add_lathe(&prof, SEGMENTS, 0, id, Vec3::ZERO);
            let glaze = random_color(&mut rng, (0.0, 0.7), (0.3, 0.95));
            let rim = random_color(&mut rng, (0.0, 0.8), (0.2, 0.9));
            params = vec![
                ("height_to_radius", height),
                ("foot_radius", foot_r),
                ("foot_height", foot_h),
                ("wall_thickness", wall),
                ("lip_flare", flare),
                ("wall_curvature", curvature),
            ];
            let rim_pattern = if rng.chance(0.5) {
                Pattern::Band {
                    y0: rng.range(0.8, 0.92),
                    y1: 1.01,
                    color: rim,
                }
            } else {
                Pattern::Solid
            };
            materials = vec![Material {
                color: glaze,
                pattern: rim_pattern,
                specular: 0.5,
                shininess: 48.0,
            }];
            // Metric: the rim diameter.
            metric_dim = rng.range(0.12, 0.24);
        }
        Category::Can => {
            let radius = rng.range(0.26, 0.45);
            let neck = rng.range(0.82, 0.95);
            let neck_h = rng.range(0.05, 0.12);
            let bevel = rng.range(0.02, 0.06);
            let rim = rng.range(0.008, 0.02);
            let stripes = rng.range(2.0, 8.0);
            let side = [
                (0.0, 0.01),
                (radius * 0.85, 0.0),
                (radius, bevel),
                (radius, 1.0 - neck_h),
                (radius * neck, 1.0 - rim),
                (radius * neck, 1.0),
            ];
            let lid = [
                (radius * neck, 1.0),
                (radius * neck * 0.92, 1.0),
                (radius * neck * 0.9, 1.0 - 2.0 * rim),
                (0.0, 1.0 - 2.0 * rim),
            ];
            mesh.add_lathe(&side, SEGMENTS, 0, id, Vec3::ZERO);
            mesh.add_lathe(&lid, SEGMENTS, 1, id, Vec3::ZERO);
            let a = random_color(&mut rng, (0.4, 1.0), (0.3, 1.0));
            let b = random_color(&mut rng, (0.0, 1.0), (0.1, 1.0));
            params = vec![
                ("radius_to_height", radius),
                ("neck_taper", neck),
                ("neck_height", neck_h),
                ("bottom_bevel", bevel),
                ("rim_height", rim),
                ("stripe_count", stripes),
            ];
            let mut materials_can = vec![Material {
                color: a,
                pattern: Pattern::Stripes {
                    count: libm::floor(stripes),
                    color: b,
                },
                specular: 0.8,
                shininess: 96.0,
            }];
            materials_can.push(Material::solid(grey(&mut rng, 0.55, 0.85), 0.9));
            materials = materials_can;
            metric_dim = rng.range(0.08, 0.17);
        }
        Category::Mug => {
            let radius = rng.range(0.33, 0.5);
            let taper = rng.range(0.82, 1.05);
            let wall = rng.range(0.04, 0.08) * radius;
            let handle_r = rng.range(0.2, 0.33);
            let handle_t = rng.range(0.035, 0.07);
            let handle_c = rng.range(0.42, 0.6);
            let handle_aspect = rng.range(0.8, 1.3);
            let bottom_r = radius * taper;
            let prof = vec![
                (0.0, 0.0),
                (bottom_r, 0.0),
                (radius, 1.0),
                (radius - wall, 1.0),
                (bottom_r - wall, 0.08),
                (0.0, 0.08),
            ];
            mesh.add_lathe(&prof, SEGMENTS, 0, id, Vec3::ZERO);
            // Handle: half an ellipse in the xy plane on +x, ends buried in
            // the wall.
            let r_at = |y: f64| bottom_r + (radius - bottom_r) * y;
            let attach = r_at(handle_c) - wall;
            let path: Vec<Vec3> = (0..=20)
                .map(|i| {
                    let phi =
                        -core::f64::consts::FRAC_PI_2 + core::f64::consts::PI * i as f64 / 20.0;
                    Vec3::new(
                        attach + handle_r * libm::cos(phi),
                        handle_c + handle_r * handle_aspect * 0.8 * libm::sin(phi),
                        0.0,
                    )
                })
                .collect();
            mesh.add_tube(&path, handle_t, 12, MUG_HANDLE_PART, false);
            let glaze = random_color(&mut rng, (0.0, 0.8), (0.25, 0.95));
            let band = random_color(&mut rng, (0.0, 1.0), (0.2, 1.0));
            params = vec![
                ("radius_to_height", radius),
                ("taper", taper),
                ("wall_thickness", wall),
                ("handle_radius", handle_r),
                ("handle_thickness", handle_t),
                ("handle_height", handle_c),
                ("handle_aspect", handle_aspect),
            ];
            let body_pattern = if rng.chance(0.4) {
                Pattern::Band {
                    y0: rng.range(0.3, 0.5),
                    y1: rng.range(0.55, 0.75),
                    color: band,
                }
            } else {
                Pattern::Solid
            };
            materials = vec![
                Material {
                    color: glaze,
                    pattern: body_pattern,
                    specular: 0.5,
                    shininess: 48.0,
                },
                Material::solid(glaze, 0.5),
            ];
            metric_dim = rng.range(0.08, 0.12);
        }
        Category::Camera => {
            let h = rng.range(0.55, 0.8);
            let d = rng.range(0.3, 0.55);
            let lens_r = rng.range(0.18, 0.3).min(0.45 * h);
            let lens_len = rng.range(0.2, 0.7);
            let lens_x = rng.range(-0.15, 0.15);
            let bump = rng.range(0.05, 0.2);
            let grip = rng.range(0.0, 0.15);
            mesh.add_box(
                Vec3::new(0.0, h * 0.5, 0.0),
                id,
                Vec3::new(0.5, h * 0.5, d * 0.5),
                0,
            );
            mesh.add_box(
                Vec3::new(lens_x * 0.5, h + bump * 0.5, -d * 0.1),
                id,
                Vec3::new(0.16, bump * 0.5, d * 0.3),
                0,
            );
            if grip > 0.01 {
                mesh.add_box(
                    Vec3::new(-0.38, h * 0.45, d * 0.5 + grip * 0.5),
                    id,
                    Vec3::new(0.1, h * 0.42, grip * 0.5),
                    0,
                );
            }
            // Lens: a lathe about local y, turned to point along +z.
            let to_z = Mat3::rot_x(core::f64::consts::FRAC_PI_2);
            let lens_centre = Vec3::new(lens_x, h * 0.48, d * 0.5);
            let lens = [
                (lens_r * 0.9, 0.0),
                (lens_r, 0.05),
                (lens_r, lens_len * 0.7),
                (lens_r * 1.05, lens_len * 0.75),
                (lens_r * 1.05, lens_len),
            ];
            mesh.add_lathe(&lens, SEGMENTS, 1, to_z, lens_centre);
            mesh.add_lathe(
                &[
                    (lens_r * 1.05, lens_len),
                    (lens_r * 0.8, lens_len),
                    (0.0, lens_len - 0.02),
                ],
                SEGMENTS,
                2,
                to_z,
                lens_centre,
            );
            let body = if rng.chance(0.6) {
                grey(&mut rng, 0.03, 0.12)
            } else {
                grey(&mut rng, 0.45, 0.8)
            };
            params = vec![
                ("body_height", h),
                ("body_depth", d),
                ("lens_radius", lens_r),
                ("lens_length", lens_len),
                ("lens_offset", lens_x),
                ("top_bump", bump),
                ("grip_depth", grip),
            ];
            materials = vec![
                Material::solid(body, 0.3),
                Material::solid(grey(&mut rng, 0.02, 0.08), 0.4),
                Material {
                    color: Vec3::new(0.02, 0.03, 0.06),
                    pattern: Pattern::Solid,
                    specular: 0.9,
                    shininess: 128.0,
                },
            ];
            // Metric: body width (canonical x).
            metric_dim = rng.range(0.09, 0.16);
        }
        Category::Laptop => {
            let depth = rng.range(0.6, 0.8);
            let base_t = rng.range(0.02, 0.05);
            let lid_t = rng.range(0.012, 0.03);
            let angle = rng.range(95.0, 135.0_f64).to_radians();
            let lid_len = depth * rng.range(0.92, 1.0);
            let bezel = rng.range(0.02, 0.06);
            mesh.add_box(
                Vec3::new(0.0, base_t * 0.5, 0.0),
                id,
                Vec3::new(0.5, base_t * 0.5, depth * 0.5),
                0,
            );
            // Lid: hinged at the back edge, opened by `angle` from the base.
            let along = Vec3::new(0.0, libm::sin(angle), libm::cos(angle));
            let normal = Vec3::new(0.0, libm::cos(angle), -libm::sin(angle));
            let hinge = Vec3::new(0.0, base_t, -depth * 0.5);
            let axes = Mat3::from_cols(Vec3::new(1.0, 0.0, 0.0), along, normal);
            let lid_centre = hinge + along * (lid_len * 0.5) + normal * (lid_t * 0.5);
            mesh.add_box(
                lid_centre,
                axes,
                Vec3::new(0.5, lid_len * 0.5, lid_t * 0.5),
                0,
            );
            // Screen on the lid's inner face (facing the user, -normal side),
            // keyboard on top of the base.
            let inner = lid_centre - normal * (lid_t * 0.5 + 1e-3);
            mesh.add_quad(
                inner,
                Vec3::new(0.5 - bezel, 0.0, 0.0),
                along * (lid_len * 0.5 - bezel),
                1,
            );
            mesh.add_quad(
                Vec3::new(0.0, base_t + 1e-3, -depth * 0.12),
                Vec3::new(0.42, 0.0, 0.0),
                Vec3::new(0.0, 0.0, depth * 0.22),
                2,
            );
            let body = grey(&mut rng, 0.05, 0.8);
            params = vec![
                ("depth_to_width", depth),
                ("base_thickness", base_t),
                ("lid_thickness", lid_t),
                ("lid_angle_deg", angle.to_degrees()),
                ("lid_length", lid_len),
                ("bezel", bezel),
            ];
            materials = vec![
                Material::solid(body, 0.4),
                Material {
                    color: Vec3::new(0.01, 0.01, 0.015),
                    pattern: Pattern::Solid,
                    specular: 0.9,
                    shininess: 128.0,
                },
                Material::solid(grey(&mut rng, 0.02, 0.3), 0.2),
            ];
            // Metric: width (canonical x).
            metric_dim = rng.range(0.26, 0.40);
        }
    }
    finish(Some(category), seed, params, mesh, materials, metric_dim)
}

/// Normalises the mesh and derives the metric scale from the category's
/// characteristic dimension (height, or width where that is what varies).
fn finish(
    category: Option<Category>,
    seed: u64,
    params: Vec<(&'static str, f64)>,
    mut mesh: Mesh,
    materials: Vec<Material>,
    metric_dim: f64,
) -> Instance {
    let nocs_extent = mesh.normalize_nocs();
    mesh.compute_normals();
    let along = match category {
        Some(Category::Bowl) => nocs_extent.z,
        Some(Category::Camera | Category::Laptop) => nocs_extent.x,
        _ => nocs_extent.y,
    };
    let name = category.map_or("distractor", Category::name);
    Instance {
        category,
        seed,
        model: format!("{name}_{seed:08x}"),
        params,
        mesh,
        nocs_extent,
        scale: metric_dim / along,
        materials,
    }
}

/// A distractor: a box (book, carton), a ball, a cone or a ring; none of
/// them belongs to a NOCS category.
pub fn distractor_instance(seed: u64) -> Instance {
    let mut rng = Rng::new(derive(seed, 0xD15_7AC7));
    let mut mesh = Mesh::default();
    let id = Mat3::IDENTITY;
    let kind = rng.index(4);
    let a = rng.range(0.3, 1.0);
    let b = rng.range(0.3, 1.0);
    let c = rng.range(0.1, 1.0);
    match kind {
        0 => mesh.add_box(Vec3::ZERO, id, Vec3::new(0.5, c * 0.5, a * 0.5), 0),
        1 => {
            let prof = curve(16, |t| {
                let ang = -core::f64::consts::FRAC_PI_2 + core::f64::consts::PI * t;
                (
                    0.5 * libm::cos(ang).max(0.0),
                    0.5 * libm::sin(ang) * a.max(0.6),
                )
            });
            mesh.add_lathe(&prof, SEGMENTS, 0, id, Vec3::ZERO);
        }
        2 => mesh.add_lathe(
            &[
                (0.0, 0.0),
                (0.5, 0.0),
                (0.5 * b * 0.3, c + 0.3),
                (0.0, c + 0.3),
            ],
            if rng.chance(0.5) { 4 } else { SEGMENTS },
            0,
            id,
            Vec3::ZERO,
        ),
        _ => {
            let path: Vec<Vec3> = (0..28)
                .map(|i| {
                    let ang = core::f64::consts::TAU * i as f64 / 28.0;
                    Vec3::new(0.4 * libm::cos(ang), 0.0, 0.4 * libm::sin(ang))
                })
                .collect();
            mesh.add_tube(&path, 0.08 + 0.08 * b, 12, 0, true);
        }
    }
    let color = random_color(&mut rng, (0.0, 1.0), (0.1, 1.0));
    let size = rng.range(0.05, 0.2);
    let params = vec![
        ("kind", kind as f64),
        ("a", a),
        ("b", b),
        ("c", c),
        ("size", size),
    ];
    let materials = vec![Material::solid(color, rng.range(0.0, 0.6))];
    finish(None, seed, params, mesh, materials, size)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_category_has_five_parameters_and_unit_diagonal() {
        for c in Category::ALL {
            let inst = category_instance(c, 12345);
            assert!(inst.params.len() >= 5, "{c:?}");
            assert!((inst.nocs_extent.norm() - 1.0).abs() < 1e-9);
            let (lo, hi) = inst.mesh.bounds();
            assert!(((lo + hi) * 0.5).norm() < 1e-9, "{c:?} not centred");
            assert_eq!(inst.mesh.triangles.len(), inst.mesh.parts.len());
            let max_part = *inst.mesh.parts.iter().max().expect("parts") as usize;
            assert!(
                max_part < inst.materials.len(),
                "{c:?} part without material"
            );
        }
    }

    #[test]
    fn metric_sizes_are_realistic() {
        // (category, min, max) of the tight box diagonal in metres.
        let ranges = [
            (Category::Bottle, 0.16, 0.45),
            (Category::Bowl, 0.12, 0.36),
            (Category::Camera, 0.10, 0.30),
            (Category::Can, 0.08, 0.30),
            (Category::Laptop, 0.30, 0.70),
            (Category::Mug, 0.09, 0.22),
        ];
        for (c, lo, hi) in ranges {
            for seed in 0..50 {
                let s = category_instance(c, seed).scale;
                assert!(s > lo && s < hi, "{c:?} seed {seed}: diagonal {s} m");
            }
        }
    }

    #[test]
    fn instances_vary_within_a_category() {
        for c in Category::ALL {
            let a = category_instance(c, 1);
            let b = category_instance(c, 2);
            let differ = a
                .params
                .iter()
                .zip(&b.params)
                .filter(|(x, y)| (x.1 - y.1).abs() > 1e-6)
                .count();
            assert!(differ >= 5, "{c:?}: only {differ} parameters differ");
        }
    }

    #[test]
    fn mug_handle_is_on_plus_x() {
        for seed in 0..20 {
            let m = category_instance(Category::Mug, seed);
            let extent_x = |part: u8| {
                m.mesh
                    .triangles
                    .iter()
                    .zip(&m.mesh.parts)
                    .filter(|(_, &p)| p == part)
                    .flat_map(|(t, _)| t.iter().map(|&i| m.mesh.positions[i as usize].x))
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                        (lo.min(x), hi.max(x))
                    })
            };
            let (body_lo, body_hi) = extent_x(0);
            let (handle_lo, handle_hi) = extent_x(MUG_HANDLE_PART);
            assert!(
                handle_hi > body_hi + 0.05,
                "seed {seed}: handle sticks out on +x"
            );
            assert!(handle_lo > body_lo, "seed {seed}: nothing sticks out on -x");
        }
    }

    #[test]
    fn split_ranges_are_disjoint() {
        let train = Split::Train.seed_range();
        let test = Split::Test.seed_range();
        assert!(train.end <= test.start);
        assert_eq!(Split::of_instance_seed(train.end - 1), Some(Split::Train));
        assert_eq!(Split::of_instance_seed(test.start), Some(Split::Test));
        assert_eq!(Split::of_instance_seed(1 << 40), None);
    }
}
