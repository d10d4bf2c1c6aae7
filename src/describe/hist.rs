//! The gradient-histogram engine behind `sift`, `rootsift` and `psift`: tables precomputed once
//! per descriptor, per-patch work in flat loops over rows (vectorizable gradient and
//! orientation passes, then a scalar scatter of 4 weighted votes per pixel into a per-row
//! histogram that is folded into the two neighbouring cell rows).

use std::f32::consts::{FRAC_PI_2, PI};

use super::sift::SiftConfig;
use crate::format::{PATCH_BYTES, PATCH_SIZE};
use crate::load::gather::patch_to_f32;
use crate::load::Normalize;

/// Precomputed tables for one [`SiftConfig`].
#[derive(Clone, Debug)]
pub(crate) struct Engine {
    /// Side of the image the gradients are sampled on: 64 (octave 0) or 32 (octave 1).
    side: usize,
    /// Spatial cells per side.
    cells: usize,
    /// Orientation bins.
    orientations: usize,
    /// Normalized Gaussian smoothing taps in octave pixels (empty = none), length 2·radius + 1.
    kernel: Vec<f32>,
    /// Per pixel coordinate (column or row): first padded cell index (`floor(b) + 1`).
    bin: Vec<usize>,
    /// Per coordinate: weight of the first cell, (1 − frac) × Gaussian window.
    w_first: Vec<f32>,
    /// Per coordinate: weight of the second cell, frac × Gaussian window.
    w_second: Vec<f32>,
}

/// Reusable per-call buffers.
pub(crate) struct Scratch {
    img: Vec<f32>,
    tmp: Vec<f32>,
    padded: Vec<f32>,
    row_hist: Vec<f32>,
    hist: Vec<f32>,
}

impl Engine {
    /// Precomputes the tables; `config` must be valid (checked by `SiftConfig::validate`).
    pub(crate) fn new(config: &SiftConfig) -> Self {
        let cells = config.cells;
        let side = PATCH_SIZE >> config.octave;
        // σ are given in patch pixels; the octave image has 2^octave patch pixels per pixel.
        let scale = (1u32 << config.octave) as f32;
        let kernel = gaussian_kernel(config.smoothing_sigma / scale);
        let window_sigma = config.window_sigma / scale;
        let cell_width = side as f32 / cells as f32;
        let centre = (side as f32 - 1.0) / 2.0;
        let mut bin = vec![0usize; side];
        let mut w_first = vec![0f32; side];
        let mut w_second = vec![0f32; side];
        for x in 0..side {
            // Continuous cell coordinate: cell k spans [k·w, (k+1)·w), centre at (k + ½)·w.
            let b = (x as f32 + 0.5) / cell_width - 0.5;
            let first = b.floor();
            let frac = b - first;
            let d = x as f32 - centre;
            let g = if window_sigma.is_finite() {
                (-(d * d) / (2.0 * window_sigma * window_sigma)).exp()
            } else {
                1.0
            };
            // first ∈ [−1, cells − 1]: +1 maps it into the padded range [0, cells].
            bin[x] = (first as i64 + 1) as usize;
            w_first[x] = (1.0 - frac) * g;
            w_second[x] = frac * g;
        }
        Engine {
            side,
            cells,
            orientations: config.orientations,
            kernel,
            bin,
            w_first,
            w_second,
        }
    }

    /// Histogram length, cells² × orientations.
    pub(crate) fn dim(&self) -> usize {
        self.cells * self.cells * self.orientations
    }

    /// Fresh scratch buffers for this engine.
    pub(crate) fn scratch(&self) -> Scratch {
        let padded_cells = self.cells + 2;
        let side = self.side;
        Scratch {
            img: vec![0.0; side * side],
            tmp: vec![0.0; side * side],
            padded: vec![0.0; side + self.kernel.len()],
            row_hist: vec![0.0; padded_cells * self.orientations],
            hist: vec![0.0; padded_cells * padded_cells * self.orientations],
        }
    }

    /// The unnormalized histogram of one patch (4096 bytes) into `out` (length
    /// [`dim`](Self::dim)), layout `[cell_y][cell_x][orientation]`.
    pub(crate) fn histogram(&self, patch: &[u8; PATCH_BYTES], s: &mut Scratch, out: &mut [f32]) {
        // Octave 1 = the exact 2×2 mean (the loader's 32×32 conversion).
        patch_to_f32(patch, self.side, Normalize::None, &mut s.img);
        let side = self.side;
        if !self.kernel.is_empty() {
            self.smooth(s);
        }
        let o = self.orientations;
        let padded_cells = self.cells + 2;
        let row_len = padded_cells * o;
        s.hist.fill(0.0);
        let bins_per_radian = o as f32 / (2.0 * PI);
        let mut gx = [0f32; PATCH_SIZE];
        let mut mag = [0f32; PATCH_SIZE];
        let mut ori = [0f32; PATCH_SIZE];
        let (gx, mag, ori) = (&mut gx[..side], &mut mag[..side], &mut ori[..side]);
        for y in 0..side {
            let row = &s.img[y * side..(y + 1) * side];
            // Central differences (½·(I[+1] − I[−1])), one-sided at the border, as VLFeat.
            let up = &s.img[y.saturating_sub(1) * side..][..side];
            let down = &s.img[(y + 1).min(side - 1) * side..][..side];
            let gy_scale = if y == 0 || y == side - 1 { 1.0 } else { 0.5 };
            gx[0] = row[1] - row[0];
            gx[side - 1] = row[side - 1] - row[side - 2];
            for x in 1..side - 1 {
                gx[x] = 0.5 * (row[x + 1] - row[x - 1]);
            }
            for x in 0..side {
                let gy = gy_scale * (down[x] - up[x]);
                mag[x] = (gx[x] * gx[x] + gy * gy).sqrt();
                let t = atan2_approx(gy, gx[x]) * bins_per_radian;
                ori[x] = if t < 0.0 { t + o as f32 } else { t };
            }
            s.row_hist.fill(0.0);
            for x in 0..side {
                let t = ori[x];
                // t ∈ [0, o]; t == o (rounding) votes fully for bin 0 through o1.
                let o0 = (t as usize).min(o - 1);
                let f = t - o0 as f32;
                let o1 = if o0 + 1 == o { 0 } else { o0 + 1 };
                let m0 = mag[x] * (1.0 - f);
                let m1 = mag[x] * f;
                let b = self.bin[x] * o;
                let (wa, wb) = (self.w_first[x], self.w_second[x]);
                s.row_hist[b + o0] += wa * m0;
                s.row_hist[b + o1] += wa * m1;
                s.row_hist[b + o + o0] += wb * m0;
                s.row_hist[b + o + o1] += wb * m1;
            }
            let first = self.bin[y] * row_len;
            let (wa, wb) = (self.w_first[y], self.w_second[y]);
            let (h0, h1) = s.hist[first..first + 2 * row_len].split_at_mut(row_len);
            for ((a, b), &r) in h0.iter_mut().zip(h1.iter_mut()).zip(&s.row_hist) {
                *a += wa * r;
                *b += wb * r;
            }
        }
        // Drop the padding cells (votes that fell outside the patch's cell grid).
        for cy in 0..self.cells {
            let src = ((cy + 1) * padded_cells + 1) * o;
            let dst = cy * self.cells * o;
            out[dst..dst + self.cells * o].copy_from_slice(&s.hist[src..src + self.cells * o]);
        }
    }

    /// Separable Gaussian smoothing of `s.img` in place, borders replicated.
    fn smooth(&self, s: &mut Scratch) {
        let side = self.side;
        let k = &self.kernel;
        let r = k.len() / 2;
        // Horizontal pass: img → tmp through a border-replicated row.
        for y in 0..side {
            let row = &s.img[y * side..(y + 1) * side];
            s.padded[..r].fill(row[0]);
            s.padded[r..r + side].copy_from_slice(row);
            s.padded[r + side..].fill(row[side - 1]);
            let dst = &mut s.tmp[y * side..(y + 1) * side];
            dst.fill(0.0);
            for (j, &kj) in k.iter().enumerate() {
                for (d, &p) in dst.iter_mut().zip(&s.padded[j..j + side]) {
                    *d += kj * p;
                }
            }
        }
        // Vertical pass: tmp → img, rows clamped at the border.
        for y in 0..side {
            let dst = &mut s.img[y * side..(y + 1) * side];
            dst.fill(0.0);
            for (j, &kj) in k.iter().enumerate() {
                let src_y = (y + j).saturating_sub(r).min(side - 1);
                let src = &s.tmp[src_y * side..(src_y + 1) * side];
                for (d, &p) in dst.iter_mut().zip(src) {
                    *d += kj * p;
                }
            }
        }
    }
}

/// Taps of a normalized Gaussian of standard deviation `sigma`, radius ceil(3σ); empty for
/// σ = 0 (no smoothing).
fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    if sigma <= 0.0 {
        return Vec::new();
    }
    let radius = (3.0 * sigma).ceil() as i64;
    let taps: Vec<f64> = (-radius..=radius)
        .map(|i| (-((i * i) as f64) / (2.0 * f64::from(sigma).powi(2))).exp())
        .collect();
    let sum: f64 = taps.iter().sum();
    taps.iter().map(|&t| (t / sum) as f32).collect()
}

/// atan2(y, x) in (−π, π] by an odd 17th-order polynomial for atan on [0, 1] (Abramowitz &
/// Stegun 4.4.49; error below 1e-6 rad in f32, far below the 45° orientation bins) and octant
/// reflections; branch-free enough to vectorize. atan2(0, 0) = 0.
#[inline(always)]
pub(crate) fn atan2_approx(y: f32, x: f32) -> f32 {
    let ax = x.abs();
    let ay = y.abs();
    let hi = ax.max(ay);
    let lo = ax.min(ay);
    let a = lo / hi.max(f32::MIN_POSITIVE);
    let s = a * a;
    // Abramowitz & Stegun 4.4.49: |error| ≤ 2e-8 on [0, 1] (f32 rounding dominates).
    let poly =
        ((((((0.002_866_225_7 * s - 0.016_165_737) * s + 0.042_909_614) * s - 0.075_289_64) * s
            + 0.106_562_64)
            * s
            - 0.142_089)
            * s
            + 0.199_935_51)
            * s
            - 0.333_331_45;
    let mut r = a + a * s * poly;
    if ay > ax {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 {
        r = -r;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atan2_approximation_is_close_to_std() {
        let mut worst = 0f32;
        for i in 0..2000 {
            let angle = i as f32 * 0.00314159 - PI + 1e-4;
            for r in [0.01f32, 1.0, 300.0] {
                let (y, x) = (r * angle.sin(), r * angle.cos());
                worst = worst.max((atan2_approx(y, x) - y.atan2(x)).abs());
            }
        }
        assert!(worst < 1e-6, "max error {worst}");
        assert_eq!(atan2_approx(0.0, 0.0), 0.0);
    }

    #[test]
    fn kernel_sums_to_one() {
        let k = gaussian_kernel(1.2);
        assert_eq!(k.len(), 2 * 4 + 1);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(gaussian_kernel(0.0).is_empty());
    }

    #[test]
    fn cell_tables_cover_the_patch() {
        for cells in [4, 8] {
            let e = Engine::new(&SiftConfig {
                cells,
                octave: 0,
                window_sigma: f32::INFINITY,
                ..SiftConfig::sift()
            });
            for x in 0..PATCH_SIZE {
                assert!(e.bin[x] <= cells);
                assert!((e.w_first[x] + e.w_second[x] - 1.0).abs() < 1e-6);
            }
            // A pixel half a cell in votes (almost) only for the first cell.
            let w = PATCH_SIZE / cells;
            assert_eq!(e.bin[w / 2], 1);
            assert!(e.w_second[w / 2] < 0.07);
        }
    }
}
