//! The exact intersection volume of two oriented boxes: the first box, as a
//! convex polyhedron, clipped by the six half-spaces of the second
//! (Sutherland–Hodgman on every face, plus the cap polygon each cut
//! leaves), then its volume by the divergence theorem. Fixed-size arrays,
//! no allocation.

use super::BoxPose;
use crate::math::Vec3;

/// An oriented box: centre, unit axes (a right-handed frame) and half
/// extents along them.
#[derive(Clone, Copy, Debug)]
pub struct Cuboid {
    pub centre: Vec3,
    pub axes: [Vec3; 3],
    pub half: [f64; 3],
}

impl Cuboid {
    /// The box a [`BoxPose`] describes. Its linear part must be a scaled
    /// rotation (the input checks reject anything else), so the columns are
    /// orthogonal and their lengths scale the extents.
    pub fn from_box(b: &BoxPose) -> Cuboid {
        let mut axes = [Vec3::ZERO; 3];
        let mut half = [0.0; 3];
        for a in 0..3 {
            let col = b.linear.col(a);
            let len = col.norm();
            axes[a] = col * (1.0 / len);
            half[a] = 0.5 * len * b.extent.to_array()[a];
        }
        Cuboid {
            centre: b.translation,
            axes,
            half,
        }
    }

    pub fn volume(&self) -> f64 {
        8.0 * self.half[0] * self.half[1] * self.half[2]
    }
}

/// Most faces a clipped box can have: its 6 plus one cap per clipping plane.
const MAX_FACES: usize = 12;
/// Most vertices of one face: a quadrilateral cut by 6 planes gains at most
/// one vertex per cut; a cap has at most one vertex per face it crosses.
const MAX_VERTS: usize = 16;

#[derive(Clone, Copy)]
struct Polygon {
    len: usize,
    v: [Vec3; MAX_VERTS],
}

impl Polygon {
    const EMPTY: Polygon = Polygon {
        len: 0,
        v: [Vec3::ZERO; MAX_VERTS],
    };

    fn push(&mut self, p: Vec3) {
        if self.len < MAX_VERTS {
            self.v[self.len] = p;
            self.len += 1;
        }
    }

    fn verts(&self) -> &[Vec3] {
        &self.v[..self.len]
    }
}

struct Polyhedron {
    len: usize,
    faces: [Polygon; MAX_FACES],
}

impl Polyhedron {
    /// The box's 6 faces, counter-clockwise seen from outside, in
    /// coordinates relative to `origin`.
    fn from_cuboid(c: &Cuboid, origin: Vec3) -> Polyhedron {
        let mut p = Polyhedron {
            len: 0,
            faces: [Polygon::EMPTY; MAX_FACES],
        };
        let centre = c.centre - origin;
        for a in 0..3 {
            let (b, d) = ((a + 1) % 3, (a + 2) % 3);
            let ub = c.axes[b] * c.half[b];
            let ud = c.axes[d] * c.half[d];
            for sign in [1.0, -1.0] {
                let fc = centre + c.axes[a] * (sign * c.half[a]);
                // Counter-clockwise about +axes[a] (axes[b] × axes[d] = axes[a]);
                // reversed for the face whose outward normal is −axes[a].
                let quad = [fc + ub + ud, fc - ub + ud, fc - ub - ud, fc + ub - ud];
                let face = &mut p.faces[p.len];
                for k in 0..4 {
                    face.push(if sign > 0.0 { quad[k] } else { quad[3 - k] });
                }
                p.len += 1;
            }
        }
        p
    }

    /// Keeps the part with `n·x ≤ d` (`n` a unit vector). Points within
    /// `eps` of the plane count as on it.
    fn clip(&mut self, n: Vec3, d: f64, eps: f64) {
        let mut any_outside = false;
        let mut any_inside = false;
        for f in &self.faces[..self.len] {
            for &p in f.verts() {
                let s = n.dot(p) - d;
                any_outside |= s > eps;
                any_inside |= s < -eps;
            }
        }
        if !any_outside {
            return;
        }
        if !any_inside {
            self.len = 0;
            return;
        }
        let mut cap = Polygon::EMPTY;
        let mut kept = 0;
        for i in 0..self.len {
            let face = self.faces[i];
            let mut out = Polygon::EMPTY;
            let m = face.len;
            for k in 0..m {
                let (p, q) = (face.v[k], face.v[(k + 1) % m]);
                let (sp, sq) = (n.dot(p) - d, n.dot(q) - d);
                if sp <= eps {
                    out.push(p);
                    if sp.abs() <= eps {
                        push_unique(&mut cap, p, eps);
                    }
                }
                if (sp < -eps && sq > eps) || (sp > eps && sq < -eps) {
                    // Interpolate from the inside end so both faces sharing
                    // the edge compute the same point.
                    let (a, b, sa, sb) = if sp < 0.0 {
                        (p, q, sp, sq)
                    } else {
                        (q, p, sq, sp)
                    };
                    let x = a + (b - a) * (sa / (sa - sb));
                    out.push(x);
                    push_unique(&mut cap, x, eps);
                }
            }
            if out.len >= 3 {
                self.faces[kept] = out;
                kept += 1;
            }
        }
        self.len = kept;
        if cap.len >= 3 && self.len < MAX_FACES {
            order_around(&mut cap, n);
            self.faces[self.len] = cap;
            self.len += 1;
        }
    }

    /// Volume by the divergence theorem: Σ over face fans of det/6.
    fn volume(&self) -> f64 {
        let mut six_v = 0.0;
        for f in &self.faces[..self.len] {
            let v = f.verts();
            for k in 1..v.len().saturating_sub(1) {
                six_v += v[0].dot(v[k].cross(v[k + 1]));
            }
        }
        six_v / 6.0
    }
}

fn push_unique(poly: &mut Polygon, p: Vec3, eps: f64) {
    if !poly.verts().iter().any(|&q| (q - p).norm() <= 4.0 * eps) {
        poly.push(p);
    }
}

/// Sorts a convex polygon's vertices counter-clockwise about `n`.
fn order_around(poly: &mut Polygon, n: Vec3) {
    let len = poly.len;
    let centroid = poly.verts().iter().fold(Vec3::ZERO, |a, &p| a + p) * (1.0 / len as f64);
    let helper = if n.x.abs() < 0.9 {
        Vec3::new(1.0, 0.0, 0.0)
    } else {
        Vec3::new(0.0, 1.0, 0.0)
    };
    let u = n.cross(helper).normalized();
    let w = n.cross(u);
    let angle = |p: Vec3| {
        let r = p - centroid;
        libm::atan2(r.dot(w), r.dot(u))
    };
    poly.v[..len].sort_by(|&a, &b| angle(a).total_cmp(&angle(b)));
}

/// The volume of the intersection of `a` and `b`, cubic metres.
pub fn box_intersection_volume(a: &Cuboid, b: &Cuboid) -> f64 {
    // Work relative to a's centre: small coordinates, small rounding.
    let origin = a.centre;
    let mut poly = Polyhedron::from_cuboid(a, origin);
    let scale = a.half.iter().chain(&b.half).fold(0.0f64, |m, &h| m.max(h));
    let eps = 1e-12 * scale.max(f64::MIN_POSITIVE);
    let centre = b.centre - origin;
    for k in 0..3 {
        let n = b.axes[k];
        let c = n.dot(centre);
        poly.clip(n, c + b.half[k], eps);
        poly.clip(-n, -c + b.half[k], eps);
        if poly.len == 0 {
            return 0.0;
        }
    }
    poly.volume().max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::Mat3;

    fn cuboid(centre: Vec3, rotation: Mat3, size: [f64; 3]) -> Cuboid {
        Cuboid::from_box(&BoxPose {
            linear: rotation,
            translation: centre,
            extent: Vec3::from_array(size),
        })
    }

    #[test]
    fn a_box_with_itself_gives_its_volume() {
        let c = cuboid(
            Vec3::new(0.3, -0.1, 0.9),
            Mat3::rot_z(0.5) * Mat3::rot_x(1.1),
            [0.1, 0.2, 0.3],
        );
        let v = box_intersection_volume(&c, &c);
        assert!((v - 0.006).abs() < 1e-15, "{v}");
    }

    #[test]
    fn a_box_inside_another_gives_the_small_volume() {
        let big = cuboid(Vec3::ZERO, Mat3::rot_y(0.3), [1.0, 1.0, 1.0]);
        let small = cuboid(Vec3::new(0.05, 0.0, 0.0), Mat3::rot_x(0.7), [0.2, 0.1, 0.3]);
        for (a, b) in [(&big, &small), (&small, &big)] {
            let v = box_intersection_volume(a, b);
            assert!((v - 0.006).abs() < 1e-15, "{v}");
        }
    }

    #[test]
    fn cube_rotated_45_degrees_about_its_axis() {
        // Unit cube ∩ the same cube turned 45° about z: a regular octagonal
        // prism of height 1 and area 2(√2 − 1)·... = 8·(1/2)²·tan(22.5°)·2.
        let a = cuboid(Vec3::ZERO, Mat3::IDENTITY, [1.0, 1.0, 1.0]);
        let b = cuboid(
            Vec3::ZERO,
            Mat3::rot_z(core::f64::consts::FRAC_PI_4),
            [1.0, 1.0, 1.0],
        );
        // Octagon with inradius r = ½: area = 8 r² tan(π/8).
        let area = 8.0 * 0.25 * (core::f64::consts::PI / 8.0).tan();
        let v = box_intersection_volume(&a, &b);
        assert!((v - area).abs() < 1e-12, "{v} vs {area}");
    }

    #[test]
    fn touching_and_disjoint_boxes_give_zero() {
        let a = cuboid(Vec3::ZERO, Mat3::IDENTITY, [1.0, 1.0, 1.0]);
        let touching = cuboid(Vec3::new(1.0, 0.0, 0.0), Mat3::IDENTITY, [1.0, 1.0, 1.0]);
        let far = cuboid(Vec3::new(3.0, 0.2, 0.0), Mat3::rot_y(0.4), [1.0, 1.0, 1.0]);
        assert!(box_intersection_volume(&a, &touching).abs() < 1e-12);
        assert_eq!(box_intersection_volume(&a, &far), 0.0);
    }
}
