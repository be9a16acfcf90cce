//! Triangle meshes and the primitives the procedural shapes are built from:
//! surfaces of revolution, oriented boxes, swept tubes and flat quads.
//!
//! Every triangle carries a part index (which material paints it, and for
//! mugs whether it belongs to the handle). Vertex normals are area-weighted
//! averages over the triangles sharing a vertex, so a lathe is smooth and a
//! box (which gets its own vertices per face) stays flat.

use crate::math::{Mat3, Vec3};

/// An indexed triangle mesh.
#[derive(Clone, Debug, Default)]
pub struct Mesh {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
    pub triangles: Vec<[u32; 3]>,
    /// Part index per triangle.
    pub parts: Vec<u8>,
}

impl Mesh {
    fn push_vertex(&mut self, p: Vec3) -> u32 {
        self.positions.push(p);
        (self.positions.len() - 1) as u32
    }

    fn push_triangle(&mut self, a: u32, b: u32, c: u32, part: u8) {
        self.triangles.push([a, b, c]);
        self.parts.push(part);
    }

    /// A surface of revolution about the local y axis: `profile` is a list of
    /// `(radius, height)` points, swept through `segments` steps, then placed
    /// with `rotation` and `offset`. Radius 0 closes the surface on the axis.
    pub fn add_lathe(
        &mut self,
        profile: &[(f64, f64)],
        segments: usize,
        part: u8,
        rotation: Mat3,
        offset: Vec3,
    ) {
        let base = self.positions.len() as u32;
        for &(r, y) in profile {
            for s in 0..segments {
                let a = core::f64::consts::TAU * s as f64 / segments as f64;
                let local = Vec3::new(r * libm::cos(a), y, r * libm::sin(a));
                self.push_vertex(rotation * local + offset);
            }
        }
        self.connect_rings(base, profile.len(), segments, part, false);
    }

    /// Joins `rings` consecutive closed rings of `per_ring` vertices each,
    /// starting at vertex `base`, with two triangles per quad; `wrap` also
    /// joins the last ring to the first.
    fn connect_rings(&mut self, base: u32, rings: usize, per_ring: usize, part: u8, wrap: bool) {
        let seg = per_ring as u32;
        let n = rings as u32;
        let joins = if wrap { n } else { n.saturating_sub(1) };
        for i in 0..joins {
            let j = (i + 1) % n;
            for s in 0..seg {
                let a = base + i * seg + s;
                let b = base + i * seg + (s + 1) % seg;
                let c = base + j * seg + s;
                let d = base + j * seg + (s + 1) % seg;
                self.push_triangle(a, c, b, part);
                self.push_triangle(b, c, d, part);
            }
        }
    }

    /// A box with half extents `half` along the columns of `axes`, centred
    /// at `centre`; each face has its own vertices (flat shading).
    pub fn add_box(&mut self, centre: Vec3, axes: Mat3, half: Vec3, part: u8) {
        let ax = [
            axes.col(0) * half.x,
            axes.col(1) * half.y,
            axes.col(2) * half.z,
        ];
        for k in 0..3 {
            let (i, j) = ((k + 1) % 3, (k + 2) % 3);
            for sign in [1.0, -1.0] {
                let c = centre + ax[k] * sign;
                let (u, v) = if sign > 0.0 {
                    (ax[i], ax[j])
                } else {
                    (ax[j], ax[i])
                };
                let v0 = self.push_vertex(c - u - v);
                let v1 = self.push_vertex(c + u - v);
                let v2 = self.push_vertex(c + u + v);
                let v3 = self.push_vertex(c - u + v);
                self.push_triangle(v0, v1, v2, part);
                self.push_triangle(v0, v2, v3, part);
            }
        }
    }

    /// A flat quad with corners `c ± u ± v` (its own vertices).
    pub fn add_quad(&mut self, c: Vec3, u: Vec3, v: Vec3, part: u8) {
        let v0 = self.push_vertex(c - u - v);
        let v1 = self.push_vertex(c + u - v);
        let v2 = self.push_vertex(c + u + v);
        let v3 = self.push_vertex(c - u + v);
        self.push_triangle(v0, v1, v2, part);
        self.push_triangle(v0, v2, v3, part);
    }

    /// A tube of radius `tube` swept along `path` (at least 2 points), with
    /// `sides` vertices around it. An open tube's ends are left open (they
    /// are buried in the body it attaches to); a `closed` one joins its last
    /// point back to its first (a ring; do not repeat the first point).
    pub fn add_tube(&mut self, path: &[Vec3], tube: f64, sides: usize, part: u8, closed: bool) {
        let base = self.positions.len() as u32;
        let n = path.len();
        let tangent = |i: usize| {
            let (prev, next) = if closed {
                ((i + n - 1) % n, (i + 1) % n)
            } else {
                (i.saturating_sub(1), (i + 1).min(n - 1))
            };
            (path[next] - path[prev]).normalized()
        };
        // Rotation-minimising frame: carry the normal along the path by
        // projecting it onto each new cross-section (no twist, no pinch).
        let t0 = tangent(0);
        let helper = if t0.z.abs() < 0.9 {
            Vec3::new(0.0, 0.0, 1.0)
        } else {
            Vec3::new(1.0, 0.0, 0.0)
        };
        let mut a = t0.cross(helper).normalized();
        for (i, &centre) in path.iter().enumerate() {
            let t = tangent(i);
            a = (a - t * a.dot(t)).normalized();
            let b = t.cross(a);
            for s in 0..sides {
                let ang = core::f64::consts::TAU * s as f64 / sides as f64;
                let off = a * (tube * libm::cos(ang)) + b * (tube * libm::sin(ang));
                self.push_vertex(centre + off);
            }
        }
        self.connect_rings(base, n, sides, part, closed);
    }

    /// Axis-aligned bounds `(min, max)` of the vertices.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        let inf = Vec3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        self.positions
            .iter()
            .fold((inf, -inf), |(lo, hi), &p| (lo.min_elem(p), hi.max_elem(p)))
    }

    /// Moves the tight box centre to the origin and scales the tight box
    /// diagonal to 1 (NOCS normalisation); returns the normalised extents.
    pub fn normalize_nocs(&mut self) -> Vec3 {
        let (lo, hi) = self.bounds();
        let centre = (lo + hi) * 0.5;
        let inv = 1.0 / (hi - lo).norm();
        for p in &mut self.positions {
            *p = (*p - centre) * inv;
        }
        (hi - lo) * inv
    }

    /// Fills `normals` with area-weighted vertex normals.
    pub fn compute_normals(&mut self) {
        self.normals.clear();
        self.normals.resize(self.positions.len(), Vec3::ZERO);
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.positions[i as usize]);
            let n = (b - a).cross(c - a);
            for &i in t {
                self.normals[i as usize] = self.normals[i as usize] + n;
            }
        }
        for n in &mut self.normals {
            *n = n.normalized();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lathe_cylinder_has_expected_bounds_and_count() {
        let mut m = Mesh::default();
        m.add_lathe(
            &[(0.0, 0.0), (1.0, 0.0), (1.0, 2.0), (0.0, 2.0)],
            16,
            0,
            Mat3::IDENTITY,
            Vec3::ZERO,
        );
        assert_eq!(m.triangles.len(), 3 * 16 * 2);
        let (lo, hi) = m.bounds();
        assert!((lo - Vec3::new(-1.0, 0.0, -1.0)).norm() < 1e-9);
        assert!((hi - Vec3::new(1.0, 2.0, 1.0)).norm() < 0.03);
    }

    #[test]
    fn normalisation_centres_and_gives_unit_diagonal() {
        let mut m = Mesh::default();
        m.add_box(
            Vec3::new(3.0, 1.0, -2.0),
            Mat3::IDENTITY,
            Vec3::new(1.0, 2.0, 0.5),
            0,
        );
        let ext = m.normalize_nocs();
        assert!((ext.norm() - 1.0).abs() < 1e-12);
        let (lo, hi) = m.bounds();
        assert!(((lo + hi) * 0.5).norm() < 1e-12);
        assert!((ext.y / ext.x - 2.0).abs() < 1e-12);
    }

    #[test]
    fn box_normals_are_flat_and_unit() {
        let mut m = Mesh::default();
        m.add_box(Vec3::ZERO, Mat3::IDENTITY, Vec3::new(1.0, 1.0, 1.0), 0);
        m.compute_normals();
        for (p, n) in m.positions.iter().zip(&m.normals) {
            assert!((n.norm() - 1.0).abs() < 1e-12);
            // A face normal is parallel to one axis, and points outwards.
            assert!(p.dot(*n) > 0.99, "{p:?} {n:?}");
        }
    }
}
