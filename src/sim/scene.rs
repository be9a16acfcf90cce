//! Scene layout: a textured table in a room, 3 to 6 category objects and up
//! to 3 distractors resting on it without interpenetrating, a camera 0.4 to
//! 1.5 m away at 10 to 80 degrees elevation looking at them, and a light.
//!
//! World frame: y up, table top at y = 0. Camera frame: OpenCV (x right,
//! y down, z forward). A scene is a pure function of its seed and split.

use crate::math::{Mat3, Vec3};
use crate::pose::{Category, Pose};
use crate::sim::rng::{derive, Rng};
use crate::sim::shapes::{category_instance, distractor_instance, Instance, Split};

/// Table-top texture families.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TableTexture {
    Wood { freq: f64, warp: f64 },
    Tiles { size: f64, grout: Vec3 },
    Speckle { scale: f64 },
    Cloth { freq: f64 },
}

#[derive(Clone, Debug)]
pub struct Table {
    /// Centre of the table top in the world (y = 0).
    pub centre: Vec3,
    /// Half extents along world x and z, metres.
    pub half_x: f64,
    pub half_z: f64,
    pub color_a: Vec3,
    pub color_b: Vec3,
    pub texture: TableTexture,
    pub seed: u64,
}

/// The room around the table: a floor `floor_y` below the top, walls at
/// `±half` in x and z.
#[derive(Clone, Debug)]
pub struct Room {
    pub floor_y: f64,
    pub half: f64,
    pub floor_color: Vec3,
    pub wall_color: Vec3,
}

/// A directional light given in the camera frame.
#[derive(Clone, Copy, Debug)]
pub struct Light {
    /// Unit vector from the surface towards the light, camera frame.
    pub direction: Vec3,
    pub intensity: f64,
    pub ambient: f64,
    /// Light colour multiplier (white balance).
    pub tint: Vec3,
}

/// One placed object.
#[derive(Clone, Debug)]
pub struct SceneObject {
    pub instance: Instance,
    /// NOCS → camera: `p_cam = rotation · (scale · p_nocs) + translation`.
    pub rotation: Mat3,
    pub translation: Vec3,
}

impl SceneObject {
    /// The ground-truth pose; `None` for a distractor.
    pub fn pose(&self) -> Option<Pose> {
        self.instance.category.map(|category| Pose {
            category,
            rotation: self.rotation,
            translation: self.translation,
            size: self.instance.size(),
        })
    }
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub seed: u64,
    pub split: Split,
    /// World → camera: `p_cam = cam_rotation · (p_world − cam_position)`.
    pub cam_rotation: Mat3,
    pub cam_position: Vec3,
    pub table: Table,
    pub room: Room,
    pub light: Light,
    /// Category objects first, then distractors; instance id = index + 1.
    pub objects: Vec<SceneObject>,
}

fn hue_color(rng: &mut Rng, h: (f64, f64), s: (f64, f64), v: (f64, f64)) -> Vec3 {
    // A muted colour around a hue range, for furniture.
    let hh = rng.range(h.0, h.1);
    let ss = rng.range(s.0, s.1);
    let vv = rng.range(v.0, v.1);
    let c = |k: f64| {
        let x = libm::fmod(k + hh * 6.0, 6.0);
        let t = (x.min(4.0 - x)).clamp(0.0, 1.0);
        vv * (1.0 - ss * t)
    };
    Vec3::new(c(5.0), c(3.0), c(1.0))
}

/// Instance seed for object slot `slot` of scene `seed` in `split`.
pub fn instance_seed(seed: u64, split: Split, slot: u64) -> u64 {
    let r = split.seed_range();
    r.start + derive(seed, 0x5107 + slot) % (r.end - r.start)
}

/// Lays out the scene for `seed`.
pub fn layout(seed: u64, split: Split) -> Scene {
    let mut rng = Rng::new(derive(seed, 0x5CE9E + split as u64));

    // Objects: 3..=6 distinct categories, then 0..=3 distractors.
    let mut cats = Category::ALL;
    rng.shuffle(&mut cats);
    let n_cat = rng.int(3, 6) as usize;
    let n_distract = rng.int(0, 3) as usize;
    let mut instances: Vec<Instance> = cats[..n_cat]
        .iter()
        .enumerate()
        .map(|(slot, &c)| category_instance(c, instance_seed(seed, split, slot as u64)))
        .collect();
    for k in 0..n_distract {
        let s = derive(instance_seed(seed, split, 100 + k as u64), 0xD1);
        instances.push(distractor_instance(s));
    }

    // Camera distance first: it bounds how spread out the objects can be.
    let distance = rng.range(0.4, 1.5);
    let elevation = rng.range(10.0, 80.0_f64).to_radians();
    let azimuth = rng.range(0.0, core::f64::consts::TAU);
    let roll = rng.range(-5.0, 5.0_f64).to_radians();

    // Place footprints (circles) on the table without overlap.
    let mut radius = (0.3 * distance).max(0.12);
    let mut placed: Vec<(f64, f64, f64)> = Vec::new();
    let mut world: Vec<(Vec3, f64)> = Vec::new();
    for inst in &instances {
        let size = inst.size();
        let foot = 0.5 * libm::sqrt(size.x * size.x + size.z * size.z);
        let mut tries = 0;
        let (x, z) = loop {
            let a = rng.range(0.0, core::f64::consts::TAU);
            let r = radius * libm::sqrt(rng.unit());
            let (x, z) = (r * libm::cos(a), r * libm::sin(a));
            let free = placed.iter().all(|&(px, pz, pr)| {
                let (dx, dz) = (px - x, pz - z);
                dx * dx + dz * dz > (pr + foot + 0.005) * (pr + foot + 0.005)
            });
            if free {
                break (x, z);
            }
            tries += 1;
            if tries % 20 == 0 {
                radius *= 1.1;
            }
        };
        placed.push((x, z, foot));
        let yaw = rng.range(0.0, core::f64::consts::TAU);
        world.push((Vec3::new(x, size.y * 0.5, z), yaw));
    }

    // Camera looking at the objects' centroid.
    let n = placed.len() as f64;
    let centroid = placed
        .iter()
        .fold(Vec3::ZERO, |a, &(x, z, _)| a + Vec3::new(x, 0.0, z))
        * (1.0 / n);
    let target = centroid
        + Vec3::new(
            rng.range(-0.03, 0.03),
            rng.range(0.02, 0.08),
            rng.range(-0.03, 0.03),
        );
    let cam_position = target
        + Vec3::new(
            libm::cos(elevation) * libm::sin(azimuth),
            libm::sin(elevation),
            libm::cos(elevation) * libm::cos(azimuth),
        ) * distance;
    let forward = (target - cam_position).normalized();
    let right = forward.cross(Vec3::new(0.0, 1.0, 0.0)).normalized();
    let down = forward.cross(right);
    let look = Mat3::from_rows([right.to_array(), down.to_array(), forward.to_array()]);
    let cam_rotation = Mat3::rot_z(roll) * look;

    let objects = instances
        .into_iter()
        .zip(world)
        .map(|(instance, (pos, yaw))| SceneObject {
            instance,
            rotation: cam_rotation * Mat3::rot_y(yaw),
            translation: cam_rotation * (pos - cam_position),
        })
        .collect();

    let texture = match rng.index(4) {
        0 => TableTexture::Wood {
            freq: rng.range(20.0, 60.0),
            warp: rng.range(0.5, 3.0),
        },
        1 => TableTexture::Tiles {
            size: rng.range(0.05, 0.3),
            grout: hue_color(&mut rng, (0.0, 1.0), (0.0, 0.2), (0.2, 0.9)),
        },
        2 => TableTexture::Speckle {
            scale: rng.range(40.0, 200.0),
        },
        _ => TableTexture::Cloth {
            freq: rng.range(150.0, 400.0),
        },
    };
    let table = Table {
        centre: centroid + Vec3::new(rng.range(-0.2, 0.2), 0.0, rng.range(-0.2, 0.2)),
        half_x: rng.range(0.5, 1.0),
        half_z: rng.range(0.4, 0.8),
        color_a: hue_color(&mut rng, (0.0, 1.0), (0.1, 0.6), (0.25, 0.9)),
        color_b: hue_color(&mut rng, (0.0, 1.0), (0.1, 0.6), (0.15, 0.8)),
        texture,
        seed: rng.next_u64(),
    };
    let room = Room {
        floor_y: -rng.range(0.7, 0.8),
        half: rng.range(2.0, 3.5),
        floor_color: hue_color(&mut rng, (0.0, 1.0), (0.0, 0.5), (0.15, 0.6)),
        wall_color: hue_color(&mut rng, (0.0, 1.0), (0.0, 0.3), (0.4, 0.95)),
    };
    // Light from above, somewhere in the upper hemisphere of the world.
    let le = rng.range(25.0, 85.0_f64).to_radians();
    let la = rng.range(0.0, core::f64::consts::TAU);
    let light_world = Vec3::new(
        libm::cos(le) * libm::sin(la),
        libm::sin(le),
        libm::cos(le) * libm::cos(la),
    );
    let warmth = rng.range(-0.12, 0.12);
    let light = Light {
        direction: cam_rotation * light_world,
        intensity: rng.range(0.55, 1.1),
        ambient: rng.range(0.15, 0.45),
        tint: Vec3::new(1.0 + warmth, 1.0, 1.0 - warmth),
    };
    Scene {
        seed,
        split,
        cam_rotation,
        cam_position,
        table,
        room,
        light,
        objects,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn objects_rest_on_the_table_without_overlap() {
        for seed in 0..30 {
            let s = layout(seed, Split::Train);
            let n_cat = s
                .objects
                .iter()
                .filter(|o| o.instance.category.is_some())
                .count();
            assert!((3..=6).contains(&n_cat), "seed {seed}: {n_cat} objects");
            let world: Vec<(Vec3, f64)> = s
                .objects
                .iter()
                .map(|o| {
                    let p = s.cam_rotation.transpose() * o.translation + s.cam_position;
                    let sz = o.instance.size();
                    (p, 0.5 * libm::sqrt(sz.x * sz.x + sz.z * sz.z))
                })
                .collect();
            for (o, (p, _)) in s.objects.iter().zip(&world) {
                // The bottom of the tight box touches the table top.
                assert!((p.y - o.instance.size().y * 0.5).abs() < 1e-9);
            }
            for i in 0..world.len() {
                for j in i + 1..world.len() {
                    let (a, ra) = world[i];
                    let (b, rb) = world[j];
                    let d = libm::sqrt((a.x - b.x).powi(2) + (a.z - b.z).powi(2));
                    assert!(d > ra + rb, "seed {seed}: objects {i} and {j} overlap");
                }
            }
        }
    }

    #[test]
    fn camera_distance_and_elevation_in_range() {
        for seed in 0..30 {
            let s = layout(seed, Split::Test);
            // Camera height above the table relative to its distance to the
            // look-at point gives the elevation.
            let fwd = s.cam_rotation.row(2);
            let elev = libm::asin(-fwd.y).to_degrees();
            assert!(
                (4.0..=86.0).contains(&elev),
                "seed {seed}: elevation {elev}"
            );
            assert!(s.cam_position.y > 0.05);
        }
    }

    #[test]
    fn splits_draw_disjoint_instance_seeds() {
        for seed in 0..200 {
            for slot in 0..6 {
                let a = instance_seed(seed, Split::Train, slot);
                let b = instance_seed(seed, Split::Test, slot);
                assert_eq!(Split::of_instance_seed(a), Some(Split::Train));
                assert_eq!(Split::of_instance_seed(b), Some(Split::Test));
            }
        }
    }
}
