//! A z-buffer triangle rasteriser on the CPU.
//!
//! Pixel `(u, v)` is sampled at its integer coordinates (the convention of
//! [`Intrinsics`]). The first pass keeps, per
//! pixel, the nearest triangle by perspective-correct depth; the caller then
//! shades each pixel once (deferred), intersecting the pixel's ray with that
//! triangle's plane for the exact surface point. All arithmetic is `f64`,
//! so results are identical on every architecture.

use crate::frame::Intrinsics;
use crate::math::Vec3;

/// A triangle in camera space with its projection.
#[derive(Clone, Copy, Debug)]
pub struct CameraTriangle {
    pub object: u16,
    pub part: u8,
    /// Vertices in the camera frame, metres.
    pub vertices: [Vec3; 3],
    /// Vertex normals in the camera frame.
    pub normals: [Vec3; 3],
    /// Vertices in the object's NOCS frame.
    pub nocs: [Vec3; 3],
}

/// Marks a pixel no triangle covers.
pub const NO_TRIANGLE: u32 = u32::MAX;

/// Depth and triangle buffers, reused frame to frame.
#[derive(Default)]
pub struct Raster {
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f64>,
    pub triangle: Vec<u32>,
}

/// Near clipping distance: triangles with a vertex closer are skipped
/// (objects are never that close in the simulated scenes).
const NEAR: f64 = 0.05;

impl Raster {
    /// Clears the buffers for a `width x height` image.
    pub fn clear(&mut self, width: usize, height: usize) {
        self.width = width;
        self.height = height;
        self.depth.clear();
        self.depth.resize(width * height, f64::INFINITY);
        self.triangle.clear();
        self.triangle.resize(width * height, NO_TRIANGLE);
    }

    /// Rasterises triangle number `id` into the buffers.
    pub fn draw(&mut self, k: &Intrinsics, id: u32, tri: &CameraTriangle) {
        let v = tri.vertices;
        if v.iter().any(|p| p.z < NEAR) {
            return;
        }
        let s: [(f64, f64, f64); 3] = v.map(|p| {
            let iz = 1.0 / p.z;
            (k.fx * p.x * iz + k.cx, k.fy * p.y * iz + k.cy, iz)
        });
        let area = (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[1].1 - s[0].1) * (s[2].0 - s[0].0);
        if area.abs() < 1e-12 {
            return;
        }
        let inv_area = 1.0 / area;
        let min_x = s.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
        let max_x = s.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
        let min_y = s.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let max_y = s.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let x0 = min_x.ceil().max(0.0);
        let x1 = max_x.floor().min(self.width as f64 - 1.0);
        let y0 = min_y.ceil().max(0.0);
        let y1 = max_y.floor().min(self.height as f64 - 1.0);
        if x0 > x1 || y0 > y1 {
            return;
        }
        let (x0, x1, y0, y1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
        // Edge functions e_i(x, y) = a_i x + b_i y + c_i, normalised so that
        // they are the barycentric weights (sum 1, all >= 0 inside).
        let edge = |p: (f64, f64, f64), q: (f64, f64, f64)| {
            let a = (p.1 - q.1) * inv_area;
            let b = (q.0 - p.0) * inv_area;
            let c = (p.0 * q.1 - p.1 * q.0) * inv_area;
            (a, b, c)
        };
        let e0 = edge(s[1], s[2]);
        let e1 = edge(s[2], s[0]);
        let e2 = edge(s[0], s[1]);
        let edges = [e0, e1, e2];
        for y in y0..=y1 {
            let fy = y as f64;
            // The span of x where every edge function can be >= 0, widened
            // by a pixel against rounding; the exact test below decides.
            let (mut lo, mut hi) = (x0 as f64, x1 as f64);
            for &(a, b, c) in &edges {
                let rest = b * fy + c;
                if a > 0.0 {
                    lo = lo.max(-rest / a - 1.0);
                } else if a < 0.0 {
                    hi = hi.min(-rest / a + 1.0);
                } else if rest < 0.0 {
                    hi = lo - 1.0;
                }
            }
            if lo > hi {
                continue;
            }
            let (xa, xb) = (lo.ceil() as usize, (hi.floor() as usize).min(x1));
            let row = y * self.width;
            for x in xa.max(x0)..=xb {
                let fx = x as f64;
                let w0 = e0.0 * fx + e0.1 * fy + e0.2;
                let w1 = e1.0 * fx + e1.1 * fy + e1.2;
                let w2 = e2.0 * fx + e2.1 * fy + e2.2;
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let iz = w0 * s[0].2 + w1 * s[1].2 + w2 * s[2].2;
                let z = 1.0 / iz;
                let i = row + x;
                if z < self.depth[i] {
                    self.depth[i] = z;
                    self.triangle[i] = id;
                }
            }
        }
    }
}

/// The exact surface point of `tri` seen by pixel `(u, v)` and its
/// perspective-correct barycentric weights.
pub fn surface_point(k: &Intrinsics, tri: &CameraTriangle, u: f64, v: f64) -> (Vec3, [f64; 3]) {
    let ray = Vec3::new((u - k.cx) / k.fx, (v - k.cy) / k.fy, 1.0);
    let [a, b, c] = tri.vertices;
    let n = (b - a).cross(c - a);
    let denom = n.dot(ray);
    let t = if denom.abs() > 1e-300 {
        n.dot(a) / denom
    } else {
        a.z
    };
    let p = ray * t;
    // Barycentrics from sub-triangle areas (signed along n).
    let nn = n.dot(n);
    let w0 = (c - b).cross(p - b).dot(n) / nn;
    let w1 = (a - c).cross(p - c).dot(n) / nn;
    let w2 = 1.0 - w0 - w1;
    (p, [w0, w1, w2])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Intrinsics {
        Intrinsics {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
        }
    }

    fn tri(z: [f64; 3], object: u16) -> CameraTriangle {
        CameraTriangle {
            object,
            part: 0,
            vertices: [
                Vec3::new(-0.5, -0.5, z[0]),
                Vec3::new(0.5, -0.5, z[1]),
                Vec3::new(0.0, 0.5, z[2]),
            ],
            normals: [Vec3::new(0.0, 0.0, -1.0); 3],
            nocs: [Vec3::ZERO; 3],
        }
    }

    #[test]
    fn nearer_triangle_wins_and_depth_is_exact() {
        let mut r = Raster::default();
        r.clear(64, 48);
        let far = tri([2.0, 2.0, 2.0], 0);
        let near = tri([1.0, 1.0, 1.0], 1);
        r.draw(&k(), 0, &far);
        r.draw(&k(), 1, &near);
        let centre = 24 * 64 + 32;
        assert_eq!(r.triangle[centre], 1);
        assert!((r.depth[centre] - 1.0).abs() < 1e-12);
        // Winding does not matter.
        let mut flipped = near;
        flipped.vertices.swap(0, 1);
        r.clear(64, 48);
        r.draw(&k(), 7, &flipped);
        assert_eq!(r.triangle[centre], 7);
    }

    #[test]
    fn slanted_plane_depth_matches_ray_intersection() {
        let mut r = Raster::default();
        r.clear(64, 48);
        let t = tri([1.0, 1.5, 2.0], 0);
        r.draw(&k(), 0, &t);
        for y in 0..48 {
            for x in 0..64 {
                let i = y * 64 + x;
                if r.triangle[i] == NO_TRIANGLE {
                    continue;
                }
                let (p, w) = surface_point(&k(), &t, x as f64, y as f64);
                assert!((p.z - r.depth[i]).abs() < 1e-9, "({x},{y})");
                assert!(w.iter().all(|&w| w > -1e-9), "({x},{y}) outside");
            }
        }
        let covered = r.triangle.iter().filter(|&&t| t != NO_TRIANGLE).count();
        assert!(covered > 100);
    }

    #[test]
    fn triangles_behind_the_near_plane_are_skipped() {
        let mut r = Raster::default();
        r.clear(64, 48);
        r.draw(&k(), 0, &tri([0.01, 1.0, 1.0], 0));
        assert!(r.triangle.iter().all(|&t| t == NO_TRIANGLE));
    }
}
