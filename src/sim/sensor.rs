//! The depth sensor model: turns the rendered (exact) depth into what an
//! active-stereo camera reports.
//!
//! - Gaussian noise with standard deviation `base + quadratic · z²`
//!   (stereo depth error grows with the square of distance);
//! - millimetre quantisation, 0 meaning "no measurement";
//! - holes outside the working range, at depth discontinuities, on grazing
//!   surfaces, on dark (low-albedo) surfaces, and random speckle dropout;
//! - optionally IR-projector shadows: pixels the emitter, offset by a
//!   baseline along +x, cannot see.
//!
//! Randomness is a hash of (seed, pixel), so the result does not depend on
//! traversal order and is identical on every architecture.

use crate::math::round_clamped;
use crate::sim::rng::{mix64, GaussTable};

/// Sensor parameters (defaults resemble a RealSense D435 at 640x480).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorModel {
    /// Noise standard deviation at zero range, metres.
    pub noise_base_m: f64,
    /// Noise growth with range: sigma += this · z², per metre.
    pub noise_quadratic: f64,
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Probability that a pixel on a depth discontinuity is a hole.
    pub edge_hole_probability: f64,
    /// Below this |cos| between normal and view ray, a pixel is a hole with
    /// `grazing_hole_probability`.
    pub grazing_cos: f64,
    pub grazing_hole_probability: f64,
    /// Albedo luminance below which a pixel may be a hole (too dark for the
    /// stereo matcher), with probability rising to `dark_hole_probability`.
    pub dark_luminance: f64,
    pub dark_hole_probability: f64,
    pub speckle_probability: f64,
    /// Emitter offset along +x for IR shadows, metres; `None` disables them.
    pub ir_shadow_baseline_m: Option<f64>,
}

impl Default for SensorModel {
    fn default() -> Self {
        SensorModel {
            noise_base_m: 0.0008,
            noise_quadratic: 0.0022,
            min_range_m: 0.1,
            max_range_m: 4.0,
            edge_hole_probability: 0.6,
            grazing_cos: 0.2,
            grazing_hole_probability: 0.8,
            dark_luminance: 0.06,
            dark_hole_probability: 0.7,
            speckle_probability: 0.002,
            ir_shadow_baseline_m: None,
        }
    }
}

/// Per-pixel inputs of the sensor model, all `width x height`.
pub struct SensorInput<'a> {
    pub width: usize,
    pub height: usize,
    pub fx: f64,
    /// Exact depth in metres (`INFINITY` where nothing is hit).
    pub depth_m: &'a [f32],
    /// |cos| of the angle between surface normal and view ray.
    pub cos_view: &'a [f32],
    /// Albedo luminance 0..1.
    pub luminance: &'a [f32],
}

/// Uniform in [0, 1) from the 26 bits of `bits` starting at bit `shift`.
fn unit26(bits: u64, shift: u32) -> f64 {
    ((bits >> shift) & ((1 << 26) - 1)) as f64 * (1.0 / (1u64 << 26) as f64)
}

impl SensorModel {
    /// Writes the measured depth (mm) for `input` into `out`.
    /// `shadow` is scratch space reused across frames.
    pub fn measure(
        &self,
        input: &SensorInput<'_>,
        seed: u64,
        gauss: &GaussTable,
        shadow: &mut Vec<bool>,
        out: &mut [u16],
    ) {
        let (w, h) = (input.width, input.height);
        shadow.clear();
        shadow.resize(w * h, false);
        if let Some(b) = self.ir_shadow_baseline_m {
            // Sweep each row from the emitter's side; a pixel whose emitter
            // coordinate is not left of everything seen so far is occluded.
            let fb = input.fx * b;
            for y in 0..h {
                let mut running = f64::INFINITY;
                for x in (0..w).rev() {
                    let z = input.depth_m[y * w + x] as f64;
                    if !z.is_finite() {
                        continue;
                    }
                    let ue = x as f64 - fb / z;
                    if ue >= running {
                        shadow[y * w + x] = true;
                    } else {
                        running = ue;
                    }
                }
            }
        }
        let stream = mix64(seed ^ 0xDE97_4000);
        let d = input.depth_m;
        for y in 0..h {
            // Row slices (bounds checked once a row); a missing neighbour
            // row at the border is the row itself, which never differs.
            let row = y * w;
            let up = if y > 0 { row - w } else { row };
            let down = if y + 1 < h { row + w } else { row };
            let (here, above, below) = (&d[row..row + w], &d[up..up + w], &d[down..down + w]);
            let cos_row = &input.cos_view[row..row + w];
            let lum_row = &input.luminance[row..row + w];
            let shadow_row = &shadow[row..row + w];
            let out_row = &mut out[row..row + w];
            for x in 0..w {
                let z = here[x] as f64;
                if !(z >= self.min_range_m && z <= self.max_range_m) || shadow_row[x] {
                    out_row[x] = 0;
                    continue;
                }
                // One hash a pixel: bits 0..12 pick the Gaussian sample,
                // 12..38 and 38..64 are two independent uniforms.
                let bits = mix64(stream ^ (row + x) as u64);
                let threshold = 0.01 + 0.03 * z;
                let jumps = |n: f32| (n as f64 - z).abs() > threshold;
                let edge = jumps(here[x.saturating_sub(1)])
                    || jumps(here[(x + 1).min(w - 1)])
                    || jumps(above[x])
                    || jumps(below[x]);
                let u1 = unit26(bits, 12);
                let cos = cos_row[x] as f64;
                let lum = lum_row[x] as f64;
                let hole = (edge && u1 < self.edge_hole_probability)
                    || (cos < self.grazing_cos && u1 < self.grazing_hole_probability)
                    || (lum < self.dark_luminance
                        && u1 < self.dark_hole_probability * (1.0 - lum / self.dark_luminance))
                    || unit26(bits, 38) < self.speckle_probability;
                if hole {
                    out_row[x] = 0;
                    continue;
                }
                let sigma = self.noise_base_m + self.noise_quadratic * z * z;
                let noisy = z + sigma * gauss.sample(bits) as f64;
                out_row[x] = round_clamped(noisy * 1000.0, 65535.0).max(1) as u16;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(w: usize, h: usize, z: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        (vec![z; w * h], vec![1.0; w * h], vec![0.5; w * h])
    }

    fn run(model: &SensorModel, d: &[f32], c: &[f32], l: &[f32], w: usize, h: usize) -> Vec<u16> {
        let input = SensorInput {
            width: w,
            height: h,
            fx: 500.0,
            depth_m: d,
            cos_view: c,
            luminance: l,
        };
        let mut out = vec![0u16; w * h];
        model.measure(&input, 3, &GaussTable::new(), &mut Vec::new(), &mut out);
        out
    }

    #[test]
    fn noise_grows_with_distance_squared() {
        let model = SensorModel {
            speckle_probability: 0.0,
            ..SensorModel::default()
        };
        let (w, h) = (200, 100);
        let mut stds = Vec::new();
        for z in [0.5f32, 2.0] {
            let (d, c, l) = flat(w, h, z);
            let out = run(&model, &d, &c, &l, w, h);
            let vals: Vec<f64> = out.iter().map(|&v| v as f64 / 1000.0).collect();
            let mean = vals.iter().sum::<f64>() / vals.len() as f64;
            let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64;
            assert!((mean - z as f64).abs() < 0.002, "mean {mean} at {z}");
            stds.push(var.sqrt());
        }
        let expect = |z: f64| 0.0008 + 0.0022 * z * z;
        // Quantisation adds about 0.29 mm of spread at short range.
        assert!((stds[0] - expect(0.5)).abs() < 0.0006, "{stds:?}");
        assert!((stds[1] - expect(2.0)).abs() < 0.0008, "{stds:?}");
    }

    #[test]
    fn holes_at_edges_grazing_dark_and_out_of_range() {
        let model = SensorModel {
            speckle_probability: 0.0,
            ..SensorModel::default()
        };
        let (w, h) = (100, 100);
        let (mut d, mut c, mut l) = flat(w, h, 1.0);
        for y in 0..h {
            for x in 50..w {
                d[y * w + x] = 1.5; // a step: edge at x = 49/50
            }
            c[y * w + 10] = 0.05; // grazing column
            l[y * w + 20] = 0.0; // black column
            d[y * w + 30] = 5.0; // out of range
        }
        let out = run(&model, &d, &c, &l, w, h);
        let holes = |x: usize| (0..h).filter(|&y| out[y * w + x] == 0).count();
        assert_eq!(holes(30), h);
        assert!(holes(49) > 40 && holes(50) > 40, "edge holes");
        assert!(holes(10) > 60, "grazing holes");
        assert!(holes(20) > 55, "dark holes");
        assert_eq!(holes(5), 0, "flat, bright, frontal: no holes");
    }

    #[test]
    fn ir_shadow_falls_beside_a_near_object() {
        let model = SensorModel {
            speckle_probability: 0.0,
            edge_hole_probability: 0.0,
            ir_shadow_baseline_m: Some(0.05),
            ..SensorModel::default()
        };
        let (w, h) = (200, 1);
        let (mut d, c, l) = flat(w, h, 2.0);
        for z in &mut d[100..120] {
            *z = 0.5;
        }
        let out = run(&model, &d, &c, &l, w, h);
        // Disparity difference 500·0.05·(1/0.5 − 1/2) = 37.5 px, on the side
        // away from the emitter (left of the object).
        let shadowed: Vec<usize> = (0..w).filter(|&x| out[x] == 0).collect();
        assert_eq!(shadowed.first(), Some(&63));
        assert_eq!(shadowed.last(), Some(&99));
        assert!(out[100..120].iter().all(|&v| v > 0));
    }
}
